//! The runners of one episode: on threads of this process ([`sim`]), as one
//! OS process per robot over iceoryx2 ([`launch`]), and between hosts over
//! Zenoh ([`net`]). Each writes the same run directory, and assembles the
//! run's outcome from the robots' end-of-run reports the same way ([`report`]).

pub mod launch;
pub mod net;
pub mod report;
pub mod sim;
