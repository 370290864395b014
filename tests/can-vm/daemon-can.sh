#!/usr/bin/env bash
# tests/can-vm/daemon-can.sh - the daemon's CAN link over real socketcan, in
# one boot of the can-vm (run.sh): `zerobp daemon` with link.transport =
# "can" on vcan0, classic and then CAN FD; can-utils as an external peer
# (candump logs the bus, cansend sends hand-encoded frames: foreign ones,
# a short one to be dropped, a trigger seq 7), `zerobp plc --can` as the
# PLC peer, and the interface taken down (classic) / removed (FD) and
# brought back to prove the re-open. The host halves are the ignored tests
# can::vcan_prepare and can::vcan_check of the e2e binary (tests/e2e/can.rs):
# they write the store, frame and configs, and decode the bus logs.
#
#   tests/can-vm/daemon-can.sh        # builds, boots, checks; exit 0 = pass
#
# Env: ZEROBP_BIN (a built zerobp; else cargo build), ZEROBP_E2E_BIN (the e2e
# test binary; else cargo test --no-run), ZEROBP_CAN_WORK (work dir, default
# target/can-vm-daemon; emptied first).
set -euo pipefail

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
REPO=$(cd "$HERE/../.." && pwd)
W=${ZEROBP_CAN_WORK:-$REPO/target/can-vm-daemon}
cd "$REPO"
now() { date +%s.%N; }
secs() { awk -v a="$1" -v b="$2" 'BEGIN { printf "%.1f", b - a }'; }
t0=$(now)

if [ -z "${ZEROBP_BIN:-}" ]; then
  cargo build -p zerobp-daemon
  ZEROBP_BIN=$REPO/target/debug/zerobp
fi
if [ -z "${ZEROBP_E2E_BIN:-}" ]; then
  ZEROBP_E2E_BIN=$(cargo test -p zerobp-daemon --test e2e --no-run 2>&1 \
    | sed -n 's/^ *Executable .*(\(.*\))$/\1/p' | tail -n1)
  case $ZEROBP_E2E_BIN in /*) ;; ?*) ZEROBP_E2E_BIN=$REPO/$ZEROBP_E2E_BIN;; esac
fi
[ -x "$ZEROBP_BIN" ] || { echo "FAIL: no zerobp binary at '$ZEROBP_BIN'"; exit 1; }
[ -x "$ZEROBP_E2E_BIN" ] || { echo "FAIL: no e2e test binary at '$ZEROBP_E2E_BIN'"; exit 1; }
rm -rf "$W"; mkdir -p "$W"
W=$(cd "$W" && pwd)
# A private copy: a rebuild of target/debug/zerobp during the boot cannot
# change the binary under the guest (and run.sh packs its libraries).
BIN=$W/zerobp
cp "$ZEROBP_BIN" "$BIN"
export ZEROBP_CAN_WORK=$W
"$ZEROBP_E2E_BIN" can::vcan_prepare --ignored --exact --quiet > "$W/prepare.out" 2>&1 \
  || { echo "FAIL: can::vcan_prepare"; cat "$W/prepare.out"; exit 1; }
t1=$(now)

cat > "$W/guest.sh" <<EOF
#!/bin/sh
# runs inside the VM (written by tests/can-vm/daemon-can.sh)
W=$W
BIN=$BIN
EOF
cat >> "$W/guest.sh" <<'EOF'
fails=0
fail() { echo "FAIL: $*"; fails=$((fails + 1)); }
# wait_log FILE NEEDLE COUNT SECONDS: until FILE has COUNT lines with NEEDLE
wait_log() {
  n=0
  while :; do
    c=$(grep -c -F -- "$2" "$1" 2>/dev/null) || true   # the file may not exist yet
    [ "${c:-0}" -ge "$3" ] && return 0
    n=$((n + 1))
    if [ "$n" -gt $(($4 * 10)) ]; then fail "no '$2' x$3 in $1 within $4 s"; tail -n 20 "$1"; return 1; fi
    sleep 0.1
  done
}
# round MODE PLC_FLAGS TRIGGER SHORT
round() {
  mode=$1 flags=$2 trigger=$3 short=$4 log=$W/$1-daemon.log
  candump -L vcan0 > "$W/$mode-bus.log" 2> "$W/$mode-candump.err" &
  cd_pid=$!
  sleep 1                                   # candump has bound its socket
  "$BIN" daemon --config "$W/$mode.toml" > "$log" 2>&1 &
  d_pid=$!
  wait_log "$log" "link up" 1 90 || return 1
  sleep 1                                   # a few daemon heartbeats
  cansend vcan0 123#DEADBEEF                # foreign: ignored, not counted
  cansend vcan0 1F334455#1122334455667788   # extended id: ignored
  cansend vcan0 "$short"                    # ours, too short: dropped
  wait_log "$log" "dropped a frame" 1 30
  t=$(date +%s.%N)
  cansend vcan0 "$trigger"                  # the trigger seq 7 by hand
  wait_log "$log" "seq=7" 1 60
  sleep 0.5
  echo "$mode: cansend trigger seq 7 answered (daemon log: $(grep -F 'seq=7' "$log" | tail -n1 | cut -c1-160))"
  "$BIN" plc --can vcan0 $flags --count 3 --first-seq 1 --json --timeout-ms 30000 \
    > "$W/$mode-plc.jsonl" 2> "$W/$mode-plc.err" \
    || fail "$mode: zerobp plc exit $?: $(cat "$W/$mode-plc.err"; dmesg | tail -n 3)"
  # the eye-in-hand trigger (classic: 8 segments at base + 6, through the
  # daemon's kernel filter; FD: one frame), while candump still logs the bus
  "$BIN" plc --can vcan0 $flags --flange=350,0,900,0,1,0,0 --count 1 --first-seq 200 --json --timeout-ms 30000 \
    > "$W/$mode-plc-at.jsonl" 2>> "$W/$mode-plc.err" || fail "$mode: zerobp plc --flange: exit $?"
  # pull the plug, then plug it back: the daemon re-opens
  if [ "$mode" = fd ]; then
    ip link del vcan0
  else
    ip link set vcan0 down
  fi
  wait_log "$log" "link down" 1 30
  sleep 0.3
  if [ "$mode" = fd ]; then
    ip link add dev vcan0 type vcan && ip link set vcan0 mtu 72 && ip link set vcan0 up
  else
    ip link set vcan0 up
  fi
  wait_log "$log" "link up" 2 30
  "$BIN" plc --can vcan0 $flags --count 1 --first-seq 100 --json --timeout-ms 30000 \
    > "$W/$mode-plc-after.jsonl" 2>> "$W/$mode-plc.err" || fail "$mode: zerobp plc after re-open: exit $?"
  kill -TERM "$d_pid"; wait "$d_pid" || fail "$mode: daemon exit status $? on SIGTERM"
  kill -TERM "$cd_pid" 2>/dev/null; wait "$cd_pid" 2>/dev/null
  return 0
}
echo "guest: $(uname -r); $(ip -details link show vcan0 | sed -n 1p)"
round classic "" 300#0700000001000100 300#07 || fail "classic round"
round fd --can-fd 308##00C01000700000001000EDE96AD000000 308##00501 || fail "fd round"
exit "$fails"
EOF

echo "== boot: daemon + zerobp plc + can-utils on vcan0, classic then CAN FD (work: $W)"
set +e
"$HERE/run.sh" --share "$W" --env RUST_LOG=info --env NO_COLOR=1 --timeout 400 \
  -- sh "$W/guest.sh"
rc=$?
set -e
t2=$(now)
if [ "$rc" != 0 ]; then
  echo "FAIL: guest script exit status $rc; daemon logs:"
  for f in "$W"/*-daemon.log; do [ -e "$f" ] && { echo "--- $f"; tail -n 30 "$f"; }; done
  exit 1
fi
echo "== host: decode the bus logs (can::vcan_check)"
"$ZEROBP_E2E_BIN" can::vcan_check --ignored --exact --nocapture 2>&1 | grep -v '^$' | tee "$W/check.out"
grep -q '^test result: ok. 1 passed' "$W/check.out" || { echo "daemon-can: FAIL"; exit 1; }
t3=$(now)
echo "timings: build+prepare $(secs "$t0" "$t1") s, VM $(secs "$t1" "$t2") s, check $(secs "$t2" "$t3") s"
echo "daemon-can: PASS"
