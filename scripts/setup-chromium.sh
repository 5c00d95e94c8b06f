#!/usr/bin/env bash
# Provision headless Chromium (Debian's package) for the viewer's screenshot
# test (tests/viewer.rs). Idempotent: does nothing when it is already there.
set -euo pipefail
for name in chromium chromium-browser; do
  if command -v "$name" >/dev/null; then
    echo "setup-chromium: $(command -v "$name") already present"
    exit 0
  fi
done
if [[ "$(id -u)" != 0 ]]; then
  echo "setup-chromium: chromium is missing; install it as root: apt-get install chromium" >&2
  exit 1
fi
echo "setup-chromium: installing Debian's chromium"
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq --no-install-recommends chromium fonts-dejavu-core >/dev/null
command -v chromium
