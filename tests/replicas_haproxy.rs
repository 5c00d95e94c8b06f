//! Two `upose3d serve` replicas on one PostgreSQL rig store behind a real HAProxy
//! (Debian's package; `scripts/test.sh` installs it): rigs written through the
//! balancer are read through either replica, a session's requests reach the
//! replica that owns it (the balancer routes by the id's replica prefix; a
//! replica asked for another's session answers 421 naming it), and a write load
//! runs while one replica after the other is killed with SIGKILL and restarted,
//! ten times: every acknowledged write is there afterwards with its version and
//! its own cameras, nothing is mixed, no request goes unanswered (the client
//! retries where the balancer answers 502/503 during a kill). The latency,
//! retry and throughput figures are printed.

mod common;

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use common::postgres::{admin_url, services_required, TestDatabase};
use common::{free_port, percentile, ring_cameras, views_of, Server, ServerOptions};
use serde_json::{json, Value};
use upose3d::rigs::MAX_KEPT_VERSIONS;

/// Kills (and restarts) during the write load.
const KILLS: usize = 10;
/// Rigs the writer cycles through (a version of the wrong rig would show).
const RIGS: usize = 4;
/// Tries per write before the client gives up (the test then fails).
const MAX_TRIES: usize = 200;
/// Pause between a failed try and the next.
const RETRY_PAUSE: Duration = Duration::from_millis(50);
/// Length of each throughput run.
const LOAD_RUN: Duration = Duration::from_secs(4);
/// Requests in flight during a throughput run.
const LOAD_CONCURRENCY: usize = 8;

fn haproxy() -> Option<PathBuf> {
    let found = std::env::var_os("UPOSE3D_TEST_HAPROXY")
        .map(PathBuf::from)
        .or_else(|| {
            [
                "/usr/sbin/haproxy",
                "/usr/local/sbin/haproxy",
                "/usr/bin/haproxy",
            ]
            .iter()
            .map(PathBuf::from)
            .find(|p| p.exists())
        });
    if found.is_none() {
        assert!(
            !services_required(),
            "UPOSE3D_REQUIRE_SERVICES=1 but no haproxy"
        );
        eprintln!("skipped: no haproxy (run scripts/test.sh, or apt-get install haproxy)");
    }
    found
}

/// One replica: its id, fixed port (so the balancer finds it after a restart)
/// and process.
struct Replica {
    id: String,
    port: u16,
    store: String,
    server: Option<Server>,
}

impl Replica {
    fn start(id: &str, store: &str) -> Self {
        let mut replica = Self {
            id: id.to_string(),
            port: free_port(),
            store: store.to_string(),
            server: None,
        };
        replica.restart();
        replica
    }

    fn restart(&mut self) {
        let options = ServerOptions {
            env: vec![
                ("UPOSE3D_RIG_STORE".into(), self.store.clone()),
                ("UPOSE3D_REPLICA_ID".into(), self.id.clone()),
            ],
            ..ServerOptions::default()
        }
        .arg("--port", &self.port.to_string());
        self.server = Some(Server::start_with(options));
    }

    fn kill(&mut self) {
        if let Some(mut server) = self.server.take() {
            server.signal("KILL");
            server.wait_exit(Duration::from_secs(10));
        }
    }

    fn server(&self) -> &Server {
        self.server.as_ref().expect("running")
    }
}

/// HAProxy in front of the replicas, in the foreground, stopped when dropped.
struct Balancer {
    child: Child,
    base: String,
    _config: tempfile::TempDir,
}

impl Balancer {
    fn start(binary: &PathBuf, replicas: &[&Replica]) -> Self {
        let port = free_port();
        let routes: String = replicas
            .iter()
            .map(|r| {
                format!(
                    "    use-server {id} if {{ path_beg /v1/sessions/{id}. }}\n",
                    id = r.id
                )
            })
            .collect();
        let servers: String = replicas
            .iter()
            .map(|r| format!("    server {} 127.0.0.1:{} check\n", r.id, r.port))
            .collect();
        let config = format!(
            "global\n    maxconn 512\n\
             defaults\n    mode http\n    timeout connect 1s\n    timeout client 30s\n    timeout server 30s\n\
             \x20   retries 3\n    option redispatch\n    retry-on conn-failure empty-response response-timeout\n\
             frontend api\n    bind 127.0.0.1:{port}\n    default_backend replicas\n\
             backend replicas\n    balance roundrobin\n    option httpchk GET /health/ready\n    http-check expect status 200\n\
             \x20   default-server inter 200ms fall 2 rise 1\n{routes}{servers}"
        );
        let folder = tempfile::tempdir().expect("dir");
        let path = folder.path().join("haproxy.cfg");
        std::fs::write(&path, config).expect("config");
        let child = Command::new(binary)
            .arg("-db")
            .arg("-f")
            .arg(&path)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("start haproxy");
        Self {
            child,
            base: format!("http://127.0.0.1:{port}"),
            _config: folder,
        }
    }

    fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// Waits until the balancer answers ready through a healthy replica.
    async fn wait_ready(&self) {
        let client = reqwest::Client::new();
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            if let Ok(r) = client.get(self.url("/health/ready")).send().await {
                if r.status() == 200 {
                    return;
                }
            }
            assert!(Instant::now() < deadline, "the balancer never became ready");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
}

impl Drop for Balancer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Rig `rig` as written by write `seq`: its first camera's x says both.
fn rig_cameras(rig: usize, seq: usize) -> Vec<Value> {
    let mut cameras = ring_cameras(3);
    cameras[0]["t"] = json!([(rig * 1_000_000 + seq) as f64, 0.0, 4000.0]);
    cameras
}

/// One acknowledged write.
struct Ack {
    rig: usize,
    seq: usize,
    version: u64,
}

/// PUTs until an answer that is not a balancer or replica outage (502, 503, 504,
/// or no connection); the final status, its body and the tries it took.
async fn put_retrying(client: &reqwest::Client, url: &str, body: &Value) -> (u16, Value, usize) {
    for tries in 1..=MAX_TRIES {
        match client.put(url).json(body).send().await {
            Ok(r) if ![502, 503, 504].contains(&r.status().as_u16()) => {
                let status = r.status().as_u16();
                return (status, r.json().await.unwrap_or(Value::Null), tries);
            }
            _ => tokio::time::sleep(RETRY_PAUSE).await,
        }
    }
    panic!("{url}: no answer in {MAX_TRIES} tries");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rigs_and_sessions_hold_across_replicas_and_ten_kills_lose_no_write() {
    let Some(admin) = admin_url() else { return };
    let Some(binary) = haproxy() else { return };
    let database = TestDatabase::create(&admin).await;
    let mut replicas = [
        Replica::start("r1", &database.url),
        Replica::start("r2", &database.url),
    ];
    let balancer = Balancer::start(&binary, &[&replicas[0], &replicas[1]]);
    for replica in &replicas {
        replica.server().wait_ready().await;
    }
    balancer.wait_ready().await;
    let client = reqwest::Client::new();

    // A rig written through the balancer is read through each replica.
    let (status, body, _) = put_retrying(
        &client,
        &balancer.url("/v1/rigs/stage"),
        &json!({"cameras": ring_cameras(3)}),
    )
    .await;
    assert_eq!(status, 201, "{body}");
    for replica in &replicas {
        let (status, read) = replica.server().get_json("/v1/rigs/stage").await;
        assert_eq!(
            (status, read["version"].as_u64()),
            (200, Some(1)),
            "{}: {read}",
            replica.id
        );
    }

    // Sessions: created through the balancer, served by their owner.
    let (status, info) = common::post_json_url(
        &balancer.url("/v1/sessions"),
        &json!({"rig": "stage", "joints": ["a", "b"], "options": {"method": "mle", "lag": 0}}),
    )
    .await;
    assert_eq!(status, 201, "{info}");
    let id = info["id"].as_str().expect("id").to_string();
    let owner = upose3d::session::owner_of(&id)
        .expect("the id names its replica")
        .to_string();
    let points: Vec<[f64; 3]> = vec![[0.0, 0.0, 0.0], [100.0, 200.0, 50.0]];
    let frames =
        json!({"first_index": 0, "frames": [{"views": views_of(&ring_cameras(3), &points)}]});
    for _ in 0..4 {
        // Round robin would send every other request to the wrong replica.
        let (status, out) = common::post_json_url(
            &balancer.url(&format!("/v1/sessions/{id}/frames")),
            &json!({"frames": frames["frames"]}),
        )
        .await;
        assert_eq!(status, 200, "routed to the owner: {out}");
    }
    let other = replicas
        .iter()
        .find(|r| r.id != owner)
        .expect("the other replica");
    let (status, body) = other.server().get_json(&format!("/v1/sessions/{id}")).await;
    assert_eq!(status, 421, "{body}");
    assert_eq!(body["error"]["code"], "session_elsewhere");
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap_or("")
            .contains(&owner),
        "{body}"
    );

    // Writes through the balancer while replicas are killed and restarted.
    let running = Arc::new(AtomicBool::new(true));
    let writer = {
        let running = Arc::clone(&running);
        let client = client.clone();
        let base = balancer.base.clone();
        tokio::spawn(async move {
            let mut acks = Vec::new();
            let mut latencies = Vec::new();
            let mut retried = 0;
            let mut seq = 0;
            while running.load(Ordering::SeqCst) {
                seq += 1;
                let rig = seq % RIGS;
                let started = Instant::now();
                let (status, body, tries) = put_retrying(
                    &client,
                    &format!("{base}/v1/rigs/take-{rig}"),
                    &json!({"cameras": rig_cameras(rig, seq)}),
                )
                .await;
                latencies.push(started.elapsed().as_secs_f64() * 1e3);
                retried += usize::from(tries > 1);
                assert!(
                    status == 200 || status == 201,
                    "write {seq}: {status} {body}"
                );
                let version = body["version"].as_u64().expect("a version");
                acks.push(Ack { rig, seq, version });
            }
            (acks, latencies, retried)
        })
    };
    let kills_started = Instant::now();
    for round in 0..KILLS {
        tokio::time::sleep(Duration::from_millis(300)).await;
        let victim = &mut replicas[round % 2];
        tokio::task::block_in_place(|| {
            victim.kill();
            victim.restart();
        });
        victim.server().wait_ready().await;
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    running.store(false, Ordering::SeqCst);
    let (acks, mut latencies, retried) = writer.await.expect("writer");
    let kill_phase = kills_started.elapsed();

    // Every acknowledged write is there, as its rig's version, with its cameras
    // (the versions a rig still keeps; older ones were pruned by design), and
    // each rig's current version is its last acknowledged write.
    assert!(
        acks.len() > 2 * KILLS,
        "only {} writes went through",
        acks.len()
    );
    let mut checked = 0;
    for rig in 0..RIGS {
        let (status, current) = replicas[rig % 2]
            .server()
            .get_json(&format!("/v1/rigs/take-{rig}"))
            .await;
        assert_eq!(status, 200, "{current}");
        let current = current["version"].as_u64().expect("version");
        let last = acks
            .iter()
            .filter(|a| a.rig == rig)
            .map(|a| a.version)
            .max();
        assert_eq!(
            Some(current),
            last,
            "rig {rig}: the last acknowledged write is current"
        );
        for ack in acks
            .iter()
            .filter(|a| a.rig == rig && a.version + MAX_KEPT_VERSIONS > current)
        {
            let reader = &replicas[ack.seq % 2];
            let (status, stored) = reader
                .server()
                .get_json(&format!("/v1/rigs/take-{rig}?version={}", ack.version))
                .await;
            assert_eq!(
                status, 200,
                "write {} (rig {rig}, v{}): {stored}",
                ack.seq, ack.version
            );
            let x = stored["cameras"][0]["t"][0].as_f64().expect("x");
            assert_eq!(
                x,
                (rig * 1_000_000 + ack.seq) as f64,
                "write {} lost or mixed",
                ack.seq
            );
            checked += 1;
        }
    }
    let mut versions: Vec<(usize, u64)> = acks.iter().map(|a| (a.rig, a.version)).collect();
    versions.sort_unstable();
    versions.dedup();
    assert_eq!(
        versions.len(),
        acks.len(),
        "two acknowledged writes share a version"
    );
    latencies.sort_by(f64::total_cmp);
    let figure = |q: f64| percentile(&latencies, q).unwrap_or(f64::NAN);
    println!(
        "kills: {KILLS} SIGKILLs + restarts in {:.1} s; {} writes acknowledged ({checked} still kept, each read back), 0 lost, 0 mixed; \
         {retried} needed a retry (502/503/refused during a kill); write latency ms p50 {:.1}, p95 {:.1}, p99 {:.1}, max {:.1}",
        kill_phase.as_secs_f64(),
        acks.len(),
        figure(0.5),
        figure(0.95),
        figure(0.99),
        latencies.last().copied().unwrap_or(f64::NAN),
    );

    // Throughput: a rig-referencing triangulation through the balancer, with
    // both replicas and then with one.
    let request = json!({
        "rig": "stage",
        "joints": ["a", "b"],
        "frames": [{"views": views_of(&ring_cameras(3), &points)}],
    });
    let both = load_run(&balancer.url("/v1/triangulate"), &request).await;
    replicas[1].kill();
    tokio::time::sleep(Duration::from_millis(800)).await; // two failed checks
    let one = load_run(&balancer.url("/v1/triangulate"), &request).await;
    println!(
        "throughput through HAProxy, {LOAD_CONCURRENCY} in flight, {} s each: two replicas {both:.0} req/s, one {one:.0} req/s ({:.2}x; both replicas share this machine's 2 cores)",
        LOAD_RUN.as_secs(),
        both / one
    );
    assert!(one > 0.0 && both > 0.0);
}

/// Requests per second answered 200 during [`LOAD_RUN`]; any other answer fails.
async fn load_run(url: &str, body: &Value) -> f64 {
    let client = reqwest::Client::new();
    let started = Instant::now();
    let tasks: Vec<_> = (0..LOAD_CONCURRENCY)
        .map(|_| {
            let client = client.clone();
            let url = url.to_string();
            let body = body.clone();
            tokio::spawn(async move {
                let mut done = 0usize;
                while started.elapsed() < LOAD_RUN {
                    let r = client
                        .post(&url)
                        .json(&body)
                        .send()
                        .await
                        .expect("answered");
                    assert_eq!(r.status(), 200, "{}", r.text().await.unwrap_or_default());
                    done += 1;
                }
                done
            })
        })
        .collect();
    let mut total = 0;
    for task in tasks {
        total += task.await.expect("load task");
    }
    total as f64 / started.elapsed().as_secs_f64()
}
