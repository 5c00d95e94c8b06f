#!/usr/bin/env bash
# Provision ONNX Runtime for the `ort` crate (feature load-dynamic): take
# libonnxruntime.so.1.31.1 out of the PyPI wheel onnxruntime==1.31.1 into
# third_party/onnxruntime/ (git-ignored). Idempotent: does nothing when the
# library is already there and matches the wheel's version.
set -euo pipefail

ORT_VERSION="1.31.1"
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
dest="$here/third_party/onnxruntime"
lib="$dest/libonnxruntime.so.$ORT_VERSION"
stamp="$dest/.version"

if [[ -f "$lib" && -f "$stamp" && "$(cat "$stamp")" == "$ORT_VERSION" ]]; then
  echo "setup-ort: $lib already present"
  exit 0
fi

python="${PYTHON:-python3}"
command -v "$python" >/dev/null || { echo "setup-ort: python3 with pip is required" >&2; exit 1; }

mkdir -p "$dest"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

echo "setup-ort: downloading onnxruntime==$ORT_VERSION wheel from PyPI"
"$python" -m pip download --quiet --no-deps --only-binary=:all: \
  "onnxruntime==$ORT_VERSION" -d "$tmp"

wheel="$(ls "$tmp"/onnxruntime-"$ORT_VERSION"-*.whl | head -n 1)"
"$python" - "$wheel" "$dest" "$ORT_VERSION" <<'PY'
import sys, zipfile, os, shutil
wheel, dest, version = sys.argv[1], sys.argv[2], sys.argv[3]
name = f"onnxruntime/capi/libonnxruntime.so.{version}"
with zipfile.ZipFile(wheel) as zf:
    members = [m for m in zf.namelist() if m == name]
    if not members:
        sys.exit(f"setup-ort: {name} not found in {wheel}")
    target = os.path.join(dest, os.path.basename(name))
    with zf.open(members[0]) as src, open(target + ".tmp", "wb") as out:
        shutil.copyfileobj(src, out)
    os.replace(target + ".tmp", target)
PY
ln -sf "libonnxruntime.so.$ORT_VERSION" "$dest/libonnxruntime.so"
echo "$ORT_VERSION" > "$stamp"
echo "setup-ort: installed $lib"
