//! The shipped pose compiler against the toolkit's golden vectors: its RealNVP flow
//! (`*.flow.golden.json`, PyTorch float64) through the Rust density to the float64
//! reordering tolerance, and the ONNX model through this server's ONNX Runtime
//! session pool against the PyTorch outputs (`*.golden.json`) to the float32 model
//! tolerance, normwise per output tensor (`tests/tolerance`). Each comparison is
//! also shown to fail when one golden value moves by 10× its tolerance.

mod tolerance;

use std::path::{Path, PathBuf};

use ndarray::{ArrayD, IxDyn};
use serde_json::Value;
use upose3d::density::RealNvp;
use upose3d::models::{ModelKind, ModelRegistry, RegistryOptions};
use upose3d::runtime::{init_ort, locate_ort_library};

fn models_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models")
}

/// The shipped compiler's ONNX file (the project ships exactly one).
fn shipped_compiler() -> PathBuf {
    let found: Vec<PathBuf> = std::fs::read_dir(models_dir())
        .expect("models/")
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            let name = p
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            name.starts_with("compiler-") && name.ends_with(".onnx")
        })
        .collect();
    assert_eq!(
        found.len(),
        1,
        "exactly one shipped compiler in models/: {found:?}"
    );
    found[0].clone()
}

fn sibling(model: &Path, suffix: &str) -> PathBuf {
    let stem = model
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    model.with_file_name(format!("{stem}{suffix}"))
}

fn read_json(path: &Path) -> Value {
    serde_json::from_str(
        &std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())),
    )
    .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn the_shipped_flow_matches_pytorch() {
    let model = shipped_compiler();
    let flow = RealNvp::from_file(&sibling(&model, ".flow.json")).expect("flow parses");
    let golden = read_json(&sibling(&model, ".flow.golden.json"));
    assert!(golden["points"].as_array().expect("points").len() >= 10);
    tolerance::check_flow_golden(&flow, &golden, 3);
}

fn array_of(value: &Value) -> ArrayD<f32> {
    fn shape_of(v: &Value, shape: &mut Vec<usize>) {
        if let Some(items) = v.as_array() {
            shape.push(items.len());
            if let Some(first) = items.first() {
                shape_of(first, shape);
            }
        }
    }
    fn flatten(v: &Value, out: &mut Vec<f32>) {
        match v {
            Value::Array(items) => items.iter().for_each(|i| flatten(i, out)),
            other => out.push(other.as_f64().expect("number") as f32),
        }
    }
    let mut shape = Vec::new();
    shape_of(value, &mut shape);
    let mut data = Vec::new();
    flatten(value, &mut data);
    ArrayD::from_shape_vec(IxDyn(&shape), data).expect("rectangular")
}

/// The normwise tolerance of the shipped model against its float32 PyTorch outputs: the
/// float32 model tolerance, or for an int8 model the one its golden states (the toolkit
/// measures the quantization's deviation at export and allows 3× that), which may not
/// exceed [`tolerance::QUANTIZED_MODEL_MAX_RTOL`].
fn model_rtol(golden: &Value) -> f64 {
    match golden["quantization"]["rtol"].as_f64() {
        Some(rtol) => {
            assert!(
                rtol > 0.0 && rtol <= tolerance::QUANTIZED_MODEL_MAX_RTOL,
                "int8 golden tolerance {rtol}"
            );
            rtol
        }
        None => tolerance::F32_MODEL_RTOL,
    }
}

#[test]
fn the_shipped_onnx_model_matches_pytorch_through_the_session_pool() {
    let model = shipped_compiler();
    let golden = read_json(&sibling(&model, ".golden.json"));
    let library = locate_ort_library(None).expect("scripts/setup-ort.sh has run");
    let environment = init_ort(&library).expect("ONNX Runtime");
    let registry = ModelRegistry::load_dir(
        &environment,
        &models_dir(),
        &RegistryOptions {
            intra_threads: 1,
            pool_size: 1,
        },
    )
    .expect("models load");
    let compiler = registry
        .first_of_kind(ModelKind::Compiler)
        .expect("a compiler");
    let cases = golden["cases"].as_array().expect("cases");
    assert!(!cases.is_empty());
    for case in cases {
        let inputs = vec![
            ("points".to_string(), array_of(&case["points"])),
            ("mask".to_string(), array_of(&case["mask"])),
        ];
        let outputs = compiler.pool.run_now(inputs).expect("inference");
        for name in ["mu", "sigma"] {
            let (got, want) = (&outputs[name], array_of(&case[name]));
            assert_eq!(got.shape(), want.shape(), "{} {name}", case["name"]);
            let got: Vec<f64> = got.iter().map(|v| f64::from(*v)).collect();
            let mut want: Vec<f64> = want.iter().map(|v| f64::from(*v)).collect();
            let rtol = model_rtol(&golden);
            let allowed = rtol * tolerance::max_abs(&want);
            let worst = tolerance::worst_difference(&got, &want);
            assert!(
                worst <= allowed,
                "{} {name}: max difference {worst} > {allowed} (normwise {rtol})",
                case["name"],
            );
            eprintln!(
                "{} {name}: max difference {worst:.3e} ({:.3} of the tolerance)",
                case["name"],
                worst / allowed
            );
            // Power: the smallest output moved by 10× the tolerance is caught.
            let smallest = (0..want.len())
                .min_by(|&a, &b| want[a].abs().total_cmp(&want[b].abs()))
                .expect("outputs");
            want[smallest] += tolerance::POWER_FACTOR * allowed;
            assert!(tolerance::worst_difference(&got, &want) > allowed);
        }
    }
}
