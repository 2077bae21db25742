//! What is made from a finished run directory: SVG figures ([`plot`]), the
//! interactive replay page ([`page`]), the MCAP recording ([`recording`]),
//! and the rerun that checks a run reproduces ([`replay`]).

pub mod page;
pub mod plot;
pub mod recording;
pub mod replay;
