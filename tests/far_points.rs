//! Never a confident far-away point (issue 16): on the benchmark samples that once
//! gave joints metres from the truth with a small covariance
//! (`tests/fixtures/far_points/`), every method the server offers answers each
//! joint within 2 m of the truth or not at all, per frame and with the temporal
//! prior, and still answers most joints.

use std::path::PathBuf;

use serde::Deserialize;
use upose3d::camera::CameraSpec;
use upose3d::compiler::Compiler;
use upose3d::models::{ModelRegistry, RegistryOptions};
use upose3d::pipeline::{validate, Models, Pipeline};
use upose3d::runtime::{init_ort, locate_ort_library};
use upose3d::schema::{FrameInput, Method, NumberOrAuto, TriangulateOptions, TriangulateRequest};

/// The far-point failure: an answered joint this far from the truth (mm).
const FAR_MM: f64 = 2000.0;
/// The priors tried: the benchmark's former fixed one (mm per frame²) and the clip's own.
const PRIORS: [Option<NumberOrAuto>; 3] = [
    None,
    Some(NumberOrAuto::Number(3.0)),
    Some(NumberOrAuto::Auto),
];

#[derive(Deserialize)]
struct Fixture {
    joints: Vec<String>,
    centre_frame: usize,
    cases: Vec<Case>,
}

#[derive(Deserialize)]
struct Case {
    id: usize,
    cameras: Vec<CameraSpec>,
    frames: Vec<FrameInput>,
    truth_centre_mm: Vec<[f64; 3]>,
}

fn fixture() -> Fixture {
    let path =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/far_points/cases.json");
    serde_json::from_str(&std::fs::read_to_string(&path).expect("fixture")).expect("fixture JSON")
}

/// The pipeline with the shipped compiler (`upose3d` is the method that failed).
fn pipeline() -> Pipeline {
    let library = locate_ort_library(None).expect("scripts/setup-ort.sh has run");
    let environment = init_ort(&library).expect("ONNX Runtime");
    let models = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models");
    let registry = ModelRegistry::load_dir(
        &environment,
        &models,
        &RegistryOptions {
            intra_threads: 1,
            pool_size: 1,
        },
    )
    .expect("shipped models");
    Pipeline::with_models(Models {
        compiler: Compiler::from_registry(&registry).expect("compiler"),
        ..Models::default()
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_method_answers_a_joint_metres_from_the_truth() {
    let fixture = fixture();
    let pipeline = pipeline();
    let mut answered = 0;
    for case in &fixture.cases {
        for method in [Method::Dlt, Method::Ransac, Method::Mle, Method::Upose3d] {
            for prior in PRIORS {
                let temporal = prior.is_some();
                if temporal && !matches!(method, Method::Mle | Method::Upose3d) {
                    continue;
                }
                let (frames, scored) = match temporal {
                    true => (case.frames.clone(), fixture.centre_frame),
                    false => (vec![case.frames[fixture.centre_frame].clone()], 0),
                };
                let request = TriangulateRequest {
                    cameras: Some(case.cameras.clone()),
                    rig: None,
                    joints: fixture.joints.clone(),
                    frames,
                    options: TriangulateOptions {
                        method,
                        acceleration_sd: prior,
                        ..Default::default()
                    },
                };
                let clip = validate(case.cameras.clone(), &request).expect("valid request");
                let (_, solved) = pipeline
                    .solve_clip(clip, &request.options)
                    .await
                    .expect("solve");
                let frame = &solved.frames[scored];
                for (j, (point, truth)) in frame
                    .keypoints3d
                    .iter()
                    .zip(&case.truth_centre_mm)
                    .enumerate()
                {
                    let Some(point) = point else { continue };
                    answered += 1;
                    let error: f64 = point
                        .iter()
                        .zip(truth)
                        .map(|(p, t)| (p - t).powi(2))
                        .sum::<f64>()
                        .sqrt();
                    assert!(
                        error <= FAR_MM,
                        "sample {}, {} (prior: {prior:?}), joint {} ({}): {error:.0} mm from the truth, covariance {:?}",
                        case.id,
                        method.name(),
                        j,
                        fixture.joints[j],
                        frame.covariance[j]
                    );
                }
            }
        }
    }
    // The check must not pass by answering nothing: most joints are still answered.
    let asked = fixture.cases.len() * 6 * fixture.joints.len();
    assert!(
        answered * 10 >= asked * 8,
        "{answered} of {asked} joints answered"
    );
}
