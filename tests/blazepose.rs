//! The Rust BlazePose pipeline (detector → ROI → landmarks → sigma, and tracking)
//! against reference values of the conversion script's own Python pipeline
//! (`training/scripts/export_blazepose_golden.py`) on real frames of the Pose2Sim
//! S00 videos (`tests/fixtures/blazepose/`, BSD-3-Clause, see its README), and
//! the `rle` family's crop and decoding through a fixture model.

use std::path::PathBuf;
use std::sync::{Arc, OnceLock};

use image::RgbImage;
use nalgebra::Vector2;
use ndarray::{ArrayD, IxDyn};
use serde_json::Value;
use upose3d::estimator::image::{warp, write_input, Border};
use upose3d::estimator::rle::box_crop;
use upose3d::estimator::{BlazePose, CropRequest, RleEstimator, Roi, RoiSource, ViewPose};
use upose3d::models::{ModelRegistry, RegistryOptions};
use upose3d::runtime::{init_ort, locate_ort_library};

/// The acceptance bound: median landmark difference to the Python reference, pixels.
const MEDIAN_LANDMARK_PX: f64 = 1.0;
/// From the reference's own ROI, no landmark may be further off than this.
const MAX_LANDMARK_PX_SAME_ROI: f64 = 1.5;
/// End to end, a ROI that differs by a fraction of a pixel can move a landmark's
/// heatmap window by one cell (tens of pixels, golden.json `sensitivity`), so only
/// the 90th percentile is bounded.
const P90_LANDMARK_PX_END_TO_END: f64 = 3.0;
/// ROI bounds, from the reference's sensitivity to ±1 grey level.
const ROI_CENTRE_PX: f64 = 3.0;
const ROI_SIZE_REL: f64 = 5e-3;
const ROI_ROTATION_RAD: f64 = 0.01;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn fixtures() -> PathBuf {
    root().join("tests/fixtures/blazepose")
}

struct Loaded {
    _environment: ort::environment::Environment,
    shipped: ModelRegistry,
    fixture: ModelRegistry,
}

fn loaded() -> &'static Loaded {
    static LOADED: OnceLock<Loaded> = OnceLock::new();
    LOADED.get_or_init(|| {
        let library = locate_ort_library(None).expect("scripts/setup-ort.sh has run");
        let environment = init_ort(&library).expect("ONNX Runtime");
        let options = RegistryOptions {
            intra_threads: 1,
            pool_size: 1,
        };
        let shipped = ModelRegistry::load_dir(&environment, &root().join("models"), &options)
            .expect("models/");
        let fixture = ModelRegistry::load_dir(
            &environment,
            &root().join("tests/fixtures/models"),
            &options,
        )
        .expect("fixture models");
        Loaded {
            _environment: environment,
            shipped,
            fixture,
        }
    })
}

fn blazepose() -> BlazePose {
    BlazePose::from_registry(&loaded().shipped)
        .expect("valid")
        .expect("both BlazePose models shipped")
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .expect("runtime")
}

fn golden() -> Value {
    let path = fixtures().join("golden.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).expect("golden.json")
}

fn frame(file: &str) -> Arc<RgbImage> {
    let path = fixtures().join(file);
    Arc::new(
        image::open(&path)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
            .to_rgb8(),
    )
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

fn pairs(v: &Value) -> Vec<Vector2<f64>> {
    v.as_array()
        .expect("list of pairs")
        .iter()
        .map(|p| Vector2::new(f(&p[0]), f(&p[1])))
        .collect()
}

fn roi_of(v: &Value) -> Roi {
    Roi {
        centre: [f(&v["centre"][0]), f(&v["centre"][1])],
        width: f(&v["size"]),
        height: f(&v["size"]),
        rotation: f(&v["rotation"]),
    }
}

fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

/// Compares one view's landmarks, visibility and sigma with the reference.
/// `max_px`: a bound on every landmark, or `None` to bound the 90th percentile only.
fn check_landmarks(what: &str, pose: &ViewPose, want: &Value, max_px: Option<f64>) {
    let person = pose
        .person()
        .unwrap_or_else(|| panic!("{what}: no person ({pose:?})"));
    assert!(
        (person.pose_score - f(&want["pose_flag"])).abs() < 0.01,
        "{what}: pose score {} vs {}",
        person.pose_score,
        want["pose_flag"]
    );
    let expected = pairs(&want["landmarks"]);
    assert_eq!(person.keypoints.len(), expected.len());
    let distances: Vec<f64> = person
        .keypoints
        .iter()
        .zip(&expected)
        .map(|(k, e)| (k.xy - e).norm())
        .collect();
    let mut sorted = distances.clone();
    sorted.sort_by(f64::total_cmp);
    let p90 = sorted[sorted.len() * 9 / 10];
    let (med, worst) = (median(distances), sorted[sorted.len() - 1]);
    println!(
        "{what}: landmarks vs reference median {med:.4} px, p90 {p90:.4} px, max {worst:.4} px"
    );
    assert!(med <= MEDIAN_LANDMARK_PX, "{what}: median {med} px");
    match max_px {
        Some(bound) => assert!(worst <= bound, "{what}: max {worst} px"),
        None => assert!(p90 <= P90_LANDMARK_PX_END_TO_END, "{what}: p90 {p90} px"),
    }
    for (k, v) in person
        .keypoints
        .iter()
        .zip(want["visibility"].as_array().expect("visibility"))
    {
        let got = k.score.expect("visibility");
        assert!((got - f(v)).abs() < 0.05, "{what}: visibility {got} vs {v}");
    }
    let sigma = pairs(&want["sigma"]);
    let ratios: Vec<f64> = person
        .keypoints
        .iter()
        .zip(&sigma)
        .flat_map(|(k, s)| [k.sigma.x / s.x, k.sigma.y / s.y])
        .map(|r| (r - 1.0).abs())
        .collect();
    let med_ratio = median(ratios);
    println!("{what}: sigma vs reference median relative difference {med_ratio:.4}");
    assert!(
        med_ratio < 0.05,
        "{what}: sigma median relative difference {med_ratio}"
    );
}

/// Whether the reference itself is stable on this frame: ±1 grey level on 30 %
/// of the pixels, with the ROI fixed, moves no landmark by more than this
/// (golden.json `sensitivity`, measured by the export script).
const STABLE_FRAME_PX: f64 = 5.0;

fn is_stable(golden: &Value, file: &str) -> bool {
    let per_image = &golden["sensitivity"]["per_image"][file];
    let worst = per_image
        .as_object()
        .expect("sensitivity per image")
        .iter()
        .filter(|(k, _)| k.ends_with("_same_roi"))
        .map(|(_, v)| f(&v["landmarks_px"]))
        .fold(0.0, f64::max);
    worst <= STABLE_FRAME_PX
}

#[test]
fn detection_and_roi_match_the_python_reference_on_every_frame() {
    let golden = golden();
    let bp = blazepose();
    assert!(bp.sigma_calibrated, "models/ ships the sigma calibration");
    let rt = runtime();
    let frames = golden["images"].as_array().expect("images");
    assert_eq!(frames.len(), 4, "one frame per camera");
    for want in frames {
        let file = want["file"].as_str().expect("file");
        let poses = rt
            .block_on(bp.estimate(&[frame(file)], &[CropRequest::Detect]))
            .expect("estimate");
        let person = poses[0]
            .person()
            .unwrap_or_else(|| panic!("{file}: no person"));
        assert_eq!(person.source, RoiSource::Detector);
        let score = person.detection_score.expect("detector ran");
        assert!(
            (score - f(&want["detection"]["score"])).abs() < 5e-3,
            "{file}: score {score}"
        );
        let roi = roi_of(&want["roi"]);
        let centre_off = (Vector2::from(person.roi.centre) - Vector2::from(roi.centre)).norm();
        println!(
            "{file}: ROI centre {centre_off:.3} px, size {:.3} px, rotation {:.5} rad from the reference",
            (person.roi.width - roi.width).abs(),
            (person.roi.rotation - roi.rotation).abs()
        );
        // The detector sees the frame at 1/8.6 scale without antialiasing: ±1 grey
        // level of JPEG-decoder difference moves its ROI by up to 2 px (golden.json
        // `sensitivity`).
        assert!(
            centre_off < ROI_CENTRE_PX,
            "{file}: ROI centre {centre_off} px off"
        );
        assert!(
            (person.roi.width / roi.width - 1.0).abs() < ROI_SIZE_REL,
            "{file}: ROI size"
        );
        assert!(
            (person.roi.rotation - roi.rotation).abs() < ROI_ROTATION_RAD,
            "{file}: ROI rotation"
        );
    }
}

#[test]
fn the_whole_pipeline_matches_the_python_reference_on_stable_frames() {
    let golden = golden();
    let bp = blazepose();
    let rt = runtime();
    let mut checked = 0;
    for want in golden["images"].as_array().expect("images") {
        let file = want["file"].as_str().expect("file");
        if !is_stable(&golden, file) {
            println!("{file}: the reference is unstable on this frame; ROI checked only");
            continue;
        }
        let poses = rt
            .block_on(bp.estimate(&[frame(file)], &[CropRequest::Detect]))
            .expect("estimate");
        check_landmarks(
            &format!("{file} detector → landmarks"),
            &poses[0],
            want,
            None,
        );
        let person = poses[0].person().expect("person");
        let next = person.next_roi.expect("tracking ROI");
        let want_next = roi_of(&want["next_roi"]);
        assert!(
            (Vector2::from(next.centre) - Vector2::from(want_next.centre)).norm() < ROI_CENTRE_PX
        );
        checked += 1;
    }
    assert!(checked >= 3, "at least three stable frames");
}

#[test]
fn the_landmark_stage_matches_the_python_reference_from_its_roi() {
    let golden = golden();
    let bp = blazepose();
    let rt = runtime();
    for want in golden["images"].as_array().expect("images") {
        let file = want["file"].as_str().expect("file");
        if !is_stable(&golden, file) {
            continue;
        }
        let roi = roi_of(&want["roi"]);
        let poses = rt
            .block_on(bp.estimate(&[frame(file)], &[CropRequest::Track(roi)]))
            .expect("estimate");
        check_landmarks(
            &format!("{file} landmarks from the reference ROI"),
            &poses[0],
            want,
            Some(MAX_LANDMARK_PX_SAME_ROI),
        );
    }
}

#[test]
fn tracking_crops_from_the_previous_landmarks_without_the_detector() {
    let golden = golden();
    let bp = blazepose();
    let rt = runtime();
    let want = &golden["tracking"];
    let roi = roi_of(&want["roi"]);
    let image = frame(want["file"].as_str().expect("file"));
    let poses = rt
        .block_on(bp.estimate(&[image], &[CropRequest::Track(roi)]))
        .expect("estimate");
    let person = poses[0].person().expect("tracked person");
    assert_eq!(person.source, RoiSource::Tracking);
    assert!(person.detection_score.is_none(), "the detector was skipped");
    check_landmarks("tracking", &poses[0], want, Some(MAX_LANDMARK_PX_SAME_ROI));
}

#[test]
fn a_lost_track_falls_back_to_the_detector() {
    let bp = blazepose();
    let rt = runtime();
    let image = frame("cam02_f050.jpg");
    // A ROI on empty floor far from the person.
    let empty = Roi {
        centre: [60.0, 1850.0],
        width: 80.0,
        height: 80.0,
        rotation: 0.0,
    };
    let poses = rt
        .block_on(bp.estimate(&[image], &[CropRequest::Track(empty)]))
        .expect("estimate");
    let person = poses[0].person().expect("found again by the detector");
    assert_eq!(person.source, RoiSource::Detector);
}

#[test]
fn a_batch_of_views_equals_the_views_one_by_one() {
    let bp = blazepose();
    let rt = runtime();
    let images: Vec<Arc<RgbImage>> = (1..=4)
        .map(|c| frame(&format!("cam0{c}_f050.jpg")))
        .collect();
    let batch = rt
        .block_on(bp.estimate(&images, &[CropRequest::Detect; 4]))
        .expect("batch");
    for (i, image) in images.iter().enumerate() {
        let single = rt
            .block_on(bp.estimate(&[Arc::clone(image)], &[CropRequest::Detect]))
            .expect("single");
        let (a, b) = (
            batch[i].person().expect("batch"),
            single[0].person().expect("single"),
        );
        for (p, q) in a.keypoints.iter().zip(&b.keypoints) {
            assert!(
                (p.xy - q.xy).norm() < 1e-2,
                "view {i}: {} vs {}",
                p.xy,
                q.xy
            );
        }
    }
}

#[test]
fn an_empty_image_has_no_person() {
    let bp = blazepose();
    let rt = runtime();
    let black = Arc::new(RgbImage::new(640, 480));
    let poses = rt
        .block_on(bp.estimate(&[black], &[CropRequest::Detect]))
        .expect("estimate");
    assert!(
        matches!(poses[0], ViewPose::NoPerson { .. }),
        "{:?}",
        poses[0]
    );
}

fn fixture_rle() -> RleEstimator {
    RleEstimator::from_registry(&loaded().fixture, Some("fixture-estimator"))
        .expect("valid")
        .expect("the fixture rle estimator")
}

#[test]
fn the_rle_family_crops_normalizes_and_maps_back_like_a_direct_inference() {
    let rle = fixture_rle();
    let model = &rle.model;
    let upose3d::models::KindDetails::Estimator2d { preprocessing, .. } = &model.metadata.details
    else {
        panic!("not an estimator");
    };
    let image = frame("cam01_f050.jpg");
    let bbox = [300.0, 400.0, 400.0, 800.0];
    let rt = runtime();
    let got = rt
        .block_on(rle.estimate(&[(Arc::clone(&image), bbox)]))
        .expect("estimate");
    // The same crop by hand, straight through the session pool.
    let [h, w] = preprocessing.input_size;
    let affine = box_crop(bbox, preprocessing.input_size);
    let crop = warp(&image, &affine, w, h, Border::Zero);
    let mut input = vec![0.0f32; 3 * h * w];
    write_input(&crop, preprocessing, &mut input);
    let tensor = ArrayD::from_shape_vec(IxDyn(&[1, 3, h, w]), input).expect("shape");
    let outputs = model
        .pool
        .run_now(vec![("image".to_string(), tensor)])
        .expect("inference");
    let (mu, sigma) = (&outputs["mu"], &outputs["sigma"]);
    assert_eq!(got[0].len(), rle.joints.len());
    for (j, k) in got[0].iter().enumerate() {
        let in_crop = Vector2::new(f64::from(mu[[0, j, 0]]), f64::from(mu[[0, j, 1]]));
        let want = affine.apply(&in_crop);
        assert!((k.xy - want).norm() < 1e-6, "joint {j}");
        let scale = affine.linear[(0, 0)];
        assert!((k.sigma.x - f64::from(sigma[[0, j, 0]]) * scale).abs() < 1e-6);
    }
}
