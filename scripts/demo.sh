#!/usr/bin/env bash
# Sets up and runs zerobp's main job. Until the simulated-bin demo exists
# (issue [daemon]), it prepares every shared development part into a demo
# model store and describes them.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
source scripts/lib.sh
cargo build --release --locked -p zerobp-daemon
bin=target/release/zerobp
store=target/demo-store
"$bin" cad prepare "$SHARED_DIR"/data/parts/itodd/*.stl "$SHARED_DIR"/data/parts/sileane/gear.stl --store "$store"
"$bin" cad info gear --store "$store" --explain
"$bin" cad list --store "$store"
