#!/usr/bin/env bash
# Installs the zerobp daemon as a systemd service on this machine:
#   sudo systemd/install.sh [--binary PATH] [--destdir DIR] [--no-start]
# Idempotent: an existing /etc/zerobp/zerobp.toml is kept (the shipped
# example goes beside it as zerobp.toml.example); the unit is replaced.
# --destdir lays the files out under DIR without touching users or systemd
# (for packaging and tests).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
binary="$here/../target/release/zerobp"
destdir=""
start=1
while [ $# -gt 0 ]; do
  case "$1" in
    --binary) binary="$2"; shift 2 ;;
    --destdir) destdir="$2"; shift 2 ;;
    --no-start) start=0; shift ;;
    -h|--help) sed -n '2,8p' "$0"; exit 0 ;;
    *) echo "install.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
done
[ -x "$binary" ] || { echo "install.sh: no zerobp binary at $binary: build it (cargo build --release) or pass --binary PATH" >&2; exit 1; }
"$binary" --version >/dev/null || { echo "install.sh: $binary does not run on this machine (wrong architecture?)" >&2; exit 1; }

install -d "$destdir/usr/local/bin" "$destdir/etc/zerobp" "$destdir/etc/systemd/system" "$destdir/usr/local/share/doc/zerobp"
install -m 0755 "$binary" "$destdir/usr/local/bin/zerobp"
install -m 0644 "$here/zerobp.service" "$destdir/etc/systemd/system/zerobp.service"
install -m 0644 "$here/zerobp.toml" "$destdir/etc/zerobp/zerobp.toml.example"
[ -e "$destdir/etc/zerobp/zerobp.toml" ] || install -m 0644 "$here/zerobp.toml" "$destdir/etc/zerobp/zerobp.toml"
[ -f "$here/../docs/protocol.md" ] && install -m 0644 "$here/../docs/protocol.md" "$destdir/usr/local/share/doc/zerobp/protocol.md"
# The boundary network of the learned segmenter (the daemon's default; it
# segments geometrically, and logs why, without it or ONNX Runtime).
if [ -f "$here/../models/boundary/manifest.json" ]; then
  install -d "$destdir/usr/local/share/zerobp/models/boundary"
  install -m 0644 "$here/../models/boundary/manifest.json" "$here/../models/boundary/boundary.onnx" \
    "$destdir/usr/local/share/zerobp/models/boundary/"
fi

if [ -n "$destdir" ]; then
  echo "laid out under $destdir (no user created, systemd not touched)"
  exit 0
fi
getent group dialout >/dev/null || groupadd --system dialout
id -u zerobp >/dev/null 2>&1 || useradd --system --no-create-home --home-dir /var/lib/zerobp --shell /usr/sbin/nologin --groups dialout zerobp
if [ -d /run/systemd/system ]; then
  systemctl daemon-reload
  systemctl enable zerobp.service
  [ "$start" -eq 1 ] && systemctl restart zerobp.service
  echo "zerobp.service installed; edit /etc/zerobp/zerobp.toml, then: systemctl restart zerobp; journalctl -u zerobp -f"
else
  echo "installed; systemd is not running here, so the service was not enabled"
fi
