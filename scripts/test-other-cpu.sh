#!/usr/bin/env bash
# The golden and parity tests on other CPU code paths than this machine picks by
# itself (issue 21), so a tolerance that only holds on one CPU fails here first:
#
# - Python: NumPy without its AVX2/AVX-512 loops (NPY_DISABLE_CPU_FEATURES names
#   feature groups; a group the CPU lacks is ignored), OpenBLAS on its Prescott
#   (SSE3) kernels, PyTorch's ATen on its default (no-SIMD) kernels, oneDNN and MKL
#   limited to SSE4. ONNX Runtime has no switch for its kernels (MLAS picks them
#   by CPUID); the toolkit's ONNX Runtime tests run each model with and without
#   graph optimizations instead.
# - Rust: the golden-vector test binaries under `qemu-x86_64 -cpu Nehalem` (Debian's
#   qemu-user): an emulated CPU with SSE4.2 and no AVX, so ONNX Runtime's MLAS takes
#   its SSE kernels and every float32 model output comes from other code.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"

echo "== pytest on other CPU code paths (NumPy baseline, OpenBLAS Prescott, ATen default)"
OMP_NUM_THREADS=1 \
NPY_DISABLE_CPU_FEATURES="X86_V3 X86_V4 AVX512_ICL AVX512_SPR" \
OPENBLAS_CORETYPE=Prescott \
ATEN_CPU_CAPABILITY=default \
ONEDNN_MAX_CPU_ISA=SSE41 \
MKL_ENABLE_INSTRUCTIONS=SSE4_2 \
  .venv/bin/python -m pytest -q training/tests

if ! command -v qemu-x86_64 >/dev/null; then
  echo "test-other-cpu: installing Debian's qemu-user (for an emulated SSE-only CPU)"
  if [[ "$(id -u)" == 0 ]]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq qemu-user >/dev/null
  else
    sudo apt-get update -qq && sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq qemu-user >/dev/null
  fi
fi
echo "== cargo test (golden vectors) under qemu-x86_64 -cpu Nehalem (SSE4.2, no AVX)"
CARGO_TARGET_X86_64_UNKNOWN_LINUX_GNU_RUNNER="qemu-x86_64 -cpu Nehalem" \
  cargo test --locked --no-fail-fast \
    --test shipped_compiler --test rle_parity --test geometry_pointcloud --test density_mle
