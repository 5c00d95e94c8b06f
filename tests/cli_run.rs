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
    upose3d_run_with(
        "tests/fixtures/calib/s00_Calib_qualisys.toml",
        "pose2sim",
        input,
        out,
        &[],
    )
}

/// `upose3d run` with the calibration file `calibration` (relative to the
/// repository) and `extra` arguments.
fn upose3d_run_with(
    calibration: &str,
    format: &str,
    input: &Path,
    out: &Path,
    extra: &[&str],
) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_upose3d"))
        .current_dir(repo_root())
        .args([
            "run",
            "--name",
            "take",
            "--intra-threads",
            "1",
            "--format",
            format,
        ])
        .arg("--input")
        .arg(input)
        .arg("--calibration")
        .arg(repo_root().join(calibration))
        .arg("--out")
        .arg(out)
        .arg("--models")
        .arg(repo_root().join("models"))
        .args(extra)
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

/// `upose3d run` (mle) on `input` with the multi-person take's calibration.
fn upose3d_run_demo(input: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec!["--method", "mle", "--formats", "json,trc,bvh"];
    args.extend_from_slice(extra);
    upose3d_run_with(
        "tests/fixtures/calib/demo_Calib.qca.txt",
        "qualisys",
        input,
        out,
        &args,
    )
}

/// `cam0N/` folders with frames 30 and 31 of the multi-person take.
fn multiperson_folder(root: &Path) {
    for c in 1..=4 {
        let dir = root.join(format!("cam0{c}"));
        std::fs::create_dir_all(&dir).expect("mkdir");
        for (i, f) in [30, 31].iter().enumerate() {
            let frame = repo_root().join(format!(
                "tests/fixtures/multiperson/pose2sim/cam0{c}_f{f:03}.jpg"
            ));
            std::fs::copy(&frame, dir.join(format!("{i:03}.jpg"))).expect("copy");
        }
    }
}

#[test]
fn several_people_get_one_trc_each_and_all_of_them_in_the_json() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (input, out) = (dir.path().join("take"), dir.path().join("out"));
    multiperson_folder(&input);
    let output = upose3d_run_demo(
        &input,
        &out,
        &["--max-persons", "4", "--offsets", "cam01=0,cam03=0"],
    );
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "{stderr}");
    assert!(stderr.contains("frame offsets (manual)"), "{stderr}");
    let json: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("take.json")).expect("json"))
            .expect("valid json");
    let tracks = json["tracks"].as_array().expect("tracks");
    assert_eq!(tracks.len(), 2, "two participants: {tracks:?}");
    assert_eq!(json["sync"]["mode"], "manual");
    for frame in json["frames"].as_array().expect("frames") {
        assert_eq!(
            frame["persons"].as_array().map(Vec::len),
            Some(2),
            "{frame}"
        );
    }
    for track in tracks {
        let id = track["id"].as_u64().expect("id");
        let trc = std::fs::read_to_string(out.join(format!("take.person{id}.trc"))).expect("trc");
        let lines: Vec<&str> = trc.lines().collect();
        assert!(lines[2].contains("\t2\t33\tmm\t"), "{}", lines[2]);
        assert_eq!(lines.len(), 6 + 2, "header, blank line, one row per frame");
    }
    assert!(!out.join("take.bvh").exists());
    assert!(
        stderr.contains("take.bvh: written for one-person takes only"),
        "{stderr}"
    );
}

#[test]
fn offsets_name_a_camera_of_the_calibration_and_persons_stay_within_the_limit() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (input, out) = (dir.path().join("take"), dir.path().join("out"));
    multiperson_folder(&input);
    let output = upose3d_run_demo(&input, &out, &["--offsets", "cam09=2"]);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("no camera `cam09`") && stderr.contains("cam01"),
        "{stderr}"
    );
    let output = upose3d_run_demo(&input, &out, &["--max-persons", "17"]);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("--max-persons must be 1 to 16"), "{stderr}");
    let output = upose3d_run_demo(&input, &out, &["--sync", "auto", "--offsets", "cam01=1"]);
    assert!(
        !output.status.success(),
        "--sync auto and --offsets exclude each other"
    );
}
