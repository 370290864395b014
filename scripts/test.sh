#!/usr/bin/env bash
# Sets up and runs all of zerobp's tests (the README's test command).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
cargo test --workspace --locked
