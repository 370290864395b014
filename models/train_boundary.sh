#!/usr/bin/env bash
# The boundary network from nothing: procedural synth scenes (training
# families only; never shared/data/parts), training (resumes), export to
# models/boundary/ with its manifest. Idempotent: each dataset is made
# once, a run resumes from its last.pt.
#
#   models/train_boundary.sh [--iters N] [--out RUN] [--export DIR]
#
# Defaults: 3000 iterations, run in target/zerobp-models/boundary/run,
# export to target/zerobp-models/boundary/export (copy it to
# models/boundary/ only when it improves the dev benchmark).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
ITERS=3000
WORK=target/zerobp-models/boundary
RUN="$WORK/run"
EXPORT="$WORK/export"
while [[ $# -gt 0 ]]; do
  case "$1" in
    --iters) ITERS="$2"; shift 2 ;;
    --out) RUN="$2"; shift 2 ;;
    --export) EXPORT="$2"; shift 2 ;;
    *) echo "train_boundary.sh: unknown option $1 (--iters N, --out RUN, --export DIR)" >&2; exit 2 ;;
  esac
done
scripts/setup-models.sh
cargo build --release -q -p zerobp-daemon
B=target/release/zerobp
PY=.venv-models/bin/python
# name procedural-count first-seed count-range synth-seed extra-options
SETS=(
  "a 150 20000 5..20 101"
  "b 80 21000 2..6 102 --camera-jitter-deg 5 --bin-wall-mm 20"
  "c 80 22000 15..30 103 --camera-jitter-deg 4 --bin-wall-mm 5"
  "v 40 23000 5..20 104"
)
TRAIN=()
for s in "${SETS[@]}"; do
  read -r name n first count seed extra <<< "$s"
  dir="$WORK/data/$name"
  if [[ ! -f "$dir/zerobp_synth.json" ]]; then
    echo "synth: set $name ($n procedural parts from seed $first, $count per bin)"
    # shellcheck disable=SC2086
    $B --log warn synth --procedural "$n" --procedural-start "$first" --images 1 --count "$count" \
       --seed "$seed" --no-gray $extra --out "$dir"
  fi
  [[ "$name" == v ]] || TRAIN+=("$dir")
done
PYTHONPATH=models $PY -u -m zerobp_seg.train --data "${TRAIN[@]}" --val "$WORK/data/v" --out "$RUN" --iters "$ITERS"
PYTHONPATH=models $PY -m zerobp_seg.export --checkpoint "$RUN/last.pt" --out "$EXPORT"
