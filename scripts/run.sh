#!/usr/bin/env bash
# The one run command (README "Run the server"): sets up ONNX Runtime, builds the
# release binary and serves the shipped default models from models/.
# Extra arguments go to `upose3d serve` (see `upose3d serve --help`).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"

scripts/setup-ort.sh
cargo build --release --locked --bin upose3d
exec "${CARGO_TARGET_DIR:-target}/release/upose3d" serve --models models "$@"
