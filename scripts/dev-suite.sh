#!/usr/bin/env bash
# The development benchmark suite (see scripts/suite.sh): every shared part,
# 4 synthetic bins each, regenerated into target/dev-suite.
#
#   scripts/dev-suite.sh                 # generate only
#   scripts/dev-suite.sh results.csv     # generate if missing, then evaluate
set -euo pipefail
exec "$(dirname "$0")/suite.sh" dev "$@"
