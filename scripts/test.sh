#!/usr/bin/env bash
# The one test command (README "Run every test"; .ci/run calls it): sets up
# everything a fresh machine lacks, then runs every Rust and Python test, then the
# golden and parity tests once more on other CPU code paths (issue 21: a golden
# written on one CPU must hold on another).
#
# Env: UPOSE3D_SKIP_OTHER_CPU=1 skips that second pass (a quick local run).
# PostgreSQL (scripts/setup-postgres.sh) is installed from Debian's package when
# missing and runs for the length of the tests.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"

scripts/setup-ort.sh
scripts/setup-python.sh
scripts/setup-chromium.sh
# A throwaway PostgreSQL for the PostgreSQL rig store's tests (stopped at exit).
UPOSE3D_TEST_POSTGRES_URL="$(scripts/setup-postgres.sh start | tail -1)"
export UPOSE3D_TEST_POSTGRES_URL UPOSE3D_REQUIRE_SERVICES=1
trap 'scripts/setup-postgres.sh stop' EXIT
# HAProxy, the load balancer of the multi-replica test (tests/replicas_haproxy.rs).
if ! command -v haproxy >/dev/null && [ ! -x /usr/sbin/haproxy ]; then
  echo "== installing Debian's haproxy"
  apt-get update -qq || true
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends haproxy
fi

echo "== cargo fmt --check"
cargo fmt --all -- --check
echo "== cargo test (library, HTTP and golden-vector tests)"
cargo test --all-targets --locked --no-fail-fast
echo "== the multi-replica figures (tests/replicas_haproxy.rs again, its printout shown)"
cargo test --locked --test replicas_haproxy -- --nocapture 2>&1 | grep -E "^(kills:|throughput )|test result"
echo "== cargo check of the fuzz targets (they build against the library's API)"
cargo check --manifest-path fuzz/Cargo.toml --bins --locked
echo "== pytest (model toolkit; the Helm chart, linted, rendered and validated offline)"
.venv/bin/python -m pytest -q training/tests deploy/tests

if [[ "${UPOSE3D_SKIP_OTHER_CPU:-0}" != 1 ]]; then
  scripts/test-other-cpu.sh
fi
