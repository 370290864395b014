#!/usr/bin/env bash
# Sets up and runs all of zerobp's tests (the README's test command):
# the Rust workspace (unit, property, golden and end-to-end tests, including
# the daemon over socat ptys, systemd's verify/security checks, the fault
# matrix and the ONNX parity tests against the venv's ONNX Runtime 1.31.1),
# then the Python training/export path end to end.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
scripts/setup-models.sh      # .venv-models: torch, onnx, onnxruntime 1.31.1 (whose library ort loads)
cargo test --workspace --locked
models/smoke_test.sh         # training, resume, export, int8, parity, the committed checkpoint, two bursts, the ablation
