"""Tolerances for comparing numbers that two machines (or two code paths) compute differently.

Owns: the named tolerances every golden / parity test uses, the reasoning behind each, and
:func:`compare_nested` / :func:`assert_nested_close`, which compare JSON-like structures
(dicts, lists, numbers, strings, ``None``) within a tolerance and name the worst offender.

Why no test compares floats bitwise: the same formula gives different last bits on another
CPU, because the libraries pick kernels at run time from the CPU's features --

- NumPy: SIMD loops of ``sin``/``cos``/``exp``/``log``/``arctan``... (AVX-512 / AVX2 / baseline
  variants differ by up to a few ulp) and OpenBLAS ``dgemm``/``dot`` kernels (block sizes and
  FMA change the order and rounding of every dot product);
- PyTorch and ONNX Runtime: float32 convolution / GEMM kernels (MLAS picks SSE, AVX, FMA3 or
  AVX-512F by CPUID; MKL / oneDNN likewise), whose reductions run in another order, and
  graph optimisations (fused Conv+BatchNorm, NCHWc layouts) that change the arithmetic.

So "equal" means: same keys, same lengths, same strings, same integers, and floats within
``atol + rtol * |expected|`` (``numpy.isclose``'s rule), with ``rtol``/``atol`` below.

A tolerance here is the smallest one the arithmetic justifies, with margin for conditioning,
and far below any real change: a deliberately perturbed golden value (10x the tolerance) is
tested to fail (``training/tests/test_tolerance.py`` and each golden test).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

F64_EPS = float(np.finfo(np.float64).eps)  # 2.2e-16
F32_EPS = float(np.finfo(np.float32).eps)  # 1.19e-7

#: float64 pipelines (point clouds, camera models) evaluated with reductions in another order or
#: other SIMD transcendental kernels. Each operation differs by at most a few ulp (2.2e-16); a
#: value depends on ~1e2 operations (projection, iterative undistortion, the fundamental matrix,
#: an epipolar projection dividing by a^2 + b^2) whose conditioning amplifies that by <= ~10x:
#: worst case ~1e2 * 4 ulp * 10 ~ 1e-12 relative, i.e. ~4500 ulp. Measured across NumPy's
#: AVX2 / baseline paths and OpenBLAS cores: <= ~1e-14 (see the report of issue 21).
F64_REORDER_RTOL = 1e-12
#: Absolute floor for float64 values that are differences of O(1) quantities and can be ~0
#: (normalised coordinates, rotation entries, distortion-free offsets): the same 1e-12 of the
#: O(1) scale they are computed from. Quantities of scale S >> 1 (pixels, mm) are covered by
#: the relative term.
F64_REORDER_ATOL = 1e-12

#: float32 network outputs (ONNX Runtime on another CPU kernel, or ONNX Runtime vs PyTorch):
#: float32 eps is 1.19e-7; a forward pass accumulates rounding over reductions of length
#: ~1e2-1e3 (3x3 convolutions over channels, batch norm, the head's GEMM), each reordered
#: by the kernel choice: ~sqrt(1e3) * 1.19e-7 * a few ~ 1e-5 relative to the output's scale.
#: Measured: 1.6e-6 relative between an AVX-512 and an AVX2 machine (issue 21).
F32_MODEL_RTOL = 1e-5


@dataclass
class Offence:
    """One leaf that differs: where, both values, and how far over the tolerance it is."""

    path: str
    actual: object
    expected: object
    reason: str
    #: |actual - expected| / (atol + rtol |expected|); inf for a structural mismatch.
    ratio: float = math.inf

    def __str__(self) -> str:
        if math.isinf(self.ratio):
            return f"{self.path}: {self.reason} (actual {_short(self.actual)}, expected {_short(self.expected)})"
        return f"{self.path}: {self.actual!r} vs expected {self.expected!r} ({self.reason}, {self.ratio:.3g}x the tolerance)"


@dataclass
class Comparison:
    """Result of :func:`compare_nested`: every offence (the worst first) and the worst ratio."""

    offences: list[Offence] = field(default_factory=list)
    #: Largest |a - b| / (atol + rtol |b|) over all float leaves (<= 1 when they agree).
    worst_ratio: float = 0.0
    worst_path: str = ""
    floats: int = 0

    @property
    def ok(self) -> bool:
        return not self.offences

    def message(self, limit: int = 5) -> str:
        if self.ok:
            return f"{self.floats} floats agree (worst {self.worst_ratio:.3g}x the tolerance at {self.worst_path})"
        shown = "\n  ".join(str(o) for o in self.offences[:limit])
        more = f"\n  ... and {len(self.offences) - limit} more" if len(self.offences) > limit else ""
        return f"{len(self.offences)} value(s) differ; worst first:\n  {shown}{more}"


def _short(value, n: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= n else text[: n - 3] + "..."


def _kind(value) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "bool"
    if isinstance(value, (int, np.integer)):
        return "int"
    if isinstance(value, (float, np.floating)):
        return "float"
    if isinstance(value, str):
        return "str"
    if isinstance(value, dict):
        return "dict"
    if isinstance(value, (list, tuple)):
        return "list"
    if isinstance(value, np.ndarray):
        return "array"
    return type(value).__name__


def compare_nested(actual, expected, *, rtol: float, atol: float, path: str = "$") -> Comparison:
    """Compare two JSON-like structures: dict keys, list lengths, strings, bools, ints and
    ``None`` exactly; floats within ``atol + rtol * |expected|`` (NaN equals NaN, infinities
    must match). NumPy arrays are compared as nested lists. Offences are sorted worst first."""
    result = Comparison()
    _walk(actual, expected, rtol, atol, path, result)
    result.offences.sort(key=lambda o: -o.ratio)
    return result


def _walk(a, b, rtol, atol, path, out: Comparison) -> None:
    if isinstance(a, np.ndarray):
        a = a.tolist()
    if isinstance(b, np.ndarray):
        b = b.tolist()
    ka, kb = _kind(a), _kind(b)
    if ka != kb:
        out.offences.append(Offence(path, a, b, f"type {ka} vs expected {kb}"))
        return
    if ka == "dict":
        if set(a) != set(b):
            missing, extra = sorted(set(b) - set(a)), sorted(set(a) - set(b))
            out.offences.append(Offence(path, extra, missing, f"keys differ: missing {missing}, unexpected {extra}"))
        for key in b:
            if key in a:
                _walk(a[key], b[key], rtol, atol, f"{path}.{key}", out)
    elif ka == "list":
        if len(a) != len(b):
            out.offences.append(Offence(path, len(a), len(b), f"length {len(a)} vs expected {len(b)}"))
            return
        for i, (x, y) in enumerate(zip(a, b)):
            _walk(x, y, rtol, atol, f"{path}[{i}]", out)
    elif ka == "float":
        out.floats += 1
        x, y = float(a), float(b)
        if math.isnan(x) or math.isnan(y) or math.isinf(x) or math.isinf(y):
            if not (x == y or (math.isnan(x) and math.isnan(y))):
                out.offences.append(Offence(path, x, y, "non-finite mismatch"))
            return
        allowed = atol + rtol * abs(y)
        diff = abs(x - y)
        ratio = diff / allowed if allowed > 0 else (0.0 if diff == 0 else math.inf)
        if ratio > out.worst_ratio:
            out.worst_ratio, out.worst_path = ratio, path
        if diff > allowed:
            out.offences.append(Offence(path, x, y, f"|diff| {diff:.3g} > {allowed:.3g}", ratio))
    elif a != b:
        out.offences.append(Offence(path, a, b, f"{ka} differs"))


def assert_nested_close(actual, expected, *, rtol: float, atol: float, what: str = "values") -> Comparison:
    """:func:`compare_nested`, raising ``AssertionError`` naming the worst offenders."""
    result = compare_nested(actual, expected, rtol=rtol, atol=atol)
    if not result.ok:
        raise AssertionError(f"{what} differ beyond rtol={rtol:g}, atol={atol:g}: {result.message()}")
    return result


def perturbed(doc, path: tuple, factor: float = 10.0, *, rtol: float, atol: float):
    """A deep copy of ``doc`` with the float at ``path`` (keys / indices) moved by ``factor``
    times its tolerance ``atol + rtol * |value|``: for tests proving a comparison still fails."""
    import copy

    out = copy.deepcopy(doc)
    node = out
    for key in path[:-1]:
        node = node[key]
    value = float(node[path[-1]])
    node[path[-1]] = value + factor * (atol + rtol * abs(value))
    return out


# --------------------------------------------------------------------------- float32 model outputs


def f32_model_atol(expected, scale: float = 1.0) -> float:
    """Absolute tolerance for one float32 network output tensor: ``F32_MODEL_RTOL`` of the
    tensor's largest magnitude (times ``scale``, e.g. image pixels per crop pixel).

    Normwise, not elementwise: a network's rounding error is relative to the size of the
    activations it sums, not to each output. A small output (a sigma of 0.02 px, a mu near
    0) is a difference of O(scale) terms and carries their absolute error: measured up to
    3e-4 relative elementwise but <= 1e-6 of the tensor's largest value."""
    return F32_MODEL_RTOL * float(np.max(np.abs(np.asarray(expected, dtype=np.float64)))) * scale


def assert_f32_model_close(actual, expected, what: str = "model outputs", scale: float = 1.0) -> None:
    """``actual`` within :func:`f32_model_atol` of ``expected`` everywhere (worst offender reported)."""
    atol = f32_model_atol(expected, scale)
    np.testing.assert_allclose(np.asarray(actual, np.float64), np.asarray(expected, np.float64), rtol=0, atol=atol,
                               err_msg=f"{what}: float32 outputs differ by more than {F32_MODEL_RTOL:g} of their scale")  # fmt: skip
