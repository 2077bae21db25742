#!/usr/bin/env python3
"""The per-step overhead of a Python robot over loopback, against built-in robots.

    python3 tools/python_overhead.py --swarm target/release/swarm --python VENV/bin/python --seeds 20 --out DIR

For each seed, case 4 with every observer holding still (`planner.kind = "hold"`) runs twice
over Zenoh: once with every robot built in, once with robot 2 the Python client
(`python/examples/hold.py`). Each run's `summary.json` gives, per robot, the wall time from
the world publishing its input of a step to its reading of that step arriving back
(`reading_turnaround_us`: the same path for every robot, none waiting on another), and the
whole step's wall time (`step_us`). Prints the medians over the runs of each run's median
and p99, and the Python robot's extra turnaround against the built-in robot 1 of the same
run.
"""

import argparse
import json
import statistics as st
import subprocess
import sys
from pathlib import Path


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--swarm", required=True)
    p.add_argument("--python", required=True, help="a Python with `pip install ./python`")
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--out", required=True)
    a = p.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    example = Path(__file__).resolve().parent.parent / "python" / "examples" / "hold.py"
    built_in, python = [], []
    for seed in range(a.seeds):
        common = ["run", "--transport", "zenoh", "--seed", str(seed), "--set", "planner.kind=hold"]
        d = out / ("builtin-%d" % seed)
        subprocess.run([a.swarm, *common, "--out", str(d)], check=True, capture_output=True)
        built_in.append(json.loads((d / "summary.json").read_text()))
        d = out / ("python-%d" % seed)
        world = subprocess.Popen([a.swarm, *common, "--external-robots", "2", "--out", str(d)], stdout=subprocess.PIPE, text=True)
        line = world.stdout.readline()
        args = line.split(": ", 1)[1].split()
        subprocess.run([a.python, str(example), *args], check=True, capture_output=True, timeout=300)
        world.communicate(timeout=300)
        if world.returncode != 0:
            sys.exit("the run of seed %d failed" % seed)
        python.append(json.loads((d / "summary.json").read_text()))

    def turn(s, robot, what):
        return next(t for t in s["reading_turnaround_us"] if t["robot"] == robot)[what]

    med = st.median
    print("%d seeds, %d steps each way" % (a.seeds, sum(s["steps"] for s in python)))
    print("turnaround, us (median over runs of each run's median / p99):")
    print("  Python robot 2      %7.0f / %7.0f" % (med(turn(s, 2, "median") for s in python), med(turn(s, 2, "p99") for s in python)))
    print("  built-in robot 1    %7.0f / %7.0f   (same runs)" % (med(turn(s, 1, "median") for s in python), med(turn(s, 1, "p99") for s in python)))
    print("  built-in robot 2    %7.0f / %7.0f   (every robot built in)" % (med(turn(s, 2, "median") for s in built_in), med(turn(s, 2, "p99") for s in built_in)))
    extra = [turn(s, 2, "median") - turn(s, 1, "median") for s in python]
    print("  Python's extra median, paired by run: %.0f us (least %.0f, most %.0f)" % (med(extra), min(extra), max(extra)))
    print("step, us (median over runs of each run's median / p95):")
    print("  with the Python robot  %7.0f / %7.0f" % (med(s["step_us"]["median"] for s in python), med(s["step_us"]["p95"] for s in python)))
    print("  every robot built in   %7.0f / %7.0f" % (med(s["step_us"]["median"] for s in built_in), med(s["step_us"]["p95"] for s in built_in)))


if __name__ == "__main__":
    main()
