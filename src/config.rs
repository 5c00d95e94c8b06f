//! Server configuration: every setting is a command-line flag with an
//! environment-variable twin (`UPOSE3D_*`), documented in the README.

use std::net::IpAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::Args;

use crate::telemetry::LogFormat;

/// Default request body limit: 64 MiB, room for a few frames of 4 full-HD JPEGs.
pub const DEFAULT_MAX_BODY_BYTES: usize = 64 * 1024 * 1024;

#[derive(Debug, Clone, Args)]
pub struct ServeConfig {
    /// Address to bind.
    #[arg(long, env = "UPOSE3D_HOST", default_value = "127.0.0.1")]
    pub host: IpAddr,
    /// Port to bind (0 picks a free port and logs it).
    #[arg(long, env = "UPOSE3D_PORT", default_value_t = 8080)]
    pub port: u16,
    /// Port of the gRPC service (`proto/upose3d.proto`) on the same host; unset: no
    /// gRPC (0 picks a free port and logs it).
    #[arg(long, env = "UPOSE3D_GRPC_PORT")]
    pub grpc_port: Option<u16>,
    /// Directory of ONNX models (every `*.onnx` is loaded).
    #[arg(long, env = "UPOSE3D_MODELS", default_value = "models")]
    pub models: PathBuf,
    /// More model folders served beside `--models` (e.g. a demonstration estimator
    /// kept out of the default set); comma-separated or repeated.
    #[arg(long, env = "UPOSE3D_EXTRA_MODELS", value_delimiter = ',')]
    pub extra_models: Vec<PathBuf>,
    /// Directory where registered rigs are stored (with `--rig-store files`).
    #[arg(long, env = "UPOSE3D_DATA_DIR", default_value = "data")]
    pub data_dir: PathBuf,
    /// Where the rigs live: `files` (in `--data-dir`, this server's own) or a
    /// `postgres://user:password@host:port/db` URL, one store for every replica
    /// (its schema is migrated at start). Prefer the environment variable for a
    /// URL with a password: it stays out of the process list.
    #[arg(long, env = "UPOSE3D_RIG_STORE", default_value = crate::rigs::FILE_STORE, hide_env_values = true)]
    pub rig_store: String,
    /// Path of libonnxruntime.so.1.31.1 (else ORT_DYLIB_PATH, else third_party/onnxruntime).
    #[arg(long, env = "UPOSE3D_ORT_LIB")]
    pub ort_lib: Option<PathBuf>,
    /// Intra-op threads per ONNX Runtime session.
    #[arg(long, env = "UPOSE3D_INTRA_THREADS", default_value_t = 1)]
    pub intra_threads: usize,
    /// ONNX Runtime sessions per model.
    #[arg(long, env = "UPOSE3D_POOL_SIZE", default_value_t = 2)]
    pub pool_size: usize,
    /// Largest accepted request body, in bytes.
    #[arg(long, env = "UPOSE3D_MAX_BODY_BYTES", default_value_t = DEFAULT_MAX_BODY_BYTES)]
    pub max_body_bytes: usize,
    /// Requests served at once on the /v1 API; more are answered 429 at once.
    #[arg(long, env = "UPOSE3D_MAX_CONCURRENT", default_value_t = 16)]
    pub max_concurrent: usize,
    /// Per-request time limit in seconds (408 past it).
    #[arg(long, env = "UPOSE3D_REQUEST_TIMEOUT_S", default_value_t = 30.0)]
    pub request_timeout_s: f64,
    /// Allowed CORS origins, comma-separated; `*` allows any; empty disables CORS.
    #[arg(
        long,
        env = "UPOSE3D_CORS_ORIGINS",
        value_delimiter = ',',
        default_value = ""
    )]
    pub cors_origins: Vec<String>,
    /// Frames between the starts of the pose compiler's windows (default: its
    /// window length, every frame refined once; 1: a window centred on every frame,
    /// at window-length times the compute).
    #[arg(long, env = "UPOSE3D_COMPILER_STRIDE", value_parser = clap::value_parser!(u64).range(1..))]
    pub compiler_stride: Option<u64>,
    /// Most source views in each of the compiler's point clouds (default 5: the rig
    /// sizes it is trained on; larger rigs keep its work about linear in the views).
    #[arg(long, env = "UPOSE3D_COMPILER_MAX_SOURCES", value_parser = clap::value_parser!(u64).range(1..))]
    pub compiler_max_sources: Option<u64>,
    /// Most open sessions (`POST /v1/sessions`); more are answered 429.
    #[arg(long, env = "UPOSE3D_MAX_SESSIONS", default_value_t = crate::session::DEFAULT_MAX_SESSIONS)]
    pub max_sessions: usize,
    /// Seconds a session may stay idle before it is deleted.
    #[arg(long, env = "UPOSE3D_SESSION_IDLE_S", default_value_t = crate::session::DEFAULT_SESSION_IDLE_S)]
    pub session_idle_s: u64,
    /// This replica's id behind a load balancer (e.g. the pod name): the ids of
    /// the sessions it creates start with `<id>.`, so the balancer can route a
    /// session's requests to it, and a request for another replica's session is
    /// answered 421 naming that replica. Unset: a lone server, plain session ids.
    #[arg(long, env = "UPOSE3D_REPLICA_ID")]
    pub replica_id: Option<String>,
    /// Log format.
    #[arg(long, env = "UPOSE3D_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
    /// Seconds to wait for in-flight requests after SIGTERM / SIGINT.
    #[arg(long, env = "UPOSE3D_SHUTDOWN_GRACE_S", default_value_t = 30.0)]
    pub shutdown_grace_s: f64,
    /// File of API keys, one per line (`#` comments). With any key configured,
    /// requests need `Authorization: Bearer <key>`.
    #[arg(long, env = "UPOSE3D_API_KEYS_FILE")]
    pub api_keys_file: Option<PathBuf>,
    /// API keys, comma-separated (the file is preferable: environments leak).
    #[arg(
        long,
        env = "UPOSE3D_API_KEYS",
        value_delimiter = ',',
        hide_env_values = true
    )]
    pub api_keys: Vec<Secret>,
    /// With API keys: also require one on /health/*, /metrics and /openapi.json
    /// (open by default, for load balancers and scrapers).
    #[arg(long, env = "UPOSE3D_AUTH_ALL", default_value_t = false)]
    pub auth_all: bool,
}

/// A string that never appears in `Debug` output or logs.
#[derive(Clone, PartialEq, Eq)]
pub struct Secret(pub String);

impl std::str::FromStr for Secret {
    type Err = std::convert::Infallible;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(Self(s.to_string()))
    }
}

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Secret(redacted)")
    }
}

impl ServeConfig {
    pub fn request_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.request_timeout_s.max(0.001))
    }

    pub fn session_limits(&self) -> crate::session::SessionLimits {
        crate::session::SessionLimits {
            max_sessions: self.max_sessions,
            idle: Duration::from_secs(self.session_idle_s.max(1)),
        }
    }

    pub fn shutdown_grace(&self) -> Duration {
        Duration::from_secs_f64(self.shutdown_grace_s.max(0.0))
    }

    /// CORS origins without empty entries.
    pub fn cors_origins(&self) -> Vec<String> {
        self.cors_origins
            .iter()
            .map(|o| o.trim().to_string())
            .filter(|o| !o.is_empty())
            .collect()
    }
}
