//! Geometry integration tests: synthetic rigs (2..32 cameras, distortion, skew), round
//! trips, Jacobians, epipolar geometry, DLT and RANSAC, and the calibration importers on
//! the real fixture files of `tests/fixtures/calib/` (see its README).

use nalgebra::{Matrix2x3, Matrix3, Vector2, Vector3};
use upose3d::calib::{self, CalibFormat};
use upose3d::camera::{
    cameras_from_specs, fundamental_matrix, Camera, CameraError, CameraSpec, DistortionModel,
    DistortionSpec,
};
use upose3d::triangulate::{
    triangulate_clip, triangulate_clip_detailed, triangulate_dlt, DltParams, Method, Observation,
    RansacParams, TriangulateError, TriangulationParams, ViewObservations,
};

const FIXTURES: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/calib");

/// A deterministic stream of uniform numbers in [0, 1) (no dependency needed).
struct Uniform(u64);

impl Uniform {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }

    fn range(&mut self, low: f64, high: f64) -> f64 {
        low + (high - low) * self.next()
    }
}

fn opencv_rational() -> DistortionSpec {
    DistortionSpec {
        model: DistortionModel::Opencv,
        coefficients: vec![-0.21, 0.06, 0.0007, -0.0004, -0.008, 0.03, 0.002, 0.0005],
    }
}

fn opencv_five() -> DistortionSpec {
    DistortionSpec {
        model: DistortionModel::Opencv,
        coefficients: vec![-0.12, 0.04, -0.0011, 0.0006, -0.003],
    }
}

fn fisheye() -> DistortionSpec {
    DistortionSpec {
        model: DistortionModel::Fisheye,
        coefficients: vec![-0.03, 0.004, -0.0012, 0.0002],
    }
}

/// A camera at `centre` looking at `target` (world z up), 1280×960 with skew.
fn look_at(
    name: &str,
    centre: Vector3<f64>,
    target: Vector3<f64>,
    distortion: DistortionSpec,
) -> Camera {
    let forward = (target - centre).normalize();
    let right = forward.cross(&Vector3::z()).normalize();
    let down = forward.cross(&right);
    let r = Matrix3::from_rows(&[right.transpose(), down.transpose(), forward.transpose()]);
    let t = -(r * centre);
    // Fisheye: a wide lens whose image corners are at ~50° incidence.
    let focal = if distortion.model == DistortionModel::Fisheye {
        700.0
    } else {
        1000.0
    };
    Camera::from_spec(&CameraSpec {
        name: name.into(),
        width: 1280,
        height: 960,
        intrinsics: [
            [focal, 0.8, 642.0],
            [0.0, focal * 1.01, 478.0],
            [0.0, 0.0, 1.0],
        ],
        distortion,
        rotation: Some(std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)]))),
        rvec: None,
        translation: t.into(),
        units: Some("m".into()),
    })
    .unwrap()
}

/// `count` cameras on a ring of radius 5 m at varying heights around the capture volume,
/// cycling through the distortion models.
fn ring_rig(count: usize) -> Vec<Camera> {
    let models = [
        DistortionSpec::default(),
        opencv_five(),
        opencv_rational(),
        fisheye(),
    ];
    (0..count)
        .map(|i| {
            let angle = i as f64 * std::f64::consts::TAU / count as f64 + 0.1;
            let centre = Vector3::new(
                5.0 * angle.cos(),
                5.0 * angle.sin(),
                1.0 + 0.8 * (i % 3) as f64,
            );
            look_at(
                &format!("cam{i:02}"),
                centre,
                Vector3::new(0.0, 0.0, 1.0),
                models[i % models.len()].clone(),
            )
        })
        .collect()
}

/// Points spread through the capture volume (a 2 m cube around (0, 0, 1)).
fn volume_points(count: usize, seed: u64) -> Vec<Vector3<f64>> {
    let mut uniform = Uniform(seed);
    (0..count)
        .map(|_| {
            Vector3::new(
                uniform.range(-1.0, 1.0),
                uniform.range(-1.0, 1.0),
                uniform.range(0.0, 2.0),
            )
        })
        .collect()
}

fn observations_of(cameras: &[Camera], point: &Vector3<f64>) -> Vec<Observation> {
    cameras
        .iter()
        .enumerate()
        .filter_map(|(view, camera)| {
            let pixel = camera.project(point).ok()?;
            camera.contains_pixel(&pixel).then_some(())?;
            Observation::from_raw_pixel(camera, view, pixel, 1.0).ok()
        })
        .collect()
}

#[test]
fn dlt_is_exact_on_noise_free_rigs_of_2_to_32_cameras() {
    for count in [2, 3, 4, 8, 16, 32] {
        let cameras = ring_rig(count);
        for point in volume_points(50, count as u64) {
            let observations = observations_of(&cameras, &point);
            if observations.len() < 2 {
                continue;
            }
            let estimate = triangulate_dlt(&cameras, &observations, &DltParams::default()).unwrap();
            assert!(
                (estimate - point).norm() < 1e-8,
                "{count} cameras: {estimate} vs {point}"
            );
        }
    }
}

#[test]
fn near_degenerate_baselines_stay_accurate_and_zero_baselines_fail() {
    let target = Vector3::new(0.0, 0.0, 1.0);
    let point = Vector3::new(0.1, -0.05, 1.2);
    for baseline in [1e-1, 1e-2, 1e-3] {
        let cameras = [
            look_at("a", Vector3::new(5.0, 0.0, 1.0), target, opencv_five()),
            look_at("b", Vector3::new(5.0, baseline, 1.0), target, opencv_five()),
        ];
        let observations = observations_of(&cameras, &point);
        let estimate = triangulate_dlt(&cameras, &observations, &DltParams::default()).unwrap();
        // Depth error grows like (distance / baseline) x the ~1e-12 normalized error of
        // the undistortion.
        assert!(
            (estimate - point).norm() < 1e-6,
            "baseline {baseline}: {}",
            (estimate - point).norm()
        );
    }
    let same_centre = [
        look_at(
            "a",
            Vector3::new(5.0, 0.0, 1.0),
            target,
            DistortionSpec::default(),
        ),
        look_at(
            "b",
            Vector3::new(5.0, 0.0, 1.0),
            Vector3::new(0.0, 0.3, 1.0),
            DistortionSpec::default(),
        ),
    ];
    let observations = observations_of(&same_centre, &point);
    assert_eq!(observations.len(), 2);
    let result = triangulate_dlt(&same_centre, &observations, &DltParams::default());
    assert!(
        matches!(
            result,
            Err(TriangulateError::Degenerate { .. } | TriangulateError::PointAtInfinity)
        ),
        "{result:?}"
    );
}

#[test]
fn project_and_undistort_round_trip_inside_the_image() {
    for distortion in [opencv_five(), opencv_rational(), fisheye()] {
        let camera = look_at(
            "c",
            Vector3::new(4.0, 0.0, 1.0),
            Vector3::new(0.0, 0.0, 1.0),
            distortion,
        );
        let mut worst = 0.0_f64;
        for row in 0..=24 {
            for col in 0..=32 {
                let raw = Vector2::new(
                    -0.5 + 1280.0 * f64::from(col) / 32.0,
                    -0.5 + 960.0 * f64::from(row) / 24.0,
                );
                let undistorted = camera.undistorted_from_raw_pixel(&raw).unwrap();
                let back = camera.raw_from_undistorted_pixel(&undistorted).unwrap();
                worst = worst.max((back - raw).norm());
                // Through 3D: a point on the pixel's ray projects back onto the pixel.
                let ray = camera.ray_through_raw_pixel(&raw).unwrap();
                let projected = camera.project(&ray.point_at(3.0)).unwrap();
                worst = worst.max((projected - raw).norm());
            }
        }
        assert!(
            worst < 1e-6,
            "{:?}: worst round trip {worst:e} px",
            camera.distortion()
        );
    }
}

#[test]
fn analytic_projection_jacobians_match_finite_differences() {
    const STEP: f64 = 1e-6;
    let cameras = ring_rig(8);
    for camera in &cameras {
        for point in volume_points(10, 7) {
            let Ok((_, analytic)) = camera.project_with_jacobian(&point) else {
                continue;
            };
            let (_, analytic_undistorted) =
                camera.project_undistorted_with_jacobian(&point).unwrap();
            let mut numeric = Matrix2x3::zeros();
            let mut numeric_undistorted = Matrix2x3::zeros();
            for axis in 0..3 {
                let (mut plus, mut minus) = (point, point);
                plus[axis] += STEP;
                minus[axis] -= STEP;
                let difference = camera.project(&plus).unwrap() - camera.project(&minus).unwrap();
                numeric.set_column(axis, &(difference / (2.0 * STEP)));
                let difference = camera.project_undistorted(&plus).unwrap()
                    - camera.project_undistorted(&minus).unwrap();
                numeric_undistorted.set_column(axis, &(difference / (2.0 * STEP)));
            }
            let tolerance = 1e-5 * analytic.amax().max(1.0);
            assert!(
                (analytic - numeric).amax() < tolerance,
                "{}: {analytic} vs {numeric}",
                camera.name()
            );
            assert!((analytic_undistorted - numeric_undistorted).amax() < tolerance);
        }
    }
}

#[test]
fn corresponding_undistorted_pixels_satisfy_the_epipolar_constraint() {
    let cameras = ring_rig(6);
    for (i, camera_i) in cameras.iter().enumerate() {
        for (j, camera_j) in cameras.iter().enumerate() {
            if i == j {
                continue;
            }
            let f = fundamental_matrix(camera_i, camera_j);
            for point in volume_points(10, 11) {
                let (Ok(raw_i), Ok(raw_j)) = (camera_i.project(&point), camera_j.project(&point))
                else {
                    continue;
                };
                let x_i = camera_i
                    .undistorted_from_raw_pixel(&raw_i)
                    .unwrap()
                    .push(1.0);
                let x_j = camera_j
                    .undistorted_from_raw_pixel(&raw_j)
                    .unwrap()
                    .push(1.0);
                let line = f * x_j;
                let distance_px = x_i.dot(&line) / line.xy().norm();
                assert!(distance_px.abs() < 1e-6, "F_{i}{j}: {distance_px} px");
            }
        }
    }
}

#[test]
fn points_behind_a_camera_do_not_project() {
    let camera = look_at(
        "c",
        Vector3::new(4.0, 0.0, 1.0),
        Vector3::new(0.0, 0.0, 1.0),
        opencv_five(),
    );
    let behind = Vector3::new(6.0, 0.0, 1.0);
    assert!(matches!(
        camera.project(&behind),
        Err(CameraError::BehindCamera { .. })
    ));
    assert!(camera.project_with_jacobian(&behind).is_err());
}

#[test]
fn clip_ransac_removes_a_planted_outlier_view() {
    let cameras = ring_rig(8);
    let joints = volume_points(5, 3);
    let outlier_view = 3;
    let frames: Vec<Vec<ViewObservations>> = (0..2)
        .map(|_| {
            cameras
                .iter()
                .enumerate()
                .map(|(v, camera)| {
                    let keypoints = joints
                        .iter()
                        .map(|p| {
                            let mut pixel = camera.project(p).ok()?;
                            if v == outlier_view {
                                pixel += Vector2::new(60.0, 45.0);
                            }
                            camera.contains_pixel(&pixel).then(|| pixel.into())
                        })
                        .collect();
                    ViewObservations::unweighted(keypoints)
                })
                .collect()
        })
        .collect();
    for exhaustive_max_views in [10, 4] {
        let method = Method::Ransac(RansacParams {
            exhaustive_max_views,
            ..Default::default()
        });
        let result =
            triangulate_clip(&cameras, &frames, &method, &TriangulationParams::default()).unwrap();
        for frame in &result {
            for (joint, estimate) in frame.iter().enumerate() {
                let estimate = estimate.as_ref().unwrap();
                assert!(!estimate.views_used.contains(&outlier_view));
                assert!((estimate.point_in_world - joints[joint]).norm() < 1e-8);
                assert!(estimate.reprojection_error_px[outlier_view].is_none_or(|e| e > 30.0));
            }
        }
        // Deterministic: the same call gives the same answer.
        let again =
            triangulate_clip(&cameras, &frames, &method, &TriangulationParams::default()).unwrap();
        assert_eq!(result, again);
    }
    // Plain DLT keeps the outlier and is pulled off by it.
    let dlt = triangulate_clip(
        &cameras,
        &frames,
        &Method::Dlt,
        &TriangulationParams::default(),
    )
    .unwrap();
    let pulled = dlt[0][0].as_ref().unwrap();
    assert!((pulled.point_in_world - joints[0]).norm() > 1e-3);
}

#[test]
fn clip_reports_why_joints_are_missing() {
    let cameras = ring_rig(3);
    let point = Vector3::new(0.0, 0.0, 1.0);
    let seen: Vec<Option<[f64; 2]>> = cameras
        .iter()
        .map(|c| Some(c.project(&point).unwrap().into()))
        .collect();
    let frame = vec![
        ViewObservations::unweighted(vec![seen[0], Some([-10.0, 5.0])]),
        ViewObservations::unweighted(vec![None, Some([f64::NAN, 1.0])]),
        ViewObservations::unweighted(vec![seen[2], None]),
    ];
    let detailed = triangulate_clip_detailed(
        &cameras,
        &[frame],
        &Method::Dlt,
        &TriangulationParams::default(),
    )
    .unwrap();
    assert!(detailed[0][0].is_ok());
    assert!(matches!(
        detailed[0][1],
        Err(TriangulateError::TooFewViews { available: 0, .. })
    ));
}

// ---------------------------------------------------------------------------------
// Calibration importers on real files.

fn fixture(name: &str) -> Vec<u8> {
    std::fs::read(format!("{FIXTURES}/{name}")).unwrap()
}

fn import_fixture(format: CalibFormat, names: &[&str]) -> Vec<CameraSpec> {
    let contents: Vec<Vec<u8>> = names.iter().map(|n| fixture(n)).collect();
    let files: Vec<(&str, &[u8])> = names
        .iter()
        .zip(&contents)
        .map(|(n, c)| (*n, c.as_slice()))
        .collect();
    calib::import(format, &files).unwrap()
}

/// Max abs difference of two camera lists after scaling `b`'s translation to `a`'s units.
struct CameraDifferences {
    intrinsics: f64,
    distortion: f64,
    rotation: f64,
    translation: f64,
    reprojection_px: f64,
}

fn camera_differences(a: &[CameraSpec], b: &[CameraSpec], b_to_a_units: f64) -> CameraDifferences {
    assert_eq!(a.len(), b.len());
    let cameras_a = cameras_from_specs(a).unwrap();
    let cameras_b = cameras_from_specs(b).unwrap();
    let mut d = CameraDifferences {
        intrinsics: 0.0,
        distortion: 0.0,
        rotation: 0.0,
        translation: 0.0,
        reprojection_px: 0.0,
    };
    for ((spec_a, spec_b), (ca, cb)) in a.iter().zip(b).zip(cameras_a.iter().zip(&cameras_b)) {
        assert_eq!((spec_a.width, spec_a.height), (spec_b.width, spec_b.height));
        d.intrinsics = d
            .intrinsics
            .max((ca.intrinsic_matrix() - cb.intrinsic_matrix()).amax());
        let (da, db) = (
            &spec_a.distortion.coefficients,
            &spec_b.distortion.coefficients,
        );
        assert_eq!(da.len(), db.len());
        d.distortion = da
            .iter()
            .zip(db)
            .fold(d.distortion, |m, (x, y)| m.max((x - y).abs()));
        d.rotation = d
            .rotation
            .max((ca.rotation_camera_from_world() - cb.rotation_camera_from_world()).amax());
        let ta = ca.translation_camera_from_world();
        let tb = cb.translation_camera_from_world() * b_to_a_units;
        d.translation = d.translation.max((ta - tb).amax());
        // Points of the capture volume (given in b's units), through both cameras.
        for point_b in [
            Vector3::new(0.0, 0.0, 1.0),
            Vector3::new(0.3, -0.2, 0.5),
            Vector3::new(-0.4, 0.1, 1.5),
        ] {
            if let (Ok(pa), Ok(pb)) = (ca.project(&(point_b * b_to_a_units)), cb.project(&point_b))
            {
                d.reprojection_px = d.reprojection_px.max((pa - pb).norm());
            }
        }
    }
    d
}

#[test]
fn pose2sim_toml_reads_the_s00_lab_in_metres() {
    let cameras = import_fixture(CalibFormat::Pose2Sim, &["s00_Calib_qualisys.toml"]);
    assert_eq!(cameras.len(), 4);
    assert_eq!(cameras[0].name, "cam_01");
    assert_eq!((cameras[0].width, cameras[0].height), (1088, 1920));
    assert!(cameras.iter().all(|c| c.units.as_deref() == Some("m")));
    assert_eq!(cameras[0].distortion.coefficients.len(), 5);
    // The same file as plain anipose TOML states no units.
    let anipose = import_fixture(CalibFormat::Toml, &["s00_Calib_qualisys.toml"]);
    assert!(anipose.iter().all(|c| c.units.is_none()));
    // Cameras stand 3-5 m from the origin: metres indeed.
    for camera in cameras_from_specs(&cameras).unwrap() {
        let distance = camera.centre_in_world().norm();
        assert!(
            (2.5..5.0).contains(&distance),
            "{}: {distance}",
            camera.name()
        );
    }
}

#[test]
fn qualisys_qca_and_pose2sim_toml_of_s00_agree() {
    let qca = import_fixture(CalibFormat::Qualisys, &["s00_Calib.qca.txt"]);
    let toml = import_fixture(CalibFormat::Pose2Sim, &["s00_Calib_qualisys.toml"]);
    assert!(qca.iter().all(|c| c.units.as_deref() == Some("mm")));
    let names: Vec<&str> = qca.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(names, ["cam_01", "cam_02", "cam_03", "cam_04"]);
    const MM_PER_M: f64 = 1000.0;
    let d = camera_differences(&qca, &toml, MM_PER_M);
    println!(
        "qca vs toml (s00): K {:.3e} px, distortion {:.3e}, R {:.3e}, t {:.3e} mm, reprojection {:.3e} px",
        d.intrinsics, d.distortion, d.rotation, d.translation, d.reprojection_px
    );
    // Pose2Sim's conversion reproduced: the TOML's 16-17 printed digits are matched to
    // rounding (measured: K and distortion identical, R 5e-16, t 1e-12 mm).
    assert!(d.intrinsics < 1e-9, "K differs by {}", d.intrinsics);
    assert!(
        d.distortion < 1e-15,
        "distortion differs by {}",
        d.distortion
    );
    assert!(d.rotation < 1e-12, "R differs by {}", d.rotation);
    assert!(d.translation < 1e-8, "t differs by {} mm", d.translation);
    assert!(
        d.reprojection_px < 1e-8,
        "projections differ by {} px",
        d.reprojection_px
    );
}

#[test]
fn the_demo_qca_is_the_same_lab_under_other_names() {
    let demo = import_fixture(CalibFormat::Qualisys, &["demo_Calib.qca.txt"]);
    let s00 = import_fixture(CalibFormat::Qualisys, &["s00_Calib.qca.txt"]);
    let names: Vec<&str> = demo.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(names, ["cam01", "cam02", "cam03", "cam04"]);
    let d = camera_differences(&demo, &s00, 1.0);
    assert_eq!(d.rotation + d.translation + d.intrinsics, 0.0);
}

#[test]
fn easymocap_yaml_of_the_s00_lab_matches_its_toml() {
    let yaml = import_fixture(
        CalibFormat::OpenCv,
        &["easymocap_intri.yml", "easymocap_extri.yml"],
    );
    let toml = import_fixture(CalibFormat::Toml, &["s00_Calib_qualisys.toml"]);
    assert_eq!(yaml.len(), 4);
    assert_eq!(yaml[0].name, "01");
    assert!(yaml.iter().all(|c| c.units.is_none()));
    let d = camera_differences(&yaml, &toml, 1.0);
    assert!(
        d.intrinsics < 1e-9 && d.distortion < 1e-15 && d.rotation < 1e-12 && d.translation < 1e-12
    );
    // The files may come in either order, or guessed from their names.
    let swapped = import_fixture(
        CalibFormat::OpenCv,
        &["easymocap_extri.yml", "easymocap_intri.yml"],
    );
    assert_eq!(swapped, yaml);
    assert_eq!(
        CalibFormat::guess("easymocap_intri.yml", &fixture("easymocap_intri.yml")),
        Some(CalibFormat::OpenCv)
    );
}

#[test]
fn panoptic_calibration_reads_cameras_in_cm() {
    let cameras = import_fixture(CalibFormat::Panoptic, &["panoptic_calibration.json"]);
    let names: Vec<&str> = cameras.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(names, ["01_01", "00_00", "00_01"]);
    assert_eq!((cameras[0].width, cameras[0].height), (640, 480));
    assert_eq!((cameras[1].width, cameras[1].height), (1920, 1080));
    assert!(cameras.iter().all(|c| c.units.as_deref() == Some("cm")));
    assert_eq!(
        cameras[0].translation,
        [7.643406503, 86.12390293, 305.6538102]
    );
    assert_eq!(
        CalibFormat::guess(
            "calibration_160906_pose1.json",
            &fixture("panoptic_calibration.json")
        ),
        Some(CalibFormat::Panoptic)
    );
    // The dome's cameras all see the volume centre near (10, -90, -5) cm.
    let target = Vector3::new(10.0, -90.0, -5.0);
    for camera in cameras_from_specs(&cameras).unwrap() {
        let pixel = camera.project(&target).unwrap();
        assert!(camera.contains_pixel(&pixel), "{}: {pixel}", camera.name());
    }
}

#[test]
fn native_json_round_trips_every_import() {
    let imports = [
        import_fixture(CalibFormat::Qualisys, &["s00_Calib.qca.txt"]),
        import_fixture(CalibFormat::Pose2Sim, &["s00_Calib_qualisys.toml"]),
        import_fixture(CalibFormat::Panoptic, &["panoptic_calibration.json"]),
    ];
    for specs in imports {
        let text = serde_json::to_vec(&serde_json::json!({ "cameras": specs })).unwrap();
        let again = calib::import(CalibFormat::Json, &[("rig.json", &text)]).unwrap();
        assert_same_specs(&again, &specs);
        let list = serde_json::to_vec(&specs).unwrap();
        assert_same_specs(
            &calib::import(CalibFormat::Json, &[("rig.json", &list)]).unwrap(),
            &specs,
        );
    }
}

/// Equal up to serde_json's float parsing (last-digit exact only with its
/// `float_roundtrip` feature).
fn assert_same_specs(a: &[CameraSpec], b: &[CameraSpec]) {
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(b) {
        assert_eq!(
            (&x.name, x.width, x.height, &x.units),
            (&y.name, y.width, y.height, &y.units)
        );
        assert_eq!(x.distortion.model, y.distortion.model);
        let numbers = |s: &CameraSpec| -> Vec<f64> {
            let mut v: Vec<f64> = s.intrinsics.iter().flatten().copied().collect();
            v.extend(&s.distortion.coefficients);
            v.extend(s.rotation.iter().flatten().flatten());
            v.extend(s.rvec.iter().flatten());
            v.extend(s.translation);
            v
        };
        let (nx, ny) = (numbers(x), numbers(y));
        assert_eq!(nx.len(), ny.len());
        for (p, q) in nx.iter().zip(&ny) {
            assert!((p - q).abs() <= 1e-14 * p.abs().max(1.0), "{p} vs {q}");
        }
    }
}

/// A small deterministic fuzz: truncations and byte flips of every fixture, parsed in
/// every format, must give `Ok` or `Err`, never a panic.
#[test]
fn importers_survive_mangled_files() {
    let names = [
        "s00_Calib_qualisys.toml",
        "s00_Calib.qca.txt",
        "easymocap_intri.yml",
        "easymocap_extri.yml",
        "panoptic_calibration.json",
    ];
    let mut uniform = Uniform(42);
    for name in names {
        let original = fixture(name);
        let mut variants: Vec<Vec<u8>> = Vec::new();
        for cut in (0..original.len()).step_by(original.len() / 40 + 1) {
            variants.push(original[..cut].to_vec());
        }
        for _ in 0..60 {
            let mut mangled = original.clone();
            for _ in 0..1 + (uniform.next() * 4.0) as usize {
                let at = (uniform.next() * mangled.len() as f64) as usize;
                let replacements = [
                    b'[', b']', b'"', b'<', b'>', b':', b'\n', b'-', b'9', b'e', b'.', b'#', 0xff,
                    b' ',
                ];
                mangled[at] = replacements[(uniform.next() * replacements.len() as f64) as usize];
            }
            variants.push(mangled);
        }
        for variant in &variants {
            for format in CalibFormat::ALL {
                let _ = calib::import(format, &[(name, variant)]);
            }
            let _ = calib::import(
                CalibFormat::OpenCv,
                &[
                    (name, variant),
                    ("easymocap_extri.yml", &fixture("easymocap_extri.yml")),
                ],
            );
        }
    }
}
