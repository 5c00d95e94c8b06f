//! `/v1/poses` with several people (`options.max_persons`) through the real
//! server with the shipped models: two consecutive real frames of Pose2Sim's
//! multi-person take (tests/fixtures/multiperson/pose2sim, BSD-3-Clause), two
//! participants on the platform. Each participant becomes one 3D person with
//! one id over both frames, nobody takes two 2D people of a view, and the
//! limits answer 422 with the field.

mod common;

use std::collections::BTreeSet;

use base64::Engine;
use common::{repo_root, Server, ServerOptions};
use serde_json::{json, Value};

const RIG: &str = "demo";

fn image(camera: usize, frame: usize) -> String {
    let path = repo_root().join(format!(
        "tests/fixtures/multiperson/pose2sim/cam0{camera}_f{frame:03}.jpg"
    ));
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    base64::engine::general_purpose::STANDARD.encode(bytes)
}

fn request(options: Value) -> Value {
    let frames: Vec<Value> = [30, 31]
        .iter()
        .map(|&f| {
            json!({"views": (1..=4)
                .map(|c| json!({"camera": format!("cam0{c}"), "image": image(c, f)}))
                .collect::<Vec<_>>()})
        })
        .collect();
    json!({"rig": RIG, "frames": frames, "options": options})
}

async fn server() -> Server {
    let server = Server::start_with(ServerOptions {
        models: Some(repo_root().join("models")),
        ..Default::default()
    });
    server.wait_ready().await;
    common::register_rig_file(
        &server,
        RIG,
        "tests/fixtures/calib/demo_Calib.qca.txt",
        "qualisys",
    )
    .await;
    server
}

/// The mean of a person's answered 3D joints.
fn centre(person: &Value) -> [f64; 3] {
    let points: Vec<[f64; 3]> = person["keypoints3d"]
        .as_array()
        .expect("keypoints3d")
        .iter()
        .filter_map(|p| {
            let p = p.as_array()?;
            Some([p[0].as_f64()?, p[1].as_f64()?, p[2].as_f64()?])
        })
        .collect();
    // Most of the 33: joints whose largest sd exceeds 150 mm (face and hand points
    // seen by two views at this scale) are null.
    assert!(points.len() >= 15, "{} joints answered", points.len());
    let n = points.len() as f64;
    std::array::from_fn(|i| points.iter().map(|p| p[i]).sum::<f64>() / n)
}

fn median_reprojection(person: &Value) -> f64 {
    let mut errors: Vec<f64> = person["reprojection_error_px"]
        .as_array()
        .expect("reprojection")
        .iter()
        .filter_map(Value::as_f64)
        .collect();
    errors.sort_by(f64::total_cmp);
    errors[errors.len() / 2]
}

#[tokio::test]
async fn both_participants_are_found_with_one_id_each_over_the_frames() {
    let server = server().await;
    let (status, body) = common::post_json(
        &server,
        "/v1/poses",
        &request(json!({"method": "mle", "max_persons": 4, "return_2d": true})),
    )
    .await;
    assert_eq!(status, 200, "{body}");
    let frames = body["frames"].as_array().expect("frames");
    assert_eq!(frames.len(), 2);
    let mut ids_by_frame = Vec::new();
    for frame in frames {
        let persons = frame["persons"].as_array().expect("persons");
        assert_eq!(persons.len(), 2, "two participants: {frame}");
        let mut ids = BTreeSet::new();
        for person in persons {
            ids.insert(person["id"].as_u64().expect("id"));
            let views = person["views_2d"].as_object().expect("views_2d");
            assert!(
                views.len() >= 3,
                "each participant is seen by 3+ views: {views:?}"
            );
            let error = median_reprojection(person);
            assert!(error < 20.0, "median reprojection {error} px");
        }
        // No 2D person of a view is taken by both.
        for camera in ["cam01", "cam02", "cam03", "cam04"] {
            let taken: Vec<u64> = persons
                .iter()
                .filter_map(|p| p["views_2d"][camera].as_u64())
                .collect();
            let distinct: BTreeSet<u64> = taken.iter().copied().collect();
            assert_eq!(taken.len(), distinct.len(), "{camera}: {taken:?}");
        }
        let [a, b] = [centre(&persons[0]), centre(&persons[1])];
        let apart = (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt();
        assert!(apart > 500.0, "the two people are {apart} mm apart");
        ids_by_frame.push(ids);
    }
    assert_eq!(ids_by_frame[0], ids_by_frame[1], "same ids in both frames");
    assert_eq!(
        body["tracks"].as_array().map(Vec::len),
        Some(2),
        "{}",
        body["tracks"]
    );

    // The 2D of every view: one entry per 2D person, indexed as views_2d says.
    let views = body["views_2d"][0].as_array().expect("views_2d");
    let cam01: Vec<&Value> = views.iter().filter(|v| v["camera"] == "cam01").collect();
    assert_eq!(cam01.len(), 2, "cam01 shows both participants");
    let indexes: BTreeSet<u64> = cam01.iter().filter_map(|v| v["person"].as_u64()).collect();
    assert_eq!(indexes, BTreeSet::from([0, 1]));
    assert!(body["timing_ms"]["association"].as_f64().is_some());
}

#[tokio::test]
async fn max_persons_one_keeps_the_one_person_answer_and_limits_name_the_field() {
    let server = server().await;
    let (status, body) = common::post_json(
        &server,
        "/v1/poses",
        &request(json!({"method": "mle", "max_persons": 1})),
    )
    .await;
    assert_eq!(status, 200, "{body}");
    assert!(body["frames"][0]["keypoints3d"].is_array(), "{body}");
    assert!(body["frames"][0].get("persons").is_none());

    for (options, field) in [
        (json!({"max_persons": 17}), "options.max_persons"),
        (json!({"max_persons": 0}), "options.max_persons"),
    ] {
        let (status, body) = common::post_json(&server, "/v1/poses", &request(options)).await;
        assert_eq!(status, 422, "{body}");
        assert_eq!(body["error"]["field"], field, "{body}");
    }
    let mut with_box = request(json!({"max_persons": 2}));
    with_box["frames"][0]["views"][0]["bbox"] = json!([100.0, 100.0, 400.0, 900.0]);
    let (status, body) = common::post_json(&server, "/v1/poses", &with_box).await;
    assert_eq!(status, 422, "{body}");
    assert_eq!(body["error"]["field"], "frames[].views[].bbox", "{body}");
}
