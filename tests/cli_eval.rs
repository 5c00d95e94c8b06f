//! `upose3d eval` end to end on a small exact set written here: noise-free
//! projections of a 17-joint pose into a ring of cameras, one gross outlier planted
//! and labelled; the report's errors, groups and scaling rows.

mod common;

use std::path::Path;
use std::process::Command;

use common::{coco_pose, fixture_models, repo_root, ring_cameras, views_of, COCO_17};
use serde_json::{json, Value};

const FRAMES: usize = 3;
const OUTLIER_BIT: u64 = 16;
/// The planted outlier: joint, view, pixels added.
const OUTLIER: (usize, usize, f64) = (9, 0, 250.0);

/// A `upose3d-synthetic-bench-v1` file of `samples` samples seen by `views` cameras.
fn write_set(path: &Path, samples: usize, views: usize, outlier: bool) {
    let cameras = ring_cameras(views);
    let samples: Vec<Value> = (0..samples)
        .map(|n| {
            let points = coco_pose(n);
            let mut frame_views = views_of(&cameras, &points);
            let mut labels = vec![vec![vec![0u64; COCO_17.len()]; views]; FRAMES];
            for v in &mut frame_views {
                v["sigma"] = json!(vec![[2.0, 2.0]; COCO_17.len()]);
            }
            if outlier {
                let (j, v, by) = OUTLIER;
                let u = frame_views[v]["keypoints"][j][0].as_f64().unwrap();
                frame_views[v]["keypoints"][j][0] = json!(u + by);
                for frame in &mut labels {
                    frame[v][j] = OUTLIER_BIT;
                }
            }
            json!({
                "id": n, "cameras": cameras,
                "frames": vec![json!({"views": frame_views}); FRAMES],
                "joints3d_mm": vec![points; FRAMES],
                "labels": labels,
            })
        })
        .collect();
    let set = json!({
        "format": "upose3d-synthetic-bench-v1", "units": "mm", "joints": COCO_17,
        "centre_frame": FRAMES / 2,
        "corruption_bits": {"NONE": 0, "OUTLIER": OUTLIER_BIT, "SWAPPED": 4},
        "generator": {"script": "tests/cli_eval.rs"},
        "samples": samples,
    });
    std::fs::write(path, serde_json::to_vec(&set).unwrap()).unwrap();
}

/// `upose3d eval` on `set` with the fixture models, no charts, output in `out`.
fn eval_command(set: &Path, out: &Path) -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_upose3d"));
    command
        .current_dir(repo_root())
        .args(["eval", "--no-charts", "--models"])
        .arg(fixture_models())
        .arg("--set")
        .arg(set)
        .arg("--out")
        .arg(out);
    command
}

fn method<'a>(set: &'a Value, name: &str) -> &'a Value {
    set["methods"]
        .as_array()
        .unwrap()
        .iter()
        .find(|m| m["method"] == name)
        .unwrap_or_else(|| panic!("no method {name}"))
}

#[test]
fn eval_scores_exact_input_and_catches_the_planted_outlier() {
    let dir = tempfile::tempdir().unwrap();
    let main = dir.path().join("main.json");
    write_set(&main, 4, 4, true);
    let scaling = dir.path().join("scaling");
    std::fs::create_dir(&scaling).unwrap();
    for views in [2, 3, 6] {
        write_set(
            &scaling.join(format!("scaling_v1_views{views}.json")),
            2,
            views,
            false,
        );
    }
    let out = dir.path().join("out");
    let output = eval_command(&main, &out)
        .args(["--methods", "dlt,ransac,exclusion,mle"])
        .args(["--scaling-methods", "dlt,exclusion"])
        .arg("--scaling-dir")
        .arg(&scaling)
        .args(["--aniposelib", "none.json", "--load", "none.json"])
        .output()
        .expect("run upose3d eval");
    let log = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "{log}");
    let report: Value =
        serde_json::from_slice(&std::fs::read(out.join("eval.json")).unwrap()).unwrap();
    let headline = std::fs::read_to_string(out.join("headline.md")).unwrap();
    assert!(headline.contains("| exclusion |"), "{headline}");

    let main = &report["main"];
    assert_eq!(main["samples"], 4);
    assert_eq!(main["views"], 4);
    // Every method answers all 68 joints; the robust ones reject the outlier view.
    for name in ["ransac", "exclusion", "mle"] {
        let m = method(main, name);
        assert_eq!(m["common_joints"], 68, "{name}");
        let max = m["mpjpe_mm"]["max"].as_f64().unwrap();
        assert!(
            max < 0.5,
            "{name}: worst error {max} mm: {}",
            m["per_corruption"]
        );
        assert_eq!(m["pck50"], 1.0, "{name}");
        assert_eq!(m["per_corruption"]["outlier"]["common_joints"], 4, "{name}");
    }
    let dlt = method(main, "dlt");
    let dlt_outlier = dlt["per_corruption"]["outlier"]["mpjpe_mm"]["mean"]
        .as_f64()
        .unwrap();
    let dlt_clean = dlt["per_corruption"]["noise_only"]["mpjpe_mm"]["max"]
        .as_f64()
        .unwrap();
    assert!(
        dlt_outlier > 20.0,
        "dlt on the outlier joint: {dlt_outlier} mm"
    );
    assert!(dlt_clean < 0.5, "dlt on clean joints: {dlt_clean} mm");
    assert_eq!(dlt["per_corruption"]["noise_only"]["common_joints"], 64);

    let views: Vec<u64> = report["scaling"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["views"].as_u64().unwrap())
        .collect();
    assert_eq!(views, vec![2, 3, 6]);
    for s in report["scaling"].as_array().unwrap() {
        let m = method(s, "exclusion");
        assert!(m["mpjpe_mm"]["max"].as_f64().unwrap() < 0.5);
        assert!(m["ms_per_frame"]["n"].as_u64().unwrap() == 2);
    }
}

#[test]
fn eval_rejects_a_file_that_is_not_a_benchmark_set() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.json");
    std::fs::write(&bad, br#"{"format": "something-else", "units": "mm", "joints": [], "centre_frame": 0, "corruption_bits": {}, "samples": []}"#).unwrap();
    let output = eval_command(&bad, &dir.path().join("out"))
        .args(["--methods", "dlt", "--scaling-dir", "none"])
        .output()
        .expect("run upose3d eval");
    let log = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success());
    assert!(log.contains("upose3d-synthetic-bench-v1"), "{log}");
}
