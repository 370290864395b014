# Shared helpers of the project's scripts (sourced, not run).

# ensure_apt PKG...: installs the Debian packages that are missing, once.
ensure_apt() {
  local missing=()
  for p in "$@"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
  done
  [ ${#missing[@]} -eq 0 ] && return 0
  echo "installing Debian packages: ${missing[*]}" >&2
  local sudo=""
  [ "$(id -u)" -eq 0 ] || sudo="sudo"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
}

# require_cmd CMD HINT: fails with HINT when CMD is not on PATH.
require_cmd() {
  command -v "$1" >/dev/null 2>&1 || { echo "error: '$1' not found: $2" >&2; exit 1; }
}

# The shared development data lives beside the repository.
SHARED_DIR="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)/shared"
require_shared() {
  [ -d "$SHARED_DIR/data/parts/itodd" ] || {
    echo "error: shared development data not found at $SHARED_DIR/data/parts (expected the shared/ folder beside the repository)" >&2
    exit 1
  }
}
