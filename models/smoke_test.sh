#!/usr/bin/env bash
# Smoke test of models/: a tiny procedural synth dataset, a few training
# iterations (and a resume), export to ONNX, static + dynamic int8
# quantization, parity checks; plus the Python pyramid against the
# committed golden file. Takes ~1 minute on 2 cores (venv present).
# Usage: models/smoke_test.sh   (from anywhere; creates the venv if needed)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
VENV="${ZEROBP_MODELS_VENV:-$ROOT/.venv-models}"
ZEROBP_MODELS_VENV="$VENV" scripts/setup-models.sh >/dev/null
PY="$VENV/bin/python"
BIN="${ZEROBP_BIN:-$ROOT/target/debug/zerobp}"
if [[ ! -x "$BIN" ]]; then
  cargo build --quiet -p zerobp-daemon --bin zerobp
  BIN="$ROOT/target/debug/zerobp"
fi
WORK="$(mktemp -d "${TMPDIR:-/tmp}/zerobp-models-smoke.XXXXXX")"
trap 'rm -rf "$WORK"' EXIT
export PYTHONPATH="$ROOT/models"
t0=$SECONDS

echo "== pyramid golden (Python twin of core::registration::pyramid)"
"$PY" -m zerobp_pac.golden_pyramid --out "$WORK/pyramid_golden.txt" >/dev/null
cmp "$WORK/pyramid_golden.txt" models/golden/pyramid_golden.txt
echo "ok: Python pyramid reproduces models/golden/pyramid_golden.txt"

echo "== synth (procedural parts only; validation on other seeds)"
common=(--images 1 --count 5..8 --width 640 --height 512 --focal 541.5 --threads 2 --no-gray --log warn)
"$BIN" synth --out "$WORK/train" --procedural 3 --procedural-start 0 --seed 1 "${common[@]}"
"$BIN" synth --out "$WORK/val" --procedural 2 --procedural-start 100000 --seed 2 "${common[@]}"

sed -e "s#^train = .*#train = \"$WORK/train\"#" -e "s#^val = .*#val = \"$WORK/val\"#" \
    -e "s#^out = .*#out = \"$WORK/run\"#" -e 's#^val_instances = .*#val_instances = 3#' \
    -e 's#^val_every = .*#val_every = 4#' -e 's#^log_every = .*#log_every = 2#' \
    -e 's#^calib_instances = .*#calib_instances = 2#' models/configs/pac_small.toml > "$WORK/smoke.toml"

echo "== train 4 iterations, then resume to 6"
"$PY" -m zerobp_pac.train --config "$WORK/smoke.toml" --iters 6 --stop-after 4 --fresh | tee "$WORK/train1.log"
"$PY" -m zerobp_pac.train --config "$WORK/smoke.toml" --iters 6 | tee "$WORK/train2.log"
grep -q "resumed from .* at iteration 4" "$WORK/train2.log"
grep -q "^val " "$WORK/train1.log"

echo "== export + quantize"
"$PY" -m zerobp_pac.export --config "$WORK/smoke.toml" --checkpoint "$WORK/run/last.pt" \
    --out "$WORK/art" --golden "$WORK/golden" 2>&1 | { grep -v -e '^WARNING' -e 'DeprecationWarning' -e 'torch.onnx.export(' || true; }
for g in backbone_scene backbone_model; do test -s "$WORK/art/$g.onnx"; done  # fp32 only (see README)
for g in pa_layer1 pa_layer2 pa_layer3 fine_scene fine_model; do
  for suffix in onnx int8.onnx dyn8.onnx; do test -s "$WORK/art/$g.$suffix"; done
done
test -s "$WORK/art/manifest.json"

echo "== parity (onnxruntime fp32 vs PyTorch, int8 vs fp32)"
# --quant-report-only: the int8 similarity and end-to-end numbers of a 6-step net are only reported.
# The int8/dyn8 descriptor cosine is still checked, at the documented bound (0.95, bounds.py; this
# tiny net measured 0.986-0.999), so no looser --int8-min-cos is passed.
"$PY" -m zerobp_pac.parity --config "$WORK/smoke.toml" --checkpoint "$WORK/run/last.pt" \
    --artifacts "$WORK/art" --golden "$WORK/golden" --pairs 2 --quant-report-only 2>&1 | { grep -v '^WARNING' || true; }
"$PY" -m zerobp_pac.check_golden --artifacts "$WORK/art" --golden "$WORK/golden" --fp32-only 2>&1 | { grep -v '^WARNING' || true; }
if [[ -f models/manifest.json && -f models/golden/io/golden.json ]]; then
  echo "== committed artifacts vs committed golden I/O"
  "$PY" -m zerobp_pac.check_golden --artifacts models/artifacts --golden models/golden/io \
      --manifest models/manifest.json 2>&1 | { grep -v '^WARNING' || true; }
fi
echo "models smoke test passed in $((SECONDS - t0)) s"
