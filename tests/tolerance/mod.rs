//! Tolerances of the golden and parity tests: what "equal" means when two machines,
//! two kernels or two languages compute the same numbers (the Rust twin of
//! `training/upose3d_train/tolerance.py`; issue 21).
//!
//! Nothing is compared bitwise: libraries pick kernels at run time from the CPU's
//! features (ONNX Runtime's MLAS chooses SSE, AVX, FMA3 or AVX-512F by CPUID;
//! NumPy and OpenBLAS likewise), and a reduction run in another order rounds
//! differently. Each tolerance is the smallest the arithmetic justifies, with a
//! margin for conditioning, and far below any real change: each golden test also
//! checks that one golden value moved by [`POWER_FACTOR`] × its tolerance fails.

#![allow(dead_code)]

/// float64 results of one formula evaluated in another order or with other SIMD
/// transcendental kernels (Rust vs NumPy / PyTorch float64): a few ulp (2.2e-16)
/// per operation over ~1e2 operations, amplified ≤ ~10× by conditioning: 1e-12
/// relative (~4500 ulp).
pub const F64_REORDER_RTOL: f64 = 1e-12;
/// Absolute floor for float64 values near zero that come from O(1) quantities
/// (normalized coordinates, offsets): 1e-12 of that O(1) scale.
pub const F64_REORDER_ATOL: f64 = 1e-12;
/// float32 network outputs (ONNX Runtime vs PyTorch, or ONNX Runtime on another
/// CPU's kernels), normwise: relative to the largest magnitude of the output
/// tensor. float32 eps is 1.19e-7 and a forward pass reorders reductions of
/// length ~1e2–1e3 (√1e3 × eps × a few ≈ 1e-5). Normwise, not per element: small
/// outputs are differences of much larger activations. Measured 1.6e-6 between
/// an AVX-512 and an AVX2 machine.
pub const F32_MODEL_RTOL: f64 = 1e-5;
/// The most an int8 model's golden may allow, normwise, against its float32 PyTorch
/// outputs: the toolkit refuses exports that deviate by over 0.05 and states 3× the
/// measured deviation (`training/upose3d_train/export.py`, `QUANTIZED_MAX_RTOL`).
pub const QUANTIZED_MODEL_MAX_RTOL: f64 = 0.15;
/// A golden value moved by this many tolerances must fail its comparison.
pub const POWER_FACTOR: f64 = 10.0;

/// `|got − want| ≤ atol + rtol·|want|`, NaN never equal.
pub fn close(got: f64, want: f64, rtol: f64, atol: f64) -> bool {
    (got - want).abs() <= atol + rtol * want.abs()
}

/// The float64 tolerance of `want` (for moving a golden value in a power test).
pub fn f64_tolerance(want: f64) -> f64 {
    F64_REORDER_ATOL + F64_REORDER_RTOL * want.abs()
}

/// The first element of two float64 sequences that is not equal within the
/// float64 tolerance: `(index, got, want)`.
pub fn f64_mismatch(got: &[f64], want: &[f64]) -> Option<(usize, f64, f64)> {
    assert_eq!(got.len(), want.len(), "lengths differ");
    got.iter()
        .zip(want)
        .enumerate()
        .find(|(_, (g, w))| !close(**g, **w, F64_REORDER_RTOL, F64_REORDER_ATOL))
        .map(|(i, (g, w))| (i, *g, *w))
}

/// The allowed absolute difference of a float32 output tensor with reference
/// values `want`, measured on `scale` (the tensor's largest magnitude unless the
/// caller knows a tighter one).
pub fn f32_model_atol(scale: f64) -> f64 {
    F32_MODEL_RTOL * scale
}

/// Largest magnitude of a tensor (its normwise scale).
pub fn max_abs(values: &[f64]) -> f64 {
    values.iter().fold(0.0, |m, v| m.max(v.abs()))
}

/// Largest absolute difference of two tensors (NaN anywhere: infinite).
pub fn worst_difference(got: &[f64], want: &[f64]) -> f64 {
    assert_eq!(got.len(), want.len(), "lengths differ");
    got.iter()
        .zip(want)
        .map(|(g, w)| {
            let d = (g - w).abs();
            if d.is_nan() {
                f64::INFINITY
            } else {
                d
            }
        })
        .fold(0.0, f64::max)
}

/// A flow's `log G` against a golden `{"points": [[x, y], …], "log_g": […]}`
/// (PyTorch or NumPy float64) to the float64 reordering tolerance; then the power
/// check: `log_g[moved]` moved by [`POWER_FACTOR`] × its tolerance must be caught.
pub fn check_flow_golden(
    flow: &upose3d::density::RealNvp,
    golden: &serde_json::Value,
    moved: usize,
) {
    let point = |p: &serde_json::Value| {
        nalgebra::Vector2::new(p[0].as_f64().expect("x"), p[1].as_f64().expect("y"))
    };
    let points = golden["points"].as_array().expect("points");
    let got: Vec<f64> = points.iter().map(|p| flow.log_density(&point(p))).collect();
    let mut expected: Vec<f64> = golden["log_g"]
        .as_array()
        .expect("log_g")
        .iter()
        .map(|v| v.as_f64().expect("number"))
        .collect();
    if let Some((i, got, want)) = f64_mismatch(&got, &expected) {
        panic!("log G{}: {got} vs {want}", points[i]);
    }
    expected[moved] += POWER_FACTOR * f64_tolerance(expected[moved]);
    assert!(
        f64_mismatch(&got, &expected).is_some(),
        "a moved log G passed"
    );
}
