#!/usr/bin/env bash
# Bounded fuzzing of every parser a client can reach (fuzz/fuzz_targets/): installs
# cargo-fuzz once, seeds each corpus from the real fixtures, runs each target for
# FUZZ_SECONDS seconds (default 60) and prints its executions. A crash fails the
# script; libFuzzer leaves the input in fuzz/artifacts/<target>/ (turn it into a
# regression test, see fuzz/README.md).
#
# Usage: scripts/fuzz.sh [target ...]      (default: every target)
set -euo pipefail

cd "$(dirname "$0")/.."
FUZZ_SECONDS="${FUZZ_SECONDS:-60}"
CARGO_FUZZ_VERSION="0.13.2"
TARGETS=("$@")
if [ ${#TARGETS[@]} -eq 0 ]; then
    TARGETS=(triangulate_json poses_json poses_multipart image_decode calibration grpc_messages)
fi

if ! cargo fuzz --version 2>/dev/null | grep -q "$CARGO_FUZZ_VERSION"; then
    cargo install cargo-fuzz --locked --version "$CARGO_FUZZ_VERSION"
fi
# cargo-fuzz passes nightly-only flags (-Z sanitizer, coverage passes); this
# machine has one stable toolchain, which accepts them with RUSTC_BOOTSTRAP.
export RUSTC_BOOTSTRAP=1
scripts/setup-ort.sh >/dev/null

seed() {
    local target="$1"; shift
    local dir="fuzz/corpus/$target"
    mkdir -p "$dir"
    for f in "$@"; do
        [ -f "$f" ] && cp "$f" "$dir/seed-$(basename "$f")"
    done
    return 0
}
seed triangulate_json docs/examples/triangulate-request.json
seed poses_json docs/examples/poses-request.json
seed image_decode fuzz/seeds/*
seed grpc_messages   # (no seed files: the corpus folder only)
seed calibration tests/fixtures/calib/*.toml tests/fixtures/calib/*.txt tests/fixtures/calib/*.yml tests/fixtures/calib/*.json
# A small real multipart body: metadata plus one (tiny) image part.
mkdir -p fuzz/corpus/poses_multipart
python3 - <<'PY'
import base64, io, json, pathlib, struct, zlib
def png(w, h):
    raw = b"".join(b"\x00" + b"\x80\x40\x20" * w for _ in range(h))
    chunk = lambda t, d: struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xffffffff)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")
b = "fuzzboundary"
meta = {"cameras": json.load(open("docs/examples/triangulate-request.json"))["cameras"],
        "frames": [{"views": [{"camera": "cam01"}, {"camera": "cam02", "part": "side"}]}]}
body = (f"--{b}\r\nContent-Disposition: form-data; name=\"metadata\"\r\n\r\n{json.dumps(meta)}\r\n"
        f"--{b}\r\nContent-Disposition: form-data; name=\"0:cam01\"\r\nContent-Type: image/png\r\n\r\n").encode() + png(8, 6) + \
       (f"\r\n--{b}\r\nContent-Disposition: form-data; name=\"side\"\r\n\r\n").encode() + png(4, 4) + f"\r\n--{b}--\r\n".encode()
pathlib.Path("fuzz/corpus/poses_multipart/seed-two-views").write_bytes(body)
img = base64.b64encode(png(8, 6)).decode()
req = {"cameras": meta["cameras"], "frames": [{"views": [{"camera": "cam01", "image": img}, {"camera": "cam02", "image": "data:image/png;base64," + img}]}]}
pathlib.Path("fuzz/corpus/poses_json/seed-inline-png.json").write_text(json.dumps(req))
pathlib.Path("fuzz/corpus/image_decode/seed-small.png").write_bytes(png(8, 6))
PY

export ORT_DYLIB_PATH="${ORT_DYLIB_PATH:-$PWD/third_party/onnxruntime/libonnxruntime.so.1.31.1}"
mkdir -p fuzz/logs
for target in "${TARGETS[@]}"; do
    echo "== fuzz $target for ${FUZZ_SECONDS} s"
    log="fuzz/logs/$target.log"
    status=0
    cargo fuzz run --fuzz-dir fuzz "$target" "fuzz/corpus/$target" -- \
        -max_total_time="$FUZZ_SECONDS" -rss_limit_mb=2048 -max_len=1048576 \
        -print_final_stats=1 > "$log" 2>&1 || status=$?
    grep -E "stat::number_of_executed_units|stat::peak_rss_mb|ERROR|panicked|SUMMARY" "$log" || true
    if [ "$status" -ne 0 ]; then
        # The linker's command line is one line of tens of kilobytes: leave it
        # out so the reason after it (and the disk left) is what shows.
        grep -v '^  = note:  "cc"' "$log" | cut -c1-2000 | tail -60 >&2
        df -h . >&2
        echo "fuzz target $target failed (exit $status): see fuzz/artifacts/$target/ and $log" >&2
        exit 1
    fi
done
