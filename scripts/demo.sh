#!/usr/bin/env bash
# Sets up and runs zerobp's main job with no hardware: the daemon's whole
# loop (`zerobp demo`) on a live simulated bin of the Siléane gear, with an
# in-process PLC on the other end of the framed serial protocol. Every cycle
# is printed (trigger, status, grasp pose in the bin frame, score, time) and
# leaves an overlay picture in target/demo/overlays/. Extra arguments go to
# `zerobp demo` (e.g. --cycles 20, --detect-bin, --part MESH); with
# --closed-loop it runs the closed-loop cell instead (see README).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
source scripts/lib.sh
require_shared
cargo build --release --locked -p zerobp-daemon
target/release/zerobp demo --out target/demo --part "$SHARED_DIR/data/parts/sileane/gear.stl" "$@"
case " $* " in
  *" --closed-loop "*) ;;
  *) echo
     echo "overlays (depth in gray, estimated poses from red = low to green = high score, the picked part in cyan): target/demo/overlays/" ;;
esac
