//! `/v1/sessions` through the real server: the lifecycle (create, append, state,
//! delete), image sessions whose BlazePose crops follow on across appends exactly
//! as within one `/v1/poses` request (real S00 frames, shipped models), multipart
//! appends, and the refusals: unknown or expired sessions (404), repeated or
//! skipped indices and a rewritten rig (409), the session cap (429), a switch of
//! input kind (422).

mod common;

use base64::Engine;
use common::{
    coco_pose, post_json, repo_root, ring_cameras, views_of, Server, ServerOptions, COCO_17,
};
use serde_json::{json, Value};

fn image(camera: usize, frame: usize) -> Vec<u8> {
    let path = repo_root().join(format!(
        "tests/fixtures/blazepose/cam0{camera}_f0{frame}.jpg"
    ));
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn base64(bytes: &[u8]) -> String {
    base64::engine::general_purpose::STANDARD.encode(bytes)
}

/// Two frames of the S00 fixtures: frame 50 of every camera, then frame 51 of
/// cam_01 with frame 50 of the others (the only second frame the fixtures have).
fn s00_frames() -> Vec<Value> {
    [50, 51]
        .iter()
        .map(|&f| {
            let views: Vec<Value> = (1..=4)
                .map(|c| {
                    let frame = if c == 1 { f } else { 50 };
                    json!({"camera": format!("cam_0{c}"), "image": base64(&image(c, frame))})
                })
                .collect();
            json!({"views": views})
        })
        .collect()
}

async fn create(server: &Server, body: &Value) -> String {
    let (status, out) = post_json(server, "/v1/sessions", body).await;
    assert_eq!(status, 201, "{out}");
    out["id"].as_str().expect("an id").to_string()
}

async fn append(server: &Server, id: &str, body: &Value) -> (u16, Value) {
    post_json(server, &format!("/v1/sessions/{id}/frames"), body).await
}

async fn delete(server: &Server, id: &str) -> u16 {
    reqwest::Client::new()
        .delete(server.url(&format!("/v1/sessions/{id}")))
        .send()
        .await
        .expect("DELETE")
        .status()
        .as_u16()
}

/// The absolute indices of the frames an append answered.
fn indices(out: &Value) -> Vec<u64> {
    let frames = out["frames"].as_array().expect("frames");
    frames.iter().filter_map(|f| f["index"].as_u64()).collect()
}

/// The error code of an answer that must have `status`.
fn assert_error(answer: (u16, Value), status: u16, code: &str) {
    let (got, out) = answer;
    assert_eq!(
        (got, out["error"]["code"].as_str()),
        (status, Some(code)),
        "{out}"
    );
}

fn keypoint_frames(count: usize) -> Vec<Value> {
    let cameras = ring_cameras(3);
    (0..count)
        .map(|f| json!({"views": views_of(&cameras, &coco_pose(f))}))
        .collect()
}

#[tokio::test]
async fn an_image_session_tracks_across_appends_as_one_request_does() {
    let server = Server::start_with(ServerOptions {
        models: Some(repo_root().join("models")),
        ..Default::default()
    });
    server.wait_ready().await;
    common::register_s00_rig(&server, "s00").await;
    let frames = s00_frames();
    let options = json!({"method": "mle"});
    let (status, whole) = post_json(
        &server,
        "/v1/poses",
        &json!({"rig": "s00", "frames": frames, "options": options}),
    )
    .await;
    assert_eq!(status, 200, "{whole}");

    let id = create(&server, &json!({"rig": "s00", "options": options})).await;
    let mut answered = Vec::new();
    // The first frame as JSON, the second as multipart.
    let (status, out) = append(&server, &id, &json!({"frames": [frames[0]]})).await;
    assert_eq!(status, 200, "{out}");
    assert_eq!(out["joints"], whole["joints"]);
    answered.extend(out["frames"].as_array().unwrap().clone());
    let metadata = json!({"first_index": 1, "frames": [{"views": (1..=4)
        .map(|c| json!({"camera": format!("cam_0{c}")})).collect::<Vec<_>>()}]});
    let mut form = reqwest::multipart::Form::new().text("metadata", metadata.to_string());
    for c in 1..=4 {
        let bytes = image(c, if c == 1 { 51 } else { 50 });
        form = form.part(
            format!("0:cam_0{c}"),
            reqwest::multipart::Part::bytes(bytes)
                .mime_str("image/jpeg")
                .unwrap(),
        );
    }
    let response = reqwest::Client::new()
        .post(server.url(&format!("/v1/sessions/{id}/frames")))
        .multipart(form)
        .send()
        .await
        .unwrap();
    assert_eq!(response.status().as_u16(), 200);
    let out: Value = response.json().await.unwrap();
    answered.extend(out["frames"].as_array().unwrap().clone());

    assert_eq!(answered.len(), 2);
    for (f, frame) in answered.iter().enumerate() {
        assert_eq!(frame["index"], f);
        assert_eq!(
            frame["keypoints3d"], whole["frames"][f]["keypoints3d"],
            "frame {f}: the crop of frame 1 is tracked from frame 0 in both"
        );
    }
    let found = answered[1]["keypoints3d"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|p| !p.is_null())
        .count();
    assert!(found >= 20, "{found} joints");

    // Several people per view, the first frame without cam_01 and both frames in
    // one append: every person's answer has every joint (the first solve knows
    // the estimator's joints) and is what one `/v1/poses` request answers (the
    // person seen by three views in the first frame is found in neither).
    let mut two = frames.clone();
    two[0]["views"].as_array_mut().unwrap().remove(0);
    let persons_options = json!({"method": "mle", "max_persons": 2});
    let (status, request) = post_json(
        &server,
        "/v1/poses",
        &json!({"rig": "s00", "frames": two, "options": persons_options}),
    )
    .await;
    assert_eq!(status, 200, "{request}");
    let persons_id = create(&server, &json!({"rig": "s00", "options": persons_options})).await;
    let (status, out) = append(&server, &persons_id, &json!({"frames": two})).await;
    assert_eq!(status, 200, "{out}");
    let joints = out["joints"].as_array().unwrap().len();
    assert_eq!(joints, 33);
    let answered = out["frames"].as_array().unwrap();
    assert_eq!(answered.len(), 2);
    assert_eq!(
        answered[1]["persons"].as_array().map(Vec::len),
        Some(1),
        "{out}"
    );
    for (f, frame) in answered.iter().enumerate() {
        let persons = frame["persons"].as_array().unwrap();
        let expected = request["frames"][f]["persons"].as_array().unwrap();
        assert_eq!(persons.len(), expected.len(), "frame {f}");
        for (person, expected) in persons.iter().zip(expected) {
            assert_eq!(person["keypoints3d"].as_array().unwrap().len(), joints);
            assert_eq!(person["keypoints3d"], expected["keypoints3d"], "frame {f}");
        }
    }

    // A keypoint frame in an image session is refused, and changes nothing.
    let (status, out) = append(
        &server,
        &id,
        &json!({"frames": [{"views": [{"camera": "cam_01", "keypoints": [[1.0, 2.0]]}]}]}),
    )
    .await;
    assert_eq!(status, 422, "{out}");
    let (_, info) = server.get_json(&format!("/v1/sessions/{id}")).await;
    assert_eq!(info["next_index"], 2);
    assert_eq!(info["input"], "images");
}

#[tokio::test]
async fn a_session_lives_until_deleted_and_refuses_what_would_corrupt_it() {
    let server = Server::start();
    server.wait_ready().await;
    let frames = keypoint_frames(6);
    let id = create(
        &server,
        &json!({"cameras": ring_cameras(3), "joints": COCO_17, "options": {"method": "mle", "lag": 1}}),
    )
    .await;
    let (status, info) = server.get_json(&format!("/v1/sessions/{id}")).await;
    assert_eq!(status, 200);
    assert_eq!(
        (info["lag"].as_u64(), info["next_index"].as_u64()),
        (Some(1), Some(0))
    );
    assert!(info["expires_in_s"].as_f64().unwrap() > 0.0);

    let (status, out) = append(
        &server,
        &id,
        &json!({"first_index": 0, "frames": &frames[..3]}),
    )
    .await;
    assert_eq!(status, 200, "{out}");
    assert_eq!(indices(&out), vec![0, 1]);
    assert_eq!(out["pending"], 1);
    assert_eq!(out["next_index"], 3);

    let repeated = json!({"first_index": 2, "frames": &frames[2..4]});
    assert_error(
        append(&server, &id, &repeated).await,
        409,
        "frames_repeated",
    );
    let skipped = json!({"first_index": 5, "frames": &frames[5..]});
    assert_error(append(&server, &id, &skipped).await, 409, "frames_skipped");
    let unknown_camera = json!({"frames": [{"views": [{"camera": "nope", "keypoints": []}]}]});
    let (status, out) = append(&server, &id, &unknown_camera).await;
    assert_eq!(status, 422, "{out}");

    let (status, out) = append(
        &server,
        &id,
        &json!({"first_index": 3, "frames": &frames[3..], "flush": true}),
    )
    .await;
    assert_eq!(status, 200, "{out}");
    assert_eq!(
        indices(&out),
        vec![2, 3, 4, 5],
        "every frame once, in order"
    );
    assert_eq!(out["pending"], 0);

    assert_eq!(delete(&server, &id).await, 204);
    let after = json!({"frames": &frames[..1]});
    assert_error(append(&server, &id, &after).await, 404, "session_not_found");
    assert_eq!(delete(&server, &id).await, 404);
    let (status, _) = server.get_json("/v1/sessions/no-such-session").await;
    assert_eq!(status, 404);
}

#[tokio::test]
async fn sessions_are_capped_expire_when_idle_and_end_when_their_rig_changes() {
    let server = Server::start_with(
        ServerOptions::default()
            .arg("--max-sessions", "2")
            .arg("--session-idle-s", "2"),
    );
    server.wait_ready().await;
    let rig = json!({"cameras": ring_cameras(3)});
    let response = reqwest::Client::new()
        .put(server.url("/v1/rigs/ring"))
        .json(&rig)
        .send()
        .await
        .unwrap();
    assert!(response.status().is_success());
    let body = json!({"rig": "ring", "joints": COCO_17, "options": {"method": "dlt"}});
    let first = create(&server, &body).await;
    let second = create(&server, &body).await;
    assert_error(
        post_json(&server, "/v1/sessions", &body).await,
        429,
        "too_many_sessions",
    );
    let metrics = reqwest::get(server.url("/metrics"))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(metrics.contains("upose3d_sessions_open 2\n"), "{metrics}");
    assert!(metrics.contains("upose3d_sessions_max 2\n"));

    // Rewriting the rig ends the appends of sessions that started on it.
    let moved = json!({"cameras": ring_cameras(4)});
    let response = reqwest::Client::new()
        .put(server.url("/v1/rigs/ring"))
        .json(&moved)
        .send()
        .await
        .unwrap();
    assert!(response.status().is_success());
    assert_error(
        append(&server, &first, &json!({"frames": keypoint_frames(1)})).await,
        409,
        "rig_changed",
    );

    // Idle sessions expire; the cap then has room again.
    tokio::time::sleep(std::time::Duration::from_millis(2500)).await;
    let (status, _) = server.get_json(&format!("/v1/sessions/{second}")).await;
    assert_eq!(status, 404, "expired");
    let third = create(&server, &body).await;
    let frames: Vec<Value> = {
        let cameras = ring_cameras(4);
        vec![json!({"views": views_of(&cameras, &coco_pose(0))})]
    };
    let (status, out) = append(&server, &third, &json!({"frames": frames.clone()})).await;
    assert_eq!(status, 200, "{out}");
    assert_eq!(out["frames"][0]["index"], 0);

    // Deleting the rig ends them too, with the reason.
    let response = reqwest::Client::new()
        .delete(server.url("/v1/rigs/ring"))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 204);
    let (status, out) = append(&server, &third, &json!({"frames": frames})).await;
    assert_eq!(
        (status, out["error"]["code"].as_str()),
        (409, Some("rig_changed")),
        "{out}"
    );
    assert!(
        out["error"]["message"]
            .as_str()
            .unwrap_or("")
            .contains("deleted"),
        "{out}"
    );
}

#[tokio::test]
async fn bad_session_requests_get_clear_errors() {
    let server = Server::start();
    server.wait_ready().await;
    for (body, field) in [
        (json!({"joints": COCO_17}), "cameras"),
        (json!({"rig": "missing", "joints": COCO_17}), "rig"),
        (
            json!({"cameras": ring_cameras(3), "options": {"lag": 100000}}),
            "options.lag",
        ),
        (
            json!({"cameras": ring_cameras(3), "options": {"lagg": 1}}),
            "options",
        ),
    ] {
        let (status, out) = post_json(&server, "/v1/sessions", &body).await;
        assert_eq!(status, 422, "{body}: {out}");
        assert_eq!(out["error"]["field"], field, "{out}");
    }
    // Keypoint frames need the session's joints.
    let id = create(
        &server,
        &json!({"cameras": ring_cameras(3), "options": {"method": "dlt"}}),
    )
    .await;
    let (status, out) = append(&server, &id, &json!({"frames": keypoint_frames(1)})).await;
    assert_eq!(
        (status, out["error"]["field"].as_str()),
        (422, Some("joints")),
        "{out}"
    );
    let response = reqwest::Client::new()
        .post(server.url(&format!("/v1/sessions/{id}/frames")))
        .header("content-type", "application/json")
        .body("{not json")
        .send()
        .await
        .unwrap();
    assert_eq!(response.status().as_u16(), 400);
}

/// The COCO body `variant` moved by `offset` (mm).
fn body_at(offset: [f64; 3], variant: usize) -> Vec<[f64; 3]> {
    coco_pose(variant)
        .into_iter()
        .map(|[x, y, z]| [x + offset[0], y + offset[1], z + offset[2]])
        .collect()
}

/// Where the people of frame `f` stand: two walking towards each other, a
/// third who steps in at frame 6.
fn people(f: usize) -> Vec<[f64; 3]> {
    let step = 30.0 * f as f64;
    let mut out = vec![[-700.0 + step, 0.0, 0.0], [700.0 - step, 0.0, 0.0]];
    if f >= 6 {
        out.push([0.0, 0.0, 1200.0]);
    }
    out
}

/// One frame of every camera's `persons`, in an order that changes per view and frame.
fn persons_frame(cameras: &[Value], f: usize) -> Value {
    let bodies: Vec<Vec<Value>> = people(f)
        .iter()
        .enumerate()
        .map(|(p, at)| views_of(cameras, &body_at(*at, p)))
        .collect();
    let views: Vec<Value> = (0..cameras.len())
        .map(|v| {
            let mut persons: Vec<Value> = bodies
                .iter()
                .map(|b| json!({"keypoints": b[v]["keypoints"]}))
                .collect();
            let turn = (v + f) % persons.len();
            persons.rotate_left(turn);
            json!({"camera": cameras[v]["name"], "persons": persons})
        })
        .collect();
    json!({"views": views})
}

#[tokio::test]
async fn a_multi_person_session_keeps_each_persons_id_across_appends() {
    let server = Server::start();
    server.wait_ready().await;
    let cameras = ring_cameras(4);
    let id = create(
        &server,
        &json!({"cameras": cameras, "joints": COCO_17, "options": {"method": "mle"}}),
    )
    .await;
    let (_, info) = server.get_json(&format!("/v1/sessions/{id}")).await;
    let mut seen: std::collections::BTreeMap<u64, usize> = Default::default();
    for f in 0..16 {
        let (status, out) = append(
            &server,
            &id,
            &json!({"frames": [persons_frame(&cameras, f)]}),
        )
        .await;
        assert_eq!(status, 200, "{out}");
        let frame = &out["frames"][0];
        assert_eq!(frame["index"], f, "{out}");
        let persons = frame["persons"].as_array().expect("persons");
        assert_eq!(persons.len(), people(f).len(), "frame {f}: {frame}");
        for person in persons {
            // Which true person this is: the nearest centre to its left hip.
            let hip = &person["keypoints3d"][11];
            let x = [
                hip[0].as_f64().unwrap(),
                hip[1].as_f64().unwrap(),
                hip[2].as_f64().unwrap(),
            ];
            let truth = people(f)
                .iter()
                .enumerate()
                .map(|(p, at)| (p, distance(x, body_at(*at, p)[11])))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .map(|(p, d)| {
                    assert!(d < 1.0, "frame {f}: {d} mm from the truth");
                    p
                })
                .unwrap();
            let id = person["id"].as_u64().unwrap();
            assert_eq!(
                *seen.entry(id).or_insert(truth),
                truth,
                "frame {f}: id {id} changed person"
            );
        }
    }
    assert_eq!(seen.len(), 3, "three people, three ids: {seen:?}");
    assert!(info["history"].as_u64().is_some());
    let (_, info) = server.get_json(&format!("/v1/sessions/{id}")).await;
    assert!(info["buffered"].as_u64().unwrap() <= 5, "{info}");
}

fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt()
}

/// `kill -9` loses the sessions (they live in memory, as the README and
/// ARCHITECTURE say) and only them: the restarted server answers their ids 404,
/// keeps the rigs, and a new session on the same rig answers the same frames.
#[tokio::test]
async fn kill_9_loses_the_sessions_in_memory_and_nothing_else() {
    let data = tempfile::tempdir().expect("data dir");
    let data_dir = data.path().to_string_lossy().into_owned();
    let start = || Server::start_with(ServerOptions::default().arg("--data-dir", &data_dir));
    let mut server = start();
    server.wait_ready().await;
    let response = reqwest::Client::new()
        .put(server.url("/v1/rigs/ring"))
        .json(&json!({"cameras": ring_cameras(3)}))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 201);
    let body = json!({"rig": "ring", "joints": COCO_17, "options": {"method": "mle", "lag": 0}});
    let frames = keypoint_frames(3);
    let id = create(&server, &body).await;
    let (status, before) = append(&server, &id, &json!({"frames": &frames[..2]})).await;
    assert_eq!(status, 200, "{before}");

    server.signal("KILL");
    server.wait_exit(std::time::Duration::from_secs(10));
    drop(server);
    let server = start();
    server.wait_ready().await;
    assert_error(
        append(
            &server,
            &id,
            &json!({"first_index": 2, "frames": &frames[2..]}),
        )
        .await,
        404,
        "session_not_found",
    );
    let (status, rig) = server.get_json("/v1/rigs/ring").await;
    assert_eq!((status, rig["version"].as_u64()), (200, Some(1)), "{rig}");
    let again = create(&server, &body).await;
    let (status, after) = append(&server, &again, &json!({"frames": &frames[..2]})).await;
    assert_eq!(status, 200, "{after}");
    assert_eq!(
        after["frames"], before["frames"],
        "the same frames, the same answers"
    );
}
