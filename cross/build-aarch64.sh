#!/usr/bin/env bash
# Builds the whole workspace for aarch64 (the ARM edge boxes) and runs the
# pure crates' unit tests under qemu-user. Installs Debian's cross toolchain
# itself; linker and runner come from .cargo/config.toml.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/lib.sh
ensure_apt gcc-aarch64-linux-gnu libc6-dev-arm64-cross qemu-user
target=aarch64-unknown-linux-gnu
if ! rustup target list --installed 2>/dev/null | grep -qx "$target"; then
  rustup target add "$target"
fi
cargo build --workspace --locked --target "$target"
# zerobp-core and zerobp-calibration are pure: their tests must pass on ARM too.
cargo test --locked --target "$target" -p zerobp-core -p zerobp-calibration
