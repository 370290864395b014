#!/usr/bin/env bash
# The development benchmark suite: every shared part, 4 synthetic bins each
# (fixed seeds, 1280×1024, 8–16 parts), regenerated into target/dev-suite
# (not committed: ~60 images). With a BOP result CSV as argument, also
# evaluates it and prints the accuracy table.
#
#   scripts/dev-suite.sh                 # generate only
#   scripts/dev-suite.sh results.csv     # generate if missing, then evaluate
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
cargo build --release --locked -p zerobp-daemon
bin=target/release/zerobp
suite=target/dev-suite
if [ ! -f "$suite/zerobp_synth.json" ]; then
  "$bin" synth --suite dev --out "$suite"
fi
if [ $# -ge 1 ]; then
  "$bin" eval --dataset "$suite" --results "$1"
fi
