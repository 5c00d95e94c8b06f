#!/usr/bin/env bash
# The one benchmark command (issue "Evaluation and benchmark harness"): reproduces
# every figure of the README's benchmark table and charts, into docs/benchmarks/.
#
#   scripts/bench.sh                 # everything, about 30 min on 2 cores
#   BENCH_ANIPOSELIB=0 scripts/bench.sh                 # without the aniposelib run
#   ANIPOSELIB_ARGS="--samples 20" scripts/bench.sh     # a quick aniposelib check
#
# Steps (each also runs on its own with the command shown):
#  1. set-up: ONNX Runtime, .venv, the release binary;
#  2. the held-out synthetic sets (needs ../shared/data/mocap):
#     .venv/bin/python training/scripts/make_bench_sets.py
#  3. the loopback load test -> load.json:
#     cargo bench --bench http_load -- --seconds $BENCH_LOAD_SECONDS
#  4. aniposelib side by side on the same 2D (its own .venv-anipose) -> aniposelib_comparison.json:
#     .venv-anipose/bin/python training/scripts/bench_aniposelib.py
#  5. the benchmark proper, reading 3 and 4 -> eval.json, headline.md, *.png:
#     RAYON_NUM_THREADS=1 target/release/upose3d eval
# Env: BENCH_LOAD_SECONDS (default 10 per scenario), BENCH_ANIPOSELIB (default 1),
#      ANIPOSELIB_ARGS (extra arguments of bench_aniposelib.py), BENCH_LIMIT (samples per set).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"
target="${CARGO_TARGET_DIR:-target}"

echo "== 1. set-up"
scripts/setup-ort.sh
scripts/setup-python.sh
cargo build --release --locked --bin upose3d

echo "== 2. benchmark sets"
.venv/bin/python training/scripts/make_bench_sets.py

echo "== 3. load test"
cargo bench --locked --bench http_load -- --seconds "${BENCH_LOAD_SECONDS:-10}"

if [[ "${BENCH_ANIPOSELIB:-1}" == 1 ]]; then
    echo "== 4. aniposelib side by side"
    requirements=training/requirements-anipose.txt
    stamp=.venv-anipose/.requirements.sha256
    wanted="$(sha256sum "$requirements" | cut -d' ' -f1)"
    if [[ ! -x .venv-anipose/bin/python ]]; then
        "${PYTHON:-python3}" -m venv .venv-anipose
    fi
    if [[ ! -f "$stamp" || "$(cat "$stamp")" != "$wanted" ]]; then
        .venv-anipose/bin/python -m pip install --quiet -r "$requirements"
        echo "$wanted" > "$stamp"
    fi
    # shellcheck disable=SC2086
    .venv-anipose/bin/python training/scripts/bench_aniposelib.py ${ANIPOSELIB_ARGS:-}
else
    echo "== 4. aniposelib side by side: skipped (BENCH_ANIPOSELIB=0); eval reads the committed JSON"
fi

echo "== 5. upose3d eval"
limit=()
if [[ -n "${BENCH_LIMIT:-}" ]]; then
    limit=(--limit "$BENCH_LIMIT")
fi
RAYON_NUM_THREADS=1 "$target/release/upose3d" eval "${limit[@]}"
