//! Process lifecycle of `upose3d serve`: ONNX Runtime start-up, binding,
//! background model loading (readiness), and graceful shutdown on SIGINT/SIGTERM
//! (stop accepting, finish in-flight requests within the grace period, exit 0).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use thiserror::Error;
use tokio::net::TcpListener;
use tokio::sync::{oneshot, watch, Notify};
use tonic::service::interceptor::InterceptedService;

use crate::api::auth::{ApiKeys, AuthError};
use crate::api::{self, grpc, AppState, Limits, LoadedModels};
use crate::config::ServeConfig;
use crate::models::{ModelError, ModelRegistry, RegistryOptions};
use crate::pipeline::{Models, StageLoadError};
use crate::rigs::{RigError, RigStore, RigStoreSpec};
use crate::runtime::{init_ort, locate_ort_library, RuntimeError};
use crate::session::{valid_replica_id, MAX_REPLICA_ID_LEN};

#[derive(Debug, Error)]
pub enum ServerError {
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    #[error("model directory {path} does not exist")]
    NoModelDir { path: PathBuf },
    #[error("cannot bind {addr}: {message}")]
    Bind { addr: SocketAddr, message: String },
    #[error("cannot open the rig store: {0}")]
    Rigs(#[from] RigError),
    /// The compiler or a 2D estimator (its message names which).
    #[error(transparent)]
    Stages(#[from] StageLoadError),
    #[error("authentication: {0}")]
    Auth(#[from] AuthError),
    #[error("model loading failed: {0}")]
    Models(#[from] ModelError),
    #[error("the model loader stopped unexpectedly: {message}")]
    Loader { message: String },
    #[error("server error: {message}")]
    Serve { message: String },
    #[error("--replica-id `{given}`: use 1 to {MAX_REPLICA_ID_LEN} letters, digits or '-', not at either end (a DNS label, as a pod name)")]
    InvalidReplicaId { given: String },
}

/// The replica id of `--replica-id`, checked.
fn replica_id(config: &ServeConfig) -> Result<Option<String>, ServerError> {
    match config.replica_id.as_deref().map(str::trim) {
        None | Some("") => Ok(None),
        Some(id) if valid_replica_id(id) => Ok(Some(id.to_string())),
        Some(id) => Err(ServerError::InvalidReplicaId {
            given: id.to_string(),
        }),
    }
}

/// Runs the server until a shutdown signal (Ok) or a fatal start-up error.
pub async fn serve(config: ServeConfig) -> Result<(), ServerError> {
    let library = locate_ort_library(config.ort_lib.as_deref())?;
    let environment = init_ort(&library)?;
    tracing::info!(path = %library.path.display(), from = library.source_name, "ONNX Runtime loaded");
    for dir in std::iter::once(&config.models).chain(&config.extra_models) {
        if !dir.is_dir() {
            return Err(ServerError::NoModelDir { path: dir.clone() });
        }
    }

    let limits = Limits {
        max_body_bytes: config.max_body_bytes,
        max_concurrent: config.max_concurrent,
        request_timeout: config.request_timeout(),
    };
    let rigs = RigStore::open(&RigStoreSpec::parse(&config.rig_store)?, &config.data_dir).await?;
    tracing::info!(store = %rigs.describe(), "rig store open");
    let list: Vec<String> = config.api_keys.iter().map(|k| k.0.clone()).collect();
    let keys = ApiKeys::load(config.api_keys_file.as_deref(), &list)?;
    if !keys.is_empty() {
        tracing::info!(
            keys = keys.len(),
            ops_protected = config.auth_all,
            "API keys required (Authorization: Bearer)"
        );
    }
    let state = Arc::new(
        AppState::new(limits, rigs)
            .with_auth(keys, config.auth_all)
            .with_sessions(config.session_limits(), replica_id(&config)?),
    );
    spawn_session_sweeper(Arc::clone(&state));
    let grpc_listener = match config.grpc_port {
        Some(port) => Some(bind(SocketAddr::new(config.host, port)).await?),
        None => None,
    };
    let (listener, bound) = bind(SocketAddr::new(config.host, config.port)).await?;
    if let Some((_, grpc_bound)) = &grpc_listener {
        tracing::info!(addr = %grpc_bound, "gRPC listening on grpc://{grpc_bound}");
    }
    tracing::info!(addr = %bound, "upose3d listening on http://{bound}");

    let (fatal_tx, fatal_rx) = oneshot::channel::<ServerError>();
    spawn_model_loader(Arc::clone(&state), environment, &config, fatal_tx);

    let app = api::router(Arc::clone(&state), &config.cors_origins());
    let shutdown_started = Arc::new(Notify::new());
    let (fatal_seen_tx, fatal_seen_rx) = oneshot::channel::<ServerError>();
    let (stop_tx, stop_rx) = watch::channel(false);
    let trigger = shutdown_trigger(fatal_rx, fatal_seen_tx, Arc::clone(&shutdown_started));
    tokio::spawn(async move {
        trigger.await;
        let _ = stop_tx.send(true);
    });
    let grpc = grpc_listener.map(|(listener, _)| {
        tokio::spawn(serve_grpc(
            Arc::clone(&state),
            listener,
            stopped(stop_rx.clone()),
        ))
    });
    let server = axum::serve(listener, app).with_graceful_shutdown(stopped(stop_rx));
    let grace = config.shutdown_grace();
    let served = tokio::select! {
        result = server => result.map_err(|e| ServerError::Serve { message: e.to_string() }),
        _ = async { shutdown_started.notified().await; tokio::time::sleep(grace).await } => {
            tracing::warn!(grace_s = grace.as_secs_f64(), "in-flight requests outlived the shutdown grace period");
            Ok(())
        }
    };
    served?;
    if let Some(grpc) = grpc {
        match tokio::time::timeout(grace, grpc).await {
            Ok(Ok(result)) => result?,
            Ok(Err(e)) => {
                return Err(ServerError::Serve {
                    message: e.to_string(),
                })
            }
            Err(_) => tracing::warn!("gRPC calls outlived the shutdown grace period"),
        }
    }
    match fatal_seen_rx.await {
        Ok(fatal) => Err(fatal),
        Err(_) => {
            tracing::info!("shut down cleanly");
            Ok(())
        }
    }
}

/// A listener on `addr` and the address it got (port 0: a free one).
async fn bind(addr: SocketAddr) -> Result<(TcpListener, SocketAddr), ServerError> {
    let error = |e: std::io::Error| ServerError::Bind {
        addr,
        message: e.to_string(),
    };
    let listener = TcpListener::bind(addr).await.map_err(error)?;
    let bound = listener.local_addr().map_err(error)?;
    Ok((listener, bound))
}

/// Resolves once shutdown has begun.
async fn stopped(mut stop: watch::Receiver<bool>) {
    let _ = stop.wait_for(|stopping| *stopping).await;
}

/// The gRPC service and `grpc.health.v1` on `listener` until `shutdown`.
async fn serve_grpc(
    state: Arc<AppState>,
    listener: TcpListener,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<(), ServerError> {
    // No Nagle delay: a unary answer is several small writes (headers, message,
    // trailers), and the client's delayed ACK would hold the later ones ~40 ms.
    let incoming = tokio_stream::StreamExt::map(
        tokio_stream::wrappers::TcpListenerStream::new(listener),
        |accepted| {
            if let Ok(stream) = &accepted {
                let _ = stream.set_nodelay(true);
            }
            accepted
        },
    );
    let health = grpc::health_service(Arc::clone(&state));
    let mut builder = tonic::transport::Server::builder();
    let router = if state.ops_need_key() {
        builder.add_service(InterceptedService::new(
            health,
            grpc::health_auth(Arc::clone(&state)),
        ))
    } else {
        builder.add_service(health)
    };
    router
        .add_service(grpc::service(state))
        .serve_with_incoming_shutdown(incoming, shutdown)
        .await
        .map_err(|e| ServerError::Serve {
            message: format!("gRPC: {e}"),
        })
}

/// Deletes idle sessions every [`SESSION_SWEEP_INTERVAL`] (lookups also
/// refuse expired ones, so this only returns their memory).
fn spawn_session_sweeper(state: Arc<AppState>) {
    tokio::spawn(async move {
        let mut interval = tokio::time::interval(SESSION_SWEEP_INTERVAL);
        loop {
            interval.tick().await;
            let expired = state.sessions.sweep();
            if expired > 0 {
                tracing::info!(
                    expired,
                    open = state.sessions.len(),
                    "idle sessions expired"
                );
            }
        }
    });
}

/// How often idle sessions are swept.
const SESSION_SWEEP_INTERVAL: std::time::Duration = std::time::Duration::from_secs(10);

fn spawn_model_loader(
    state: Arc<AppState>,
    environment: ort::environment::Environment,
    config: &ServeConfig,
    fatal: oneshot::Sender<ServerError>,
) {
    let dirs: Vec<std::path::PathBuf> = std::iter::once(config.models.clone())
        .chain(config.extra_models.iter().cloned())
        .collect();
    let options = RegistryOptions {
        intra_threads: config.intra_threads,
        pool_size: config.pool_size,
    };
    let (stride, max_sources) = (config.compiler_stride, config.compiler_max_sources);
    tokio::spawn(async move {
        let loaded = tokio::task::spawn_blocking(move || {
            let registry = ModelRegistry::load_dirs(&environment, &dirs, &options)?;
            let mut models = Models::from_registry(&registry)?;
            if let Some(compiler) = models.compiler.as_mut() {
                compiler.set_layout(stride, max_sources);
            }
            Ok::<_, ServerError>(LoadedModels { registry, models })
        })
        .await;
        match loaded {
            Ok(Ok(models)) => {
                tracing::info!(
                    models = models.registry.len(),
                    "all models loaded and warmed up; ready"
                );
                let stages = &models.models;
                if let Some(compiler) = &stages.compiler {
                    tracing::info!(model = %compiler.model.name, window = compiler.window, stride = compiler.stride, max_sources = compiler.max_sources, "pose compiler ready");
                }
                if let Some(bp) = &stages.blazepose {
                    tracing::info!(
                        detector = %bp.detector.name,
                        landmark = %bp.landmark.name,
                        sigma_calibrated = bp.sigma_calibrated,
                        "BlazePose 2D estimator ready"
                    );
                }
                for rle in &stages.rle {
                    tracing::info!(estimator = %rle.model.name, joints = rle.joints.len(), "rle 2D estimator ready (options.estimator)");
                }
                state.set_models(models);
            }
            Ok(Err(e)) => {
                tracing::error!(error = %e, "model loading failed; shutting down");
                let _ = fatal.send(e);
            }
            Err(e) => {
                let _ = fatal.send(ServerError::Loader {
                    message: e.to_string(),
                });
            }
        }
    });
}

/// Resolves on SIGINT, SIGTERM or a fatal loader error (which it passes on).
async fn shutdown_trigger(
    fatal: oneshot::Receiver<ServerError>,
    fatal_seen: oneshot::Sender<ServerError>,
    started: Arc<Notify>,
) {
    let fatal = async {
        match fatal.await {
            Ok(error) => Some(error),
            Err(_) => std::future::pending().await,
        }
    };
    tokio::select! {
        () = termination_signal() => tracing::info!("shutdown signal received; finishing in-flight requests"),
        Some(error) = fatal => { let _ = fatal_seen.send(error); }
    }
    started.notify_one();
}

async fn termination_signal() {
    let interrupt = async {
        if tokio::signal::ctrl_c().await.is_err() {
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut signal) => {
                signal.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        () = interrupt => {},
        () = terminate => {},
    }
}
