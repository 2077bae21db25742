"""A hold-still observer: brakes to a stop and stays there.

    python python/examples/hold.py --id K --connect ENDPOINT --key KEY

The same policy as the built-in `planner.kind = "hold"`, in the same
arithmetic (a = -v / dt; the world clips it to mpc.a_max), so a run with this
robot is byte-identical to one with the built-in twin.
"""

from swarm_robot import main


def step(obs):
    vx, vy = obs.velocity
    return (-vx / obs.dt, -vy / obs.dt)


if __name__ == "__main__":
    raise SystemExit(main(step))
