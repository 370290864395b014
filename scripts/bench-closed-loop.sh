#!/usr/bin/env bash
# The closed-loop cell over the shared parts: for each part, K fresh bins of
# N parts (zerobp demo --closed-loop; the simulator judges every pick, a
# good pick removes its part and the rest settle). Writes one summary JSON
# per part and a markdown table to target/closed-loop/table.md (and stdout).
#
#   scripts/bench-closed-loop.sh [BINS] [PARTS_PER_BIN] [extra demo options…]
#   e.g. scripts/bench-closed-loop.sh 1 8            # one 8-part bin per part
#        scripts/bench-closed-loop.sh 1 8 --detect-bin
#        CLOSED_LOOP_OUT=target/cl-b scripts/bench-closed-loop.sh 1 8 --no-surface-check
# ZEROBP_BIN: a binary to run instead of building target/release/zerobp
# (a copy keeps a long run safe from rebuilds); CLOSED_LOOP_OUT: the folder;
# CLOSED_LOOP_SEED: the first bin's seed (default 1).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
source scripts/lib.sh
require_shared
bins=${1:-1}
count=${2:-8}
shift $(( $# > 2 ? 2 : $# ))
if [[ -z "${ZEROBP_BIN:-}" ]]; then
  cargo build --release --locked -p zerobp-daemon
fi
bin=${ZEROBP_BIN:-target/release/zerobp}
out=${CLOSED_LOOP_OUT:-target/closed-loop}
mkdir -p "$out"
parts=("$SHARED_DIR"/data/parts/itodd/*.stl "$SHARED_DIR"/data/parts/sileane/*.stl)
n=0
for p in "${parts[@]}"; do
  n=$((n + 1))
  name=$(basename "$p" .stl)
  echo "[$n/${#parts[@]}] $name" >&2
  "$bin" demo --closed-loop --part "$p" --out "$out/work" --bins "$bins" --count "$count..$count" \
    --seed "${CLOSED_LOOP_SEED:-1}" --max-triggers $((count * 2 + 4)) --summary-json "$out/$name.json" "$@" >&2
done
python3 - "$out" "${parts[@]}" <<'PY' | tee "$out/table.md"
import json, os, sys
out, parts = sys.argv[1], sys.argv[2:]
rows, tot = [], dict(t=0, g=0, w=0, s=0, l=0, t2=0, g2=0)
print("| part | triggers | good picks | wrong picks | NoPick by reason | NoPicks the true poses could pick | parts start → left | cleared | good picks / triggers until 2 left | registrations / trigger | reused / trigger | vision p50 / p99 ms | capture p50 ms |")
print("|---|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|")
vis, lost = [], {}
for p in parts:
    name = os.path.basename(p)[:-4]
    s = json.load(open(os.path.join(out, name + ".json")))
    hurdles = ", ".join(f"{k} {v}" for k, v in s.get("nograsp_hurdles", {}).items())
    nop = ", ".join(f"{k} {v}" for k, v in s["nopicks"].items()) or "-"
    if hurdles:
        nop += f" (NoGrasp: {hurdles})"
    nn = sum(s["nopicks"].values())
    tp = s.get("nopicks_truth_pickable", 0)
    tot["n"] = tot.get("n", 0) + nn
    tot["p"] = tot.get("p", 0) + tp
    print(f"| {name} | {s['triggers']} | {s['good_picks']} | {s['wrong_picks']} | {nop} | {tp} of {nn} | {s['parts_start']} → {s['parts_left']} "
          f"| {100*s['cleared_mean']:.0f} % | {100*s['good_pick_rate_until_2_left']:.0f} % | {s.get('registrations_mean', 0):.1f} "
          f"| {s.get('reused_mean', 0):.1f} | {s['vision_ms_p50']:.0f} / {s['vision_ms_p99']:.0f} | {s['capture_ms_p50']:.0f} |")
    tot["r"] = tot.get("r", 0) + s.get("registrations_mean", 0) * s["triggers"]
    tot["u"] = tot.get("u", 0) + s.get("reused_mean", 0) * s["triggers"]
    tot["t"] += s["triggers"]; tot["g"] += s["good_picks"]; tot["w"] += s["wrong_picks"]
    tot["s"] += s["parts_start"]; tot["l"] += s["parts_left"]
    vis.append(s["vision_ms_p50"])
    for k, v in s.get("nopicks_truth_lost", {}).items():
        lost.setdefault(k, {})[name] = v
vis.sort()
print(f"| **all** | {tot['t']} | {tot['g']} | {tot['w']} | | {tot.get('p', 0)} of {tot.get('n', 0)} | {tot['s']} → {tot['l']} | {100*(1-tot['l']/max(tot['s'],1)):.0f} % | "
      f"{100*tot['g']/max(tot['t'],1):.0f} % of all triggers | {tot.get('r', 0)/max(tot['t'],1):.1f} | {tot.get('u', 0)/max(tot['t'],1):.1f} | median of p50s {vis[len(vis)//2]:.0f} | |")
if lost:
    # Where the part the true poses would have picked was lost, for those
    # NoPicks (zerobp demo --closed-loop diagnoses each on the trigger line).
    print()
    print("| where the pickable part was lost | NoPicks | parts |")
    print("|---|---:|---|")
    for k, by in sorted(lost.items(), key=lambda kv: -sum(kv[1].values())):
        print(f"| {k} | {sum(by.values())} | " + ", ".join(f"{n} {v}" for n, v in sorted(by.items())) + " |")
PY
