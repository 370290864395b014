#!/usr/bin/env bash
# Sets up and runs zerobp's main job on a simulated bin, no hardware. Until
# the daemon's own demo exists (issue [daemon]) it runs the pipeline's
# pieces in sequence: prepare every shared part into a model store and
# describe one, drop the Siléane gear into a synthetic bin, estimate the
# poses zero-shot, score them, and leave overlay pictures to look at.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
source scripts/lib.sh
cargo build --release --locked -p zerobp-daemon
bin=target/release/zerobp
demo=target/demo
rm -rf "$demo/bin"
"$bin" cad prepare "$SHARED_DIR"/data/parts/itodd/*.stl "$SHARED_DIR"/data/parts/sileane/gear.stl --store "$demo/store"
"$bin" cad info gear --store "$demo/store" --explain
"$bin" cad list --store "$demo/store"
"$bin" synth --part "$SHARED_DIR/data/parts/sileane/gear.stl" --images 2 --count 10..14 --seed 7 --out "$demo/bin"
"$bin" estimate --scene "$demo/bin" --calibrated-bin --out "$demo/results.csv" --overlay-dir "$demo/overlays"
"$bin" eval --dataset "$demo/bin" --results "$demo/results.csv"
echo
echo "overlays (depth in gray, estimated models from red = low to green = high score): $demo/overlays/"
