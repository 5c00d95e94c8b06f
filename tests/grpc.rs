//! The gRPC service through the real server (`--grpc-port 0`) and a `tonic`
//! client: the README examples answer the same 3D over gRPC as over HTTP
//! (triangulate, persons, poses on the S00 images, a session); a session stream
//! delivers every final frame exactly once and in order, resumes on a new
//! stream, and stops reading a client that stops reading (back-pressure); the
//! errors carry the HTTP error body; API keys, health and metrics.

mod common;

use std::time::Duration;

use common::grpc::{
    channel, example, f64s, image_frame, keypoint_append, poses_options, session_request, strings,
    triangulate_request,
};
use common::{
    coco_pose, post_json, repo_root, ring_cameras, views_of, Server, ServerOptions, COCO_17,
};
use serde_json::{json, Value};
use tonic::transport::Channel;
use tonic::Code;
use upose3d::api::grpc::error_body;
use upose3d::api::grpc::pb::{self, upose3d_client::Upose3dClient};

// ---- comparing answers ------------------------------------------------------------

/// The 3D of a JSON frame (`keypoints3d` and `covariance`), flattened, `NaN` for null.
fn json_3d(frame: &Value) -> Vec<f64> {
    let mut out = Vec::new();
    for key in ["keypoints3d", "covariance"] {
        for entry in frame[key].as_array().expect(key) {
            match entry.as_array() {
                Some(values) => out.extend(values.iter().map(|v| v.as_f64().expect("number"))),
                None => out.push(f64::NAN),
            }
        }
    }
    out
}

fn pb_3d(frame: &pb::FrameOutput) -> Vec<f64> {
    let mut out = Vec::new();
    for p in &frame.keypoints3d {
        match &p.value {
            Some(p) => out.extend([p.x, p.y, p.z]),
            None => out.push(f64::NAN),
        }
    }
    for c in &frame.covariance {
        match &c.value {
            Some(c) => out.extend([c.cxx, c.cxy, c.cxz, c.cyy, c.cyz, c.czz]),
            None => out.push(f64::NAN),
        }
    }
    out
}

/// Difference allowed between the two protocols' numbers (relative, and
/// absolute in rig units): the same solve answers both, but serde_json's decimal
/// parsing (of the HTTP request, and of its answer here) may land one unit in the
/// last place off the double the gRPC message carries exactly, and the solve
/// passes such differences on (a nanometre of a millimetre rig).
const SAME_TOLERANCE: f64 = 1e-9;

/// The same numbers (the same solve behind both protocols).
fn assert_same(http: &[f64], grpc: &[f64], what: &str) {
    assert_eq!(http.len(), grpc.len(), "{what}: lengths");
    assert!(!http.is_empty(), "{what}: nothing to compare");
    for (i, (a, b)) in http.iter().zip(grpc).enumerate() {
        assert!(
            (a.is_nan() && b.is_nan())
                || (a - b).abs() <= SAME_TOLERANCE * (1.0 + a.abs().max(b.abs())),
            "{what}[{i}]: HTTP {a} vs gRPC {b}"
        );
    }
}

// ---- the server -------------------------------------------------------------------

fn grpc_server(options: ServerOptions) -> Server {
    Server::start_with(options.arg("--grpc-port", "0"))
}

async fn client(server: &Server) -> Upose3dClient<Channel> {
    Upose3dClient::new(channel(server).await)
}

/// A session's state over gRPC.
async fn session_state(grpc: &mut Upose3dClient<Channel>, id: &str) -> pb::SessionInfo {
    grpc.get_session(pb::SessionId { id: id.into() })
        .await
        .expect("GetSession")
        .into_inner()
}

/// The error code of the HTTP-style body a status carries.
fn error_code(status: &tonic::Status) -> String {
    error_body(status)
        .map(|b| b.error.code)
        .unwrap_or_else(|| panic!("no error body in {status:?}"))
}

/// The answers of HTTP and of gRPC to one example request.
async fn both_triangulate(
    server: &Server,
    grpc: &mut Upose3dClient<Channel>,
    name: &str,
) -> (Value, pb::TriangulateReply) {
    let request = example(name);
    let (status, http) = post_json(server, "/v1/triangulate", &request).await;
    assert_eq!(status, 200, "{http}");
    let reply = grpc
        .triangulate(triangulate_request(&request))
        .await
        .unwrap_or_else(|e| panic!("{name}: {e}"))
        .into_inner();
    (http, reply)
}

#[tokio::test]
async fn the_readme_triangulate_examples_answer_the_same_3d_over_grpc() {
    let server = grpc_server(ServerOptions::default());
    server.wait_ready().await;
    let mut grpc = client(&server).await;

    let (http, reply) = both_triangulate(&server, &mut grpc, "triangulate-request.json").await;
    let Some(pb::triangulate_reply::Result::Single(answer)) = reply.result else {
        panic!("a one-person answer: {reply:?}");
    };
    assert_eq!(answer.joints, strings(&http["joints"]));
    assert_eq!(answer.method, http["method"].as_str().expect("method"));
    let frames = http["frames"].as_array().expect("frames");
    assert_eq!(answer.frames.len(), frames.len());
    for (f, (h, g)) in frames.iter().zip(&answer.frames).enumerate() {
        assert_same(&json_3d(h), &pb_3d(g), &format!("frame {f}"));
    }

    let (http, reply) =
        both_triangulate(&server, &mut grpc, "triangulate-persons-request.json").await;
    let Some(pb::triangulate_reply::Result::Persons(answer)) = reply.result else {
        panic!("a multi-person answer: {reply:?}");
    };
    let frames = http["frames"].as_array().expect("frames");
    assert_eq!(answer.frames.len(), frames.len());
    for (h, g) in frames.iter().zip(&answer.frames) {
        let persons = h["persons"].as_array().expect("persons");
        assert_eq!(g.persons.len(), persons.len());
        for (hp, gp) in persons.iter().zip(&g.persons) {
            assert_eq!(u64::from(gp.id), hp["id"].as_u64().expect("id"));
            let pose = pb::FrameOutput {
                keypoints3d: gp.keypoints3d.clone(),
                covariance: gp.covariance.clone(),
                ..Default::default()
            };
            assert_same(&json_3d(hp), &pb_3d(&pose), "person");
        }
    }
    assert_eq!(
        answer.tracks.len(),
        http["tracks"].as_array().map_or(0, Vec::len)
    );
}

#[tokio::test]
async fn the_readme_poses_example_answers_the_same_3d_over_grpc() {
    let server = grpc_server(ServerOptions {
        models: Some(repo_root().join("models")),
        ..Default::default()
    });
    server.wait_ready().await;
    common::register_s00_rig(&server, "s00").await;
    let mut request = example("poses-request.json");
    // The example's images are shortened: the S00 fixture frames in their place.
    let image = |c: usize| {
        std::fs::read(repo_root().join(format!("tests/fixtures/blazepose/cam0{c}_f050.jpg")))
            .expect("fixture image")
    };
    let views: Vec<(String, Vec<u8>)> = (1..=4).map(|c| (format!("cam_0{c}"), image(c))).collect();
    request["frames"] = json!([{"views": views.iter().map(|(camera, bytes)| json!({
        "camera": camera,
        "image": base64::Engine::encode(&base64::engine::general_purpose::STANDARD, bytes),
    })).collect::<Vec<_>>()}]);
    let (status, http) = post_json(&server, "/v1/poses", &request).await;
    assert_eq!(status, 200, "{http}");

    let grpc_request = pb::PosesRequest {
        cameras: Vec::new(),
        rig: Some("s00".into()),
        joints: strings(&request["joints"]),
        frames: vec![image_frame(&views)],
        options: Some(poses_options(&request["options"])),
    };
    let reply = client(&server)
        .await
        .poses(grpc_request)
        .await
        .expect("Poses")
        .into_inner();
    let Some(pb::poses_reply::Result::Single(answer)) = reply.result else {
        panic!("a one-person answer: {reply:?}");
    };
    assert_eq!(answer.method, "upose3d");
    assert_same(
        &json_3d(&http["frames"][0]),
        &pb_3d(&answer.frames[0]),
        "poses frame 0",
    );
    // return_2d: the 2D keypoints of every view, as HTTP gives them.
    assert_eq!(answer.views_2d.len(), 1);
    let http_2d = http["views_2d"][0].as_array().expect("views_2d");
    assert_eq!(answer.views_2d[0].views.len(), http_2d.len());
    for (h, g) in http_2d.iter().zip(&answer.views_2d[0].views) {
        let keypoints: Vec<f64> = g
            .keypoints
            .iter()
            .flat_map(|p| p.value.as_ref().map_or(vec![f64::NAN], |p| vec![p.u, p.v]))
            .collect();
        let expected: Vec<f64> = h["keypoints"]
            .as_array()
            .expect("keypoints")
            .iter()
            .flat_map(|p| {
                p.as_array()
                    .map_or(vec![f64::NAN], |uv| f64s(&Value::Array(uv.clone())))
            })
            .collect();
        assert_same(&expected, &keypoints, "2D keypoints");
    }
}

/// Frames of a moving COCO-17 pose seen by three ring cameras.
fn moving_frames(first: usize, count: usize) -> Value {
    let cameras = ring_cameras(3);
    Value::Array(
        (first..first + count)
            .map(|f| json!({"views": views_of(&cameras, &coco_pose(f))}))
            .collect(),
    )
}

fn ring_session(lag: u64) -> Value {
    json!({"cameras": ring_cameras(3), "joints": COCO_17,
           "options": {"method": "mle", "lag": lag, "acceleration_sd": 5.0}})
}

/// A [`ring_session`] created over gRPC.
async fn ring_session_over_grpc(grpc: &mut Upose3dClient<Channel>, lag: u64) -> pb::SessionInfo {
    grpc.create_session(session_request(&ring_session(lag)))
        .await
        .expect("CreateSession")
        .into_inner()
}

/// (index, 3D) of every frame of stream answers.
fn stream_frames(replies: &[pb::SessionFramesReply]) -> Vec<(u64, Vec<f64>)> {
    replies
        .iter()
        .flat_map(|reply| match &reply.result {
            Some(pb::session_frames_reply::Result::Single(answer)) => answer
                .frames
                .iter()
                .map(|f| (f.index, pb_3d(f.frame.as_ref().expect("a frame"))))
                .collect::<Vec<_>>(),
            other => panic!("a one-person session answer: {other:?}"),
        })
        .collect()
}

#[tokio::test]
async fn a_session_stream_delivers_every_final_frame_once_in_order_as_http_sessions_do() {
    let server = grpc_server(ServerOptions::default());
    server.wait_ready().await;
    let mut grpc = client(&server).await;
    const FRAMES: usize = 24;
    const LAG: u64 = 3;

    // Appends of 1 to 3 frames, the last one flushing.
    let sizes = [1, 3, 1, 1, 3, 1, 2, 1, 3, 1, 1, 3, 1, 2];
    assert_eq!(sizes.iter().sum::<usize>(), FRAMES);
    let chunks: Vec<(usize, usize)> = sizes
        .iter()
        .scan(0, |first, &size| {
            let chunk = (*first, size);
            *first += size;
            Some(chunk)
        })
        .collect();

    // The HTTP session.
    let (status, info) = post_json(&server, "/v1/sessions", &ring_session(LAG)).await;
    assert_eq!(status, 201, "{info}");
    let http_id = info["id"].as_str().expect("id").to_string();
    let mut http_frames = Vec::new();
    for &(first, size) in &chunks {
        let flush = first + size == FRAMES;
        let body =
            json!({"first_index": first, "frames": moving_frames(first, size), "flush": flush});
        let (status, out) =
            post_json(&server, &format!("/v1/sessions/{http_id}/frames"), &body).await;
        assert_eq!(status, 200, "{out}");
        for frame in out["frames"].as_array().expect("frames") {
            http_frames.push((frame["index"].as_u64().expect("index"), json_3d(frame)));
        }
    }

    // The gRPC session: the same appends over a stream that is dropped halfway,
    // and a second stream that goes on where it stopped.
    let info = ring_session_over_grpc(&mut grpc, LAG).await;
    assert_eq!(info.lag, LAG as u32);
    const RESTART: usize = 7;
    let messages: Vec<pb::SessionAppend> = chunks
        .iter()
        .enumerate()
        .map(|(m, &(first, size))| {
            // Only the first message of each stream names the session.
            let id = if m == 0 || m == RESTART {
                info.id.as_str()
            } else {
                ""
            };
            keypoint_append(
                id,
                first as u64,
                &moving_frames(first, size),
                first + size == FRAMES,
            )
        })
        .collect();
    let mut replies = Vec::new();
    for half in [&messages[..RESTART], &messages[RESTART..]] {
        let mut answers = grpc
            .stream_session(tokio_stream::iter(half.to_vec()))
            .await
            .expect("StreamSession")
            .into_inner();
        while let Some(reply) = answers.message().await.expect("a stream answer") {
            replies.push(reply);
        }
    }
    assert_eq!(replies.len(), messages.len(), "one answer per message");
    let grpc_frames = stream_frames(&replies);
    let indices: Vec<u64> = grpc_frames.iter().map(|(i, _)| *i).collect();
    assert_eq!(
        indices,
        (0..FRAMES as u64).collect::<Vec<_>>(),
        "each frame once, in order"
    );
    assert_eq!(http_frames.len(), FRAMES);
    for ((hi, h), (gi, g)) in http_frames.iter().zip(&grpc_frames) {
        assert_eq!(hi, gi);
        assert_same(h, g, &format!("session frame {hi}"));
    }
    let state = session_state(&mut grpc, &info.id).await;
    assert_eq!((state.next_index, state.pending), (FRAMES as u64, 0));

    // A repeated index is refused with the HTTP body's code; nothing is kept.
    let refused = grpc
        .append_frames(keypoint_append(&info.id, 3, &moving_frames(3, 1), false))
        .await
        .expect_err("a repeated index");
    assert_eq!(refused.code(), Code::FailedPrecondition);
    assert_eq!(error_code(&refused), "frames_repeated");
    grpc.delete_session(pb::SessionId {
        id: info.id.clone(),
    })
    .await
    .expect("DeleteSession");
    let gone = grpc
        .get_session(pb::SessionId {
            id: info.id.clone(),
        })
        .await
        .expect_err("deleted");
    assert_eq!(
        (gone.code(), error_code(&gone).as_str()),
        (Code::NotFound, "session_not_found")
    );
}

#[tokio::test]
async fn a_stream_stops_reading_a_client_that_stops_reading() {
    let server = grpc_server(ServerOptions::default());
    server.wait_ready().await;
    let mut grpc = client(&server).await;
    let info = grpc
        .create_session(session_request(&json!({
            "cameras": ring_cameras(3), "joints": COCO_17, "options": {"method": "dlt", "lag": 0}})))
        .await
        .expect("CreateSession")
        .into_inner();
    const MESSAGES: usize = 400;
    const FRAMES_PER_MESSAGE: usize = 10;
    let messages: Vec<pb::SessionAppend> = (0..MESSAGES)
        .map(|m| {
            let first = m * FRAMES_PER_MESSAGE;
            let id = if m == 0 { info.id.as_str() } else { "" };
            keypoint_append(
                id,
                first as u64,
                &moving_frames(first, FRAMES_PER_MESSAGE),
                false,
            )
        })
        .collect();
    let mut answers = grpc
        .stream_session(tokio_stream::iter(messages))
        .await
        .expect("StreamSession")
        .into_inner();
    // Read nothing for a while: the server must stop taking frames, not buffer
    // answers. (The state is read over HTTP: this connection's window is full.)
    let next_index = || async {
        let (status, info) = server.get_json(&format!("/v1/sessions/{}", info.id)).await;
        assert_eq!(status, 200, "{info}");
        info["next_index"].as_u64().expect("next_index")
    };
    tokio::time::sleep(Duration::from_secs(3)).await;
    let stalled = next_index().await;
    tokio::time::sleep(Duration::from_secs(1)).await;
    assert_eq!(
        next_index().await,
        stalled,
        "no progress while the client reads nothing"
    );
    let total = (MESSAGES * FRAMES_PER_MESSAGE) as u64;
    eprintln!("the server stopped at frame {stalled} of {total} while the client read nothing");
    assert!(
        stalled < total,
        "the server stopped at {stalled} of {total} frames"
    );
    // Reading again: every answer arrives, each frame once, in order.
    let mut replies = Vec::new();
    while let Some(reply) = answers.message().await.expect("a stream answer") {
        replies.push(reply);
    }
    let indices: Vec<u64> = stream_frames(&replies)
        .into_iter()
        .map(|(i, _)| i)
        .collect();
    assert_eq!(indices, (0..total).collect::<Vec<_>>());
}

#[tokio::test]
async fn stream_errors_name_the_field_and_end_the_stream_without_losing_frames() {
    let server = grpc_server(ServerOptions::default());
    server.wait_ready().await;
    let mut grpc = client(&server).await;
    let info = ring_session_over_grpc(&mut grpc, 0).await;
    // The first message must name the session.
    let mut answers = grpc
        .stream_session(tokio_stream::iter(vec![keypoint_append(
            "",
            0,
            &moving_frames(0, 1),
            false,
        )]))
        .await
        .expect("StreamSession")
        .into_inner();
    let refused = answers.message().await.expect_err("no session named");
    assert_eq!(refused.code(), Code::InvalidArgument);
    assert_eq!(
        error_body(&refused).and_then(|b| b.error.field).as_deref(),
        Some("id")
    );
    // Good, good, skipped index: two answers, then the error; the session has 2 frames.
    let messages = vec![
        keypoint_append(&info.id, 0, &moving_frames(0, 1), false),
        keypoint_append("", 1, &moving_frames(1, 1), false),
        keypoint_append("", 5, &moving_frames(5, 1), false),
        keypoint_append("", 2, &moving_frames(2, 1), false),
    ];
    let mut answers = grpc
        .stream_session(tokio_stream::iter(messages))
        .await
        .expect("StreamSession")
        .into_inner();
    for _ in 0..2 {
        assert!(answers.message().await.expect("an answer").is_some());
    }
    let skipped = answers.message().await.expect_err("a skipped index");
    assert_eq!(
        (skipped.code(), error_code(&skipped).as_str()),
        (Code::FailedPrecondition, "frames_skipped")
    );
    let state = session_state(&mut grpc, &info.id).await;
    assert_eq!(state.next_index, 2);
    // Another session's id mid-stream is refused.
    let other = ring_session_over_grpc(&mut grpc, 0).await;
    let mut answers = grpc
        .stream_session(tokio_stream::iter(vec![
            keypoint_append(&info.id, 2, &moving_frames(2, 1), false),
            keypoint_append(&other.id, 0, &moving_frames(0, 1), false),
        ]))
        .await
        .expect("StreamSession")
        .into_inner();
    assert!(answers.message().await.expect("an answer").is_some());
    let mixed = answers.message().await.expect_err("another session's id");
    assert_eq!(mixed.code(), Code::InvalidArgument);
    // An unknown session.
    let unknown = grpc
        .append_frames(keypoint_append(
            "no-such-session",
            0,
            &moving_frames(0, 1),
            false,
        ))
        .await
        .expect_err("unknown");
    assert_eq!(
        (unknown.code(), error_code(&unknown).as_str()),
        (Code::NotFound, "session_not_found")
    );
    // A request the wire types refuse: the same field path as over HTTP.
    let mut bad = triangulate_request(&example("triangulate-request.json"));
    bad.frames[0].views[0].keypoints.pop();
    let invalid = grpc.triangulate(bad).await.expect_err("a missing keypoint");
    assert_eq!(invalid.code(), Code::InvalidArgument);
    let field = error_body(&invalid)
        .and_then(|b| b.error.field)
        .unwrap_or_default();
    assert!(field.starts_with("frames[0].views[0]"), "field {field}");
}

#[tokio::test]
async fn api_keys_health_and_metrics_cover_grpc() {
    const KEY: &str = "grpc-test-key-0123456789";
    let server = grpc_server(ServerOptions {
        env: vec![("UPOSE3D_API_KEYS".into(), KEY.into())],
        ..Default::default()
    });
    server.wait_ready().await;
    let channel = channel(&server).await;
    let request = triangulate_request(&example("triangulate-request.json"));
    let refused = Upose3dClient::new(channel.clone())
        .triangulate(request.clone())
        .await
        .expect_err("no key");
    assert_eq!(
        (refused.code(), error_code(&refused).as_str()),
        (Code::Unauthenticated, "unauthorized")
    );
    let mut keyed = Upose3dClient::with_interceptor(channel.clone(), |mut r: tonic::Request<()>| {
        r.metadata_mut().insert(
            "authorization",
            format!("Bearer {KEY}").parse().expect("metadata"),
        );
        Ok(r)
    });
    keyed.triangulate(request).await.expect("with the key");

    // Health: open without --auth-all; SERVING once ready; unknown services NOT_FOUND.
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    for service in ["", upose3d::api::grpc::SERVICE_NAME] {
        let answer = health
            .check(tonic_health::pb::HealthCheckRequest {
                service: service.into(),
            })
            .await
            .expect("Check")
            .into_inner();
        assert_eq!(
            answer.status,
            tonic_health::pb::health_check_response::ServingStatus::Serving as i32
        );
    }
    let unknown = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "no.such.Service".into(),
        })
        .await
        .expect_err("unknown service");
    assert_eq!(unknown.code(), Code::NotFound);

    let metrics = reqwest::Client::new()
        .get(server.url("/metrics"))
        .send()
        .await
        .expect("metrics")
        .text()
        .await
        .expect("text");
    for (route, status) in [("Triangulate", "401"), ("Triangulate", "200")] {
        let series = format!("route=\"/upose3d.v1.Upose3d/{route}\",status=\"{status}\"");
        assert!(metrics.contains(&series), "{series} in\n{metrics}");
    }
}

/// One gRPC message on the wire: the uncompressed flag, the length, the bytes.
fn grpc_frame(message: &impl prost::Message) -> Vec<u8> {
    let body = message.encode_to_vec();
    let mut framed = vec![0];
    framed.extend((body.len() as u32).to_be_bytes());
    framed.extend(body);
    framed
}

#[tokio::test]
async fn a_stream_that_stops_mid_message_keeps_the_whole_messages_before_it() {
    let server = grpc_server(ServerOptions::default());
    server.wait_ready().await;
    let mut grpc = client(&server).await;
    let info = ring_session_over_grpc(&mut grpc, 0).await;
    // A raw HTTP/2 client: one whole message, then the first bytes of a second
    // (its length prefix promises more) and the end of the stream.
    let address = server.grpc.clone().expect("gRPC address");
    let authority = address.trim_start_matches("http://").to_string();
    let tcp = tokio::net::TcpStream::connect(&authority)
        .await
        .expect("connect");
    let (h2, connection) = h2::client::handshake(tcp).await.expect("HTTP/2");
    tokio::spawn(connection);
    let mut h2 = h2.ready().await.expect("ready");
    let request = http::Request::builder()
        .method("POST")
        .uri(format!("{address}/upose3d.v1.Upose3d/StreamSession"))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .body(())
        .expect("request");
    let (response, mut send) = h2.send_request(request, false).expect("send");
    let whole = grpc_frame(&keypoint_append(&info.id, 0, &moving_frames(0, 1), false));
    let cut = grpc_frame(&keypoint_append("", 1, &moving_frames(1, 1), false));
    send.send_data(whole.into(), false).expect("whole message");
    send.send_data(cut[..cut.len() / 2].to_vec().into(), true)
        .expect("half a message, then the end");
    let mut body = response.await.expect("response").into_body();
    let mut received = Vec::new();
    while let Some(chunk) = body.data().await {
        let chunk = chunk.expect("data");
        let _ = body.flow_control().release_capacity(chunk.len());
        received.extend_from_slice(&chunk);
    }
    let trailers = body.trailers().await.expect("trailers").unwrap_or_default();
    // One answer, for the whole message (frame 0 final at lag 0), then an error status.
    assert!(received.len() > 5, "an answer");
    let length = u32::from_be_bytes([received[1], received[2], received[3], received[4]]) as usize;
    assert_eq!(received.len(), 5 + length, "exactly one answer");
    let reply = <pb::SessionFramesReply as prost::Message>::decode(&received[5..]).expect("reply");
    assert_eq!(
        stream_frames(&[reply])
            .into_iter()
            .map(|(i, _)| i)
            .collect::<Vec<_>>(),
        [0]
    );
    let status = trailers
        .get("grpc-status")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("0");
    assert_ne!(status, "0", "the cut message is an error: {trailers:?}");
    // The session holds exactly the whole message's frame, and goes on from it.
    assert_eq!(session_state(&mut grpc, &info.id).await.next_index, 1);
    grpc.append_frames(keypoint_append(&info.id, 1, &moving_frames(1, 1), false))
        .await
        .expect("the session goes on at frame 1");
}
