#!/usr/bin/env bash
# Benchmark of the daemon as deployed: `zerobp daemon` (release) on one end
# of a socat pty pair with the sim camera, `zerobp plc` on the other.
# Prints trigger→reply latency over N cycles (median, p99), the split into
# the daemon's own cycle time and link overhead, a link-only baseline
# measured in the same run (triggers for an unknown part: no capture, no
# estimation), and the daemon's peak RSS.
#   scripts/bench-daemon.sh [CYCLES=100] [SCALE=1.0]
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
source scripts/lib.sh
require_shared
cycles="${1:-100}"
scale="${2:-1.0}"
cargo build --release --locked -p zerobp-daemon
Z="$PWD/target/release/zerobp"
work="$PWD/target/bench-daemon"
rm -rf "$work" && mkdir -p "$work"
"$Z" cad prepare "$SHARED_DIR/data/parts/sileane/gear.stl" --store "$work/store" >/dev/null
socat pty,raw,echo=0,link="$work/daemon" pty,raw,echo=0,link="$work/plc" &
socat_pid=$!
trap 'kill $socat_pid ${daemon_pid:-} 2>/dev/null || true' EXIT
for _ in $(seq 100); do [ -e "$work/plc" ] && break; sleep 0.05; done
exec 9<>"$work/plc"   # keep the PLC end open between plc runs
cat > "$work/zerobp.toml" <<TOML
[camera]
source = "sim"
part = "gear"
count = [6, 10]
seed = 11
scale = $scale
[link]
device = "$work/daemon"
[cycle]
budget_ms = 20000
capture_ms = 10000
estimate_ms = 15000
reply_ms = 500
max_instances = 8
[store]
dir = "$work/store"
[parts]
1 = "gear"
[robot]
frame = "bin"
[bin]
calibrated = true
TOML
RUST_LOG=warn "$Z" daemon --config "$work/zerobp.toml" 2>"$work/daemon.log" &
daemon_pid=$!
sleep 1
echo "baseline: 20 triggers for an unknown part (link round trip only)" >&2
"$Z" plc --device "$work/plc" --part 99 --count 20 --first-seq 100000 --json >"$work/baseline.jsonl"
echo "$cycles cycles on the sim camera (scale $scale)..." >&2
"$Z" plc --device "$work/plc" --part 1 --count "$cycles" --first-seq 1 --timeout-ms 60000 --json >"$work/cycles.jsonl"
rss_kb=$(awk '/VmHWM/ {print $2}' "/proc/$daemon_pid/status")
kill -TERM "$daemon_pid"; wait "$daemon_pid" || true
python3 - "$work" "$rss_kb" "$cycles" "$scale" <<'PY'
import json, sys, statistics
work, rss_kb, n, scale = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
def load(p):
    rows = [json.loads(l) for l in open(p)]
    return [r for r in rows if "seq" in r], rows[-1]["summary"]
def pct(v, q):
    v = sorted(v); return v[min(len(v) - 1, int(round(q * (len(v) - 1))))]
base, _ = load(f"{work}/baseline.jsonl")
cyc, summ = load(f"{work}/cycles.jsonl")
rt = [r["round_trip_ms"] for r in cyc if r["code"] != 65535]
cm = [r["cycle_ms"] for r in cyc if r["code"] != 65535]
brt = [r["round_trip_ms"] for r in base]
ok = sum(r["status"] == "OK" for r in cyc)
med_b = statistics.median(brt)
print(f"| measurement (sim camera, scale {scale}, {len(cyc)} cycles) | median | p99 | ratio to link baseline |")
print("|---|---|---|---|")
print(f"| link round trip, unknown part (baseline) | {med_b*1e3:.0f} µs | {pct(brt, .99)*1e3:.0f} µs | 1.0× |")
print(f"| trigger → reply at the PLC | {statistics.median(rt):.0f} ms | {pct(rt, .99):.0f} ms | {statistics.median(rt)/med_b:.0f}× |")
print(f"| daemon cycle time (cycle_ms) | {statistics.median(cm):.0f} ms | {pct(cm, .99):.0f} ms | — |")
print(f"| results OK / NoPick / Fault / no reply | {ok} / {sum(r['status'].startswith('NoPick') for r in cyc)} / {sum(r['status'].startswith('Fault') for r in cyc)} / {summ['timeouts']} | | |")
print(f"| daemon peak RSS (VmHWM) | {rss_kb/1024:.0f} MiB | | |")
import os
print(f"\nload average during the run (2 cores): {os.getloadavg()[0]:.1f}")
PY
