#!/usr/bin/env python3
"""Offline check of the MPC solver against IPOPT (CasADi), not part of CI.

    python3 tools/ipopt_compare.py [--instances 300] [--seed 1] [--crowd] [--swarm target/release/swarm]
                                   [--dump DIR] [--ipopt-cache FILE]

Creates a virtual environment in tools/.venv (CasADi from PyPI) on first use, draws seeded
random instances from the closed-loop distribution (a fast main robot, crossings near and far,
alpha 0-3, forecast covariances growing over the horizon), solves each with `swarm mpc
--problem` and with IPOPT from a cold start, and prints a Markdown table: how often our cost is
worse than IPOPT's by more than 0.1 %, how often a feasible instance (IPOPT found a feasible
point) is called infeasible, and the median time ratio. With --crowd the instances have 2-10
obstacles (`others`) and 0-6 walls (`map`); IPOPT keeps each step's segment clear of each
wall exactly, by a separating line per segment and wall as extra variables. With
--ipopt-cache, IPOPT's answers are kept in FILE by each instance's content, so comparing another
build of ours on the same instances does not solve them again (the time ratio then uses the
IPOPT times recorded when they were solved).
"""
import argparse
import hashlib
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


def crowd_instance(rng):
    """`instance` with 2-10 obstacles and 0-6 walls: the further obstacles cross towards the
    path from either side, the walls lie at random clear of the start and the goal."""
    p = instance(rng)
    n, dt = p["horizon"], p["dt"]
    p["others"] = []
    for _ in range(rng.randint(1, 9)):
        x, side = rng.uniform(10.0, 140.0), rng.choice([-1.0, 1.0])
        y0, vy, c0 = side * rng.uniform(8.0, 40.0), -side * rng.uniform(0.0, 10.0), rng.uniform(0.1, 10.0)
        vx = rng.uniform(-3.0, 3.0)
        forecast = []
        for k in range(1, n + 1):
            var = c0 * (1.0 + k / n)
            forecast.append({"mean": [x + vx * k * dt, y0 + vy * k * dt], "cov": [[var, 0.0], [0.0, var]]})
        p["others"].append({"safe_distance": rng.choice([8.0, 10.0, 12.0]), "obstacle": forecast})
    clearance = rng.choice([0.5, 1.0, 2.0])
    shapes, count = [], rng.randint(0, 6)
    while len(shapes) < count:
        cx, cy = rng.uniform(0.0, 150.0), rng.uniform(-40.0, 40.0)
        length, angle, thick = rng.uniform(5.0, 30.0), rng.uniform(0.0, math.pi), rng.choice([0.0, 0.3, 1.0])
        ux, uy = math.cos(angle) * length / 2, math.sin(angle) * length / 2
        a, b = (cx - ux, cy - uy), (cx + ux, cy + uy)
        if thick == 0.0:
            shape = [list(a), list(b)]
        else:
            hx, hy = -math.sin(angle) * thick / 2, math.cos(angle) * thick / 2
            shape = [[a[0] - hx, a[1] - hy], [b[0] - hx, b[1] - hy], [b[0] + hx, b[1] + hy], [a[0] + hx, a[1] + hy]]
        if all(segment_point_distance(shape, q) > clearance + 1.0 for q in (p["position"], p["goal"])):
            shapes.append(shape)
    if shapes:
        p["map"] = {"clearance": clearance, "shapes": shapes}
    return p


def segment_point_distance(shape, q):
    """Distance from point q to the shape's outline (enough to keep starts clear of thin shapes)."""
    best = math.inf
    for i in range(len(shape)):
        a, b = shape[i], shape[(i + 1) % len(shape)]
        dx, dy = b[0] - a[0], b[1] - a[1]
        t = max(0.0, min(1.0, ((q[0] - a[0]) * dx + (q[1] - a[1]) * dy) / (dx * dx + dy * dy)))
        best = min(best, math.hypot(q[0] - a[0] - t * dx, q[1] - a[1] - t * dy))
    return best


def collision(p, o, D, dx, dy, ca):
    """The sigma-tightened collision constraint with forecast step o (<= 0 when kept)."""
    c = o["cov"]
    q = dx * (c[0][0] * dx + c[0][1] * dy) + dy * (c[1][0] * dx + c[1][1] * dy)
    return D ** 2 - (dx * dx + dy * dy) + 2 * p["alpha"] * ca.sqrt(q + 1e-12)


def ipopt(p):
    """Cost, whether IPOPT found a feasible point, and its wall time (s), from a cold start."""
    import casadi as ca
    n, dt = p["horizon"], p["dt"]
    u = ca.SX.sym("u", 2 * n)
    shapes = p.get("map", {}).get("shapes", [])
    clearance = p.get("map", {}).get("clearance", 0.0)
    # The map exactly: for each step's segment and each shape, a separating line at angle
    # theta and offset b with both ends of the segment clearance beyond it and every vertex
    # of the shape behind it (a convex shape and a segment are that far apart iff one exists).
    sep = ca.SX.sym("sep", 2 * n * len(shapes))
    prev = p["position"]
    px, py = p["position"]
    vx, vy = p["velocity"]
    vl = max(p["v_max"], math.hypot(vx, vy) * (1 + 1e-9) + 1e-9)
    cost, g, lbg, ubg = 0, [], [], []
    for k in range(n):
        ux, uy = u[2 * k], u[2 * k + 1]
        px, py = px + vx * dt + 0.5 * dt * dt * ux, py + vy * dt + 0.5 * dt * dt * uy
        vx, vy = vx + dt * ux, vy + dt * uy
        cost += (px - p["goal"][0]) ** 2 + (py - p["goal"][1]) ** 2
        for o, D in [(p["obstacle"][k], p["safe_distance"])] + [(x["obstacle"][k], x["safe_distance"]) for x in p.get("others", [])]:
            g.append(collision(p, o, D, px - o["mean"][0], py - o["mean"][1], ca))
        g += [vx * vx + vy * vy - vl * vl, ux * ux + uy * uy - p["a_max"] ** 2]
        for j, shape in enumerate(shapes):
            theta, b = sep[2 * (k * len(shapes) + j)], sep[2 * (k * len(shapes) + j) + 1]
            nx, ny = ca.cos(theta), ca.sin(theta)
            g += [b + clearance - (nx * px + ny * py), b + clearance - (nx * prev[0] + ny * prev[1])]
            g += [nx * v[0] + ny * v[1] - b for v in shape]
        prev = (px, py)
    lbg, ubg = [-ca.inf] * len(g), [0.0] * len(g)
    solver = ca.nlpsol("s", "ipopt", {"x": ca.vertcat(u, sep), "f": cost, "g": ca.vertcat(*g)},
                       {"ipopt.print_level": 0, "print_time": 0, "ipopt.max_iter": 3000, "ipopt.tol": 1e-8})
    # Cold: no control, and each separating line facing the robot's start from the shape.
    x0 = [0.0] * (2 * n)
    for _ in range(n):
        for shape in shapes:
            cx = sum(v[0] for v in shape) / len(shape)
            cy = sum(v[1] for v in shape) / len(shape)
            theta = math.atan2(p["position"][1] - cy, p["position"][0] - cx)
            b = max(math.cos(theta) * v[0] + math.sin(theta) * v[1] for v in shape)
            x0 += [theta, b]
    t = time.perf_counter()
    r = solver(x0=x0, lbg=lbg, ubg=ubg)
    wall = time.perf_counter() - t
    gv = [float(x) for x in r["g"].full().ravel()]
    feasible = max(gv) <= 1e-6 * max(1.0, p["safe_distance"] ** 2)
    return float(r["f"]), feasible, wall, [float(x) for x in r["x"].full().ravel()[: 2 * n]]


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
    ap.add_argument("--crowd", action="store_true",
                    help="instances with 2-10 obstacles and 0-6 walls (the map exactly, by separating lines)")
    ap.add_argument("--swarm", default=os.path.join(HERE, "..", "target", "release", "swarm"))
    ap.add_argument("--dump", help="write each instance that is worse than IPOPT's, or called infeasible, "
                    "with both solutions, to this directory")
    ap.add_argument("--ipopt-cache", help="JSON file of IPOPT's answers by instance content, read and extended")
    a = ap.parse_args()
    rng = random.Random(a.seed)
    cache = {}
    if a.ipopt_cache and os.path.exists(a.ipopt_cache):
        with open(a.ipopt_cache) as f:
            cache = json.load(f)
    rows = []
    for i in range(a.instances):
        p = crowd_instance(rng) if a.crowd else instance(rng)
        c_ours, status, t_ours, sol = ours(a.swarm, p)
        key = hashlib.sha256(json.dumps(p, sort_keys=True).encode()).hexdigest()
        if key not in cache:
            cache[key] = list(ipopt(p))
        c_ip, feas_ip, t_ip, x_ip = cache[key]
        rows.append((c_ours, status, t_ours, c_ip, feas_ip, t_ip))
        if a.dump and feas_ip and (status == "infeasible" or c_ours > c_ip * 1.001):
            os.makedirs(a.dump, exist_ok=True)
            with open(os.path.join(a.dump, f"instance-{i}.json"), "w") as f:
                json.dump({"problem": p, "ours": sol, "ipopt": {"cost": c_ip, "controls": x_ip}}, f, indent=1)
    if a.ipopt_cache:
        with open(a.ipopt_cache, "w") as f:
            json.dump(cache, f)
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
        over = sum(1 for g in gaps if g > 1.0)
        print(f"worse by more than 1 %: {over} of {len(both)} ({100 * over / max(1, len(both)):.1f} %)")
    # Both are local methods: where their optima differ, IPOPT's is not always the better one.
    better = [r for r in both if r[0] < r[3] * 0.999]
    if better:
        gaps = sorted(100 * (1 - r[0] / r[3]) for r in better)
        print(f"cheaper than IPOPT by > 0.1 %: {len(better)} of {len(both)} ({100 * len(better) / max(1, len(both)):.1f} %), "
              f"by {gaps[0]:.2f} % to {gaps[-1]:.2f} % (median {statistics.median(gaps):.2f} %)")


if __name__ == "__main__":
    main()
