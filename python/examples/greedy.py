"""A greedy observer: heads for the obstacle the swarm knows least about.

    python python/examples/greedy.py --id K --connect ENDPOINT --key KEY

Each obstacle's uncertainty grows with the time since anyone saw it and shrinks
with the number of robots (this one and its peers, as the links delivered
them) that saw it this step. The robot picks the most uncertain obstacle and
steers, with a proportional-derivative law, to a point `STANDOFF` metres short
of where it was last seen. Position sensors only; a range-only reading tells
no position and is ignored. Not a built-in policy: an example of a policy of
one's own, with its own estimate in trajectory.csv.
"""

import math

from swarm_robot import Action, Estimate, main
from swarm_robot.wire import POSITION

STANDOFF = 15.0  # m
KP, KD = 0.5, 1.2  # 1/s^2, 1/s


class Greedy:
    def setup(self, scenario, robot_id):
        self.obstacles = max(1, len(scenario.get("obstacles", [])))
        self.a_max = float(scenario.get("mpc", {}).get("a_max", 5.0))
        self.last = {}  # obstacle -> (step, x, y)

    def step(self, obs):
        seen_by = {}
        for r in [obs.own] + list(obs.peers):
            if r.kind != POSITION:
                continue
            for s in r.sightings:
                seen_by[s.obstacle] = seen_by.get(s.obstacle, 0) + (r.step == obs.step)
                if s.obstacle not in self.last or self.last[s.obstacle][0] <= r.step:
                    self.last[s.obstacle] = (r.step, s.value[0], s.value[1])
        estimates = [Estimate() for _ in range(self.obstacles)]
        for j, (_, x, y) in self.last.items():
            if j < self.obstacles:
                estimates[j] = Estimate(mean=(x, y, 0.0, 0.0), seen=True)
        if not self.last:
            vx, vy = obs.velocity
            return Action(accel=(-vx / obs.dt, -vy / obs.dt), estimates=estimates)

        def uncertainty(j):
            since = obs.step - self.last[j][0]
            return since + 1.0 / (1.0 + seen_by.get(j, 0))

        j = max(sorted(self.last), key=uncertainty)
        _, ox, oy = self.last[j]
        px, py = obs.position
        d = math.hypot(px - ox, py - oy) or 1.0
        tx, ty = ox + (px - ox) * STANDOFF / d, oy + (py - oy) * STANDOFF / d
        ax = KP * (tx - px) - KD * obs.velocity[0]
        ay = KP * (ty - py) - KD * obs.velocity[1]
        n = math.hypot(ax, ay)
        if n > self.a_max:
            ax, ay = ax * self.a_max / n, ay * self.a_max / n
        # The plan it publishes (peers and the replay page see it): this acceleration held for 10 steps.
        (vx, vy), plan = obs.velocity, []
        for k in range(1, 11):
            t = k * obs.dt
            plan.append((px + vx * t + 0.5 * ax * t * t, py + vy * t + 0.5 * ay * t * t))
        fused = sum(len(r.sightings) for r in obs.peers) + len(obs.own.sightings)
        return Action(accel=(ax, ay), plan=plan, estimates=estimates, fused=fused)


if __name__ == "__main__":
    raise SystemExit(main(Greedy()))
