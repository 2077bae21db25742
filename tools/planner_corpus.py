#!/usr/bin/env python3
"""A fixed corpus of observer planning instances, and two builds of swarm compared on it.

  planner_corpus.py make --swarm BIN --out DIR
      runs cases 3 and 4 (seeds 0..9) and swarm32 (seed 0) with output.planner_steps and
      gathers every observer instance written under DIR/corpus/ (about 250 files).
  planner_corpus.py compare --base BIN --new BIN --corpus DIR [--repeats R]
      solves every instance with both builds (`swarm plan --repeats R`, alternating) and
      reports the information of the new plans against the base ones (ratio of the summed MI,
      median and least) and the median solve times with their ratio.

The information of a plan is minus its cost (nats). A plan that holds no information in the
base build (cost 0) is compared by difference instead.
"""

import argparse
import json
import pathlib
import shutil
import statistics
import subprocess
import sys
import tempfile

# (scenario, seeds, steps): the observers of the paper's cases 3 and 4 and of a 32-robot swarm.
SOURCES = [
    ("configs/case3.toml", range(10), [3, 10, 20, 30, 40]),
    ("configs/case4.toml", range(10), [3, 10, 20, 30, 40]),
    ("configs/swarm32.toml", range(1), [5, 25]),
]


def make(args):
    corpus = pathlib.Path(args.out) / "corpus"
    corpus.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        for scenario, seeds, steps in SOURCES:
            name = pathlib.Path(scenario).stem
            for seed in seeds:
                run = pathlib.Path(tmp) / f"{name}-{seed}"
                subprocess.run(
                    [args.swarm, "run", scenario, "--in-process", "--seed", str(seed), "--set",
                     f"output.planner_steps={steps}", "--set", "output.replay=false", "--out", str(run)],
                    check=True, stdout=subprocess.DEVNULL)
                for f in sorted((run / "planner").glob("*.json")):
                    shutil.copy(f, corpus / f"{name}-seed{seed}-{f.name}")
    print(f"{len(list(corpus.glob('*.json')))} instances in {corpus}")


def solve(swarm, f, repeats):
    out = subprocess.run([swarm, "plan", "--problem", str(f), "--repeats", str(repeats)],
                         check=True, capture_output=True, text=True)
    return json.loads(out.stdout)


def compare(args):
    files = sorted(pathlib.Path(args.corpus).glob("corpus/*.json"))
    if not files:
        sys.exit(f"no instances under {args.corpus}/corpus (run `make` first)")
    ratios, diffs, times, same = [], [], {"base": [], "new": []}, 0
    worst = (float("inf"), None)
    for f in files:
        best = {which: solve(getattr(args, which), f, args.repeats) for which in ("base", "new")}
        a, b = -best["base"]["cost"], -best["new"]["cost"]
        # JSON floats are printed shortest-round-trip, so equal text is equal bits.
        same += best["base"]["controls"] == best["new"]["controls"]
        for which in ("base", "new"):
            times[which].append(best[which]["solve_us"])
        if a > 1e-12:
            r = b / a
            ratios.append(r)
            if r < worst[0]:
                worst = (r, f.name)
        else:
            diffs.append(b - a)
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"instances: {len(files)} ({len(ratios)} with information in the base plan, {same} planned to the same bits)")
    print(f"information new / base: median {statistics.median(ratios):.9f}, least {worst[0]:.9f} ({worst[1]}),"
          f" below 0.98: {sum(r < 0.98 for r in ratios)}, below 0.999: {sum(r < 0.999 for r in ratios)}")
    if diffs:
        print(f"plans without base information: {len(diffs)}, least difference {min(diffs):.3g} nats")
    print(f"solve time median (of each instance's median of {args.repeats}, us): base {med['base']:.0f}, new {med['new']:.0f},"
          f" new / base {med['new'] / med['base']:.3f}")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("make")
    m.add_argument("--swarm", default="target/release/swarm")
    m.add_argument("--out", required=True)
    c = sub.add_parser("compare")
    c.add_argument("--base", required=True)
    c.add_argument("--new", required=True)
    c.add_argument("--corpus", required=True)
    c.add_argument("--repeats", type=int, default=20)
    args = p.parse_args()
    make(args) if args.cmd == "make" else compare(args)


if __name__ == "__main__":
    main()
