#!/usr/bin/env bash
# The pipeline benchmark of issue [pipeline]: zerobp (position-aware on and
# off) and the Open3D FPFH + RANSAC + ICP peer on the same development-suite
# frames and the same instance clouds, each scored by `zerobp eval`.
# Installs its own Python environment (target/peer-venv) and libusb.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/lib.sh
ensure_apt libusb-1.0-0 python3-venv
venv=target/peer-venv
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
"$venv/bin/python" -c "import open3d" 2>/dev/null || "$venv/bin/pip" install -q open3d numpy
scripts/dev-suite.sh
bin=target/release/zerobp
suite=target/dev-suite
out=target/peer-bench
mkdir -p "$out"
rm -rf "$out/segments"
"$bin" estimate --scene "$suite" --calibrated-bin --out "$out/zerobp.csv" --export-segments "$out/segments"
"$bin" estimate --scene "$suite" --calibrated-bin --no-position-aware --out "$out/zerobp-nopa.csv"
"$venv/bin/python" bench/peer_open3d.py "$suite" "$out/segments" "$out/open3d.csv"
for r in zerobp zerobp-nopa open3d; do
  echo "== $r"
  "$bin" eval --dataset "$suite" --results "$out/$r.csv" | grep -E "^\| (mean|pooled) |pick precision|mean time"
done
"$bin" segment --dataset "$suite" --calibrated-bin | tail -1
