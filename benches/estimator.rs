//! BlazePose per view: the full Rust pipeline from a decoded RGB frame (letterbox,
//! detector, decoding, ROI, rotated crop, landmark model, heatmap refinement,
//! sigma) against the two raw ONNX Runtime sessions alone, and tracking mode
//! (crop + landmark model + decoding) against the landmark session alone.
//!
//! `cargo bench --bench estimator [-- --rounds N --threads T]`. Each round runs
//! every case once, interleaved, so machine load affects all alike; medians are
//! printed with the two acceptance ratios. Sessions are built as the server
//! builds them (all optimizations, `--threads` intra-op threads, default 1 =
//! the server's default). Frames: `tests/fixtures/blazepose/` (Pose2Sim, BSD-3).

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use image::RgbImage;
use ndarray::ArrayD;
use ort::session::Session;
use ort::value::Tensor;
use upose3d::estimator::{BlazePose, CropRequest};
use upose3d::models::{build_session, ModelRegistry, RegistryOptions};
use upose3d::runtime::{init_ort, locate_ort_library};

const DEFAULT_ROUNDS: usize = 60;
const WARM_UP_ROUNDS: usize = 5;
const FRAMES: [&str; 4] = [
    "cam01_f050.jpg",
    "cam02_f050.jpg",
    "cam03_f050.jpg",
    "cam04_f050.jpg",
];

fn arg(name: &str, default: usize) -> usize {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn median_ms(mut samples: Vec<f64>) -> f64 {
    samples.sort_by(f64::total_cmp);
    samples[samples.len() / 2]
}

fn time_ms(f: impl FnOnce()) -> f64 {
    let start = Instant::now();
    f();
    start.elapsed().as_secs_f64() * 1e3
}

/// One raw `Session::run` on a prepared input; outputs are dropped unread.
fn run_raw(session: &mut Session, input: &ArrayD<f32>) {
    let tensor = Tensor::from_array(input.clone()).expect("tensor");
    let outputs = session
        .run(vec![("image".to_string(), tensor)])
        .expect("run");
    drop(outputs);
}

fn main() {
    // `cargo test --all-targets` runs bench binaries without `--bench`: one quick
    // round there, which still checks that every case runs.
    let benching = std::env::args().any(|a| a == "--bench");
    let rounds = if benching {
        arg("--rounds", DEFAULT_ROUNDS)
    } else {
        1
    };
    let warm_up = if benching { WARM_UP_ROUNDS } else { 0 };
    let threads = arg("--threads", 1);
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let library = locate_ort_library(None).expect("scripts/setup-ort.sh has run");
    let env = init_ort(&library).expect("ONNX Runtime");
    let registry = ModelRegistry::load_dir(
        &env,
        &root.join("models"),
        &RegistryOptions {
            intra_threads: threads,
            pool_size: 1,
        },
    )
    .expect("models/");
    let bp = BlazePose::from_registry(&registry)
        .expect("valid")
        .expect("BlazePose models");
    let mut raw_detector =
        build_session(&env, "detector", &bp.detector.path, threads).expect("detector session");
    let mut raw_landmark =
        build_session(&env, "landmark", &bp.landmark.path, threads).expect("landmark session");
    let images: Vec<Arc<RgbImage>> = FRAMES
        .iter()
        .map(|f| {
            let path = root.join("tests/fixtures/blazepose").join(f);
            Arc::new(image::open(&path).expect("frame").to_rgb8())
        })
        .collect();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .expect("runtime");
    // Tracking ROIs from one detector pass; the raw sessions get the real inputs.
    let detected = rt
        .block_on(bp.estimate(&images, &[CropRequest::Detect; 4]))
        .expect("detect");
    let tracks: Vec<CropRequest> = detected
        .iter()
        .map(|p| {
            CropRequest::Track(
                p.person()
                    .and_then(|p| p.next_roi)
                    .expect("a person per frame"),
            )
        })
        .collect();
    let pre = |m: &upose3d::models::LoadedModel| match &m.metadata.details {
        upose3d::models::KindDetails::Detector { preprocessing, .. }
        | upose3d::models::KindDetails::Estimator2d { preprocessing, .. } => preprocessing.clone(),
        upose3d::models::KindDetails::Compiler { .. } => unreachable!("a 2D model"),
    };
    let detector_inputs: Vec<ArrayD<f32>> = images
        .iter()
        .map(|im| {
            upose3d::estimator::blazepose::letterboxed_batch(&[Arc::clone(im)], &pre(&bp.detector))
                .expect("input")
        })
        .collect();
    let landmark_inputs: Vec<ArrayD<f32>> = images
        .iter()
        .zip(&tracks)
        .map(|(im, t)| {
            let CropRequest::Track(roi) = t else {
                unreachable!()
            };
            upose3d::estimator::blazepose::cropped_batch(
                &[(Arc::clone(im), *roi)],
                &pre(&bp.landmark),
            )
            .expect("input")
        })
        .collect();
    assert_eq!(detector_inputs[0].shape(), &[1, 224, 224, 3]);

    let (mut det, mut lm, mut full, mut track) = (vec![], vec![], vec![], vec![]);
    for round in 0..warm_up + rounds {
        let v = round % images.len();
        let d = time_ms(|| run_raw(&mut raw_detector, &detector_inputs[v]));
        let l = time_ms(|| run_raw(&mut raw_landmark, &landmark_inputs[v]));
        let p = time_ms(|| {
            let poses = rt
                .block_on(bp.estimate(&images[v..v + 1], &[CropRequest::Detect]))
                .expect("pipeline");
            assert!(poses[0].person().is_some());
        });
        let t = time_ms(|| {
            let poses = rt
                .block_on(bp.estimate(&images[v..v + 1], &tracks[v..v + 1]))
                .expect("tracking");
            assert!(poses[0].person().is_some());
        });
        if round >= warm_up {
            det.push(d);
            lm.push(l);
            full.push(p);
            track.push(t);
        }
    }
    let (det, lm, full, track) = (
        median_ms(det),
        median_ms(lm),
        median_ms(full),
        median_ms(track),
    );
    println!("BlazePose per view, 1080x1920 RGB frames, {rounds} rounds, {threads} intra-op thread(s), medians:");
    println!("  raw detector session        {det:8.3} ms");
    println!("  raw landmark session        {lm:8.3} ms");
    println!("  pipeline (detect + landmark){full:8.3} ms   ratio to the two sessions {:.3}  (target <= 1.15)", full / (det + lm));
    println!("  tracking (landmark only)    {track:8.3} ms   ratio to the landmark session {:.3}  (target <= 1.15)", track / lm);
}
