//! Rig health and refinement through the real server: `POST /v1/rigs/{id}/refine`
//! finds the bumped camera and puts it back, `?apply=true` stores a new version
//! (`GET ?version=N` keeps the old one), bad takes are refused with the reason and
//! the rig untouched, and `/v1/triangulate` warns about a camera that is off.

mod common;

use common::{coco_pose, post_json, ring_cameras, views_of, Server, COCO_17};
use nalgebra::{Rotation3, Vector3};
use serde_json::{json, Value};
use upose3d::camera::{Camera, CameraSpec};
use upose3d::rigfit::moved_camera;

const BUMPED: usize = 2;
const SIGMA_PX: f64 = 2.0;

fn camera(spec: &Value) -> Camera {
    Camera::from_spec(&serde_json::from_value::<CameraSpec>(spec.clone()).expect("spec"))
        .expect("camera")
}

/// `frames` frames of a 17-joint body moving through the volume.
fn motion(frames: usize) -> Vec<Vec<[f64; 3]>> {
    (0..frames)
        .map(|f| {
            let phase = f as f64 * 0.15;
            coco_pose(f)
                .into_iter()
                .map(|p| {
                    [
                        p[0] + 400.0 * phase.sin(),
                        p[1] + 100.0 * phase.cos(),
                        p[2] + 400.0 * phase.cos(),
                    ]
                })
                .collect()
        })
        .collect()
}

fn take(truth: &[Value], points: &[Vec<[f64; 3]>]) -> Value {
    let frames: Vec<Value> = points
        .iter()
        .map(|frame| {
            let views: Vec<Value> = views_of(truth, frame)
                .into_iter()
                .map(|mut v| {
                    v["sigma"] = json!(vec![[SIGMA_PX, SIGMA_PX]; frame.len()]);
                    v
                })
                .collect();
            json!({"views": views})
        })
        .collect();
    json!({"joints": COCO_17, "frames": frames})
}

/// The ring with camera `BUMPED` turned 1.5° and moved 40 mm.
fn believed(truth: &[Value]) -> Vec<Value> {
    let mut cameras = truth.to_vec();
    let moved = moved_camera(
        &camera(&truth[BUMPED]),
        Vector3::new(0.4, 1.0, -0.3),
        1.5,
        Vector3::new(30.0, -20.0, 20.0),
    )
    .expect("moved");
    cameras[BUMPED] = serde_json::to_value(moved.to_spec()).expect("json");
    cameras
}

fn angle_deg(a: &Camera, b: &Camera) -> f64 {
    let relative = a.rotation_camera_from_world() * b.rotation_camera_from_world().transpose();
    Rotation3::from_matrix_unchecked(relative)
        .angle()
        .to_degrees()
}

async fn put_rig(server: &Server, id: &str, cameras: &[Value]) -> Value {
    let response = reqwest::Client::new()
        .put(server.url(&format!("/v1/rigs/{id}")))
        .json(&json!({"cameras": cameras}))
        .send()
        .await
        .expect("PUT");
    assert!(response.status().is_success(), "{}", response.status());
    response.json().await.expect("rig")
}

#[tokio::test]
async fn a_bumped_camera_is_found_refined_and_stored_as_a_new_version() {
    let server = Server::start();
    let truth = ring_cameras(4);
    let bumped = believed(&truth);
    assert_eq!(put_rig(&server, "lab", &bumped).await["version"], 1);
    let body = take(&truth, &motion(40));

    let (status, report) = post_json(&server, "/v1/rigs/lab/refine", &body).await;
    assert_eq!(status, 200, "{report}");
    let verdicts: Vec<&str> = report["health_before"]
        .as_array()
        .expect("health")
        .iter()
        .map(|h| h["verdict"].as_str().unwrap_or(""))
        .collect();
    assert_eq!(verdicts, ["ok", "ok", "off", "ok"], "{report}");
    assert_eq!(report["applied"], true);
    assert!(report.get("version").is_none(), "not stored without apply");
    let refined = camera(&report["cameras"][BUMPED]);
    assert!(
        angle_deg(&refined, &camera(&truth[BUMPED])) < 0.02,
        "{}",
        angle_deg(&refined, &camera(&truth[BUMPED]))
    );
    assert!((refined.centre_in_world() - camera(&truth[BUMPED]).centre_in_world()).norm() < 1.0);
    assert!(
        report["reprojection_px_after"].as_f64() < Some(0.1),
        "{report}"
    );
    let (_, current) = server.get_json("/v1/rigs/lab").await;
    assert_eq!(current["version"], 1, "the rig is untouched without apply");

    let (status, applied) = post_json(&server, "/v1/rigs/lab/refine?apply=true", &body).await;
    assert_eq!(status, 200, "{applied}");
    assert_eq!(applied["version"], 2);
    let (_, current) = server.get_json("/v1/rigs/lab").await;
    assert_eq!(current["version"], 2);
    assert!(
        angle_deg(
            &camera(&current["cameras"][BUMPED]),
            &camera(&truth[BUMPED])
        ) < 0.02
    );
    let (status, old) = server.get_json("/v1/rigs/lab?version=1").await;
    assert_eq!(status, 200);
    assert!(
        angle_deg(&camera(&old["cameras"][BUMPED]), &camera(&bumped[BUMPED])) < 1e-9,
        "version 1 is the rig as it was"
    );
    let (status, _) = server.get_json("/v1/rigs/lab?version=7").await;
    assert_eq!(status, 404);

    // The refined rig written as anipose / Pose2Sim TOML registers as the same cameras.
    let specs: Vec<CameraSpec> = serde_json::from_value(report["cameras"].clone()).expect("specs");
    let response = reqwest::Client::new()
        .put(server.url("/v1/rigs/from-toml?format=toml"))
        .body(upose3d::calib::to_toml(&specs))
        .send()
        .await
        .expect("PUT toml");
    assert!(response.status().is_success(), "{}", response.status());
    let (_, from_toml) = server.get_json("/v1/rigs/from-toml").await;
    assert!(angle_deg(&camera(&from_toml["cameras"][BUMPED]), &refined) < 1e-9);

    let (status, again) = post_json(&server, "/v1/rigs/lab/refine?apply=true", &body).await;
    assert_eq!(status, 200, "{again}");
    assert_eq!(again["applied"], false);
    assert!(
        again["reason"]
            .as_str()
            .unwrap_or("")
            .contains("no camera is flagged"),
        "{again}"
    );
    let (_, current) = server.get_json("/v1/rigs/lab").await;
    assert_eq!(current["version"], 2, "nothing stored when nothing changes");
}

#[tokio::test]
async fn bad_takes_are_refused_with_the_reason_and_the_rig_untouched() {
    let server = Server::start();
    let truth = ring_cameras(4);
    put_rig(&server, "lab", &believed(&truth)).await;

    let (status, body) = post_json(
        &server,
        "/v1/rigs/lab/refine?apply=true",
        &take(&truth, &motion(5)),
    )
    .await;
    assert_eq!(status, 422, "{body}");
    assert_eq!(body["error"]["field"], "frames");
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap_or("")
            .contains("at least 10"),
        "{body}"
    );

    let line: Vec<Vec<[f64; 3]>> = (0..30)
        .map(|_| {
            (0..17)
                .map(|j| [0.0, 800.0 - 100.0 * j as f64, 0.0])
                .collect()
        })
        .collect();
    let mut request = take(&truth, &line);
    request["options"] = json!({"cameras": "all"});
    let (status, body) = post_json(&server, "/v1/rigs/lab/refine?apply=true", &request).await;
    assert_eq!(status, 422, "{body}");
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap_or("")
            .contains("line"),
        "{body}"
    );

    let mut request = take(&truth, &motion(30));
    request["options"] = json!({"cameras": ["cam09"]});
    let (status, body) = post_json(&server, "/v1/rigs/lab/refine", &request).await;
    assert_eq!(status, 422, "{body}");
    assert_eq!(body["error"]["field"], "options.cameras[0]");

    request["options"] = json!({"cameras": "some"});
    let (status, body) = post_json(&server, "/v1/rigs/lab/refine", &request).await;
    assert_eq!(status, 422, "{body}");
    assert_eq!(body["error"]["field"], "options.cameras");

    let mut blind = take(&truth, &motion(30));
    for frame in blind["frames"].as_array_mut().expect("frames") {
        frame["views"][BUMPED]["keypoints"] = json!(vec![Value::Null; 17]);
    }
    blind["options"] = json!({"cameras": ["cam02"]});
    let (status, body) = post_json(&server, "/v1/rigs/lab/refine?apply=true", &blind).await;
    assert_eq!(status, 422, "{body}");
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap_or("")
            .contains("cam02 has 0 keypoint"),
        "{body}"
    );

    let (status, _) = post_json(
        &server,
        "/v1/rigs/nobody/refine",
        &take(&truth, &motion(30)),
    )
    .await;
    assert_eq!(status, 404);
    let (_, current) = server.get_json("/v1/rigs/lab").await;
    assert_eq!(current["version"], 1, "no refusal touched the rig");
}

#[tokio::test]
async fn triangulate_warns_about_a_camera_that_is_off() {
    let server = Server::start();
    let truth = ring_cameras(4);
    put_rig(&server, "bumped", &believed(&truth)).await;
    put_rig(&server, "good", &truth).await;
    let mut request = take(&truth, &motion(20));
    request["options"] = json!({"method": "dlt"});
    request["rig"] = json!("bumped");
    let (status, body) = post_json(&server, "/v1/triangulate", &request).await;
    assert_eq!(status, 200, "{body}");
    let warnings: Vec<&str> = body["warnings"]
        .as_array()
        .map(|w| w.iter().filter_map(Value::as_str).collect())
        .unwrap_or_default();
    assert_eq!(warnings.len(), 1, "{warnings:?}");
    assert!(
        warnings[0].contains("camera cam02 looks off"),
        "{warnings:?}"
    );
    request["rig"] = json!("good");
    let (status, body) = post_json(&server, "/v1/triangulate", &request).await;
    assert_eq!(status, 200);
    assert!(body.get("warnings").is_none(), "{body}");
}
