//! The point-cloud contract with training: `tests/fixtures/pointcloud_golden.json`
//! (written by `training/` in float64, format in docs/pointcloud.md) must be
//! reproduced by `build_point_clouds`: the float32 points to one float32 rounding
//! of values that agree to the float64 reordering tolerance, the float64 centres
//! and scales to that tolerance, the mask exactly (`tests/tolerance`). A golden
//! value moved by 10× its tolerance must fail. The file is committed; its absence
//! is a failure.

mod tolerance;

use serde::Deserialize;
use upose3d::camera::{cameras_from_specs, CameraSpec};
use upose3d::triangulate::{build_point_clouds, PointClouds, FEATURE_COUNT};

const GOLDEN: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/fixtures/pointcloud_golden.json"
);
/// The points are float32 (the compiler's input): the Rust and NumPy float64
/// values (equal to `F64_REORDER_RTOL`) each round to float32, and a value at a
/// rounding boundary may round either way: one float32 ulp, `f32::EPSILON` relative.
const F32_STORAGE_RTOL: f64 = f32::EPSILON as f64;

/// How a golden value is compared: its relative and absolute tolerance.
#[derive(Clone, Copy)]
enum Kind {
    /// float64 in both (centre, scale).
    F64,
    /// float32 here, float64 in the golden (the points' features).
    F32,
    /// 0 or 1 (the mask): exact.
    Exact,
}

impl Kind {
    fn allowed(self, wanted: f64) -> f64 {
        let f64_tolerance = tolerance::f64_tolerance(wanted);
        match self {
            Kind::F64 => f64_tolerance,
            Kind::F32 => f64_tolerance + F32_STORAGE_RTOL * wanted.abs(),
            Kind::Exact => 0.0,
        }
    }
}

type Keypoints = Vec<Vec<Vec<Option<[f64; 2]>>>>;

#[derive(Deserialize)]
struct Golden {
    #[serde(default)]
    generated_by: Option<String>,
    cases: Vec<Case>,
}

#[derive(Deserialize, Clone)]
struct Case {
    name: String,
    cameras: Vec<CameraSpec>,
    #[serde(default)]
    joints: Vec<String>,
    keypoints: Keypoints,
    sigma: Keypoints,
    expected: Expected,
}

#[derive(Deserialize, Clone)]
struct Expected {
    points: Vec<Vec<Vec<Vec<Vec<f64>>>>>,
    mask: Vec<Vec<Vec<Vec<f64>>>>,
    centre: Vec<[f64; 2]>,
    scale: Vec<f64>,
}

fn read_golden() -> Golden {
    let text = std::fs::read_to_string(GOLDEN).unwrap_or_else(|e| panic!("{GOLDEN}: {e}"));
    serde_json::from_str(&text).expect("golden file parses")
}

fn clouds_of(case: &Case) -> PointClouds {
    let cameras = cameras_from_specs(&case.cameras)
        .unwrap_or_else(|e| panic!("case {}: cameras: {e}", case.name));
    build_point_clouds(&cameras, &case.keypoints, &case.sigma)
        .unwrap_or_else(|e| panic!("case {}: {e}", case.name))
}

#[test]
fn point_clouds_reproduce_the_golden_vectors() {
    let golden = read_golden();
    assert!(!golden.cases.is_empty(), "golden file has no cases");
    let mut worst = 0.0_f64;
    for case in &golden.cases {
        let clouds = clouds_of(case);
        if !case.joints.is_empty() {
            assert_eq!(
                clouds.points.shape()[2],
                case.joints.len(),
                "case {}: joints",
                case.name
            );
        }
        worst = worst.max(
            compare(&case.name, &clouds, &case.expected)
                .unwrap_or_else(|message| panic!("{message}")),
        );
    }
    eprintln!(
        "{} golden cases ({}) reproduced, worst difference {worst:.3} of its tolerance",
        golden.cases.len(),
        golden
            .generated_by
            .as_deref()
            .unwrap_or("unknown generator")
    );
}

#[test]
fn a_golden_value_moved_by_ten_tolerances_fails() {
    let golden = read_golden();
    let case = golden
        .cases
        .iter()
        .find(|c| !c.expected.points.is_empty())
        .expect("a case");
    let clouds = clouds_of(case);
    // The first valid point's x feature, its scale, and one mask entry.
    let mut moved_point = case.expected.clone();
    let (i, t, k, n) = (0..clouds.mask.shape()[0])
        .flat_map(|i| (0..clouds.mask.shape()[1]).map(move |t| (i, t)))
        .flat_map(|(i, t)| (0..clouds.mask.shape()[2]).map(move |k| (i, t, k)))
        .flat_map(|(i, t, k)| (0..clouds.mask.shape()[3]).map(move |n| (i, t, k, n)))
        .find(|&(i, t, k, n)| clouds.mask[[i, t, k, n]] > 0.5)
        .expect("a valid point");
    let x = &mut moved_point.points[i][t][k][n][0];
    *x += tolerance::POWER_FACTOR * Kind::F32.allowed(*x);
    let mut moved_scale = case.expected.clone();
    moved_scale.scale[0] += tolerance::POWER_FACTOR * Kind::F64.allowed(moved_scale.scale[0]);
    let mut flipped_mask = case.expected.clone();
    flipped_mask.mask[i][t][k][n] = 0.0;
    for (what, expected) in [
        ("point", moved_point),
        ("scale", moved_scale),
        ("mask", flipped_mask),
    ] {
        assert!(
            compare(&case.name, &clouds, &expected).is_err(),
            "a moved {what} passed"
        );
    }
}

/// Checks one case; returns the largest difference seen as a fraction of its
/// tolerance, or the first value that is off.
fn compare(name: &str, clouds: &PointClouds, expected: &Expected) -> Result<f64, String> {
    let shape = clouds.points.shape();
    let (views, frames, joints) = (shape[0], shape[1], shape[2]);
    assert_eq!(expected.points.len(), views, "case {name}: reference views");
    assert_eq!(expected.scale.len(), views, "case {name}: scale");
    assert_eq!(expected.centre.len(), views, "case {name}: centre");
    let mut worst = 0.0_f64;
    let mut check = |what: String, actual: f64, wanted: f64, kind: Kind| {
        let difference = (actual - wanted).abs();
        let allowed = kind.allowed(wanted);
        if !(difference <= allowed) {
            return Err(format!(
                "case {name}: {what}: got {actual}, expected {wanted} (allowed {allowed:e})"
            ));
        }
        if allowed > 0.0 {
            worst = worst.max(difference / allowed);
        }
        Ok(())
    };
    for i in 0..views {
        check(
            format!("scale[{i}]"),
            clouds.scale[i],
            expected.scale[i],
            Kind::F64,
        )?;
        for axis in 0..2 {
            check(
                format!("centre[{i}][{axis}]"),
                clouds.centre[i][axis],
                expected.centre[i][axis],
                Kind::F64,
            )?;
        }
        assert_eq!(expected.points[i].len(), frames, "case {name}: frames");
        for t in 0..frames {
            assert_eq!(expected.points[i][t].len(), joints, "case {name}: joints");
            for k in 0..joints {
                assert_eq!(
                    expected.points[i][t][k].len(),
                    views,
                    "case {name}: points per cloud"
                );
                for n in 0..views {
                    let wanted_mask = expected.mask[i][t][k][n];
                    check(
                        format!("mask[{i}][{t}][{k}][{n}]"),
                        f64::from(clouds.mask[[i, t, k, n]]),
                        wanted_mask,
                        Kind::Exact,
                    )?;
                    assert_eq!(
                        expected.points[i][t][k][n].len(),
                        FEATURE_COUNT,
                        "case {name}: features"
                    );
                    for f in 0..FEATURE_COUNT {
                        check(
                            format!("points[{i}][{t}][{k}][{n}][{f}]"),
                            f64::from(clouds.points[[i, t, k, n, f]]),
                            expected.points[i][t][k][n][f],
                            Kind::F32,
                        )?;
                    }
                }
            }
        }
    }
    Ok(worst)
}
