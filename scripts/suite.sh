#!/usr/bin/env bash
# A benchmark suite, generated once into target/<name>-suite (not committed:
# ~60 images each). With a BOP result CSV, also evaluates it.
#
#   dev: every shared part, 4 bins each (seed 2026, 8–16 parts) — the suite
#        decisions are tuned on;
#   val: 15 parts of five procedural families held out of training, 4 bins
#        each under five conditions the dev suite lacks (seed 7331) — the
#        suite that is quoted and never tuned on.
#
#   scripts/suite.sh dev|val                 # generate only
#   scripts/suite.sh dev|val results.csv     # generate if missing, then evaluate
set -euo pipefail
cd "$(dirname "$0")/.."
name=${1:?usage: scripts/suite.sh dev|val [results.csv]}
case "$name" in dev|val) ;; *) echo "unknown suite '$name': dev or val" >&2; exit 2 ;; esac
scripts/setup.sh
cargo build --release --locked -p zerobp-daemon
bin=target/release/zerobp
suite=target/$name-suite
if [ ! -f "$suite/zerobp_synth.json" ]; then
  "$bin" synth --suite "$name" --out "$suite"
fi
if [ $# -ge 2 ]; then
  "$bin" eval --dataset "$suite" --results "$2"
fi
