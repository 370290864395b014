#!/usr/bin/env bash
# Soak benchmark of the daemon as deployed: `zerobp daemon` (release) with
# the replay camera looping over a small synthetic dataset (the shared gear
# part, small images so that each cycle is fast), the real serial link (one
# end of a socat pty pair) and `zerobp plc` on the other end, for N triggers
# after a warm-up. The PLC runs in windows (one `zerobp plc` per window,
# seqs never repeat); between windows the daemon's RSS and open fds are
# sampled and one progress line per window goes to stderr.
#
# Prints a markdown table (per window: trigger → reply p50/p99/max, RSS,
# fds), every status count, the PLC-side stale/duplicate pose counters, and
# checks the targets (PASS/FAIL each; exit status 1 if any fails):
#   - RSS growth: VmRSS at the end ≤ 1.05 × VmRSS after the warm-up
#     (the warm-up loads the model and fills the caches; VmRSS right after
#     startup is shown too, not judged);
#   - fds: open fds (entries of /proc/PID/fd) at the end == after warm-up;
#   - latency flatness: p99 (nearest rank) of trigger → reply over the last
#     window ≤ 1.5 × p99 over the first window (windows after the warm-up;
#     the triggers without a reply are left out of the latencies and
#     counted apart);
#   - 0 stale poses and 0 duplicate poses (summed over the plc summaries).
#
#   scripts/bench-soak.sh [N=10000]
# ZEROBP_BIN: a binary to run instead of building target/release/zerobp
# (a copy keeps a long run safe from rebuilds). SOAK_WINDOWS (10) and
# SOAK_WARMUP (50 triggers) change the windows.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
source scripts/lib.sh
require_shared
n="${1:-10000}"
windows="${SOAK_WINDOWS:-10}"
warmup="${SOAK_WARMUP:-50}"
[[ "$n" =~ ^[0-9]+$ && "$windows" =~ ^[0-9]+$ && "$warmup" =~ ^[0-9]+$ && $n -ge $windows && $windows -ge 1 ]] || {
  echo "usage: scripts/bench-soak.sh [N >= SOAK_WINDOWS]" >&2; exit 2; }
if [[ -z "${ZEROBP_BIN:-}" ]]; then
  cargo build --release --locked -p zerobp-daemon
fi
Z="$(realpath "${ZEROBP_BIN:-target/release/zerobp}")"
work="$PWD/target/bench-soak"
rm -rf "$work" && mkdir -p "$work"
gear="$SHARED_DIR/data/parts/sileane/gear.stl"
"$Z" cad prepare "$gear" --store "$work/store" >/dev/null
# 5 piles of 2–3 gears at 320×256 (focal scaled with the image: the view of
# the 1280×1024 camera at a quarter of the resolution). 5 frames: with the
# default warm-up (50) and N/10 windows of a multiple of 5 triggers, every
# RSS sample follows the same frame of the loop (RSS moves with the frame).
"$Z" --log warn synth --out "$work/frames" --part "$gear" --images 5 --count 2..3 --seed 9 \
  --width 320 --height 256 --focal 270.774 --threads 1 2>"$work/synth.log"
socat pty,raw,echo=0,link="$work/daemon" pty,raw,echo=0,link="$work/plc" 2>"$work/socat.log" &
socat_pid=$!
trap 'kill $socat_pid ${daemon_pid:-} 2>/dev/null || true' EXIT
for _ in $(seq 100); do [ -e "$work/plc" ] && break; sleep 0.05; done
exec 9<>"$work/plc"   # keep the PLC end open between plc runs
cat > "$work/zerobp.toml" <<TOML
[camera]
source = "replay"
dataset = "$work/frames"
split = "test"
loop = true
[link]
device = "$work/daemon"
[cycle]
budget_ms = 5000
capture_ms = 2000
estimate_ms = 4000
reply_ms = 200
max_instances = 2
[store]
dir = "$work/store"
[parts]
1 = "gear"
[robot]
frame = "bin"
[bin]
calibrated = true
[output]
# The black box on, as in a cell: its ring must not grow the fds or the disk.
blackbox_dir = "$work/blackbox"
blackbox_cycles = 20
TOML
"$Z" daemon --config "$work/zerobp.toml" --check >"$work/check.log" 2>&1 || {
  cat "$work/check.log" >&2; exit 1; }
RUST_LOG=warn "$Z" daemon --config "$work/zerobp.toml" 2>"$work/daemon.log" &
daemon_pid=$!
sleep 1

# sample LABEL TRIGGERS: one line of samples.tsv (label, triggers done,
# seconds since the first trigger, VmRSS kB, VmHWM kB, open fds, threads).
t0=""
sample() {
  sleep 1   # the black box writes the last cycle after its reply: let it finish
  kill -0 "$daemon_pid" 2>/dev/null || { echo "error: the daemon died (see $work/daemon.log)" >&2; tail -5 "$work/daemon.log" >&2; exit 1; }
  local st rss hwm thr fds el
  st=$(<"/proc/$daemon_pid/status")
  rss=$(awk '/^VmRSS:/ {print $2}' <<<"$st")
  hwm=$(awk '/^VmHWM:/ {print $2}' <<<"$st")
  thr=$(awk '/^Threads:/ {print $2}' <<<"$st")
  fds=$(find "/proc/$daemon_pid/fd" -mindepth 1 -maxdepth 1 | wc -l)
  el=0; [ -n "$t0" ] && el=$(awk -v a="$t0" -v b="$(date +%s.%N)" 'BEGIN {printf "%.2f", b - a}')
  printf '%s\t%s\t%s\t%s\t%s\t%s\t%s\n' "$1" "$2" "$el" "$rss" "$hwm" "$fds" "$thr" >>"$work/samples.tsv"
}
# chunk FILE FIRST_SEQ COUNT: one plc run of COUNT triggers.
chunk() {
  "$Z" plc --device "$work/plc" --part 1 --count "$3" --first-seq "$2" --timeout-ms 10000 --settle-ms 50 --json >"$1"
}
# progress LABEL FILE: one line to stderr about a window.
progress() {
  python3 - "$1" "$2" "$work/samples.tsv" "$n" <<'PY' >&2
import json, math, sys
label, path, samples, n = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
rows = [json.loads(l) for l in open(path)]
cyc = [r for r in rows if "seq" in r]
rt = sorted(r["round_trip_ms"] for r in cyc if r["code"] != 65535)
s = open(samples).read().split("\n")[-2].split("\t")
pct = lambda q: rt[max(0, math.ceil(q * len(rt) - 1e-9) - 1)] if rt else float("nan")
ok = sum(r["status"] == "OK" for r in cyc)
done, el = int(s[1]), float(s[2])
eta = f", eta {(n - done) * el / done / 60:.0f} min" if done else ""
print(f"{label:>10}: seq {cyc[0]['seq']}–{cyc[-1]['seq']} ({done}/{n} after warm-up, {el:.0f} s{eta}) | "
      f"p50 {pct(.5):.0f} ms, p99 {pct(.99):.0f} ms, OK {ok}/{len(cyc)}, no reply {len(cyc) - len(rt)} | "
      f"RSS {int(s[3]) / 1024:.1f} MiB, fds {s[5]}, threads {s[6]}")
PY
}

sample startup 0
echo "soak: $warmup warm-up + $n triggers in $windows windows, replay of $(ls "$work"/frames/test/*/depth/*.png | wc -l) synthetic frames (320×256, loop)" >&2
seq_next=1
if [ "$warmup" -gt 0 ]; then
  chunk "$work/warmup.jsonl" "$seq_next" "$warmup"
  seq_next=$((seq_next + warmup))
  sample warmup 0
  progress warm-up "$work/warmup.jsonl"
fi
t0=$(date +%s.%N)
done_n=0
for w in $(seq 1 "$windows"); do
  size=$(( n * w / windows - n * (w - 1) / windows ))
  chunk "$work/window-$w.jsonl" "$seq_next" "$size"
  seq_next=$((seq_next + size))
  done_n=$((done_n + size))
  sample "window-$w" "$done_n"
  progress "window $w" "$work/window-$w.jsonl"
done
kill -TERM "$daemon_pid"
daemon_rc=0; wait "$daemon_pid" || daemon_rc=$?
daemon_pid=""
set +e
python3 - "$work" "$n" "$windows" "$warmup" "$daemon_rc" <<'PY'
import json, math, os, sys, collections
work, n, nw, warmup, daemon_rc = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])

def load(p):
    rows = [json.loads(l) for l in open(p)]
    return [r for r in rows if "seq" in r], rows[-1]["summary"]

def pct(v, q):  # nearest rank
    v = sorted(v)
    return v[max(0, math.ceil(q * len(v) - 1e-9) - 1)] if v else float("nan")

samples = {}
for line in open(f"{work}/samples.tsv"):
    label, done, el, rss, hwm, fds, thr = line.rstrip("\n").split("\t")
    samples[label] = dict(done=int(done), el=float(el), rss=int(rss), hwm=int(hwm), fds=int(fds), thr=int(thr))
chunks = ([("warm-up", f"{work}/warmup.jsonl", "warmup")] if warmup else []) + \
    [(f"{w}", f"{work}/window-{w}.jsonl", f"window-{w}") for w in range(1, nw + 1)]
status = collections.Counter()
tot = collections.Counter()
lat = {}
print(f"| window | triggers | seqs | trigger → reply p50 | p99 | max | daemon cycle_ms p50 | RSS after | fds after | threads after |")
print("|---|---:|---|---:|---:|---:|---:|---:|---:|---:|")
s0 = samples["startup"]
print(f"| startup | 0 | | | | | | {s0['rss']/1024:.1f} MiB | {s0['fds']} | {s0['thr']} |")
for name, path, label in chunks:
    cyc, summ = load(path)
    for k in ("sent", "results", "ok", "timeouts", "stale_poses", "duplicate_poses", "dropped_frames", "unexpected"):
        tot[k] += summ[k]
    status.update(r["status"] for r in cyc)
    rt = [r["round_trip_ms"] for r in cyc if r["code"] != 65535]
    cm = [r["cycle_ms"] for r in cyc if r["code"] != 65535]
    lat[label] = rt
    s = samples[label]
    print(f"| {name} | {len(cyc)} | {cyc[0]['seq']}–{cyc[-1]['seq']} | {pct(rt, .5):.0f} ms | {pct(rt, .99):.0f} ms | "
          f"{max(rt, default=float('nan')):.0f} ms | {pct(cm, .5):.0f} ms | {s['rss']/1024:.1f} MiB | {s['fds']} | {s['thr']} |")

print()
print("| status | count |")
print("|---|---:|")
order = ["OK"] + sorted(k for k in status if k.startswith("NoPick")) + sorted(k for k in status if k.startswith("Fault"))
for k in order:
    print(f"| {k} | {status[k]} |")
print(f"| no reply | {status['no reply']} |")
others = sorted(k for k in status if k not in order and k != "no reply")
for k in others:
    print(f"| {k} | {status[k]} |")
print(f"| **all triggers** (warm-up {warmup} + {n}) | {sum(status.values())} |")
print(f"| PLC summary: stale_poses | {tot['stale_poses']} |")
print(f"| PLC summary: duplicate_poses | {tot['duplicate_poses']} |")
print(f"| PLC summary: dropped_frames / unexpected | {tot['dropped_frames']} / {tot['unexpected']} |")

base = samples["warmup"] if warmup else samples["startup"]
end = samples[f"window-{nw}"]
p99_first, p99_last = pct(lat["window-1"], .99), pct(lat[f"window-{nw}"], .99)
growth = end["rss"] / base["rss"] - 1
checks = [
    ("RSS growth, end vs after warm-up", f"{base['rss']/1024:.1f} → {end['rss']/1024:.1f} MiB ({100*growth:+.1f} %)", "≤ +5 %", growth <= 0.05),
    ("open fds, end vs after warm-up", f"{base['fds']} → {end['fds']}", "equal", end["fds"] == base["fds"]),
    ("p99 trigger → reply, last vs first window", f"{p99_first:.0f} → {p99_last:.0f} ms ({p99_last/p99_first:.2f}×)", "≤ 1.5×", p99_last <= 1.5 * p99_first),
    ("stale poses", f"{tot['stale_poses']}", "0", tot["stale_poses"] == 0),
    ("duplicate poses", f"{tot['duplicate_poses']}", "0", tot["duplicate_poses"] == 0),
]
print()
print("| target | measured | rule | result |")
print("|---|---|---|---|")
for what, got, rule, ok in checks:
    print(f"| {what} | {got} | {rule} | {'PASS' if ok else 'FAIL'} |")
el = end["el"]
print()
print(f"{n} triggers (after the warm-up) in {el:.1f} s: {el/n:.3f} s per trigger, {n/el:.1f} triggers/s "
      f"(10 000 triggers ≈ {10000*el/n/60:.0f} min); daemon peak RSS (VmHWM) {end['hwm']/1024:.1f} MiB; "
      f"VmRSS right after startup {s0['rss']/1024:.1f} MiB, {s0['fds']} fds")
log = open(f"{work}/daemon.log", errors="replace").read().splitlines()
warns = sum(" WARN " in l for l in log)
errs = sum(" ERROR " in l for l in log)
lost = sum("link lost" in l for l in log)
print(f"daemon log ({work}/daemon.log): {len(log)} lines, {warns} WARN ({lost} link lost), {errs} ERROR; exit status after SIGTERM {daemon_rc}; "
      f"load average {os.getloadavg()[0]:.1f}")
ring = os.path.join(work, "blackbox", "test")
kept = sorted(os.listdir(ring)) if os.path.isdir(ring) else []
size = sum(os.path.getsize(os.path.join(dp, f)) for dp, _, fs in os.walk(os.path.join(work, "blackbox")) for f in fs)
print(f"black box: {len(kept)} cycles kept ({kept[0] if kept else '-'}…{kept[-1] if kept else '-'}), {size/1e6:.1f} MB")
sys.exit(0 if all(c[3] for c in checks) else 1)
PY
