#!/usr/bin/env bash
# The one test command (README "Run every test"; .ci/run calls it): sets up
# everything a fresh machine lacks, then runs every Rust and Python test.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"

scripts/setup-ort.sh
scripts/setup-python.sh

echo "== cargo fmt --check"
cargo fmt --all -- --check
echo "== cargo test (library, HTTP and golden-vector tests)"
cargo test --all-targets --locked --no-fail-fast
echo "== pytest (model toolkit)"
.venv/bin/python -m pytest -q training/tests
