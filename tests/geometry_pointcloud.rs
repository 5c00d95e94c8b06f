//! The point-cloud contract with training: `tests/fixtures/pointcloud_golden.json`
//! (written by `training/`, format in docs/pointcloud.md) must be reproduced by
//! `build_point_clouds` to the file's tolerance (1e-5).
//! The file is committed; its absence is a failure.

use serde::Deserialize;
use upose3d::camera::{cameras_from_specs, CameraSpec};
use upose3d::triangulate::{build_point_clouds, PointClouds, FEATURE_COUNT};

const GOLDEN: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/fixtures/pointcloud_golden.json"
);
const DEFAULT_TOLERANCE: f64 = 1e-5;

type Keypoints = Vec<Vec<Vec<Option<[f64; 2]>>>>;

#[derive(Deserialize)]
struct Golden {
    #[serde(default)]
    generated_by: Option<String>,
    #[serde(default)]
    tolerance: Option<f64>,
    cases: Vec<Case>,
}

#[derive(Deserialize)]
struct Case {
    name: String,
    cameras: Vec<CameraSpec>,
    #[serde(default)]
    joints: Vec<String>,
    keypoints: Keypoints,
    sigma: Keypoints,
    expected: Expected,
}

#[derive(Deserialize)]
struct Expected {
    points: Vec<Vec<Vec<Vec<Vec<f64>>>>>,
    mask: Vec<Vec<Vec<Vec<f64>>>>,
    centre: Vec<[f64; 2]>,
    scale: Vec<f64>,
}

#[test]
fn point_clouds_reproduce_the_golden_vectors() {
    let text = std::fs::read_to_string(GOLDEN).unwrap_or_else(|e| panic!("{GOLDEN}: {e}"));
    let golden: Golden = serde_json::from_str(&text).expect("golden file parses");
    let tolerance = golden.tolerance.unwrap_or(DEFAULT_TOLERANCE);
    assert!(!golden.cases.is_empty(), "golden file has no cases");
    let mut worst = 0.0_f64;
    for case in &golden.cases {
        let cameras = cameras_from_specs(&case.cameras)
            .unwrap_or_else(|e| panic!("case {}: cameras: {e}", case.name));
        let clouds = build_point_clouds(&cameras, &case.keypoints, &case.sigma)
            .unwrap_or_else(|e| panic!("case {}: {e}", case.name));
        if !case.joints.is_empty() {
            assert_eq!(
                clouds.points.shape()[2],
                case.joints.len(),
                "case {}: joints",
                case.name
            );
        }
        worst = worst.max(compare(&case.name, &clouds, &case.expected, tolerance));
    }
    eprintln!(
        "{} golden cases ({}) reproduced, worst difference {worst:.3e} (tolerance {tolerance:e})",
        golden.cases.len(),
        golden
            .generated_by
            .as_deref()
            .unwrap_or("unknown generator")
    );
}

/// Checks one case; returns the largest difference seen.
fn compare(name: &str, clouds: &PointClouds, expected: &Expected, tolerance: f64) -> f64 {
    let shape = clouds.points.shape();
    let (views, frames, joints) = (shape[0], shape[1], shape[2]);
    assert_eq!(expected.points.len(), views, "case {name}: reference views");
    assert_eq!(expected.scale.len(), views, "case {name}: scale");
    assert_eq!(expected.centre.len(), views, "case {name}: centre");
    let mut worst = 0.0_f64;
    let mut check = |what: String, actual: f64, wanted: f64| {
        let difference = (actual - wanted).abs();
        worst = worst.max(difference);
        assert!(
            difference <= tolerance,
            "case {name}: {what}: got {actual}, expected {wanted}"
        );
    };
    for i in 0..views {
        check(format!("scale[{i}]"), clouds.scale[i], expected.scale[i]);
        for axis in 0..2 {
            check(
                format!("centre[{i}][{axis}]"),
                clouds.centre[i][axis],
                expected.centre[i][axis],
            );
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
                    );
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
                        );
                    }
                }
            }
        }
    }
    worst
}
