"""A constant-heading observer: accelerates to its cruise velocity and keeps it.

    python python/examples/constant_heading.py --id K --connect ENDPOINT --key KEY

The cruise velocity comes from the scenario the world sends when the robot
joins: its `[[observers]]` entry's `cruise_velocity`, else
`planner.cruise_velocity`, as for the built-in `planner.kind =
"constant_heading"`. a = (c - v) / dt, clipped by the world to mpc.a_max.
"""

from swarm_robot import main


class ConstantHeading:
    def setup(self, scenario, robot_id):
        mine = scenario.get("observers", [])[robot_id - 1]
        c = mine.get("cruise_velocity", scenario.get("planner", {}).get("cruise_velocity", [0.0, 0.0]))
        self.cruise = (float(c[0]), float(c[1]))

    def step(self, obs):
        (cx, cy), (vx, vy) = self.cruise, obs.velocity
        return ((cx - vx) / obs.dt, (cy - vy) / obs.dt)


if __name__ == "__main__":
    raise SystemExit(main(ConstantHeading()))
