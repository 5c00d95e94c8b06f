//! Loopback load test of the release server on the shipped models (issue "Evaluation
//! and benchmark harness"): requests/s and latency percentiles of `/v1/triangulate`
//! (17 COCO joints, 4 and 8 views, T = 1 frame and T = a 9-frame clip per request,
//! method `upose3d`) and of `/v1/poses` (one frame of the four S00 fixture JPEGs,
//! base64 JSON), each bounded in time and in count; the server's peak RSS (VmHWM).
//!
//! ```text
//! cargo bench --bench http_load                        # writes docs/benchmarks/load.json
//! cargo bench --bench http_load -- --seconds 3         # a quick look
//! ```
//! Inputs: the held-out synthetic sets of `training/scripts/make_bench_sets.py`
//! (`--set4`, `--set8`). The client shares the machine with the server.
//!
//! Without `--bench` (as `cargo test --all-targets` runs it) it is a smoke test: a
//! few requests per scenario, exact synthetic bodies where the sets are missing, the
//! report in a temporary folder, and a failure on any error response.

#[path = "../tests/common/mod.rs"]
mod common;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use common::{image_views, memory_mib, percentile, repo_root, s00_frame_jpegs, Server};
use serde_json::{json, Value};

/// Samples of a set turned into distinct request bodies.
const BODIES_PER_SCENARIO: usize = 64;
/// Frames of the "clip" scenarios (the sets store 9 per sample).
const CLIP_FRAMES: usize = 9;
/// The rig of the `/v1/poses` fixture frames.
const RIG: &str = "s00";

struct Args {
    /// `--bench` given: the measured run; else the smoke test.
    measure: bool,
    set4: PathBuf,
    set8: PathBuf,
    seconds: f64,
    max_requests: usize,
    out: PathBuf,
}

fn parse_args() -> Args {
    let mut args = Args {
        measure: false,
        set4: repo_root().join("training/.cache/bench/synthetic_v1.json"),
        set8: repo_root().join("training/.cache/bench/scaling_v1_views8.json"),
        seconds: 10.0,
        max_requests: 20_000,
        out: repo_root().join("docs/benchmarks/load.json"),
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().unwrap_or_else(|| panic!("{flag} needs a value"));
        match flag.as_str() {
            "--set4" => args.set4 = PathBuf::from(value()),
            "--set8" => args.set8 = PathBuf::from(value()),
            "--seconds" => args.seconds = value().parse().expect("--seconds: a number"),
            "--max-requests" => {
                args.max_requests = value().parse().expect("--max-requests: a count")
            }
            "--out" => args.out = PathBuf::from(value()),
            "--bench" => args.measure = true,
            // `cargo test` hands every test binary its filters and flags.
            other => eprintln!("http_load: ignoring argument {other}"),
        }
    }
    if !args.measure {
        args.seconds = SMOKE_SECONDS;
        args.max_requests = SMOKE_REQUESTS;
        args.out =
            std::env::temp_dir().join(format!("upose3d-load-smoke-{}.json", std::process::id()));
    }
    args
}

/// The smoke test's bounds per scenario.
const SMOKE_SECONDS: f64 = 0.5;
const SMOKE_REQUESTS: usize = 6;

/// Exact projections of a 17-joint pose into a ring of cameras (the smoke test's
/// bodies when the benchmark sets are not there).
fn synthetic_bodies(views: usize, frames: usize) -> Vec<Vec<u8>> {
    let cameras = common::ring_cameras(views);
    let points = common::coco_pose(0);
    let frame = json!({"views": common::views_of(&cameras, &points)});
    vec![serde_json::to_vec(&json!({
        "cameras": cameras, "joints": common::COCO_17, "frames": vec![frame; frames],
        "options": {"method": "upose3d"}
    }))
    .expect("serialize")]
}

/// One scenario: which route, the bodies cycled through, the concurrency.
struct Scenario {
    name: String,
    route: &'static str,
    views: usize,
    frames_per_request: usize,
    concurrency: usize,
    bodies: Arc<Vec<Vec<u8>>>,
}

/// `/v1/triangulate` bodies from a benchmark set: `frames` centred on the scored frame.
fn triangulate_bodies(path: &Path, frames: usize) -> Vec<Vec<u8>> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| {
        panic!(
            "{}: {e} (make it with `.venv/bin/python training/scripts/make_bench_sets.py`)",
            path.display()
        )
    });
    let set: Value = serde_json::from_slice(&bytes).expect("benchmark JSON");
    let centre = set["centre_frame"].as_u64().expect("centre_frame") as usize;
    let start = centre - frames / 2;
    set["samples"]
        .as_array()
        .expect("samples")
        .iter()
        .take(BODIES_PER_SCENARIO)
        .map(|s| {
            let clip: Vec<Value> =
                s["frames"].as_array().expect("frames")[start..start + frames].to_vec();
            serde_json::to_vec(&json!({
                "cameras": s["cameras"], "joints": set["joints"], "frames": clip,
                "options": {"method": "upose3d"}
            }))
            .expect("serialize")
        })
        .collect()
}

/// One `/v1/poses` body: frame 50 of the four S00 cameras (tests/fixtures/blazepose).
fn poses_body() -> Vec<u8> {
    let views = image_views(&s00_frame_jpegs());
    serde_json::to_vec(&json!({"rig": RIG, "frames": [{"views": views}]})).expect("serialize")
}

/// A path as the report shows it: relative to the repository when inside it.
fn relative(path: &Path) -> String {
    path.strip_prefix(repo_root())
        .unwrap_or(path)
        .display()
        .to_string()
}

/// Runs one scenario to its time or count bound.
async fn run(server: &Server, scenario: &Scenario, seconds: f64, max_requests: usize) -> Value {
    let client = reqwest::Client::new();
    let url = server.url(scenario.route);
    let issued = Arc::new(AtomicUsize::new(0));
    let deadline = Instant::now() + Duration::from_secs_f64(seconds);
    let started = Instant::now();
    let mut workers = Vec::new();
    for worker in 0..scenario.concurrency {
        let (client, url, issued, bodies) = (
            client.clone(),
            url.clone(),
            Arc::clone(&issued),
            Arc::clone(&scenario.bodies),
        );
        workers.push(tokio::spawn(async move {
            let mut out = (Vec::new(), 0usize, 0usize);
            loop {
                let n = issued.fetch_add(1, Ordering::Relaxed);
                if n >= max_requests || Instant::now() >= deadline {
                    break;
                }
                let body = bodies[(n + worker) % bodies.len()].clone();
                let sent = Instant::now();
                let response = client
                    .post(&url)
                    .header("content-type", "application/json")
                    .body(body)
                    .send()
                    .await;
                let status = match response {
                    Ok(r) => {
                        let status = r.status().as_u16();
                        let _ = r.bytes().await;
                        status
                    }
                    Err(_) => 0,
                };
                match status {
                    200 => out.0.push(sent.elapsed().as_secs_f64() * 1e3),
                    429 => out.1 += 1,
                    _ => out.2 += 1,
                }
            }
            out
        }));
    }
    let (mut latency, mut rejected, mut errors) = (Vec::new(), 0, 0);
    for w in workers {
        let (l, r, e) = w.await.expect("worker");
        latency.extend(l);
        rejected += r;
        errors += e;
    }
    let elapsed = started.elapsed().as_secs_f64();
    latency.sort_by(f64::total_cmp);
    let ok = latency.len();
    let row = json!({
        "name": scenario.name, "route": scenario.route, "views": scenario.views,
        "joints": if scenario.route == "/v1/poses" { 33 } else { 17 },
        "frames_per_request": scenario.frames_per_request, "concurrency": scenario.concurrency,
        "ok": ok, "rejected_429": rejected, "errors": errors, "seconds": elapsed,
        "requests_per_s": ok as f64 / elapsed,
        "frames_per_s": (ok * scenario.frames_per_request) as f64 / elapsed,
        "latency_ms": {"p50": percentile(&latency, 0.5), "p90": percentile(&latency, 0.9),
                       "p99": percentile(&latency, 0.99), "max": latency.last()},
    });
    eprintln!(
        "  {:<28} c={} ok={ok:>6} 429={rejected} err={errors} {:>8.1} req/s p50 {:.2} ms p99 {:.2} ms",
        scenario.name,
        scenario.concurrency,
        row["requests_per_s"].as_f64().unwrap_or(0.0),
        row["latency_ms"]["p50"].as_f64().unwrap_or(f64::NAN),
        row["latency_ms"]["p99"].as_f64().unwrap_or(f64::NAN)
    );
    row
}

fn scenarios(args: &Args) -> Vec<Scenario> {
    let mut out = Vec::new();
    for (views, set) in [(4, &args.set4), (8, &args.set8)] {
        for frames in [1, CLIP_FRAMES] {
            let bodies = Arc::new(if set.is_file() || args.measure {
                triangulate_bodies(set, frames)
            } else {
                synthetic_bodies(views, frames)
            });
            for concurrency in [1, 4] {
                out.push(Scenario {
                    name: format!("triangulate {views}v T={frames}"),
                    route: "/v1/triangulate",
                    views,
                    frames_per_request: frames,
                    concurrency,
                    bodies: Arc::clone(&bodies),
                });
            }
        }
    }
    let poses = Arc::new(vec![poses_body()]);
    for concurrency in [1, 2] {
        out.push(Scenario {
            name: "poses 4v JPEG T=1".into(),
            route: "/v1/poses",
            views: 4,
            frames_per_request: 1,
            concurrency,
            bodies: Arc::clone(&poses),
        });
    }
    out
}

fn main() {
    let args = parse_args();
    common::bench_runtime().block_on(async {
        let server = common::shipped_quiet_server();
        let ready_after = server.wait_ready().await;
        common::register_s00_rig(&server, RIG).await;
        let pid = server.child.id();
        let (_, models) = server.get_json("/v1/models").await;
        let rss_ready = memory_mib(pid, "VmRSS:");
        eprintln!("server ready in {:.1} s, RSS {:.1} MiB", ready_after.as_secs_f64(), rss_ready.unwrap_or(f64::NAN));
        let load_start = upose3d::eval::report::load_average();
        let mut rows = Vec::new();
        for scenario in scenarios(&args) {
            rows.push(run(&server, &scenario, args.seconds, args.max_requests).await);
        }
        let peak = memory_mib(pid, "VmHWM:");
        let report = json!({
            "command": format!("cargo bench --bench http_load -- {}", std::env::args().skip(1).filter(|a| a != "--bench").collect::<Vec<_>>().join(" ")).trim().to_string(),
            "load_average": [load_start, upose3d::eval::report::load_average()],
            "unix_time": std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs()),
            "cpus": std::thread::available_parallelism().map_or(0, |n| n.get()),
            "bound": {"seconds_per_scenario": args.seconds, "max_requests_per_scenario": args.max_requests},
            "server": {"models": models["models"].as_array().map(|m| m.iter().map(|m| m["name"].clone()).collect::<Vec<_>>()),
                       "pool_size": 1, "log": "warn,upose3d::server=info"},
            "inputs": {"set4": relative(&args.set4), "set8": relative(&args.set8),
                       "poses": "tests/fixtures/blazepose/cam0{1..4}_f050.jpg (1920x1088 JPEG, base64 JSON)"},
            "server_rss_ready_mib": rss_ready,
            "server_peak_rss_mib": peak,
            "scenarios": rows,
        });
        if let Some(dir) = args.out.parent() {
            std::fs::create_dir_all(dir).expect("output folder");
        }
        std::fs::write(&args.out, serde_json::to_string_pretty(&report).expect("json") + "\n").expect("write report");
        eprintln!("server peak RSS {:.1} MiB; wrote {}", peak.unwrap_or(f64::NAN), args.out.display());
        if !args.measure {
            let rows = report["scenarios"].as_array().cloned().unwrap_or_default();
            let _ = std::fs::remove_file(&args.out);
            for row in rows {
                assert!(row["ok"].as_u64().unwrap_or(0) > 0 && row["errors"] == 0, "smoke test: {row}");
            }
        }
    });
}
