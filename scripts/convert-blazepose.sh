#!/usr/bin/env bash
# Converts the BlazePose models of the mediapipe==0.10.21 wheel to ONNX
# (models/blazepose-detector.onnx, models/blazepose-landmark-full.onnx) and checks
# their parity with the TFLite originals. Idempotent: the venv .venv-convert/ is
# made once and re-synced only when training/requirements-convert.txt changes;
# the models are rebuilt from the wheel on every run.
#
# Usage: scripts/convert-blazepose.sh [convert_blazepose.py options...]
#   e.g. scripts/convert-blazepose.sh --skip-mediapipe-check   (faster, no MediaPipe comparison)
# Env: PYTHON (default python3, 3.9-3.12), VENV (default .venv-convert).
set -euo pipefail

cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"
VENV="${VENV:-.venv-convert}"
REQ=training/requirements-convert.txt
STAMP="$VENV/.requirements.sha256"

if [ ! -x "$VENV/bin/python" ]; then
    "$PYTHON" -m venv "$VENV"
fi
want="$(sha256sum "$REQ" | cut -d' ' -f1)"
if [ "$(cat "$STAMP" 2>/dev/null || true)" != "$want" ]; then
    "$VENV/bin/python" -m pip install --quiet --upgrade pip
    "$VENV/bin/python" -m pip install --quiet -r "$REQ"
    echo "$want" > "$STAMP"
fi

# ffmpeg decodes the real frame used for the parity check.
if ! command -v ffmpeg >/dev/null 2>&1; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
        apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q ffmpeg
    else
        echo "warning: ffmpeg not found (Debian package ffmpeg): real-frame parity will be skipped" >&2
    fi
fi

export TF_CPP_MIN_LOG_LEVEL=2 TF_ENABLE_ONEDNN_OPTS=0 GLOG_minloglevel=2
exec "$VENV/bin/python" training/scripts/convert_blazepose.py "$@"
