//! Shared harness of the HTTP tests: starts the real `upose3d serve` binary on
//! 127.0.0.1 with an ephemeral port and stops it when dropped.

#![allow(dead_code)]

pub mod grpc;
pub mod postgres;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use serde_json::{json, Value};
use upose3d::camera::{Camera, CameraSpec};

/// How long a test waits for the server to report its address.
pub const START_TIMEOUT: Duration = Duration::from_secs(60);
const LISTEN_MARKER: &str = "listening on http://";
const GRPC_LISTEN_MARKER: &str = "gRPC listening on grpc://";

/// The address a log line names from byte `start` on (up to the next space).
fn address_at(line: &str, start: usize) -> String {
    line[start..]
        .chars()
        .take_while(|c| !c.is_whitespace())
        .collect()
}

pub fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Frame 50 of the four S00 cameras (tests/fixtures/blazepose): camera name and
/// JPEG bytes.
pub fn s00_frame_jpegs() -> Vec<(String, Vec<u8>)> {
    (1..=4)
        .map(|c| {
            let path = repo_root().join(format!("tests/fixtures/blazepose/cam0{c}_f050.jpg"));
            let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            (format!("cam_0{c}"), bytes)
        })
        .collect()
}

/// Images as `/v1/poses` views (base64 in JSON).
pub fn image_views(images: &[(String, Vec<u8>)]) -> Vec<Value> {
    use base64::Engine;
    images
        .iter()
        .map(|(camera, bytes)| {
            json!({"camera": camera,
                   "image": base64::engine::general_purpose::STANDARD.encode(bytes)})
        })
        .collect()
}

pub fn fixture_models() -> PathBuf {
    repo_root().join("tests/fixtures/models")
}

pub struct Server {
    pub child: Child,
    pub base: String,
    /// `http://host:port` of the gRPC service (with `--grpc-port`).
    pub grpc: Option<String>,
    pub data_dir: tempfile::TempDir,
    pub log: mpsc::Receiver<String>,
}

/// Extra arguments and environment for one server start.
#[derive(Default, Clone)]
pub struct ServerOptions {
    pub args: Vec<String>,
    pub models: Option<PathBuf>,
    pub env: Vec<(String, String)>,
}

impl ServerOptions {
    pub fn arg(mut self, flag: &str, value: &str) -> Self {
        self.args.push(flag.to_string());
        self.args.push(value.to_string());
        self
    }
}

pub fn command(models: &Path, data_dir: &Path) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_upose3d"));
    cmd.current_dir(repo_root())
        .arg("serve")
        .args([
            "--host",
            "127.0.0.1",
            "--port",
            "0",
            "--pool-size",
            "1",
            "--log-format",
            "text",
        ])
        .arg("--models")
        .arg(models)
        .arg("--data-dir")
        .arg(data_dir)
        .env("RUST_LOG", "info")
        .env("NO_COLOR", "1")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    cmd
}

impl Server {
    pub fn start() -> Self {
        Self::start_with(ServerOptions::default())
    }

    pub fn start_with(options: ServerOptions) -> Self {
        let data_dir = tempfile::tempdir().expect("temp dir");
        let models = options.models.clone().unwrap_or_else(fixture_models);
        let mut cmd = command(&models, data_dir.path());
        cmd.args(&options.args);
        for (k, v) in &options.env {
            cmd.env(k, v);
        }
        let mut child = cmd.spawn().expect("spawn upose3d");
        let (tx, log) = mpsc::channel::<String>();
        for stream in [
            child
                .stdout
                .take()
                .map(|s| Box::new(s) as Box<dyn std::io::Read + Send>),
            child
                .stderr
                .take()
                .map(|s| Box::new(s) as Box<dyn std::io::Read + Send>),
        ]
        .into_iter()
        .flatten()
        {
            let tx = tx.clone();
            std::thread::spawn(move || {
                for line in BufReader::new(stream).lines().map_while(Result::ok) {
                    let _ = tx.send(line);
                }
            });
        }
        drop(tx);
        let deadline = Instant::now() + START_TIMEOUT;
        let mut seen = Vec::new();
        let mut grpc = None;
        let base = loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match log.recv_timeout(left) {
                Ok(line) => {
                    if let Some(pos) = line.find(GRPC_LISTEN_MARKER) {
                        grpc = Some(format!(
                            "http://{}",
                            address_at(&line, pos + GRPC_LISTEN_MARKER.len())
                        ));
                        continue;
                    }
                    if let Some(pos) = line.find(LISTEN_MARKER) {
                        break format!("http://{}", address_at(&line, pos + LISTEN_MARKER.len()));
                    }
                    seen.push(line);
                }
                Err(_) => {
                    let _ = child.kill();
                    panic!("server did not start; log:\n{}", seen.join("\n"));
                }
            }
        };
        Self {
            child,
            base,
            grpc,
            data_dir,
            log,
        }
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{}", self.base, path)
    }

    /// `GET path`: the status and the JSON body (`null` when the body is not JSON).
    pub async fn get_json(&self, path: &str) -> (u16, serde_json::Value) {
        let response = reqwest::get(self.url(path)).await.expect("GET");
        let status = response.status().as_u16();
        (
            status,
            response.json().await.unwrap_or(serde_json::Value::Null),
        )
    }

    /// Polls `/metrics` until at least `requests` other requests are being served
    /// (the gauge counts the `/metrics` request itself too).
    pub async fn wait_in_flight(&self, requests: i64) {
        let started = Instant::now();
        loop {
            let text = match reqwest::get(self.url("/metrics")).await {
                Ok(response) => response.text().await.unwrap_or_default(),
                Err(_) => String::new(),
            };
            let gauge = text
                .lines()
                .find_map(|l| l.strip_prefix("upose3d_requests_in_flight "))
                .and_then(|v| v.trim().parse::<i64>().ok())
                .unwrap_or(0);
            if gauge - 1 >= requests {
                return;
            }
            assert!(
                started.elapsed() < START_TIMEOUT,
                "fewer than {requests} requests in flight after {START_TIMEOUT:?}"
            );
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }

    /// Polls `/health/ready` until it answers 200.
    pub async fn wait_ready(&self) -> Duration {
        let started = Instant::now();
        let client = reqwest::Client::new();
        loop {
            if let Ok(r) = client.get(self.url("/health/ready")).send().await {
                if r.status() == 200 {
                    return started.elapsed();
                }
            }
            assert!(
                started.elapsed() < START_TIMEOUT,
                "server not ready within {START_TIMEOUT:?}"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    pub fn signal(&self, signal: &str) {
        let status = Command::new("kill")
            .args([&format!("-{signal}"), &self.child.id().to_string()])
            .status();
        assert!(
            status.map(|s| s.success()).unwrap_or(false),
            "kill -{signal} failed"
        );
    }

    /// Waits for the process to exit on its own.
    pub fn wait_exit(&mut self, timeout: Duration) -> ExitStatus {
        let deadline = Instant::now() + timeout;
        loop {
            if let Ok(Some(status)) = self.child.try_wait() {
                return status;
            }
            assert!(
                Instant::now() < deadline,
                "server did not exit within {timeout:?}"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Every log line received so far.
    pub fn drain_log(&self) -> Vec<String> {
        self.log.try_iter().collect()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Runs the binary to completion (for start-up failures) and returns status and output.
pub fn run_to_exit(
    models: &Path,
    extra_env: &[(&str, &str)],
    extra_args: &[&str],
) -> (ExitStatus, String) {
    let data_dir = tempfile::tempdir().expect("temp dir");
    let mut cmd = command(models, data_dir.path());
    cmd.args(extra_args);
    for (k, v) in extra_env {
        cmd.env(k, v);
    }
    let output = cmd.output().expect("run upose3d");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    (output.status, text)
}

/// `count` cameras on a circle of radius 4 m around the origin, looking at it, in mm.
pub fn ring_cameras(count: usize) -> Vec<Value> {
    (0..count)
        .map(|i| {
            let yaw = i as f64 * std::f64::consts::TAU / count as f64;
            // Camera looks along -z of the world rotated by yaw about y.
            json!({
                "name": format!("cam{i:02}"), "width": 1920, "height": 1080,
                "K": [[1100.0, 0.5, 960.0], [0.0, 1100.0, 540.0], [0.0, 0.0, 1.0]],
                "distortion": {"model": "opencv", "coefficients": [-0.1, 0.02, 0.001, -0.001, 0.0]},
                "rvec": [0.0, yaw, 0.0],
                "t": [0.0, 0.0, 4000.0],
                "units": "mm"
            })
        })
        .collect()
}

/// Each camera's exact projections of `points` as a `/v1/triangulate` view.
pub fn views_of(cameras: &[Value], points: &[[f64; 3]]) -> Vec<Value> {
    cameras
        .iter()
        .map(|spec| {
            let camera =
                Camera::from_spec(&serde_json::from_value::<CameraSpec>(spec.clone()).unwrap())
                    .unwrap();
            let keypoints: Vec<Value> = points
                .iter()
                .map(|p| {
                    let pixel = camera.project(&nalgebra::Vector3::from(*p)).unwrap();
                    json!([pixel.x, pixel.y])
                })
                .collect();
            json!({"camera": spec["name"], "keypoints": keypoints})
        })
        .collect()
}

/// A deterministic pixel jitter of `amplitude` (px), different per frame, view, joint and axis.
pub fn jitter(frame: usize, view: usize, joint: usize, axis: usize, amplitude: f64) -> f64 {
    let seed = (frame * 31 + view * 7 + joint * 3 + axis) as f64;
    amplitude * (seed * 12.9898).sin()
}

/// `count` frames of `/v1/triangulate` views of the points `truth(frame)`, each
/// keypoint moved by [`jitter`].
pub fn jittered_frames(
    cameras: &[Value],
    count: usize,
    amplitude: f64,
    truth: impl Fn(usize) -> Vec<[f64; 3]>,
) -> Vec<Value> {
    (0..count)
        .map(|f| {
            let mut views = views_of(cameras, &truth(f));
            for (v, view) in views.iter_mut().enumerate() {
                let points = view["keypoints"].as_array_mut().expect("keypoints");
                for (j, point) in points.iter_mut().enumerate() {
                    let (u, w) = (
                        point[0].as_f64().unwrap_or(0.0),
                        point[1].as_f64().unwrap_or(0.0),
                    );
                    *point = json!([
                        u + jitter(f, v, j, 0, amplitude),
                        w + jitter(f, v, j, 1, amplitude)
                    ]);
                }
            }
            json!({"views": views})
        })
        .collect()
}

/// The 17 COCO joints in their canonical names.
pub const COCO_17: [&str; 17] = [
    "nose",
    "left_eye",
    "right_eye",
    "left_ear",
    "right_ear",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_hip",
    "right_hip",
    "left_knee",
    "right_knee",
    "left_ankle",
    "right_ankle",
];

/// A 17-joint point set (mm) within a ring camera's view; `variant` turns it.
pub fn coco_pose(variant: usize) -> Vec<[f64; 3]> {
    (0..COCO_17.len())
        .map(|j| {
            let a = j as f64 * 0.7 + variant as f64;
            [300.0 * a.cos(), 900.0 - 100.0 * j as f64, 250.0 * a.sin()]
        })
        .collect()
}

/// Registers the Pose2Sim S00 calibration fixture as rig `id`.
pub async fn register_s00_rig(server: &Server, id: &str) {
    register_rig_file(
        server,
        id,
        "tests/fixtures/calib/s00_Calib_qualisys.toml",
        "pose2sim",
    )
    .await;
}

/// Registers the calibration file `path` (relative to the repository) as rig `id`.
pub async fn register_rig_file(server: &Server, id: &str, path: &str, format: &str) {
    let body = std::fs::read(repo_root().join(path)).expect("calibration fixture");
    let response = reqwest::Client::new()
        .put(server.url(&format!("/v1/rigs/{id}?format={format}")))
        .header("content-type", "text/plain")
        .body(body)
        .send()
        .await
        .expect("PUT rig");
    assert!(
        response.status().is_success(),
        "PUT rig {path}: {}",
        response.status()
    );
}

/// POSTs a JSON body; the status and the JSON answer (null when it is not JSON).
pub async fn post_json(server: &Server, path: &str, body: &Value) -> (u16, Value) {
    post_json_url(&server.url(path), body).await
}

/// POSTs `body` to `url` (a server's or a balancer's); the status and JSON answer.
pub async fn post_json_url(url: &str, body: &Value) -> (u16, Value) {
    let response = reqwest::Client::new()
        .post(url)
        .json(body)
        .send()
        .await
        .expect("POST");
    let status = response.status().as_u16();
    (status, response.json().await.unwrap_or(Value::Null))
}

/// A loopback port free now (for a process that must keep one across restarts).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port()
}

/// The `q` quantile (0..1) of sorted values, linearly interpolated.
pub fn percentile(sorted: &[f64], q: f64) -> Option<f64> {
    if sorted.is_empty() {
        return None;
    }
    let position = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (position.floor() as usize, position.ceil() as usize);
    Some(sorted[lo] + (sorted[hi] - sorted[lo]) * (position - lo as f64))
}

/// `VmHWM` / `VmRSS` (the `key` of `/proc/<pid>/status`) of a process, MiB.
pub fn memory_mib(pid: u32, key: &str) -> Option<f64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with(key))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

/// The server on the shipped models, logging warnings only (the benches' server).
pub fn shipped_quiet_server() -> Server {
    shipped_quiet_server_with(&[])
}

/// [`shipped_quiet_server`] with more `upose3d serve` arguments.
pub fn shipped_quiet_server_with(args: &[&str]) -> Server {
    Server::start_with(ServerOptions {
        args: args.iter().map(|a| a.to_string()).collect(),
        models: Some(repo_root().join("models")),
        env: vec![("RUST_LOG".into(), "warn,upose3d::server=info".into())],
    })
}

/// The multi-threaded runtime a bench command runs its client in.
pub fn bench_runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .expect("runtime")
}
