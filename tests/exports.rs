//! The result files of `upose3d run`, checked the way their users would open
//! them: the C3D and BVH read back by independent readers from PyPI (py-c3d,
//! bvhio; `training/scripts/check_exports.py`), and the viewer page drawn by
//! headless Chromium (a screenshot whose pixels are checked, and the page's
//! own account of what it drew).
//!
//! Needs the toolkit's venv (`scripts/setup-python.sh`) and Chromium
//! (`scripts/setup-chromium.sh`); `scripts/test.sh` sets both up.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use nalgebra::{Matrix3, Vector2, Vector3};
use upose3d::camera::{Camera, CameraSpec, DistortionSpec};
use upose3d::export::{OutputFormat, TrcAxes, ALL_FORMATS};
use upose3d::schema::{FrameOutput, Method};
use upose3d::take::{write_outputs, TakeOutput};

mod common;
use common::COCO_17;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A camera at `centre` looking at `target` (world z up), 1280×720, metres.
fn look_at(name: &str, centre: Vector3<f64>, target: Vector3<f64>) -> CameraSpec {
    let forward = (target - centre).normalize();
    let right = forward.cross(&Vector3::z()).normalize();
    let down = forward.cross(&right);
    let r = Matrix3::from_rows(&[right.transpose(), down.transpose(), forward.transpose()]);
    let t = -(r * centre);
    CameraSpec {
        name: name.into(),
        width: 1280,
        height: 720,
        intrinsics: [[900.0, 0.0, 640.0], [0.0, 900.0, 360.0], [0.0, 0.0, 1.0]],
        distortion: DistortionSpec::default(),
        rotation: Some(std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)]))),
        rvec: None,
        translation: t.into(),
        units: Some("m".into()),
    }
}

fn rig() -> Vec<CameraSpec> {
    let target = Vector3::new(0.5, 0.0, 1.0);
    (0..4)
        .map(|i| {
            let a = std::f64::consts::FRAC_PI_2 * i as f64 + 0.4;
            let centre = Vector3::new(0.5 + 4.0 * a.cos(), 4.0 * a.sin(), 1.8 + 0.2 * i as f64);
            look_at(&format!("cam{:02}", i + 1), centre, target)
        })
        .collect()
}

/// A person walking along world +x (z up, left on +y), metres.
fn walker(t: usize) -> Vec<Vector3<f64>> {
    let phase = t as f64 * 0.25;
    let (s, c) = (phase.sin(), phase.cos());
    let pelvis = Vector3::new(0.02 * t as f64, 0.0, 0.95 + 0.02 * c);
    let side = |left: bool| if left { 1.0 } else { -1.0 };
    let hip = |l: bool| pelvis + Vector3::new(0.0, 0.1 * side(l), 0.0);
    let knee = |l: bool| hip(l) + Vector3::new(0.15 * s * side(l), 0.0, -0.43);
    let ankle = |l: bool| knee(l) + Vector3::new(0.1 * s * side(l) - 0.08, 0.0, -0.41);
    let shoulder = |l: bool| pelvis + Vector3::new(0.0, 0.18 * side(l), 0.5);
    let elbow = |l: bool| shoulder(l) + Vector3::new(-0.12 * s * side(l), 0.03 * side(l), -0.27);
    let wrist = |l: bool| elbow(l) + Vector3::new(0.12 + 0.05 * c, 0.0, -0.2);
    let nose = pelvis + Vector3::new(0.1, 0.0, 0.72);
    let eye = |l: bool| nose + Vector3::new(-0.02, 0.03 * side(l), 0.03);
    let ear = |l: bool| nose + Vector3::new(-0.09, 0.075 * side(l), 0.0);
    vec![
        nose,
        eye(true),
        eye(false),
        ear(true),
        ear(false),
        shoulder(true),
        shoulder(false),
        elbow(true),
        elbow(false),
        wrist(true),
        wrist(false),
        hip(true),
        hip(false),
        knee(true),
        knee(false),
        ankle(true),
        ankle(false),
    ]
}

/// A take of `frames` frames; `hidden(t, k)` makes keypoint `k` of frame `t` null.
fn take(frames: usize, hidden: impl Fn(usize, usize) -> bool) -> TakeOutput {
    let specs = rig();
    let cameras: Vec<Camera> = specs
        .iter()
        .map(|s| Camera::from_spec(s).expect("camera"))
        .collect();
    let names: Vec<String> = specs.iter().map(|s| s.name.clone()).collect();
    let mut out_frames = Vec::new();
    let mut keypoints2d = Vec::new();
    for t in 0..frames {
        let points = walker(t);
        let visible = |k: usize| !hidden(t, k);
        out_frames.push(FrameOutput {
            keypoints3d: (0..17)
                .map(|k| visible(k).then(|| points[k].into()))
                .collect(),
            covariance: (0..17)
                .map(|k| {
                    let sd = 0.01 + 0.002 * k as f64;
                    visible(k).then(|| [sd * sd, 1e-6, 0.0, 2.0 * sd * sd, -1e-6, 1.5 * sd * sd])
                })
                .collect(),
            reprojection_error_px: (0..17)
                .map(|k| visible(k).then_some(0.3 + 2.1 * k as f64 + (t % 7) as f64))
                .collect(),
            views_used: (0..17).map(|k| names[..2 + k % 3].to_vec()).collect(),
            views_discounted: Vec::new(),
        });
        keypoints2d.push(
            cameras
                .iter()
                .map(|cam| {
                    Some(
                        points
                            .iter()
                            .map(|p| cam.project(p).ok().map(|q: Vector2<f64>| [q.x, q.y]))
                            .collect(),
                    )
                })
                .collect(),
        );
    }
    TakeOutput {
        joints: COCO_17.iter().map(|s| s.to_string()).collect(),
        units: "m".into(),
        method: Method::Mle,
        cameras: names,
        frame_rate: 30.0,
        frames: out_frames,
        sigma2d: keypoints2d
            .iter()
            .map(|f: &Vec<Option<Vec<Option<[f64; 2]>>>>| vec![None; f.len()])
            .collect(),
        keypoints2d,
        rig_health: Vec::new(),
        sync: None,
        timing_s: BTreeMap::new(),
    }
}

fn write(output: &TakeOutput, dir: &Path, formats: &[OutputFormat]) {
    write_outputs(output, &rig(), dir, "take", TrcAxes::Opensim, formats).expect("write");
}

fn python() -> PathBuf {
    let python = repo().join(".venv/bin/python");
    assert!(
        python.exists(),
        "{} is missing: run scripts/setup-python.sh (scripts/test.sh does)",
        python.display()
    );
    python
}

fn check_exports(dir: &Path) -> (bool, String) {
    let out = Command::new(python())
        .arg(repo().join("training/scripts/check_exports.py"))
        .args([
            "--result",
            "take.json",
            "--c3d",
            "take.c3d",
            "--bvh",
            "take.bvh",
            "--skeleton",
            "take.skeleton.json",
        ])
        .current_dir(dir)
        .output()
        .expect("run check_exports.py");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.success(), text)
}

#[test]
fn c3d_and_bvh_read_back_by_independent_readers() {
    let dir = tempfile::tempdir().expect("tempdir");
    // The left wrist hides in frames 10–14, the whole person in frame 20.
    let output = take(40, |t, k| (10..15).contains(&t) && k == 9 || t == 20);
    write(&output, dir.path(), &ALL_FORMATS);
    let (ok, text) = check_exports(dir.path());
    assert!(ok, "{text}");
    assert!(text.contains("PASS"), "{text}");
}

#[test]
fn the_checker_catches_a_c3d_point_that_moved() {
    // The check above could not fail if the checker passed anything: move one
    // point in the result after writing and it must fail.
    let dir = tempfile::tempdir().expect("tempdir");
    let mut output = take(8, |_, _| false);
    write(&output, dir.path(), &[OutputFormat::C3d, OutputFormat::Bvh]);
    if let Some(p) = output.frames[3].keypoints3d[5].as_mut() {
        p[0] += 0.05;
    }
    write(&output, dir.path(), &[OutputFormat::Json]);
    let (ok, text) = check_exports(dir.path());
    assert!(!ok, "{text}");
}

fn chromium() -> PathBuf {
    for name in ["chromium", "chromium-browser"] {
        for dir in std::env::var("PATH").unwrap_or_default().split(':') {
            let path = Path::new(dir).join(name);
            if path.exists() {
                return path;
            }
        }
    }
    panic!("headless Chromium is missing: run scripts/setup-chromium.sh (scripts/test.sh does)");
}

fn browser(args: &[&str], page: &str) -> std::process::Output {
    let profile = tempfile::tempdir().expect("profile");
    Command::new(chromium())
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--hide-scrollbars",
            "--force-device-scale-factor=1",
        ])
        .arg(format!("--user-data-dir={}", profile.path().display()))
        .args(["--window-size=1000,700", "--virtual-time-budget=5000"])
        .args(args)
        .arg(page)
        .output()
        .expect("run chromium")
}

/// The page's `data-status` (what the last draw drew) and load time.
fn page_status(page: &str) -> (serde_json::Value, Option<f64>) {
    let out = browser(&["--dump-dom"], page);
    let dom = String::from_utf8_lossy(&out.stdout).to_string();
    let attr = |name: &str| {
        let start = dom.find(&format!("{name}=\""))? + name.len() + 2;
        let end = start + dom[start..].find('"')?;
        Some(dom[start..end].replace("&quot;", "\""))
    };
    let status = attr("data-status").unwrap_or_else(|| {
        panic!(
            "no status in the DOM: {}",
            String::from_utf8_lossy(&out.stderr)
        )
    });
    let parsed = serde_json::from_str(&status).unwrap_or(serde_json::Value::String(status));
    (parsed, attr("data-load-ms").and_then(|v| v.parse().ok()))
}

/// Pixels within `tolerance` of `rgb` in the drawing (the controls' bars above
/// and below left out).
fn pixels_near(image: &image::RgbaImage, rgb: [u8; 3], tolerance: i32) -> usize {
    const BARS_PX: u32 = 50;
    image
        .enumerate_pixels()
        .filter(|(_, y, _)| *y > BARS_PX && *y + BARS_PX < image.height())
        .filter(|(_, _, p)| (0..3).all(|c| (p[c] as i32 - rgb[c] as i32).abs() <= tolerance))
        .count()
}

fn screenshot(page: &str, dir: &Path, name: &str) -> image::RgbaImage {
    let png = dir.join(name);
    let out = browser(&[&format!("--screenshot={}", png.display())], page);
    assert!(
        png.exists(),
        "no screenshot: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    // UPOSE3D_SCREENSHOT_DIR keeps the screenshots for a look.
    if let Ok(keep) = std::env::var("UPOSE3D_SCREENSHOT_DIR") {
        let _ = std::fs::copy(&png, Path::new(&keep).join(name));
    }
    image::open(&png).expect("png").to_rgba8()
}

#[test]
fn the_viewer_draws_the_skeleton_ellipsoids_and_cameras() {
    let dir = tempfile::tempdir().expect("tempdir");
    write(
        &take(30, |_, _| false),
        dir.path(),
        &[OutputFormat::Bvh, OutputFormat::Html],
    );
    let page = format!("file://{}?frame=12", dir.path().join("take.html").display());
    let (status, _) = page_status(&page);
    assert_eq!(status["frame"], 12, "{status}");
    assert_eq!(status["frames"], 30);
    assert_eq!(status["joints"], 17);
    assert_eq!(status["ellipses"], 17);
    assert_eq!(status["fitted"], 15, "every marker of the fitted skeleton");
    assert!(status["bones"].as_u64().unwrap_or(0) >= 14, "{status}");
    let image = screenshot(&page, dir.path(), "3d.png");
    // Left side blue, right side orange, background the page's; frusta grey.
    let (left, right) = (
        pixels_near(&image, [0x4a, 0xa3, 0xff], 24),
        pixels_near(&image, [0xff, 0x9f, 0x43], 24),
    );
    let background = pixels_near(&image, [0x16, 0x18, 0x1d], 4);
    assert!(left > 150 && right > 150, "left {left} right {right} px");
    assert!(background > image.width() as usize * image.height() as usize / 2);
    assert!(
        pixels_near(&image, [0x6b, 0x71, 0x80], 10) > 50,
        "camera frusta"
    );

    // Through a camera: the 2D keypoints (pink crosses) over the frame.
    let page = format!(
        "file://{}?frame=12&camera=cam02",
        dir.path().join("take.html").display()
    );
    let (status, _) = page_status(&page);
    assert_eq!(status["view"], "cam02", "{status}");
    assert_eq!(status["keypoints2d"], 17);
    let image = screenshot(&page, dir.path(), "cam02.png");
    assert!(pixels_near(&image, [0xff, 0x5d, 0x8f], 30) > 100);
    assert!(
        pixels_near(&image, [0, 0, 0], 2) > 10_000,
        "the frame's rectangle"
    );
}

#[test]
fn the_viewer_survives_nulls_everywhere_and_a_single_frame() {
    let dir = tempfile::tempdir().expect("tempdir");
    write(&take(3, |_, _| true), dir.path(), &[OutputFormat::Html]);
    let page = format!("file://{}", dir.path().join("take.html").display());
    let (status, _) = page_status(&page);
    assert_eq!(status["joints"], 0, "{status}");
    assert_eq!(status["frames"], 3);
    let image = screenshot(&page, dir.path(), "empty.png");
    assert_eq!(pixels_near(&image, [0x4a, 0xa3, 0xff], 24), 0);
    assert!(
        pixels_near(&image, [0x9a, 0xa0, 0xad], 30) > 20,
        "the 'no 3D keypoints' note"
    );

    write(&take(1, |_, _| false), dir.path(), &[OutputFormat::Html]);
    let (status, _) = page_status(&page);
    assert_eq!(
        (status["frames"].as_u64(), status["joints"].as_u64()),
        (Some(1), Some(17)),
        "{status}"
    );
}

#[test]
fn the_viewer_loads_ten_thousand_frames() {
    let dir = tempfile::tempdir().expect("tempdir");
    write(
        &take(10_000, |_, _| false),
        dir.path(),
        &[OutputFormat::Html],
    );
    let page = format!(
        "file://{}?frame=9999",
        dir.path().join("take.html").display()
    );
    let (status, load_ms) = page_status(&page);
    assert_eq!(status["frames"], 10_000, "{status}");
    assert_eq!(status["frame"], 9999);
    assert_eq!(status["joints"], 17);
    // A figure, not a gate (speed goals are measured by benchmarks).
    eprintln!(
        "10,000 frames: page load {load_ms:?} ms after navigation start (the page's performance.now()), {} bytes",
        std::fs::metadata(dir.path().join("take.html"))
            .map(|m| m.len())
            .unwrap_or(0)
    );
}

#[test]
fn the_viewer_draws_a_posted_frame_under_the_camera_view() {
    use base64::Engine;
    let dir = tempfile::tempdir().expect("tempdir");
    let output = take(4, |_, _| false);
    let mut png = Vec::new();
    image::RgbImage::from_pixel(128, 72, image::Rgb([200, 30, 30]))
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .expect("png");
    let url = format!(
        "data:image/png;base64,{}",
        base64::engine::general_purpose::STANDARD.encode(&png)
    );
    let result = upose3d::schema::ViewerResult {
        joints: output.joints.clone(),
        units: output.units.clone(),
        frames: output.frames.clone(),
        frame_rate: Some(30.0),
    };
    let images = BTreeMap::from([("cam02".to_string(), vec![None, Some(url)])]);
    let page = upose3d::pipeline::result_page(
        "posted",
        &result,
        &rig(),
        30.0,
        upose3d::schema::ViewerSkeleton::None,
        Some(&images),
    )
    .expect("page");
    let path = dir.path().join("posted.html");
    std::fs::write(&path, page).expect("write");
    let page = format!("file://{}?frame=1&camera=cam02", path.display());
    let (status, _) = page_status(&page);
    assert_eq!(status["image"], true, "{status}");
    let image = screenshot(&page, dir.path(), "posted.png");
    assert!(
        pixels_near(&image, [200, 30, 30], 12) > 50_000,
        "the frame fills the camera's box"
    );

    // Frame 0 has no image: the box stays black.
    let page = format!("file://{}?frame=0&camera=cam02", path.display());
    let image = screenshot(&page, dir.path(), "posted0.png");
    assert_eq!(pixels_near(&image, [200, 30, 30], 12), 0);

    let bad = BTreeMap::from([("cam09".to_string(), vec![None])]);
    let err = upose3d::pipeline::result_page(
        "x",
        &result,
        &rig(),
        30.0,
        upose3d::schema::ViewerSkeleton::None,
        Some(&bad),
    );
    assert!(
        matches!(err, Err(upose3d::pipeline::PipelineError::Invalid { ref field, .. }) if field == "images.cam09"),
        "{err:?}"
    );
    let bad = BTreeMap::from([(
        "cam02".to_string(),
        vec![Some("https://example.invalid/x.jpg".to_string())],
    )]);
    let err = upose3d::pipeline::result_page(
        "x",
        &result,
        &rig(),
        30.0,
        upose3d::schema::ViewerSkeleton::None,
        Some(&bad),
    );
    assert!(
        matches!(err, Err(upose3d::pipeline::PipelineError::Invalid { ref field, .. }) if field == "images.cam02[0]"),
        "{err:?}"
    );
}

#[test]
fn a_take_the_skeleton_cannot_fit_gets_every_other_file_and_the_reason() {
    let dir = tempfile::tempdir().expect("tempdir");
    // The ears are never seen: no neck length, so no skeleton.
    let output = take(5, |_, k| k == 3 || k == 4);
    let written = write_outputs(
        &output,
        &rig(),
        dir.path(),
        "take",
        TrcAxes::Opensim,
        &ALL_FORMATS,
    )
    .expect("write");
    assert_eq!(written.skipped.len(), 1, "{:?}", written.skipped);
    assert!(
        written.skipped[0].contains("take.bvh") && written.skipped[0].contains("neck"),
        "{:?}",
        written.skipped
    );
    for ext in ["json", "trc", "c3d", "html"] {
        assert!(dir.path().join(format!("take.{ext}")).exists(), "{ext}");
    }
    assert!(!dir.path().join("take.bvh").exists());
}
