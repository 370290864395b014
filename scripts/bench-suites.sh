#!/usr/bin/env bash
# The headline accuracy table: zerobp estimate on the validation suite (the
# quoted one) and the dev suite (the tuned one), the bin detected in every
# frame first, the calibrated bin second. Result CSVs and eval tables go to
# target/suites/<suite>-<bin>.{csv,eval}.
#
#   scripts/bench-suites.sh            # val and dev
#   scripts/bench-suites.sh val        # one suite
set -euo pipefail
cd "$(dirname "$0")/.."
suites=("${@:-val dev}")
read -r -a suites <<< "${suites[*]}"
mkdir -p target/suites
for s in "${suites[@]}"; do
  scripts/suite.sh "$s"
  for mode in detected calibrated; do
    flag=()
    [ "$mode" = calibrated ] && flag=(--calibrated-bin)
    echo "== $s suite, $mode bin" >&2
    target/release/zerobp estimate --scene "target/$s-suite" --out "target/suites/$s-$mode.csv" "${flag[@]}"
    target/release/zerobp eval --dataset "target/$s-suite" --results "target/suites/$s-$mode.csv" \
      | tee "target/suites/$s-$mode.eval" | grep -E "^\| (mean|pooled)|pick precision|mean time"
  done
done
