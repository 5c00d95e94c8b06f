#!/usr/bin/env bash
# Start-up bench: seconds from process start to the first `/health/ready` 200 of
# `upose3d serve` on the shipped models, over several starts (median, min, max).
#
# Usage: scripts/startup-time.sh [BINARY] [RUNS]   (default target/release/upose3d, 5)
# Env:   COLD=1  delete the flow table caches (models/*.flow.table) before every start,
#              so each start tabulates the compiler's flow (the cost the cache saves).
#        PORT    port to serve on (default 18181), MODELS (default models)
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"
binary="${1:-target/release/upose3d}"
runs="${2:-5}"
port="${PORT:-18181}"
models="${MODELS:-models}"
[[ -x "$binary" ]] || { echo "startup-time: $binary is not built (cargo build --release)" >&2; exit 1; }
scripts/setup-ort.sh >/dev/null

data="$(mktemp -d)"
trap 'rm -rf "$data"' EXIT
times=()
for ((i = 1; i <= runs; i++)); do
  [[ "${COLD:-0}" == 1 ]] && rm -f "$models"/*.flow.table
  start=$(date +%s.%N)
  "$binary" serve --models "$models" --port "$port" --data-dir "$data" >"$data/log" 2>&1 &
  pid=$!
  ready=""
  for ((t = 0; t < 3000; t++)); do  # at most 60 s at 20 ms
    if curl -fs -o /dev/null "http://127.0.0.1:$port/health/ready"; then
      ready=$(date +%s.%N); break
    fi
    kill -0 "$pid" 2>/dev/null || break
    sleep 0.02
  done
  kill "$pid" 2>/dev/null || true
  wait "$pid" 2>/dev/null || true
  if [[ -z "$ready" ]]; then
    echo "startup-time: run $i never became ready; its log:" >&2
    cat "$data/log" >&2
    exit 1
  fi
  s=$(awk -v a="$start" -v b="$ready" 'BEGIN { printf "%.3f", b - a }')
  printf 'run %d: %.3f s to /health/ready\n' "$i" "$s"
  times+=("$s")
done
printf '%s\n' "${times[@]}" | sort -g | awk '{a[NR]=$1} END {printf "startup-time: %s runs, median %.3f s, min %.3f s, max %.3f s (%s)\n", NR, (NR%2 ? a[(NR+1)/2] : (a[NR/2]+a[NR/2+1])/2), a[1], a[NR], "'"$binary"'"}'
