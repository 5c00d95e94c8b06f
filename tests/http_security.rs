//! Hardening through the real server: bearer-key authentication (401 with the
//! error body, open health and metrics unless `--auth-all`, keys never logged),
//! and crash safety of the rig store (`kill -9` during `PUT /v1/rigs/{id}`
//! leaves the old or the new rig, never a broken file).

mod common;

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use common::{Server, ServerOptions};
use serde_json::{json, Value};

const KEY: &str = "studio-key-0123456789abcdef";

fn keyed_server(extra: &[&str]) -> Server {
    let mut options = ServerOptions::default().arg("--api-keys", KEY);
    for flag in extra {
        options.args.push((*flag).to_string());
    }
    Server::start_with(options)
}

async fn status_of(request: reqwest::RequestBuilder) -> (u16, Value, reqwest::header::HeaderMap) {
    let response = request.send().await.expect("request");
    let status = response.status().as_u16();
    let headers = response.headers().clone();
    (
        status,
        response.json().await.unwrap_or(Value::Null),
        headers,
    )
}

#[tokio::test]
async fn without_the_key_work_routes_answer_401_and_health_stays_open() {
    let server = keyed_server(&[]);
    server.wait_ready().await;
    let client = reqwest::Client::new();
    let (status, body, headers) = status_of(client.get(server.url("/v1/rigs"))).await;
    assert_eq!(status, 401, "{body}");
    assert_eq!(body["error"]["code"], "unauthorized");
    assert_eq!(headers["www-authenticate"], "Bearer");
    let (status, _, _) = status_of(
        client
            .get(server.url("/v1/rigs"))
            .bearer_auth("wrong-key-0123456789abcdef"),
    )
    .await;
    assert_eq!(status, 401);
    let (status, body, _) = status_of(client.get(server.url("/v1/rigs")).bearer_auth(KEY)).await;
    assert_eq!(status, 200, "{body}");
    let (status, _, _) = status_of(client.get(server.url("/v1/models"))).await;
    assert_eq!(status, 401, "model details need a key");
    let (status, _, _) =
        status_of(client.post(server.url("/v1/triangulate")).json(&json!({}))).await;
    assert_eq!(status, 401, "rejected before the body is read");
    for open in ["/health/live", "/health/ready", "/metrics"] {
        let response = client.get(server.url(open)).send().await.expect("GET");
        assert_eq!(response.status(), 200, "{open} stays open");
    }
    let log = server.drain_log().join("\n");
    assert!(!log.contains(KEY), "the key never reaches the log");
}

#[tokio::test]
async fn auth_all_protects_health_and_metrics_too() {
    let server = keyed_server(&["--auth-all"]);
    let client = reqwest::Client::new();
    // wait_ready would be refused: poll with the key.
    let started = std::time::Instant::now();
    loop {
        let r = client
            .get(server.url("/health/ready"))
            .bearer_auth(KEY)
            .send()
            .await;
        if r.is_ok_and(|r| r.status() == 200) {
            break;
        }
        assert!(started.elapsed() < Duration::from_secs(60), "not ready");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    for path in ["/health/live", "/metrics", "/openapi.json"] {
        let (status, _, _) = status_of(client.get(server.url(path))).await;
        assert_eq!(status, 401, "{path}");
    }
}

#[test]
fn a_short_key_stops_the_server_with_a_message() {
    let dir = tempfile::tempdir().expect("tempdir");
    let output = common::command(&common::fixture_models(), dir.path())
        .args(["--api-keys", "short"])
        .output()
        .expect("run");
    assert!(!output.status.success());
    let text = String::from_utf8_lossy(&output.stderr).to_string()
        + &String::from_utf8_lossy(&output.stdout);
    assert!(text.contains("shorter than 16"), "{text}");
    assert!(
        !text.contains("short\""),
        "the key itself is not echoed: {text}"
    );
}

/// A rig of `cameras` cameras whose translation marks the `version`.
fn rig(cameras: usize, version: f64) -> Value {
    let cameras: Vec<Value> = (0..cameras)
        .map(|i| {
            json!({"name": format!("cam{i:02}"), "width": 1920, "height": 1080,
                   "K": [[1000.0, 0.0, 959.5], [0.0, 1000.0, 539.5], [0.0, 0.0, 1.0]],
                   "distortion": {"model": "opencv", "coefficients": [0.01, -0.02, 0.0, 0.0, 0.001]},
                   "rvec": [0.0, 0.1 * i as f64, 0.0], "t": [version, 0.0, 4000.0], "units": "mm"})
        })
        .collect();
    json!({"cameras": cameras})
}

#[tokio::test]
async fn kill_9_during_rig_writes_leaves_the_old_or_the_new_rig() {
    const ROUNDS: u64 = 8;
    const WRITES_TIMEOUT: Duration = Duration::from_secs(60);
    let data = tempfile::tempdir().expect("data dir");
    let (old, new) = (rig(64, 1.0), rig(64, 2.0));
    for round in 0..ROUNDS {
        let server = Server::start_with(
            ServerOptions::default().arg("--data-dir", data.path().to_str().expect("utf8 path")),
        );
        server.wait_ready().await;
        let client = reqwest::Client::new();
        let url = server.url("/v1/rigs/studio");
        let response = client.put(&url).json(&old).send().await.expect("PUT old");
        assert!(response.status().is_success());
        // Keep overwriting old ↔ new while the process is killed at a varying moment:
        // after `round + 1` completed overwrites (so the kill always lands among
        // writes, however slow the disk), plus a delay that moves it through a write.
        let completed = Arc::new(AtomicU64::new(0));
        let writer = {
            let (client, url, old, new) = (client.clone(), url.clone(), old.clone(), new.clone());
            let completed = Arc::clone(&completed);
            tokio::spawn(async move {
                for i in 0u64.. {
                    let body = if i % 2 == 0 { &new } else { &old };
                    match client.put(&url).json(body).send().await {
                        Ok(r) if r.status().is_success() => {
                            completed.fetch_add(1, Ordering::SeqCst);
                        }
                        _ => break,
                    }
                }
            })
        };
        let started = Instant::now();
        while completed.load(Ordering::SeqCst) <= round {
            assert!(
                started.elapsed() < WRITES_TIMEOUT,
                "round {round}: fewer than {} overwrites in {WRITES_TIMEOUT:?}",
                round + 1
            );
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
        tokio::time::sleep(Duration::from_millis(3 * round)).await;
        server.signal("KILL");
        writer.await.expect("writer");
        let written = completed.load(Ordering::SeqCst);
        println!("round {round}: killed after {written} completed overwrites");
        drop(server);
        let store =
            upose3d::rigs::FileRigStore::open(data.path()).expect("the store opens after kill -9");
        let cameras = store.get("studio").expect("the rig is there");
        let t0 = cameras[0].translation[0];
        assert!(
            t0 == 1.0 || t0 == 2.0,
            "round {round}: a whole old or new rig, t = {t0}"
        );
        assert_eq!(cameras.len(), 64, "round {round}: complete");
        assert!(
            cameras.iter().all(|c| c.translation[0] == t0),
            "round {round}: not a mix"
        );
    }
}
