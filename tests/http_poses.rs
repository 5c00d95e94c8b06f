//! `/v1/poses` through the real server with the shipped models: four real frames
//! of the Pose2Sim S00 rig (tests/fixtures/blazepose, BSD-3-Clause) as JSON with
//! base64 images and as multipart; the 3D answer, the per-view 2D, the stage
//! timings; views that cannot be used left out with a warning; limits and errors.

mod common;

use base64::Engine;
use common::{repo_root, Server, ServerOptions};
use serde_json::{json, Value};

const RIG: &str = "s00";

fn shipped_server() -> Server {
    Server::start_with(ServerOptions {
        models: Some(repo_root().join("models")),
        ..Default::default()
    })
}

fn frame_bytes(camera: usize) -> Vec<u8> {
    let path = repo_root().join(format!("tests/fixtures/blazepose/cam0{camera}_f050.jpg"));
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn base64(bytes: &[u8]) -> String {
    base64::engine::general_purpose::STANDARD.encode(bytes)
}

async fn register_rig(server: &Server) {
    common::register_s00_rig(server, RIG).await;
}

fn json_view(camera: usize, bytes: &[u8]) -> Value {
    json!({"camera": format!("cam_0{camera}"), "image": base64(bytes)})
}

async fn post(server: &Server, body: &Value) -> (u16, Value) {
    common::post_json(server, "/v1/poses", body).await
}

fn point(body: &Value, joint: &str) -> Option<[f64; 3]> {
    let index = body["joints"].as_array()?.iter().position(|j| j == joint)?;
    let p = body["frames"][0]["keypoints3d"][index].as_array()?;
    Some([p[0].as_f64()?, p[1].as_f64()?, p[2].as_f64()?])
}

fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).powi(2))
        .sum::<f64>()
        .sqrt()
}

fn warnings(body: &Value) -> Vec<String> {
    body["warnings"]
        .as_array()
        .map(|w| {
            w.iter()
                .filter_map(|s| s.as_str().map(String::from))
                .collect()
        })
        .unwrap_or_default()
}

#[tokio::test]
async fn four_real_views_give_a_plausible_skeleton_as_json_and_as_multipart() {
    let server = shipped_server();
    server.wait_ready().await;
    register_rig(&server).await;
    let images: Vec<Vec<u8>> = (1..=4).map(frame_bytes).collect();
    let body = json!({
        "rig": RIG,
        "frames": [{"views": (1..=4).map(|c| json_view(c, &images[c - 1])).collect::<Vec<_>>()}],
        "options": {"return_2d": true}
    });
    let (status, out) = post(&server, &body).await;
    assert_eq!(status, 200, "{out}");
    assert_eq!(out["method"], "upose3d");
    assert_eq!(out["joints"].as_array().expect("joints").len(), 33);
    let answered = out["frames"][0]["keypoints3d"]
        .as_array()
        .expect("keypoints3d")
        .iter()
        .filter(|p| p.is_array())
        .count();
    assert!(answered >= 25, "{answered} of 33 joints answered: {out}");
    // The rig is in metres: hips 15–45 cm apart, thighs 30–60 cm.
    let hips = distance(
        point(&out, "left_hip").expect("left hip"),
        point(&out, "right_hip").expect("right hip"),
    );
    assert!((0.15..0.45).contains(&hips), "hip width {hips} m");
    let thigh = distance(
        point(&out, "left_hip").expect("hip"),
        point(&out, "left_knee").expect("knee"),
    );
    assert!((0.3..0.6).contains(&thigh), "thigh {thigh} m");
    for stage in ["decode", "estimator2d", "compiler", "mle", "total"] {
        assert!(
            out["timing_ms"][stage].as_f64().is_some(),
            "timing {stage}: {out}"
        );
    }
    // BlazePose labels the body mirrored in cam_02 on this frame; the other three
    // views outvote it and the labels are swapped back.
    assert!(
        warnings(&out)
            .iter()
            .any(|w| w.contains("cam_02") && w.contains("mirrored")),
        "{:?}",
        warnings(&out)
    );
    // cam_01 and cam_02 are 1080 px wide where the calibration says 1088.
    assert!(
        warnings(&out)
            .iter()
            .any(|w| w.contains("cam_01") && w.contains("within 1 %")),
        "{:?}",
        warnings(&out)
    );
    let views_2d = out["views_2d"][0].as_array().expect("views_2d");
    assert_eq!(views_2d.len(), 4);
    for view in views_2d {
        assert_eq!(view["keypoints"].as_array().expect("keypoints").len(), 33);
        assert!(
            view["sigma"][0][0].as_f64().is_some_and(|s| s > 0.0),
            "{view}"
        );
        assert!(view["compiler_keypoints"].is_array(), "{view}");
        assert_eq!(view["crop"], "detector");
    }

    let metrics = reqwest::get(server.url("/metrics"))
        .await
        .expect("metrics")
        .text()
        .await
        .expect("text");
    let landmark_runs = metrics
        .lines()
        .find(|l| {
            l.starts_with("upose3d_model_inferences_total{model=\"blazepose-landmark-full\"}")
        })
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse::<u64>().ok())
        .expect("landmark inference counter");
    assert!(
        landmark_runs >= 1,
        "this request's landmark inference is counted: {landmark_runs}"
    );

    // The same request as multipart: metadata plus one binary part per view.
    let metadata = json!({
        "rig": RIG,
        "frames": [{"views": (1..=4).map(|c| json!({"camera": format!("cam_0{c}")})).collect::<Vec<_>>()}]
    });
    let mut form = reqwest::multipart::Form::new().text("metadata", metadata.to_string());
    for c in 1..=4 {
        form = form.part(
            format!("0:cam_0{c}"),
            reqwest::multipart::Part::bytes(images[c - 1].clone())
                .mime_str("image/jpeg")
                .expect("mime"),
        );
    }
    let response = reqwest::Client::new()
        .post(server.url("/v1/poses"))
        .multipart(form)
        .send()
        .await
        .expect("multipart POST");
    let status = response.status();
    let multipart: Value = response.json().await.expect("json");
    assert_eq!(status, 200, "{multipart}");
    assert_eq!(
        multipart["frames"][0]["keypoints3d"], out["frames"][0]["keypoints3d"],
        "JSON and multipart give the same 3D"
    );
}

#[tokio::test]
async fn unusable_views_are_left_out_with_a_warning_and_errors_name_the_field() {
    let server = shipped_server();
    server.wait_ready().await;
    register_rig(&server).await;
    let images: Vec<Vec<u8>> = (1..=4).map(frame_bytes).collect();

    // cam_03 does not decode, cam_04 has the wrong size: both left out, never a 500.
    let mut small = Vec::new();
    image::RgbImage::new(64, 64)
        .write_to(
            &mut std::io::Cursor::new(&mut small),
            image::ImageFormat::Png,
        )
        .expect("png");
    let body = json!({
        "rig": RIG,
        "frames": [{"views": [
            json_view(1, &images[0]),
            json_view(2, &images[1]),
            json_view(3, b"this is not an image"),
            json_view(4, &small),
        ]}]
    });
    let (status, out) = post(&server, &body).await;
    assert_eq!(status, 200, "{out}");
    let w = warnings(&out);
    assert!(
        w.iter()
            .any(|w| w.contains("cam_03") && w.contains("does not decode")),
        "{w:?}"
    );
    assert!(
        w.iter()
            .any(|w| w.contains("cam_04") && w.contains("more than 1 %")),
        "{w:?}"
    );
    for used in out["frames"][0]["views_used"]
        .as_array()
        .expect("views_used")
    {
        let used: Vec<&str> = used
            .as_array()
            .expect("list")
            .iter()
            .filter_map(Value::as_str)
            .collect();
        assert!(
            !used.contains(&"cam_03") && !used.contains(&"cam_04"),
            "{used:?}"
        );
    }
    assert!(
        point(&out, "left_shoulder").is_some(),
        "two good views still triangulate"
    );

    // One view: 2D only, null 3D with a reason.
    let body = json!({
        "rig": RIG,
        "frames": [{"views": [json_view(2, &images[1])]}],
        "options": {"return_2d": true, "method": "dlt"}
    });
    let (status, out) = post(&server, &body).await;
    assert_eq!(status, 200, "{out}");
    assert!(out["frames"][0]["keypoints3d"]
        .as_array()
        .expect("3d")
        .iter()
        .all(Value::is_null));
    assert!(out["views_2d"][0][0]["keypoints"][0].is_array(), "{out}");
    assert!(
        warnings(&out).iter().any(|w| w.contains("fewer than 2")),
        "{out}"
    );

    // Limits and semantic errors.
    let many: Vec<Value> = (0..300)
        .map(|_| json!({"views": [{"camera": "cam_01", "image": "AA=="}]}))
        .collect();
    let (status, out) = post(&server, &json!({"rig": RIG, "frames": many})).await;
    assert_eq!(status, 413, "{out}");
    let cases = [
        (
            json!({"rig": RIG, "joints": ["tail"], "frames": [{"views": [json_view(1, &images[0])]}]}),
            "joints[0]",
        ),
        (
            json!({"rig": RIG, "frames": [{"views": [{"camera": "cam_09", "image": base64(&images[0])}]}]}),
            "frames[0].views[0].camera",
        ),
        (
            json!({"rig": RIG, "frames": [{"views": [{"camera": "cam_01"}]}]}),
            "frames[0].views[0].image",
        ),
        (
            json!({"rig": RIG, "frames": [{"views": [{"camera": "cam_01", "image": "@@@"}]}]}),
            "frames[0].views[0].image",
        ),
        (
            json!({"rig": RIG, "frames": [{"views": [json_view(1, &images[0])]}], "options": {"window": 3}}),
            "options.window",
        ),
        (
            json!({"rig": RIG, "frames": [{"views": [json_view(1, &images[0])]}], "options": {"estimator": "nope"}}),
            "options.estimator",
        ),
    ];
    for (body, field) in cases {
        let (status, out) = post(&server, &body).await;
        assert_eq!(status, 422, "{field}: {out}");
        assert_eq!(out["error"]["field"], field, "{out}");
    }
}
