//! `upose3d run` end to end on image sequences: one folder per camera of the S00
//! fixture frames (tests/fixtures/blazepose, BSD-3-Clause) plus the S00
//! calibration → `<name>.json` and an OpenSim TRC file; a camera without
//! matching input stops with a message that names it.

mod common;

use std::path::Path;
use std::process::Command;

use common::repo_root;
use serde_json::Value;

fn upose3d_run(input: &Path, out: &Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_upose3d"))
        .current_dir(repo_root())
        .args([
            "run",
            "--name",
            "take",
            "--intra-threads",
            "1",
            "--format",
            "pose2sim",
        ])
        .arg("--input")
        .arg(input)
        .arg("--calibration")
        .arg(repo_root().join("tests/fixtures/calib/s00_Calib_qualisys.toml"))
        .arg("--out")
        .arg(out)
        .arg("--models")
        .arg(repo_root().join("models"))
        .output()
        .expect("run upose3d")
}

/// `cam0N/` folders (the calibration says `cam_0N`) with frames 50 and 51 of cam01
/// standing in for two consecutive frames of every camera.
fn take_folder(root: &Path, cameras: usize) {
    for c in 1..=cameras {
        let dir = root.join(format!("cam0{c}"));
        std::fs::create_dir_all(&dir).expect("mkdir");
        let frame = repo_root().join(format!("tests/fixtures/blazepose/cam0{c}_f050.jpg"));
        std::fs::copy(&frame, dir.join("000.jpg")).expect("copy");
        std::fs::copy(&frame, dir.join("001.jpg")).expect("copy");
    }
}

#[test]
fn a_take_of_image_folders_gives_json_and_trc() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (input, out) = (dir.path().join("take"), dir.path().join("out"));
    take_folder(&input, 4);
    let output = upose3d_run(&input, &out);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "{stderr}");
    assert!(
        stderr.contains("cam_01 ←"),
        "the camera matching is shown: {stderr}"
    );
    let json: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("take.json")).expect("json"))
            .expect("valid json");
    assert_eq!(json["frames"].as_array().expect("frames").len(), 2);
    assert_eq!(json["joints"].as_array().expect("joints").len(), 33);
    assert_eq!(json["units"], "m");
    let hip = json["joints"]
        .as_array()
        .expect("joints")
        .iter()
        .position(|j| j == "left_hip")
        .expect("left_hip");
    assert!(
        json["frames"][1]["keypoints3d"][hip].is_array(),
        "3D for the hip"
    );
    let trc = std::fs::read_to_string(out.join("take.trc")).expect("trc");
    let lines: Vec<&str> = trc.lines().collect();
    assert_eq!(lines[0], "PathFileType\t4\t(X/Y/Z)\ttake.trc");
    assert!(lines[2].contains("\t2\t33\tm\t"), "{}", lines[2]);
    assert!(lines[3].starts_with("Frame#\tTime\tnose"));
    assert_eq!(lines.len(), 6 + 2, "header, blank line, one row per frame");
}

#[test]
fn a_camera_without_input_is_named() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (input, out) = (dir.path().join("take"), dir.path().join("out"));
    take_folder(&input, 3);
    let output = upose3d_run(&input, &out);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("cam_04") && stderr.contains("no video or image folder"),
        "{stderr}"
    );
}
