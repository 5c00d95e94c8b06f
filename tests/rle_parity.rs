//! PyTorch ↔ ONNX Runtime ↔ Rust parity of the paper's 2D estimator family (HRNet +
//! RLE head, `training/upose3d_train/estimator2d.py`): the contract fixture
//! `tests/fixtures/rle/` (random weights, exported by
//! `training/scripts/export_rle_golden.py`) loaded like any `models/` estimator; the
//! crop affine, the crop pixels, the decoded keypoints and sigma in image pixels, the
//! flow's log-density and the RLE negative log-likelihood the MLE uses, against the
//! golden values of PyTorch and ONNX Runtime. Tolerances (`tests/tolerance`):
//! the crop bytes exactly, the affine and the flow to the float64 reordering
//! tolerance, mu and sigma to the float32 model tolerance of their crop-pixel
//! outputs (normwise) times the crop's scale; each also fails with one golden
//! value moved by 10× its tolerance.

mod tolerance;

use std::path::PathBuf;
use std::sync::Arc;

use nalgebra::Vector2;
use serde_json::Value;
use upose3d::density::{KeypointDensity, RealNvp, LAPLACE_SMOOTHING};
use upose3d::estimator::image::{warp, Border};
use upose3d::estimator::rle::box_crop;
use upose3d::estimator::RleEstimator;
use upose3d::models::{ModelRegistry, RegistryOptions};
use upose3d::runtime::{init_ort, locate_ort_library};

/// The MLE reads the flow from a table (`density::table`); its −log P may differ
/// from the flow evaluated exactly by this much.
const TABULATED_NLL_TOLERANCE: f64 = 2e-3;

fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/rle")
}

fn golden() -> Value {
    let text = std::fs::read_to_string(dir().join("golden.json")).expect("golden.json");
    serde_json::from_str(&text).expect("golden JSON")
}

fn pairs(v: &Value) -> Vec<[f64; 2]> {
    v.as_array()
        .expect("list of pairs")
        .iter()
        .map(|p| [p[0].as_f64().unwrap(), p[1].as_f64().unwrap()])
        .collect()
}

fn max_difference(a: &[[f64; 2]], b: &[[f64; 2]]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .flat_map(|(p, q)| [(p[0] - q[0]).abs(), (p[1] - q[1]).abs()])
        .fold(0.0, f64::max)
}

fn f64_of(v: &Value) -> f64 {
    v.as_f64().expect("number")
}

#[tokio::test]
async fn the_rust_rle_path_matches_pytorch_and_onnx_runtime() {
    let golden = golden();
    let library = locate_ort_library(None).expect("scripts/setup-ort.sh has run");
    let environment = init_ort(&library).expect("ONNX Runtime");
    let options = RegistryOptions {
        intra_threads: 1,
        pool_size: 1,
    };
    let registry = ModelRegistry::load_dir(&environment, &dir(), &options).expect("fixture dir");
    let estimator = RleEstimator::from_registry(&registry, None)
        .expect("rle estimator")
        .expect("the fixture is an rle estimator");
    let names: Vec<String> = serde_json::from_value(golden["joint_names"].clone()).unwrap();
    assert_eq!(estimator.joints, names);
    let [height, width] = [64usize, 48usize];
    assert_eq!(golden["input_size"], serde_json::json!([height, width]));

    for case in golden["cases"].as_array().unwrap() {
        let name = case["name"].as_str().unwrap();
        let image = image::open(dir().join(case["image"].as_str().unwrap()))
            .expect("fixture image")
            .to_rgb8();
        assert_eq!(
            serde_json::json!([image.width(), image.height()]),
            case["image_size"]
        );
        let bbox: [f64; 4] = serde_json::from_value(case["bbox"].clone()).unwrap();

        // 1. The crop affine and the crop pixels, exactly.
        let affine = box_crop(bbox, [height, width]);
        let linear = &case["image_from_crop"]["linear"];
        let offset = &case["image_from_crop"]["offset"];
        for r in 0..2 {
            for c in 0..2 {
                let want = f64_of(&linear[r][c]);
                assert!(
                    (affine.linear[(r, c)] - want).abs() <= tolerance::f64_tolerance(want),
                    "{name}"
                );
            }
            let want = f64_of(&offset[r]);
            assert!(
                (affine.offset[r] - want).abs() <= tolerance::f64_tolerance(want),
                "{name}"
            );
        }
        let crop = warp(&image, &affine, width, height, Border::Zero);
        let expected: Vec<u8> = serde_json::from_value(case["crop_u8"].clone()).unwrap();
        let differing = crop.iter().zip(&expected).filter(|(a, b)| a != b).count();
        assert_eq!(differing, 0, "{name}: {differing} crop bytes differ");

        // 2. Keypoints and sigma in image pixels vs ONNX Runtime and PyTorch.
        let poses = estimator
            .estimate(&[(Arc::new(image), bbox)])
            .await
            .expect("inference");
        let mu: Vec<[f64; 2]> = poses[0].iter().map(|k| [k.xy.x, k.xy.y]).collect();
        let sigma: Vec<[f64; 2]> = poses[0].iter().map(|k| [k.sigma.x, k.sigma.y]).collect();
        // The network's float32 outputs are in crop pixels; the image's are those
        // times the crop's scale (plus an exact offset for mu).
        let crop_scale = affine.linear.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
        let allowed = |crop_key: &str| {
            let crop: Vec<f64> = pairs(&case[crop_key]).into_iter().flatten().collect();
            tolerance::f32_model_atol(tolerance::max_abs(&crop)) * crop_scale
        };
        let (allowed_mu, allowed_sigma) = (allowed("crop_mu"), allowed("crop_sigma"));
        for (reference, key_mu, key_sigma) in
            [("ort", "mu_ort", "sigma_ort"), ("torch", "mu", "sigma")]
        {
            let (want_mu, mut want_sigma) = (pairs(&case[key_mu]), pairs(&case[key_sigma]));
            let d_mu = max_difference(&mu, &want_mu);
            let d_sigma = max_difference(&sigma, &want_sigma);
            assert!(
                d_mu <= allowed_mu,
                "{name} vs {reference}: mu off by {d_mu} px (allowed {allowed_mu:e})"
            );
            assert!(
                d_sigma <= allowed_sigma,
                "{name} vs {reference}: sigma off by {d_sigma} px (allowed {allowed_sigma:e})"
            );
            // Power: the smallest sigma moved by 10× the tolerance is caught.
            let smallest = (0..want_sigma.len())
                .min_by(|&a, &b| want_sigma[a][0].total_cmp(&want_sigma[b][0]))
                .expect("joints");
            want_sigma[smallest][0] += tolerance::POWER_FACTOR * allowed_sigma;
            assert!(max_difference(&sigma, &want_sigma) > allowed_sigma);
        }
    }
}

#[test]
fn the_flow_and_the_rle_likelihood_match_the_toolkit() {
    let golden = golden();
    let flow =
        RealNvp::from_file(&dir().join(golden["flow_file"].as_str().unwrap())).expect("flow");
    tolerance::check_flow_golden(&flow, &golden["flow"], 0);

    let model =
        upose3d::density::rle_density(Some(&dir().join(golden["flow_file"].as_str().unwrap())))
            .expect("rle density");
    for example in golden["rle_nll"]["examples"].as_array().unwrap() {
        let [x, mu, sigma] = ["x", "mu", "sigma"].map(|k| {
            let p = pairs(&Value::Array(vec![example[k].clone()]))[0];
            Vector2::new(p[0], p[1])
        });
        let density = KeypointDensity::new(mu, sigma, model.clone()).expect("valid sigma");
        let got = density.evaluate(&x).value;
        let expected = f64_of(&example["neg_log_p"]);
        // The formula itself, exactly: Σ log σ − log G(r) + Σ (log 2b + |r| / b).
        let r = density.residual(&x);
        let b = std::f64::consts::FRAC_1_SQRT_2;
        let exact = sigma.x.ln() + sigma.y.ln() - flow.log_density(&r)
            + r.iter().map(|v| (2.0 * b).ln() + v.abs() / b).sum::<f64>();
        assert!(
            (exact - expected).abs() <= tolerance::f64_tolerance(expected),
            "{}: exact -log P {exact} vs {expected}",
            example["joint"]
        );
        let moved = expected + tolerance::POWER_FACTOR * tolerance::f64_tolerance(expected);
        assert!((exact - moved).abs() > tolerance::f64_tolerance(moved));
        // What the MLE evaluates: the same with the Laplace kink rounded
        // (`|r|` → `sqrt(r² + δ²) − δ`) and the flow read from its table.
        let rounded = exact
            + r.iter()
                .map(|v| {
                    ((v * v + LAPLACE_SMOOTHING * LAPLACE_SMOOTHING).sqrt()
                        - LAPLACE_SMOOTHING
                        - v.abs())
                        / b
                })
                .sum::<f64>();
        assert!(
            (got - rounded).abs() < TABULATED_NLL_TOLERANCE,
            "{}: served -log P {got} vs {rounded} (exact {exact})",
            example["joint"]
        );
    }
}
