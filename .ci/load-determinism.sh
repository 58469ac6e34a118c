#!/usr/bin/env bash
# Issue 8's load check, by hand (not part of .ci/run): beside two CPU-bound processes per core,
# N default `hil run --record` and N `hil run --rrd` (alternated) must all exit 0 with per-breath
# figures identical to a reference run. Usage: bash .ci/load-determinism.sh [N] (default 20),
# from the repository root after quick-start command 2. Output in runs/load/.
set -u
n=${1:-20}
out=runs/load; rm -rf "$out"; mkdir -p "$out"
hil=.venv/bin/hil
"$hil" run --json --no-record > "$out/ref.json" 2> "$out/ref.err"
pids=""
for _ in $(seq $((2 * $(nproc)))); do python3 -c 'while True: pass' & pids="$pids $!"; done
trap 'kill $pids 2>/dev/null' EXIT
for i in $(seq 1 "$n"); do
  "$hil" run --json --record "$out/run$i.mcap" > "$out/run$i.json" 2> "$out/run$i.err"
  echo "run $i exit $? load $(cut -d' ' -f1 /proc/loadavg)"
  "$hil" run --json --no-record --rrd "$out/rrd$i.rrd" > "$out/rrd$i.json" 2> "$out/rrd$i.err"
  echo "rrd $i exit $? load $(cut -d' ' -f1 /proc/loadavg)"
done
python3 - "$out" <<'PY'
import glob, json, sys
out = sys.argv[1]
ref = json.load(open(f"{out}/ref.json"))["per_breath"]
runs = sorted(glob.glob(f"{out}/run*.json") + glob.glob(f"{out}/rrd*.json"))
same = sum(1 for f in runs if json.load(open(f))["per_breath"] == ref)
print(f"identical to the reference: {same} of {len(runs)}")
sys.exit(0 if same == len(runs) else 1)
PY
