//! `/v1/triangulate` and `/v1/rigs` through the real server: exact recovery on a
//! synthetic rig, the error model (400, 413, 422 with field paths, 429), and a
//! request in flight surviving SIGTERM.

mod common;

use std::time::Duration;

use common::{ring_cameras, views_of, Server, ServerOptions};
use serde_json::{json, Value};

const POINTS_MM: [[f64; 3]; 3] = [
    [0.0, 0.0, 0.0],
    [150.0, -300.0, 80.0],
    [-200.0, 400.0, -120.0],
];

fn request(method: &str) -> Value {
    let cameras = ring_cameras(3);
    let views = views_of(&cameras, &POINTS_MM);
    json!({"cameras": cameras, "joints": ["pelvis", "left_wrist", "head"],
           "frames": [{"views": views}], "options": {"method": method}})
}

async fn post(server: &Server, body: &Value) -> (u16, Value) {
    let r = reqwest::Client::new()
        .post(server.url("/v1/triangulate"))
        .json(body)
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

fn assert_points_recovered(body: &Value) {
    assert_points_within(body, 1e-6);
}

fn assert_points_within(body: &Value, tolerance_mm: f64) {
    for (k, expected) in POINTS_MM.iter().enumerate() {
        let got = &body["frames"][0]["keypoints3d"][k];
        for axis in 0..3 {
            let error = (got[axis].as_f64().unwrap() - expected[axis]).abs();
            assert!(
                error < tolerance_mm,
                "joint {k} axis {axis}: {got} vs {expected:?}"
            );
        }
        assert_eq!(
            body["frames"][0]["views_used"][k].as_array().unwrap().len(),
            3
        );
    }
}

#[tokio::test]
async fn dlt_and_ransac_recover_exact_points_through_distortion() {
    let server = Server::start();
    for method in ["dlt", "ransac"] {
        let (status, body) = post(&server, &request(method)).await;
        assert_eq!(status, 200, "{body}");
        assert_eq!(body["method"], method);
        assert_eq!(body["units"], "mm");
        assert_points_recovered(&body);
        assert!(body["timing_ms"]["total"].as_f64().unwrap() >= 0.0);
    }
}

#[tokio::test]
async fn mle_recovers_exact_points_with_a_covariance_and_discounts_an_outlier_view() {
    let server = Server::start();
    let (status, body) = post(&server, &request("mle")).await;
    assert_eq!(status, 200, "{body}");
    assert_points_within(&body, 1e-3);
    for k in 0..3 {
        let c = body["frames"][0]["covariance"][k]
            .as_array()
            .expect("a covariance");
        assert_eq!(c.len(), 6);
        assert!(
            c[0].as_f64().unwrap() > 0.0
                && c[3].as_f64().unwrap() > 0.0
                && c[5].as_f64().unwrap() > 0.0
        );
    }
    let mut cameras = ring_cameras(4);
    cameras.truncate(4);
    let mut views = views_of(&cameras, &POINTS_MM);
    views[2]["keypoints"][1] = json!([
        views[2]["keypoints"][1][0].as_f64().unwrap() + 80.0,
        views[2]["keypoints"][1][1].as_f64().unwrap() - 60.0
    ]);
    for view in views.iter_mut() {
        view["sigma"] = json!([[2.0, 2.0], [2.0, 2.0], [2.0, 2.0]]);
    }
    let body = json!({"cameras": cameras, "joints": ["pelvis", "left_wrist", "head"],
                      "frames": [{"views": views}], "options": {"method": "mle"}});
    let (status, out) = post(&server, &body).await;
    assert_eq!(status, 200, "{out}");
    assert_eq!(
        out["frames"][0]["views_discounted"][1],
        json!(["cam02"]),
        "{out}"
    );
    let wrist = &out["frames"][0]["keypoints3d"][1];
    let error: f64 = (0..3)
        .map(|a| (wrist[a].as_f64().unwrap() - POINTS_MM[1][a]).powi(2))
        .sum::<f64>()
        .sqrt();
    assert!(
        error < 5.0,
        "the outlier view must not drag the wrist: {error} mm"
    );
}

#[tokio::test]
async fn trajectories_recover_exact_points_and_long_clips_are_refused() {
    let server = Server::start();
    let mut body = request("mle");
    body["options"]["acceleration_sd"] = json!(3.0);
    let frame = body["frames"][0].clone();
    body["frames"] = json!(vec![frame.clone(); 5]);
    let (status, out) = post(&server, &body).await;
    assert_eq!(status, 200, "{out}");
    assert_points_within(&json!({"frames": [out["frames"][2].clone()]}), 1e-3);
    body["frames"] = json!(vec![frame; 65]);
    let (status, out) = post(&server, &body).await;
    assert_eq!(status, 422, "{out}");
    assert_eq!(out["error"]["field"], "options.acceleration_sd");
}

#[tokio::test]
async fn the_prior_comes_from_the_clip_or_per_second_with_a_frame_rate() {
    let server = Server::start();
    let mut body = request("mle");
    let frame = body["frames"][0].clone();
    body["frames"] = json!(vec![frame; 8]);
    body["options"]["acceleration_sd"] = json!("auto");
    let (status, out) = post(&server, &body).await;
    assert_eq!(status, 200, "{out}");
    assert_points_within(&json!({"frames": [out["frames"][3].clone()]}), 1e-3);
    let prior = &out["temporal_prior"];
    assert!(prior["noise_scale"].as_f64().unwrap() > 0.0, "{out}");
    assert_eq!(
        prior["acceleration_sd"].as_array().unwrap().len(),
        3,
        "{out}"
    );

    body["options"] =
        json!({"method": "mle", "acceleration_sd_per_s2": 2700.0, "frame_rate": 30.0});
    let (status, out) = post(&server, &body).await;
    assert_eq!(status, 200, "{out}");
    assert!(
        out.get("temporal_prior").is_none(),
        "a fixed prior is not reported: {out}"
    );
    assert_points_within(&json!({"frames": [out["frames"][3].clone()]}), 1e-3);

    for (options, field) in [
        (
            json!({"method": "mle", "acceleration_sd_per_s2": 2700.0}),
            "options.frame_rate",
        ),
        (
            json!({"method": "mle", "acceleration_sd": 3.0, "acceleration_sd_per_s2": 2700.0}),
            "options.acceleration_sd_per_s2",
        ),
        (
            json!({"method": "mle", "acceleration_sd": -1.0}),
            "options.acceleration_sd",
        ),
        (
            json!({"method": "dlt", "acceleration_sd": "auto"}),
            "options.acceleration_sd",
        ),
        (
            json!({"method": "mle", "acceleration_sd_per_s2": 10.0, "frame_rate": 0.0}),
            "options.frame_rate",
        ),
    ] {
        body["options"] = options;
        let (status, out) = post(&server, &body).await;
        assert_eq!(status, 422, "{field}: {out}");
        assert_eq!(out["error"]["field"], field, "{out}");
    }
    body["options"] = json!({"method": "mle", "acceleration_sd": "fast"});
    let (status, out) = post(&server, &body).await;
    assert!(status == 400 || status == 422, "{status}: {out}");
    assert!(
        out["error"]["message"].as_str().unwrap().contains("auto"),
        "{out}"
    );
}

/// An `mle` request whose answer carries the image branch's own covariance
/// (`placement_sd` 0: no shared-error term added).
fn own_covariance_request() -> Value {
    let mut body = request("mle");
    body["options"]["placement_sd"] = json!(0.0);
    body
}

#[tokio::test]
async fn sigma_scale_scales_the_covariance_and_auto_reports_its_factors() {
    let server = Server::start();
    let mut body = own_covariance_request();
    let (status, plain) = post(&server, &body).await;
    assert_eq!(status, 200, "{plain}");
    assert!(plain.get("sigma_scale").is_none(), "{plain}");
    body["options"]["sigma_scale"] = json!(2.0);
    let (status, doubled) = post(&server, &body).await;
    assert_eq!(status, 200, "{doubled}");
    assert_points_within(&doubled, 1e-3);
    // Exact observations: the covariance goes as sigma², 4 times larger.
    for (a, b) in plain["frames"][0]["covariance"][0]
        .as_array()
        .unwrap()
        .iter()
        .zip(doubled["frames"][0]["covariance"][0].as_array().unwrap())
    {
        let (a, b) = (a.as_f64().unwrap(), b.as_f64().unwrap());
        assert!(
            (b - 4.0 * a).abs() <= 1e-6 * a.abs().max(1e-12),
            "{a} -> {b}"
        );
    }
    body["options"]["sigma_scale"] = json!("auto");
    let (status, auto) = post(&server, &body).await;
    assert_eq!(status, 200, "{auto}");
    assert_eq!(auto["sigma_scale"].as_array().unwrap().len(), 3, "{auto}");
    assert_points_within(&auto, 1e-3);
    body["options"] = json!({"method": "dlt", "sigma_scale": 2.0});
    let (status, out) = post(&server, &body).await;
    assert_eq!(status, 422, "{out}");
    assert_eq!(out["error"]["field"], "options.sigma_scale", "{out}");
}

/// The upper-triangle covariance of joint `k` of frame 0.
fn covariance_of(body: &Value, k: usize) -> Vec<f64> {
    body["frames"][0]["covariance"][k]
        .as_array()
        .unwrap_or_else(|| panic!("joint {k} has a covariance: {body}"))
        .iter()
        .map(|c| c.as_f64().unwrap())
        .collect()
}

#[tokio::test]
async fn placement_sd_adds_a_shared_error_to_the_covariance_by_default_only_without_noise() {
    let server = Server::start();
    let mut body = own_covariance_request();
    let (status, own) = post(&server, &body).await;
    assert_eq!(status, 200, "{own}");
    assert!(own.get("placement_sd").is_none(), "{own}");
    // No sigma, no scores: the default 30 mm, added to the diagonal only.
    body["options"] = json!({"method": "mle"});
    let (status, unstated) = post(&server, &body).await;
    assert_eq!(status, 200, "{unstated}");
    assert_eq!(unstated["placement_sd"], json!(30.0), "{unstated}");
    assert_eq!(
        unstated["frames"][0]["keypoints3d"],
        own["frames"][0]["keypoints3d"]
    );
    for k in 0..3 {
        let (a, b) = (covariance_of(&own, k), covariance_of(&unstated, k));
        for (i, (a, b)) in a.iter().zip(&b).enumerate() {
            let added = if [0, 3, 5].contains(&i) {
                30.0 * 30.0
            } else {
                0.0
            };
            assert!(
                (b - a - added).abs() <= 1e-9 * b.abs().max(1.0),
                "joint {k}[{i}]: {a} -> {b}"
            );
        }
    }
    // Scores describe the noise: nothing is added unless asked.
    for view in body["frames"][0]["views"].as_array_mut().unwrap() {
        view["scores"] = json!([0.9, 0.9, 0.9]);
    }
    let (status, scored) = post(&server, &body).await;
    assert_eq!(status, 200, "{scored}");
    assert!(scored.get("placement_sd").is_none(), "{scored}");
    body["options"]["placement_sd"] = json!(20.0);
    let (status, asked) = post(&server, &body).await;
    assert_eq!(status, 200, "{asked}");
    assert_eq!(asked["placement_sd"], json!(20.0));
    let (a, b) = (covariance_of(&scored, 0), covariance_of(&asked, 0));
    assert!((b[0] - a[0] - 400.0).abs() <= 1e-9 * b[0], "{a:?} -> {b:?}");
    // A rig in metres gets the default in metres.
    let mut metres = request("mle");
    for camera in metres["cameras"].as_array_mut().unwrap() {
        camera["units"] = json!("m");
        let t = camera["t"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() / 1000.0)
            .collect::<Vec<_>>();
        camera["t"] = json!(t);
    }
    let (status, out) = post(&server, &metres).await;
    assert_eq!(status, 200, "{out}");
    assert!(
        (out["placement_sd"].as_f64().unwrap() - 0.030).abs() < 1e-12,
        "{out}"
    );
    for (options, why) in [
        (
            json!({"method": "dlt", "placement_sd": 10.0}),
            "no covariance",
        ),
        (json!({"method": "mle", "placement_sd": -1.0}), "negative"),
    ] {
        body["options"] = options;
        let (status, out) = post(&server, &body).await;
        assert_eq!(status, 422, "{why}: {out}");
        assert_eq!(out["error"]["field"], "options.placement_sd", "{out}");
    }
}

#[tokio::test]
async fn a_joint_seen_by_one_view_is_null() {
    let server = Server::start();
    let mut body = request("dlt");
    for v in 1..3 {
        body["frames"][0]["views"][v]["keypoints"][1] = Value::Null;
    }
    let (status, out) = post(&server, &body).await;
    assert_eq!(status, 200, "{out}");
    assert!(out["frames"][0]["keypoints3d"][1].is_null());
    assert!(out["frames"][0]["keypoints3d"][0].is_array());
}

#[tokio::test]
async fn malformed_json_is_400_with_a_json_error() {
    let server = Server::start();
    let r = reqwest::Client::new()
        .post(server.url("/v1/triangulate"))
        .header("content-type", "application/json")
        .body(r#"{"cameras": [ {"name": "#)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 400);
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["error"]["code"], "malformed_json");
}

#[tokio::test]
async fn semantic_errors_are_422_naming_the_field() {
    let server = Server::start();
    let cases: Vec<(Box<dyn Fn(&mut Value)>, &str)> = vec![
        (
            Box::new(|b| b["frames"][0]["views"][1]["camera"] = json!("cam99")),
            "frames[0].views[1].camera",
        ),
        (
            Box::new(|b| b["frames"][0]["views"][2]["camera"] = json!("cam00")),
            "frames[0].views[2].camera",
        ),
        (
            Box::new(|b| b["frames"][0]["views"][0]["keypoints"] = json!([[1.0, 2.0]])),
            "frames[0].views[0].keypoints",
        ),
        (
            Box::new(|b| {
                b["frames"][0]["views"][0]["sigma"] = json!([[1.0, 1.0], [0.0, 1.0], null])
            }),
            "frames[0].views[0].sigma[1]",
        ),
        (
            Box::new(|b| b["frames"][0]["views"][0]["scores"] = json!([1.5, null, null])),
            "frames[0].views[0].scores[0]",
        ),
        (
            Box::new(|b| {
                let c = b["cameras"][0].clone();
                b["cameras"] = json!([c]);
            }),
            "cameras",
        ),
        (
            Box::new(|b| b["cameras"][1]["name"] = json!("cam00")),
            "cameras[1].name",
        ),
        (
            Box::new(|b| b["cameras"][2]["K"][1][1] = json!(-5.0)),
            "cameras[2].K",
        ),
        (
            Box::new(|b| b["joints"] = json!(["a", "a", "b"])),
            "joints[1]",
        ),
        (Box::new(|b| b["frames"] = json!([])), "frames"),
        (
            Box::new(|b| {
                let v = b["frames"][0]["views"][0].clone();
                b["frames"][0]["views"] = json!([v]);
            }),
            "frames[0].views",
        ),
        (
            Box::new(|b| {
                b.as_object_mut().unwrap().remove("cameras");
                b["rig"] = json!("nope");
            }),
            "rig",
        ),
    ];
    for (mutate, field) in cases {
        let mut body = request("dlt");
        mutate(&mut body);
        let (status, out) = post(&server, &body).await;
        assert_eq!(status, 422, "{field}: {out}");
        assert_eq!(out["error"]["code"], "invalid_request", "{field}: {out}");
        assert!(
            out["error"]["field"].as_str().unwrap().starts_with(field),
            "{field}: {out}"
        );
    }
    // Non-finite numbers cannot be written in JSON; out-of-range ones are refused.
    let text = serde_json::to_string(&request("dlt"))
        .unwrap()
        .replacen("4000.0", "1e999", 1);
    let r = reqwest::Client::new()
        .post(server.url("/v1/triangulate"))
        .header("content-type", "application/json")
        .body(text)
        .send()
        .await
        .unwrap();
    assert!(r.status() == 400 || r.status() == 422, "{}", r.status());
}

#[tokio::test]
async fn a_body_over_the_limit_is_413() {
    let limit = 1024;
    let server =
        Server::start_with(ServerOptions::default().arg("--max-body-bytes", &limit.to_string()));
    let request = request("dlt");
    assert!(serde_json::to_vec(&request).unwrap().len() > limit);
    let (status, body) = post(&server, &request).await;
    assert_eq!(status, 413, "{body}");
    assert_eq!(body["error"]["code"], "payload_too_large");
}

/// A request whose body arrives in two halves, `pause` apart.
fn slow_body(body: &Value, pause: Duration) -> reqwest::Body {
    let bytes = serde_json::to_vec(body).unwrap();
    let (head, tail) = bytes.split_at(bytes.len() / 2);
    let (head, tail) = (head.to_vec(), tail.to_vec());
    let stream = futures::stream::once(async move { Ok::<_, std::io::Error>(head) }).chain(
        futures::stream::once(async move {
            tokio::time::sleep(pause).await;
            Ok(tail)
        }),
    );
    reqwest::Body::wrap_stream(stream)
}

use futures::StreamExt as _;

async fn post_slow(url: String, body: Value, pause: Duration) -> u16 {
    reqwest::Client::new()
        .post(url)
        .header("content-type", "application/json")
        .body(slow_body(&body, pause))
        .send()
        .await
        .map(|r| r.status().as_u16())
        .unwrap_or(0)
}

#[tokio::test]
async fn requests_over_the_concurrency_limit_get_429_while_the_rest_succeed() {
    let limit: i64 = 2;
    let server =
        Server::start_with(ServerOptions::default().arg("--max-concurrent", &limit.to_string()));
    let url = server.url("/v1/triangulate");
    let slow: Vec<_> = (0..limit)
        .map(|_| {
            tokio::spawn(post_slow(
                url.clone(),
                request("dlt"),
                Duration::from_millis(1500),
            ))
        })
        .collect();
    server.wait_in_flight(limit).await;
    let mut excess = Vec::new();
    for _ in 0..3 {
        let (status, body) = post(&server, &request("dlt")).await;
        assert_eq!(body["error"]["code"], "overloaded", "{body}");
        excess.push(status);
    }
    assert_eq!(excess, [429, 429, 429]);
    for handle in slow {
        assert_eq!(handle.await.unwrap(), 200);
    }
    let (status, _) = post(&server, &request("dlt")).await;
    assert_eq!(status, 200, "after the burst the server answers normally");
}

#[tokio::test]
async fn sigterm_lets_the_request_in_flight_finish_then_exits_0() {
    let mut server = Server::start();
    server.wait_ready().await;
    let in_flight = tokio::spawn(post_slow(
        server.url("/v1/triangulate"),
        request("dlt"),
        Duration::from_millis(1500),
    ));
    server.wait_in_flight(1).await;
    server.signal("TERM");
    assert_eq!(
        in_flight.await.unwrap(),
        200,
        "the request in flight completes"
    );
    let status = tokio::task::spawn_blocking(move || server.wait_exit(Duration::from_secs(20)))
        .await
        .unwrap();
    assert_eq!(status.code(), Some(0));
}

#[tokio::test]
async fn rigs_are_registered_used_and_survive_a_restart() {
    let server = Server::start();
    let client = reqwest::Client::new();
    let rig = json!({"cameras": ring_cameras(3)});
    let r = client
        .put(server.url("/v1/rigs/studio-a"))
        .json(&rig)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);
    let r = client
        .put(server.url("/v1/rigs/studio-a"))
        .json(&rig)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200, "replacing is not creating");

    let mut body = request("dlt");
    body.as_object_mut().unwrap().remove("cameras");
    body["rig"] = json!("studio-a");
    let (status, out) = post(&server, &body).await;
    assert_eq!(status, 200, "{out}");
    assert_points_recovered(&out);

    let (_, list) = server.get_json("/v1/rigs").await;
    assert_eq!(list["rigs"][0]["id"], "studio-a");
    let r = client
        .put(server.url("/v1/rigs/..%2Fescape"))
        .json(&rig)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422);

    // What a restarted server would load from the same data directory.
    let data_dir = server.data_dir.path().to_path_buf();
    let store = upose3d::rigs::FileRigStore::open(&data_dir).unwrap();
    assert_eq!(store.get("studio-a").unwrap().len(), 3);

    let r = client
        .delete(server.url("/v1/rigs/studio-a"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 204);
    let r = client
        .get(server.url("/v1/rigs/studio-a"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404);
    assert!(upose3d::rigs::FileRigStore::open(&data_dir)
        .unwrap()
        .get("studio-a")
        .is_err());
}

/// Joints the fixture compiler knows (tests/fixtures/models/fixture-compiler.onnx).
const COMPILER_JOINTS: [&str; 3] = ["left_shoulder", "right_shoulder", "left_hip"];

#[tokio::test]
async fn upose3d_runs_the_compiler_and_the_mle_and_reports_both_stages() {
    let server = Server::start();
    server.wait_ready().await;
    let mut body = request("upose3d");
    body["joints"] = json!(COMPILER_JOINTS);
    let frame = body["frames"][0].clone();
    body["frames"] = json!([frame.clone(), frame.clone(), frame]);
    let (status, out) = post(&server, &body).await;
    assert_eq!(status, 200, "{out}");
    assert_eq!(out["method"], "upose3d");
    assert_eq!(out["frames"].as_array().unwrap().len(), 3);
    assert!(
        out["timing_ms"]["compiler"].as_f64().is_some()
            && out["timing_ms"]["mle"].as_f64().is_some(),
        "{out}"
    );
    for f in 0..3 {
        let frame = json!({"keypoints3d": out["frames"][f]["keypoints3d"].clone(), "views_used": out["frames"][f]["views_used"].clone()});
        // The fixture compiler echoes each keypoint, but its random flow is not centred
        // on zero, so the compiler branch pulls the optimum by up to a millimetre.
        assert_points_within(&json!({"frames": [frame]}), 2.0);
        assert!(out["frames"][f]["covariance"][0].is_array());
    }
    let (_, stats) = server.get_json("/v1/stats").await;
    assert!(
        stats["stages"]["compiler"]["last_1000"]["count"]
            .as_u64()
            .unwrap()
            >= 1
    );
    assert!(
        stats["stages"]["mle"]["last_1000"]["count"]
            .as_u64()
            .unwrap()
            >= 1
    );
}

#[tokio::test]
async fn upose3d_without_a_compiler_model_is_422() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start_with(ServerOptions {
        models: Some(dir.path().to_path_buf()),
        ..Default::default()
    });
    server.wait_ready().await;
    let (status, out) = post(&server, &request("upose3d")).await;
    assert_eq!(status, 422, "{out}");
    assert_eq!(out["error"]["field"], "options.method");
}

#[tokio::test]
async fn rigs_are_imported_from_calibration_files() {
    let server = Server::start();
    let client = reqwest::Client::new();
    let toml =
        std::fs::read(common::repo_root().join("tests/fixtures/calib/s00_Calib_qualisys.toml"))
            .unwrap();
    let r = client
        .put(server.url("/v1/rigs/s00?format=pose2sim"))
        .body(toml)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);
    let rig: Value = r.json().await.unwrap();
    assert_eq!(rig["cameras"].as_array().unwrap().len(), 4);
    assert_eq!(rig["cameras"][0]["units"], "m");

    let qca =
        std::fs::read(common::repo_root().join("tests/fixtures/calib/s00_Calib.qca.txt")).unwrap();
    let r = client
        .put(server.url("/v1/rigs/s00-qca"))
        .header("content-type", "application/xml")
        .body(qca)
        .send()
        .await
        .unwrap();
    assert_eq!(
        r.status(),
        201,
        "the content type selects the Qualisys importer"
    );
    let rig: Value = r.json().await.unwrap();
    assert_eq!(rig["cameras"][0]["units"], "mm");

    let intri = std::fs::read(common::repo_root().join("tests/fixtures/calib/easymocap_intri.yml"))
        .unwrap();
    let extri = std::fs::read(common::repo_root().join("tests/fixtures/calib/easymocap_extri.yml"))
        .unwrap();
    let form = reqwest::multipart::Form::new()
        .part(
            "intri",
            reqwest::multipart::Part::bytes(intri).file_name("intri.yml"),
        )
        .part(
            "extri",
            reqwest::multipart::Part::bytes(extri).file_name("extri.yml"),
        );
    let r = client
        .put(server.url("/v1/rigs/easymocap?format=opencv"))
        .multipart(form)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201, "{}", r.text().await.unwrap());

    let r = client
        .put(server.url("/v1/rigs/broken?format=qualisys"))
        .body("<not-a-calibration/>")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422);
    let (_, list) = server.get_json("/v1/rigs").await;
    assert_eq!(
        list["rigs"].as_array().unwrap().len(),
        3,
        "a failed import stores nothing"
    );
}
