//! Sessions against one-off requests, through the release server on the shipped
//! models (issue "Live capture"): the latency of one frame appended to a session
//! (p50, p99) against the same frame as a single-frame request, for images (the
//! four S00 fixture JPEGs) and for 2D keypoints (17 COCO joints, 4 views); the
//! server's memory over a 10-minute session at 30 fps (18,000 appends); and 100
//! sessions open at once, fed concurrently, against the documented per-session cap.
//!
//! ```text
//! cargo bench --bench sessions                 # writes docs/benchmarks/sessions.json
//! ```
//! Without `--bench` (as `cargo test --all-targets` runs it) it is a smoke test:
//! a few frames per scenario, the report in a temporary folder, a failure on any
//! error answer or a frame answered twice or out of order.

#[path = "../tests/common/mod.rs"]
mod common;

use std::path::PathBuf;
use std::time::{Duration, Instant};

use common::{
    coco_pose, image_views, memory_mib, percentile, repo_root, ring_cameras, s00_frame_jpegs,
    views_of, COCO_17,
};
use serde_json::{json, Value};
use upose3d::session::MAX_SESSION_BYTES;

/// The rig of the image fixtures.
const RIG: &str = "s00";
/// Frames of the soak: ten minutes at 30 fps.
const SOAK_FRAMES: usize = 10 * 60 * 30;
/// Frames between two memory readings of the soak.
const SOAK_SAMPLE_EVERY: usize = 1_800;
/// Sessions open at once, and frames fed to each.
const CONCURRENT_SESSIONS: usize = 100;
const FRAMES_PER_CONCURRENT_SESSION: usize = 120;
/// Clients feeding the concurrent sessions.
const CLIENTS: usize = 4;

struct Args {
    measure: bool,
    latency_frames: usize,
    soak_frames: usize,
    out: PathBuf,
}

fn parse_args() -> Args {
    let measure = std::env::args().any(|a| a == "--bench");
    Args {
        measure,
        latency_frames: if measure { 60 } else { 3 },
        soak_frames: if measure { SOAK_FRAMES } else { 200 },
        out: if measure {
            repo_root().join("docs/benchmarks/sessions.json")
        } else {
            std::env::temp_dir().join(format!(
                "upose3d-sessions-smoke-{}.json",
                std::process::id()
            ))
        },
    }
}

fn keypoint_frame(f: usize) -> Value {
    json!({"views": views_of(&ring_cameras(4), &coco_pose(f))})
}

struct Client {
    http: reqwest::Client,
    server_base: String,
}

impl Client {
    async fn post(&self, path: &str, body: &Value) -> (u16, Value, f64) {
        let sent = Instant::now();
        let response = self
            .http
            .post(format!("{}{path}", self.server_base))
            .json(body)
            .send()
            .await
            .expect("POST");
        let status = response.status().as_u16();
        let out = response.json().await.unwrap_or(Value::Null);
        (status, out, sent.elapsed().as_secs_f64() * 1e3)
    }

    async fn session(&self, body: &Value) -> String {
        let (status, out, _) = self.post("/v1/sessions", body).await;
        assert_eq!(status, 201, "{out}");
        out["id"].as_str().expect("id").to_string()
    }
}

/// Checks an append's answer continues the session's answered frames in order.
fn take_answer(out: &Value, next: &mut u64) {
    for frame in out["frames"].as_array().expect("frames") {
        assert_eq!(frame["index"].as_u64(), Some(*next), "in order, once");
        *next += 1;
    }
}

fn summary(mut latency: Vec<f64>) -> Value {
    latency.sort_by(f64::total_cmp);
    json!({"count": latency.len(), "p50_ms": percentile(&latency, 0.5),
           "p99_ms": percentile(&latency, 0.99), "max_ms": latency.last()})
}

/// One frame per request against one frame per append, `frames` times each.
async fn latency(
    client: &Client,
    name: &str,
    route: &str,
    request: Value,
    session: Value,
    frame: impl Fn(usize) -> Value,
    frames: usize,
) -> Value {
    let mut single = Vec::new();
    for f in 0..frames {
        let mut body = request.clone();
        body["frames"] = json!([frame(f)]);
        let (status, out, ms) = client.post(route, &body).await;
        assert_eq!(status, 200, "{name}: {out}");
        single.push(ms);
    }
    let id = client.session(&session).await;
    let (mut appended, mut next) = (Vec::new(), 0);
    for f in 0..frames {
        let (status, out, ms) = client
            .post(
                &format!("/v1/sessions/{id}/frames"),
                &json!({"frames": [frame(f)]}),
            )
            .await;
        assert_eq!(status, 200, "{name}: {out}");
        take_answer(&out, &mut next);
        appended.push(ms);
    }
    let row = json!({"name": name, "single_frame_request": summary(single), "session_append": summary(appended),
                     "session_options": session["options"]});
    eprintln!(
        "  {name:<34} request p50 {:>7.2} p99 {:>7.2} ms | append p50 {:>7.2} p99 {:>7.2} ms",
        row["single_frame_request"]["p50_ms"]
            .as_f64()
            .unwrap_or(f64::NAN),
        row["single_frame_request"]["p99_ms"]
            .as_f64()
            .unwrap_or(f64::NAN),
        row["session_append"]["p50_ms"].as_f64().unwrap_or(f64::NAN),
        row["session_append"]["p99_ms"].as_f64().unwrap_or(f64::NAN)
    );
    row
}

/// One long session of keypoint frames; the server's RSS every `SOAK_SAMPLE_EVERY` frames.
async fn soak(client: &Client, pid: u32, frames: usize) -> Value {
    let options = json!({"method": "dlt", "lag": 8, "history": 16});
    let id = client
        .session(&json!({"cameras": ring_cameras(4), "joints": COCO_17, "options": options}))
        .await;
    let bodies: Vec<Value> = (0..64)
        .map(|f| json!({"frames": [keypoint_frame(f)]}))
        .collect();
    let (mut samples, mut latency, mut next) = (Vec::new(), Vec::new(), 0);
    let started = Instant::now();
    for f in 0..frames {
        let (status, out, ms) = client
            .post(
                &format!("/v1/sessions/{id}/frames"),
                &bodies[f % bodies.len()],
            )
            .await;
        assert_eq!(status, 200, "soak frame {f}: {out}");
        take_answer(&out, &mut next);
        latency.push(ms);
        if (f + 1) % SOAK_SAMPLE_EVERY.min(frames) == 0 {
            let info = client_info(client, &id).await;
            samples.push(
                json!({"frames": f + 1, "server_rss_mib": memory_mib(pid, "VmRSS:"),
                                "buffered_frames": info["buffered"]}),
            );
        }
    }
    let seconds = started.elapsed().as_secs_f64();
    let rss: Vec<f64> = samples
        .iter()
        .filter_map(|s| s["server_rss_mib"].as_f64())
        .collect();
    let row = json!({"frames": frames, "options": options, "seconds": seconds, "samples": samples,
                     "rss_first_mib": rss.first(), "rss_last_mib": rss.last(),
                     "rss_max_mib": rss.iter().copied().fold(f64::NAN, f64::max),
                     "append": summary(latency)});
    eprintln!(
        "  soak {frames} frames in {seconds:.0} s: RSS {:.1} → {:.1} MiB (max {:.1})",
        row["rss_first_mib"].as_f64().unwrap_or(f64::NAN),
        row["rss_last_mib"].as_f64().unwrap_or(f64::NAN),
        row["rss_max_mib"].as_f64().unwrap_or(f64::NAN)
    );
    row
}

async fn client_info(client: &Client, id: &str) -> Value {
    let response = client
        .http
        .get(format!("{}/v1/sessions/{id}", client.server_base))
        .send()
        .await
        .expect("GET");
    response.json().await.unwrap_or(Value::Null)
}

/// `CONCURRENT_SESSIONS` sessions fed by `CLIENTS` concurrent clients.
async fn concurrent(client: &Client, pid: u32, frames: usize) -> Value {
    let rss_before = memory_mib(pid, "VmRSS:");
    let options = json!({"method": "mle", "lag": 8, "history": 16});
    let mut ids = Vec::new();
    for _ in 0..CONCURRENT_SESSIONS {
        ids.push(
            client
                .session(
                    &json!({"cameras": ring_cameras(4), "joints": COCO_17, "options": options}),
                )
                .await,
        );
    }
    let started = Instant::now();
    let mut workers = Vec::new();
    for c in 0..CLIENTS {
        let mine: Vec<String> = ids.iter().skip(c).step_by(CLIENTS).cloned().collect();
        let client = Client {
            http: client.http.clone(),
            server_base: client.server_base.clone(),
        };
        workers.push(tokio::spawn(async move {
            let mut next = vec![0u64; mine.len()];
            let mut latency = Vec::new();
            for f in 0..frames {
                let body = json!({"frames": [keypoint_frame(f)]});
                for (s, id) in mine.iter().enumerate() {
                    let (status, out, ms) = client
                        .post(&format!("/v1/sessions/{id}/frames"), &body)
                        .await;
                    assert_eq!(status, 200, "{out}");
                    take_answer(&out, &mut next[s]);
                    latency.push(ms);
                }
            }
            latency
        }));
    }
    let mut latency = Vec::new();
    for w in workers {
        latency.extend(w.await.expect("client"));
    }
    let seconds = started.elapsed().as_secs_f64();
    let rss_after = memory_mib(pid, "VmRSS:");
    let mut buffered = 0;
    for id in &ids {
        buffered += client_info(client, id).await["buffered"]
            .as_u64()
            .unwrap_or(0);
    }
    let row = json!({
        "sessions": CONCURRENT_SESSIONS, "clients": CLIENTS, "frames_per_session": frames,
        "options": options, "seconds": seconds,
        "appends_per_s": (CONCURRENT_SESSIONS * frames) as f64 / seconds,
        "append": summary(latency),
        "server_rss_before_mib": rss_before, "server_rss_after_mib": rss_after,
        "buffered_frames_total": buffered,
        "documented_cap_mib": (CONCURRENT_SESSIONS * MAX_SESSION_BYTES) as f64 / (1 << 20) as f64,
    });
    eprintln!(
        "  {CONCURRENT_SESSIONS} sessions × {frames} frames in {seconds:.1} s: RSS {:.1} → {:.1} MiB (cap {:.0} MiB)",
        rss_before.unwrap_or(f64::NAN),
        rss_after.unwrap_or(f64::NAN),
        row["documented_cap_mib"].as_f64().unwrap_or(f64::NAN)
    );
    row
}

fn main() {
    let args = parse_args();
    common::bench_runtime().block_on(async {
        let server = common::shipped_quiet_server();
        server.wait_ready().await;
        common::register_s00_rig(&server, RIG).await;
        let pid = server.child.id();
        let client = Client { http: reqwest::Client::new(), server_base: server.base.clone() };
        let load_start = upose3d::eval::report::load_average();
        let images = image_views(&s00_frame_jpegs());
        let image_frame = |_f: usize| json!({"views": images});
        let rig_request = |method: &str| json!({"rig": RIG, "options": {"method": method}});
        let inline = |options: Value| json!({"cameras": ring_cameras(4), "joints": COCO_17, "options": options});
        let n = args.latency_frames;
        let mut rows = Vec::new();
        for method in ["mle", "upose3d"] {
            rows.push(latency(&client, &format!("images 4v, {method}"), "/v1/poses",
                rig_request(method), rig_request(method), image_frame, n).await);
        }
        for (name, options, session) in [
            ("keypoints 4v, mle", json!({"method": "mle"}), json!({"method": "mle"})),
            ("keypoints 4v, upose3d", json!({"method": "upose3d"}), json!({"method": "upose3d"})),
            ("keypoints 4v, mle + temporal lag 8", json!({"method": "mle", "acceleration_sd": 2.0}),
             json!({"method": "mle", "acceleration_sd": 2.0, "lag": 8, "history": 16})),
        ] {
            rows.push(latency(&client, name, "/v1/triangulate", inline(options), inline(session), keypoint_frame, n).await);
        }
        let soak = soak(&client, pid, args.soak_frames).await;
        let concurrent = concurrent(&client, pid, if args.measure { FRAMES_PER_CONCURRENT_SESSION } else { 2 }).await;
        let report = json!({
            "command": "cargo bench --bench sessions",
            "load_average": [load_start, upose3d::eval::report::load_average()],
            "cpus": std::thread::available_parallelism().map_or(0, |n| n.get()),
            "unix_time": std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(Duration::ZERO, |d| d).as_secs(),
            "inputs": {"images": "tests/fixtures/blazepose/cam0{1..4}_f050.jpg (base64 JSON, one frame)",
                       "keypoints": "exact projections of tests/common coco_pose(f) into 4 ring cameras, 17 joints"},
            "max_session_bytes": MAX_SESSION_BYTES,
            "latency": rows, "soak": soak, "concurrent": concurrent,
            "server_peak_rss_mib": memory_mib(pid, "VmHWM:"),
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
