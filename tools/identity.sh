#!/usr/bin/env bash
# The identity corpus: runs the same work with two builds of swarm and compares every output.
#
#   tools/identity.sh BASE_BIN NEW_BIN [WORK_DIR] [--quick]
#
# Runs, with each binary, in WORK_DIR/{base,new}/: the paper's cases 1-4 over seeds 0..19 in
# one process; a 7-robot joint swarm and two scenarios with link faults over threads, iceoryx2
# and Zenoh; case 4 with --mcap and output.mpc_steps; `swarm mpc` on tests/data/*.json; a sweep,
# the same sweep in three shards and their merge; `swarm study comm --seeds 0..2`; a small
# `swarm calibrate`; and `swarm plot` of two runs. Then compares the two trees file by file:
# summaries without their timing fields (`*_us`, `wall_s`), and every other file byte for byte
# except provenance.json, shard.json's program and logs/ (which name the build and the processes);
# a merged sweep's absolute run paths are compared relative to each tree. Prints the files
# compared and each one that differs; exits 1 if any does. --quick: seeds 0..4 and no Zenoh.
# summary.html is left out (its figures include the MPC timing). SWARM_IDENTITY_COMPARE_ONLY=1
# compares the trees already in WORK_DIR without running anything.
set -euo pipefail
[ $# -ge 2 ] || { sed -n 2,13p "$0"; exit 2; }
base_bin=$(realpath "$1")
new_bin=$(realpath "$2")
work=${3:-$(mktemp -d /tmp/swarm-identity.XXXXXX)}
quick=false
for a in "$@"; do [ "$a" = --quick ] && quick=true; done
[ "$work" = --quick ] && work=$(mktemp -d /tmp/swarm-identity.XXXXXX)
cd "$(dirname "$0")/.."
repo=$(pwd)
seeds=19
transports=(--in-process "" "--transport zenoh")
if $quick; then
  seeds=4
  transports=(--in-process "")
fi

corpus() {
  local bin=$1 out=$2
  rm -rf "$out"
  mkdir -p "$out"
  for c in 1 2 3 4; do
    for s in $(seq 0 "$seeds"); do
      "$bin" run "configs/case$c.toml" --seed "$s" --in-process --out "$out/case$c-seed$s" >/dev/null
    done
  done
  local seven=(configs/swarm32.toml --set swarm.observers=6 --set filter.particles=500 --set 'planner.coordination="joint"' --set max_steps=40)
  local faults=(configs/case4.toml --set comm.drop_probability=0.3 --set 'comm.jitter="uniform"' --set comm.jitter_steps=2.0)
  local hetero=(configs/comm/hetero.toml --set comm.drop_probability=0.2 --set comm.delay_steps=1 --set filter.particles=500 --set max_steps=30)
  local i=0
  for t in "${transports[@]}"; do
    i=$((i + 1))
    # shellcheck disable=SC2086
    "$bin" run "${seven[@]}" $t --out "$out/seven-$i" >/dev/null
    # shellcheck disable=SC2086
    "$bin" run "${faults[@]}" $t --out "$out/faults-$i" >/dev/null
    # shellcheck disable=SC2086
    "$bin" run "${hetero[@]}" $t --out "$out/hetero-$i" >/dev/null
  done
  "$bin" run --mcap --set 'output.mpc_steps=[0, 5, 20]' --in-process --out "$out/mcap" >/dev/null
  mkdir -p "$out/mpc"
  for f in tests/data/*.json; do
    "$bin" mpc --problem "$f" >"$out/mpc/$(basename "$f")"
  done
  local sweep=(sweep configs/case4.toml configs/case3.toml --seeds 0..3 --grid comm.drop_probability=0,0.5 --jobs 2)
  "$bin" "${sweep[@]}" --out "$out/sweep" >/dev/null 2>&1
  for k in 0 1 2; do
    "$bin" "${sweep[@]}" --shard "$k/3" --out "$out/shard$k" >/dev/null 2>&1
  done
  "$bin" sweep merge "$out/shard0" "$out/shard1" "$out/shard2" --out "$out/merged" >/dev/null
  "$bin" study comm --seeds 0..2 --jobs 2 --out "$out/study" >/dev/null 2>&1
  "$bin" calibrate configs/case2.toml --seeds 0..3 --risks 0.2,0.05 --alphas 0,1,2 --jobs 2 --out "$out/calibration" >/dev/null 2>&1
  "$bin" plot "$out/case4-seed0" "$out/faults-1" --out "$out/overlay" >/dev/null
}

echo "base: $base_bin; new: $new_bin; in $work"
if [ "${SWARM_IDENTITY_COMPARE_ONLY:-}" != 1 ]; then
  corpus "$base_bin" "$work/base"
  corpus "$new_bin" "$work/new"
fi

python3 - "$work/base" "$work/new" <<'PY'
import csv, io, json, os, sys
base, new = sys.argv[1], sys.argv[2]
def files(root):
    out = set()
    for d, dirs, fs in os.walk(root):
        dirs[:] = [x for x in dirs if x != "logs"]
        for f in fs:
            # summary.html holds the timing columns' figures: nothing to compare it by.
            if f not in ("provenance.json", "summary.html"):
                out.add(os.path.relpath(os.path.join(d, f), root))
    return out
def timing(name):
    return "_us" in name or name == "wall_s" or "(us)" in name
def timing_free(v):
    if isinstance(v, dict):
        return {k: timing_free(x) for k, x in v.items() if not timing(k)}
    if isinstance(v, list):
        return [timing_free(x) for x in v]
    return v
def table(path, root):
    try:
        # A merged sweep names its runs by absolute path: the tree's own root is not a difference.
        text = open(path).read().replace(root, "<tree>")
    except UnicodeDecodeError:
        return None
    if path.endswith(".json"):
        v = timing_free(json.loads(text))
        # shard.json names the build that ran the shard, as provenance.json does.
        if os.path.basename(path) == "shard.json" and isinstance(v, dict):
            v.pop("program", None)
        return v
    if path.endswith(".csv"):
        rows = list(csv.reader(io.StringIO(text)))
        keep = [i for i, h in enumerate(rows[0] if rows else []) if not timing(h)]
        return [[r[i] for i in keep if i < len(r)] for r in rows]
    if path.endswith(".md"):
        out, keep = [], None
        for line in text.splitlines():
            if line.startswith("|"):
                cells = line.strip("|").split("|")
                if keep is None or not line.startswith("|---") and any(timing(c) for c in cells):
                    keep = [i for i, c in enumerate(cells) if not timing(c)]
                out.append([cells[i] for i in keep if i < len(cells)])
            else:
                keep = None
                out.append(line)
        return out
    return None
a, b = files(base), files(new)
differ = sorted(a ^ b)
for f in sorted(a & b):
    pa, pb = os.path.join(base, f), os.path.join(new, f)
    if open(pa, "rb").read() == open(pb, "rb").read():
        continue
    ta = table(pa, base)
    if ta is None or ta != table(pb, new):
        differ.append(f)
print(f"{len(a | b)} files compared, {len(differ)} differ")
for f in differ:
    where = "only in base" if f not in b else "only in new" if f not in a else "differs"
    print(f"  {where}: {f}")
sys.exit(1 if differ else 0)
PY
