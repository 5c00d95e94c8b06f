//! Two `upose3d serve` replicas on one PostgreSQL rig store (`--rig-store
//! postgres://…`): a rig written through one is read through the other, and a
//! replica whose database goes away (the network to it cut, or the PostgreSQL
//! server stopped) answers 503 on readiness and on rig calls (never a 500, never
//! a crash), keeps serving requests that carry their cameras, and recovers when
//! the database is back.

mod common;

use std::time::{Duration, Instant};

use common::postgres::{admin_url, Proxy, TestDatabase};
use common::{ring_cameras, Server, ServerOptions};
use serde_json::{json, Value};

fn replica(store_url: &str) -> Server {
    Server::start_with(ServerOptions {
        env: vec![("UPOSE3D_RIG_STORE".into(), store_url.into())],
        ..ServerOptions::default()
    })
}

async fn put_rig(server: &Server, id: &str, cameras: &[Value]) -> (u16, Value) {
    let r = reqwest::Client::new()
        .put(server.url(&format!("/v1/rigs/{id}")))
        .json(&json!({ "cameras": cameras }))
        .send()
        .await
        .expect("PUT");
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

/// Polls `path` until it answers `status` with a body that contains `text`
/// (or fails the test after `within`).
async fn wait_for(server: &Server, path: &str, status: u16, text: &str, within: Duration) -> Value {
    let deadline = Instant::now() + within;
    loop {
        let (got, body) = server.get_json(path).await;
        if got == status && body.to_string().contains(text) {
            return body;
        }
        assert!(
            Instant::now() < deadline,
            "{path}: still {got} ({body}) after {within:?}, wanted {status} with `{text}`"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Waits until readiness answers 503 for the rig store; its body.
async fn store_down(server: &Server) -> Value {
    wait_for(
        server,
        "/health/ready",
        503,
        "rig store",
        Duration::from_secs(15),
    )
    .await
}

#[tokio::test]
async fn replicas_share_rigs_and_one_whose_database_is_gone_answers_503_then_recovers() {
    let Some(admin) = admin_url() else { return };
    let database = TestDatabase::create(&admin).await;
    let proxy = Proxy::start(&database.url).await;
    let a = replica(&database.url);
    let b = replica(&database.url_through(&proxy));
    a.wait_ready().await;
    b.wait_ready().await;

    let cameras = ring_cameras(4);
    let (status, rig) = put_rig(&a, "stage-1", &cameras).await;
    assert_eq!(status, 201, "{rig}");
    let (status, read) = b.get_json("/v1/rigs/stage-1").await;
    assert_eq!(status, 200, "{read}");
    assert_eq!(read["cameras"], rig["cameras"]);
    let (status, rewritten) = put_rig(&b, "stage-1", &cameras[..3]).await;
    assert_eq!((status, rewritten["version"].as_u64()), (200, Some(2)));
    let (_, listed) = a.get_json("/v1/rigs").await;
    assert_eq!(listed["rigs"][0]["version"], 2, "{listed}");
    assert_eq!(
        listed["rigs"][0]["cameras"].as_array().map(Vec::len),
        Some(3)
    );

    proxy.cut();
    let body = store_down(&b).await;
    assert!(!body.to_string().contains("password"), "{body}");
    let (status, body) = b.get_json("/v1/rigs/stage-1").await;
    assert_eq!(status, 503, "{body}");
    assert_eq!(body["error"]["code"], "rig_store_unavailable", "{body}");
    let (status, body) = put_rig(&b, "stage-2", &cameras).await;
    assert_eq!(status, 503, "a write while the store is down: {body}");
    assert_eq!(
        b.get_json("/health/live").await.0,
        200,
        "alive, not restarted"
    );
    // A request that carries its cameras needs no store.
    let points: Vec<[f64; 3]> = vec![[0.0, 0.0, 0.0], [0.1, 0.2, 0.05]];
    let request = json!({
        "cameras": cameras,
        "joints": ["a", "b"],
        "frames": [{"views": common::views_of(&cameras, &points)}],
    });
    let (status, body) = common::post_json(&b, "/v1/triangulate", &request).await;
    assert_eq!(status, 200, "{body}");
    // The other replica never lost its database.
    assert_eq!(a.get_json("/health/ready").await.0, 200);

    proxy.restore().await;
    wait_for(&b, "/health/ready", 200, "ready", Duration::from_secs(20)).await;
    let (status, read) = b.get_json("/v1/rigs/stage-1").await;
    assert_eq!((status, read["version"].as_u64()), (200, Some(2)), "{read}");
    let (status, _) = b.get_json("/v1/rigs/stage-2").await;
    assert_eq!(
        status, 404,
        "the write refused during the outage wrote nothing"
    );
    let (status, body) = put_rig(&b, "stage-2", &cameras).await;
    assert_eq!(status, 201, "{body}");
    assert_eq!(a.get_json("/v1/rigs/stage-2").await.0, 200);
}

#[tokio::test]
async fn a_replica_whose_database_is_unreachable_at_start_serves_unready_and_says_why() {
    // Nothing listens on port 1 of the loopback: refused at once.
    let server = replica("postgres://upose3d:hunter2@127.0.0.1:1/rigs");
    let (status, body) = server.get_json("/health/live").await;
    assert_eq!(status, 200, "{body}");
    let body = store_down(&server).await;
    let text = body.to_string();
    assert!(
        text.contains("rig store") && text.contains("127.0.0.1:1"),
        "{text}"
    );
    assert!(!text.contains("hunter2"), "no password in answers: {text}");
    let (status, body) = server.get_json("/v1/rigs").await;
    assert_eq!(status, 503, "{body}");
    let log = server.drain_log().join("\n");
    assert!(!log.contains("hunter2"), "no password in the log:\n{log}");
}

/// A PostgreSQL server of this test's own (`scripts/setup-postgres.sh` with its
/// own folder and port), so the test can stop and start it.
struct OwnPostgres {
    dir: tempfile::TempDir,
    port: u16,
}

impl OwnPostgres {
    fn script(&self, action: &str) -> String {
        let output =
            std::process::Command::new(common::repo_root().join("scripts/setup-postgres.sh"))
                .arg(action)
                .env("UPOSE3D_PG_DIR", self.dir.path())
                .env("UPOSE3D_PG_PORT", self.port.to_string())
                .output()
                .expect("run scripts/setup-postgres.sh");
        assert!(
            output.status.success(),
            "setup-postgres.sh {action}: {}",
            String::from_utf8_lossy(&output.stderr)
        );
        String::from_utf8_lossy(&output.stdout).trim().to_string()
    }
}

impl Drop for OwnPostgres {
    fn drop(&mut self) {
        self.script("stop");
    }
}

#[tokio::test]
async fn postgres_stopped_mid_run_makes_503s_and_the_server_recovers_when_it_is_back() {
    let Some(_) = admin_url() else { return };
    let dir = tempfile::Builder::new()
        .prefix("upose3d-pg-stop-")
        .tempdir_in("/tmp")
        .expect("dir");
    let postgres = OwnPostgres {
        dir,
        port: common::free_port(),
    };
    let url = postgres.script("start");
    let server = replica(&url);
    server.wait_ready().await;
    let cameras = ring_cameras(3);
    assert_eq!(put_rig(&server, "stage", &cameras).await.0, 201);

    postgres.script("stop");
    store_down(&server).await;
    let (status, body) = put_rig(&server, "stage", &cameras[..2]).await;
    assert_eq!(status, 503, "{body}");
    assert_eq!(body["error"]["code"], "rig_store_unavailable", "{body}");
    assert_eq!(server.get_json("/v1/rigs/stage").await.0, 503);
    assert_eq!(server.get_json("/health/live").await.0, 200, "no crash");

    postgres.script("start");
    wait_for(
        &server,
        "/health/ready",
        200,
        "ready",
        Duration::from_secs(30),
    )
    .await;
    let (status, rig) = server.get_json("/v1/rigs/stage").await;
    assert_eq!((status, rig["version"].as_u64()), (200, Some(1)), "{rig}");
    assert_eq!(
        rig["cameras"].as_array().map(Vec::len),
        Some(3),
        "the refused write wrote nothing"
    );
    assert_eq!(put_rig(&server, "stage", &cameras[..2]).await.0, 200);
}
