//! gRPC against HTTP, through the release server on the shipped models (issue
//! "Live capture"): the latency of one frame (p50, p99) as a single-frame
//! request (`/v1/triangulate`, `/v1/poses` vs the unary `Triangulate`, `Poses`)
//! and appended to a session (`POST /v1/sessions/{id}/frames` vs the unary
//! `AppendFrames` vs one message of a `StreamSession`, timed from sending it to
//! its answer), for 2D keypoints (17 COCO joints, 4 views) and for images (the
//! four S00 fixture JPEGs: base64 in JSON, bytes in protobuf).
//!
//! ```text
//! cargo bench --bench grpc                 # writes docs/benchmarks/grpc.json
//! ```
//! Without `--bench` (as `cargo test --all-targets` runs it) it is a smoke test:
//! a few frames per scenario, the report in a temporary folder, a failure on any
//! error answer or a frame answered twice or out of order.

#[path = "../tests/common/mod.rs"]
mod common;

use std::path::PathBuf;
use std::time::{Duration, Instant};

use common::grpc::{image_frame, keypoint_append, session_request, triangulate_request};
use common::{
    coco_pose, image_views, percentile, repo_root, ring_cameras, s00_frame_jpegs, views_of, COCO_17,
};
use serde_json::{json, Value};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;
use upose3d::api::grpc::pb::{self, upose3d_client::Upose3dClient};

/// The rig of the image fixtures.
const RIG: &str = "s00";

struct Args {
    measure: bool,
    frames: usize,
    out: PathBuf,
}

fn parse_args() -> Args {
    let measure = std::env::args().any(|a| a == "--bench");
    Args {
        measure,
        frames: if measure { 60 } else { 3 },
        out: if measure {
            repo_root().join("docs/benchmarks/grpc.json")
        } else {
            std::env::temp_dir().join(format!("upose3d-grpc-smoke-{}.json", std::process::id()))
        },
    }
}

fn json_image_frame(images: &[(String, Vec<u8>)]) -> Value {
    json!({"views": image_views(images)})
}

fn keypoint_frame(f: usize) -> Value {
    json!({"views": views_of(&ring_cameras(4), &coco_pose(f))})
}

fn ms(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1e3
}

fn summary(mut latency: Vec<f64>) -> Value {
    latency.sort_by(f64::total_cmp);
    json!({"count": latency.len(), "p50_ms": percentile(&latency, 0.5),
           "p99_ms": percentile(&latency, 0.99), "max_ms": latency.last()})
}

struct Clients {
    http: reqwest::Client,
    base: String,
    grpc: Upose3dClient<Channel>,
}

impl Clients {
    async fn post(&self, path: &str, body: &Value) -> (Value, f64) {
        let sent = Instant::now();
        let response = self
            .http
            .post(format!("{}{path}", self.base))
            .json(body)
            .send()
            .await
            .expect("POST");
        let status = response.status().as_u16();
        let out: Value = response.json().await.unwrap_or(Value::Null);
        assert!(status == 200 || status == 201, "{path}: {status} {out}");
        (out, ms(sent))
    }
}

/// The indices of the final frames of a session answer, checked to continue `next`.
fn take_reply(reply: &pb::SessionFramesReply, next: &mut u64) {
    let Some(pb::session_frames_reply::Result::Single(answer)) = &reply.result else {
        panic!("a one-person session answer: {reply:?}");
    };
    for frame in &answer.frames {
        assert_eq!(frame.index, *next, "in order, once");
        *next += 1;
    }
}

fn take_json(out: &Value, next: &mut u64) {
    for frame in out["frames"].as_array().expect("frames") {
        assert_eq!(frame["index"].as_u64(), Some(*next), "in order, once");
        *next += 1;
    }
}

/// Round trips of one message each over one stream: sent, then its answer read.
async fn stream_latency(
    grpc: &mut Upose3dClient<Channel>,
    messages: impl Iterator<Item = pb::SessionAppend>,
) -> Vec<f64> {
    let (outbound, receiver) = mpsc::channel(1);
    let mut answers = grpc
        .stream_session(ReceiverStream::new(receiver))
        .await
        .expect("StreamSession")
        .into_inner();
    let (mut latency, mut next) = (Vec::new(), 0);
    for message in messages {
        let sent = Instant::now();
        outbound.send(message).await.expect("stream open");
        let reply = answers
            .message()
            .await
            .expect("an answer")
            .expect("not ended");
        latency.push(ms(sent));
        take_reply(&reply, &mut next);
    }
    latency
}

fn print_row(row: &Value) {
    let cell = |key: &str| {
        let p = |q: &str| row[key][q].as_f64().unwrap_or(f64::NAN);
        format!("{:>7.2} / {:>7.2}", p("p50_ms"), p("p99_ms"))
    };
    eprintln!("  {}", row["name"].as_str().unwrap_or("?"));
    for key in [
        "http_request",
        "grpc_request",
        "http_append",
        "grpc_append",
        "grpc_stream",
    ] {
        eprintln!("    {key:<14} p50 / p99 ms {}", cell(key));
    }
}

/// One frame per append over HTTP, per unary `AppendFrames`, and per stream
/// message, `frames` times each (a new session each).
async fn session_latency(
    clients: &mut Clients,
    session: &Value,
    http_frame: impl Fn(usize) -> Value,
    grpc_append: impl Fn(&str, usize) -> pb::SessionAppend,
    frames: usize,
) -> [Vec<f64>; 3] {
    let (info, _) = clients.post("/v1/sessions", session).await;
    let id = info["id"].as_str().expect("id").to_string();
    let (mut http_append, mut next) = (Vec::new(), 0);
    for f in 0..frames {
        let body = json!({"frames": [http_frame(f)]});
        let (out, elapsed) = clients
            .post(&format!("/v1/sessions/{id}/frames"), &body)
            .await;
        take_json(&out, &mut next);
        http_append.push(elapsed);
    }
    let id = grpc_session(clients, session).await;
    let (mut unary_append, mut next) = (Vec::new(), 0);
    for f in 0..frames {
        let message = grpc_append(&id, f);
        let sent = Instant::now();
        let reply = clients
            .grpc
            .append_frames(message)
            .await
            .expect("AppendFrames");
        unary_append.push(ms(sent));
        take_reply(&reply.into_inner(), &mut next);
    }
    let id = grpc_session(clients, session).await;
    let messages: Vec<_> = (0..frames)
        .map(|f| grpc_append(if f == 0 { &id } else { "" }, f))
        .collect();
    let stream = stream_latency(&mut clients.grpc, messages.into_iter()).await;
    [http_append, unary_append, stream]
}

async fn grpc_session(clients: &mut Clients, session: &Value) -> String {
    let info = clients.grpc.create_session(session_request(session)).await;
    info.expect("CreateSession").into_inner().id
}

fn row(name: String, requests: [Vec<f64>; 2], appends: [Vec<f64>; 3]) -> Value {
    let [http_request, grpc_request] = requests;
    let [http_append, grpc_append, grpc_stream] = appends;
    json!({"name": name, "http_request": summary(http_request),
           "grpc_request": summary(grpc_request), "http_append": summary(http_append),
           "grpc_append": summary(grpc_append), "grpc_stream": summary(grpc_stream)})
}

async fn keypoints(clients: &mut Clients, method: &str, frames: usize) -> Value {
    let request = |f: usize| {
        json!({"cameras": ring_cameras(4), "joints": COCO_17,
               "frames": [keypoint_frame(f)], "options": {"method": method}})
    };
    let session =
        json!({"cameras": ring_cameras(4), "joints": COCO_17, "options": {"method": method}});
    let (mut http_request, mut grpc_request) = (Vec::new(), Vec::new());
    for f in 0..frames {
        http_request.push(clients.post("/v1/triangulate", &request(f)).await.1);
        let message = triangulate_request(&request(f));
        let sent = Instant::now();
        clients
            .grpc
            .triangulate(message)
            .await
            .expect("Triangulate");
        grpc_request.push(ms(sent));
    }
    let append =
        |id: &str, f: usize| keypoint_append(id, f as u64, &json!([keypoint_frame(f)]), false);
    let appends = session_latency(clients, &session, keypoint_frame, append, frames).await;
    row(
        format!("keypoints 4v, {method}"),
        [http_request, grpc_request],
        appends,
    )
}

async fn image_rows(clients: &mut Clients, method: &str, frames: usize) -> Value {
    let images = s00_frame_jpegs();
    let json_frame = json_image_frame(&images);
    let request = json!({"rig": RIG, "frames": [json_frame], "options": {"method": method}});
    let session = json!({"rig": RIG, "options": {"method": method}});
    let grpc_poses = || pb::PosesRequest {
        rig: Some(RIG.into()),
        frames: vec![image_frame(&images)],
        options: Some(pb::PosesOptions {
            method: method.into(),
            ..Default::default()
        }),
        ..Default::default()
    };
    let (mut http_request, mut grpc_request) = (Vec::new(), Vec::new());
    for _ in 0..frames {
        http_request.push(clients.post("/v1/poses", &request).await.1);
        let message = grpc_poses();
        let sent = Instant::now();
        clients.grpc.poses(message).await.expect("Poses");
        grpc_request.push(ms(sent));
    }
    let append = |id: &str, f: usize| pb::SessionAppend {
        id: id.into(),
        frames: Some(pb::session_append::Frames::Images(
            pb::SessionImageFramesRequest {
                first_index: Some(f as u64),
                frames: vec![image_frame(&images)],
                flush: false,
            },
        )),
    };
    let appends = session_latency(clients, &session, |_| json_frame.clone(), append, frames).await;
    row(
        format!("images 4v, {method}"),
        [http_request, grpc_request],
        appends,
    )
}

fn main() {
    let args = parse_args();
    common::bench_runtime().block_on(async {
        let server = common::shipped_quiet_server_with(&["--grpc-port", "0"]);
        server.wait_ready().await;
        common::register_s00_rig(&server, RIG).await;
        let grpc = Upose3dClient::new(common::grpc::channel(&server).await);
        let mut clients = Clients { http: reqwest::Client::new(), base: server.base.clone(), grpc };
        let load_start = upose3d::eval::report::load_average();
        let mut rows = Vec::new();
        for method in ["mle", "upose3d"] {
            rows.push(keypoints(&mut clients, method, args.frames).await);
        }
        for method in ["mle", "upose3d"] {
            rows.push(image_rows(&mut clients, method, args.frames).await);
        }
        rows.iter().for_each(print_row);
        let report = json!({
            "command": "cargo bench --bench grpc",
            "load_average": [load_start, upose3d::eval::report::load_average()],
            "cpus": std::thread::available_parallelism().map_or(0, |n| n.get()),
            "unix_time": std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(Duration::ZERO, |d| d).as_secs(),
            "inputs": {"images": "tests/fixtures/blazepose/cam0{1..4}_f050.jpg (base64 in JSON, bytes in protobuf; one frame)",
                       "keypoints": "exact projections of tests/common coco_pose(f) into 4 ring cameras, 17 joints"},
            "timed": "client-side, from sending a request (or a stream message) to its whole answer; one client, one at a time",
            "latency": rows,
        });
        if let Some(dir) = args.out.parent() {
            std::fs::create_dir_all(dir).expect("output folder");
        }
        std::fs::write(&args.out, serde_json::to_string_pretty(&report).expect("json") + "\n").expect("write");
        eprintln!("wrote {}", args.out.display());
        if !args.measure {
            let _ = std::fs::remove_file(&args.out);
        }
    });
}
