"""Bring your own robot to a swarm run: write `step(observation) -> acceleration`.

    from swarm_robot import main
    def step(obs):
        return (0.0, 0.0)
    raise SystemExit(main(step))

See docs/protocol.md for the protocol this package speaks.
"""

from .client import PROTOCOL, Action, Observation, Refused, WorldGone, main, run
from .wire import Estimate, Readings, Sighting

__all__ = ["PROTOCOL", "Action", "Observation", "Refused", "WorldGone", "main", "run", "Estimate", "Readings", "Sighting"]
