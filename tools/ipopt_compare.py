#!/usr/bin/env python3
"""Offline check of the MPC solver against IPOPT (CasADi), not part of CI.

    python3 tools/ipopt_compare.py [--instances 300] [--seed 1] [--swarm target/release/swarm]

Creates a virtual environment in tools/.venv (CasADi from PyPI) on first use, draws seeded
random instances from the closed-loop distribution (a fast main robot, crossings near and far,
alpha 0-3, forecast covariances growing over the horizon), solves each with `swarm mpc
--problem` and with IPOPT from a cold start, and prints a Markdown table: how often our cost is
worse than IPOPT's by more than 0.1 %, how often a feasible instance (IPOPT found a feasible
point) is called infeasible, and the median time ratio.
"""
import argparse
import json
import math
import os
import random
import statistics
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
VENV = os.path.join(HERE, ".venv")


def ensure_casadi():
    try:
        import casadi  # noqa: F401
        return
    except ImportError:
        pass
    py = os.path.join(VENV, "bin", "python3")
    if os.environ.get("IPOPT_COMPARE_IN_VENV"):
        sys.exit("casadi is still missing inside tools/.venv")
    if not os.path.exists(py):
        subprocess.check_call([sys.executable, "-m", "venv", VENV])
        subprocess.check_call([py, "-m", "pip", "install", "--quiet", "casadi==3.8.2"])
    env = dict(os.environ, IPOPT_COMPARE_IN_VENV="1")
    os.execve(py, [py] + sys.argv, env)


def instance(rng):
    """One closed-loop-like instance in `swarm mpc` form."""
    n, dt, D = 20, 0.1, 10.0
    speed = rng.uniform(20.0, 40.0)
    x0 = rng.uniform(95.0, 150.0)
    heading = math.radians(rng.uniform(-8.0, 8.0))
    pos = [x0, rng.uniform(-5.0, 5.0)]
    vel = [-speed * math.cos(heading), speed * math.sin(heading)]
    # The obstacle crosses x = 75 upwards, near or far from the robot's path.
    oy0 = rng.uniform(-30.0, 5.0)
    ovy = rng.uniform(4.0, 12.0)
    ovx = rng.uniform(-1.0, 1.0)
    c0 = rng.uniform(0.1, 10.0)
    growth = rng.uniform(0.0, 1.0)
    obstacle = []
    for k in range(1, n + 1):
        t = k * dt
        var = c0 * (1.0 + growth * k / n)
        rho = rng.uniform(-0.3, 0.3) * var
        obstacle.append({"mean": [75.0 + ovx * t, oy0 + ovy * t], "cov": [[var, rho], [rho, var * 1.2]]})
    return {
        "dt": dt, "horizon": n, "safe_distance": D, "alpha": rng.choice([0.0, 0.5, 1.0, 1.5, 2.0, 3.0]),
        "v_max": 40.0, "a_max": 40.0, "goal": [0.0, 0.0], "position": pos, "velocity": vel,
        "obstacle": obstacle,
    }


def ipopt(p):
    """Cost, whether IPOPT found a feasible point, and its wall time (s), from a cold start."""
    import casadi as ca
    n, dt = p["horizon"], p["dt"]
    u = ca.SX.sym("u", 2 * n)
    px, py = p["position"]
    vx, vy = p["velocity"]
    vl = max(p["v_max"], math.hypot(vx, vy) * (1 + 1e-9) + 1e-9)
    cost, g, lbg, ubg = 0, [], [], []
    for k in range(n):
        ux, uy = u[2 * k], u[2 * k + 1]
        px, py = px + vx * dt + 0.5 * dt * dt * ux, py + vy * dt + 0.5 * dt * dt * uy
        vx, vy = vx + dt * ux, vy + dt * uy
        cost += (px - p["goal"][0]) ** 2 + (py - p["goal"][1]) ** 2
        o = p["obstacle"][k]
        dx, dy = px - o["mean"][0], py - o["mean"][1]
        c = o["cov"]
        q = dx * (c[0][0] * dx + c[0][1] * dy) + dy * (c[1][0] * dx + c[1][1] * dy)
        g += [p["safe_distance"] ** 2 - (dx * dx + dy * dy) + 2 * p["alpha"] * ca.sqrt(q + 1e-12),
              vx * vx + vy * vy - vl * vl, ux * ux + uy * uy - p["a_max"] ** 2]
        lbg += [-ca.inf] * 3
        ubg += [0.0] * 3
    solver = ca.nlpsol("s", "ipopt", {"x": u, "f": cost, "g": ca.vertcat(*g)},
                       {"ipopt.print_level": 0, "print_time": 0, "ipopt.max_iter": 3000, "ipopt.tol": 1e-8})
    t = time.perf_counter()
    r = solver(x0=[0.0] * (2 * n), lbg=lbg, ubg=ubg)
    wall = time.perf_counter() - t
    gv = [float(x) for x in r["g"].full().ravel()]
    feasible = max(gv) <= 1e-6 * max(1.0, p["safe_distance"] ** 2)
    return float(r["f"]), feasible, wall, [float(x) for x in r["x"].full().ravel()]


def ours(swarm, p):
    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
        json.dump(p, f)
        path = f.name
    try:
        out = subprocess.run([swarm, "mpc", "--problem", path], capture_output=True, text=True, check=True)
    finally:
        os.unlink(path)
    s = json.loads(out.stdout)
    return s["cost"], s["status"], s["solve_us"] * 1e-6, s


def main():
    ensure_casadi()
    ap = argparse.ArgumentParser()
    ap.add_argument("--instances", type=int, default=300)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--swarm", default=os.path.join(HERE, "..", "target", "release", "swarm"))
    ap.add_argument("--dump", help="write each instance that is worse than IPOPT's, or called infeasible, "
                    "with both solutions, to this directory")
    a = ap.parse_args()
    rng = random.Random(a.seed)
    rows = []
    for i in range(a.instances):
        p = instance(rng)
        c_ours, status, t_ours, sol = ours(a.swarm, p)
        c_ip, feas_ip, t_ip, x_ip = ipopt(p)
        rows.append((c_ours, status, t_ours, c_ip, feas_ip, t_ip))
        if a.dump and feas_ip and (status == "infeasible" or c_ours > c_ip * 1.001):
            os.makedirs(a.dump, exist_ok=True)
            with open(os.path.join(a.dump, f"instance-{i}.json"), "w") as f:
                json.dump({"problem": p, "ours": sol, "ipopt": {"cost": c_ip, "controls": x_ip}}, f, indent=1)
    both = [r for r in rows if r[4] and r[1] != "infeasible"]
    worse = [r for r in both if r[0] > r[3] * 1.001]
    false_infeasible = [r for r in rows if r[4] and r[1] == "infeasible"]
    ratio = statistics.median(r[5] / r[2] for r in rows if r[2] > 0)
    print(f"| instances | IPOPT feasible | cost worse than IPOPT by > 0.1 % | feasible called infeasible | median IPOPT time / ours |")
    print("|---|---|---|---|---|")
    feas = sum(1 for r in rows if r[4])
    print(f"| {len(rows)} | {feas} | {len(worse)} of {len(both)} ({100 * len(worse) / max(1, len(both)):.1f} %) "
          f"| {len(false_infeasible)} | {ratio:.1f}x |")
    print(f"\nmedian solve time: ours {1e6 * statistics.median(r[2] for r in rows):.0f} us, "
          f"IPOPT {1e3 * statistics.median(r[5] for r in rows):.2f} ms")
    if worse:
        gaps = sorted(100 * (r[0] / r[3] - 1) for r in worse)
        print(f"\nworse by {gaps[0]:.2f} % to {gaps[-1]:.2f} % (median {statistics.median(gaps):.2f} %)")


if __name__ == "__main__":
    main()
