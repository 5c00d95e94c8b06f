//! Process lifecycle of `upose3d serve`: ONNX Runtime start-up, binding,
//! background model loading (readiness), and graceful shutdown on SIGINT/SIGTERM
//! (stop accepting, finish in-flight requests within the grace period, exit 0).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use thiserror::Error;
use tokio::net::TcpListener;
use tokio::sync::{oneshot, Notify};

use crate::api::auth::{ApiKeys, AuthError};
use crate::api::{self, AppState, Limits, LoadedModels};
use crate::config::ServeConfig;
use crate::models::{ModelError, ModelRegistry, RegistryOptions};
use crate::pipeline::{Models, StageLoadError};
use crate::rigs::{RigError, RigStore};
use crate::runtime::{init_ort, locate_ort_library, RuntimeError};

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
    let rigs = RigStore::open(&config.data_dir)?;
    let list: Vec<String> = config.api_keys.iter().map(|k| k.0.clone()).collect();
    let keys = ApiKeys::load(config.api_keys_file.as_deref(), &list)?;
    if !keys.is_empty() {
        tracing::info!(
            keys = keys.len(),
            ops_protected = config.auth_all,
            "API keys required (Authorization: Bearer)"
        );
    }
    let state = Arc::new(AppState::new(limits, rigs).with_auth(keys, config.auth_all));
    let addr = SocketAddr::new(config.host, config.port);
    let listener = TcpListener::bind(addr)
        .await
        .map_err(|e| ServerError::Bind {
            addr,
            message: e.to_string(),
        })?;
    let bound = listener.local_addr().map_err(|e| ServerError::Bind {
        addr,
        message: e.to_string(),
    })?;
    tracing::info!(addr = %bound, "upose3d listening on http://{bound}");

    let (fatal_tx, fatal_rx) = oneshot::channel::<ServerError>();
    spawn_model_loader(Arc::clone(&state), environment, &config, fatal_tx);

    let app = api::router(Arc::clone(&state), &config.cors_origins());
    let shutdown_started = Arc::new(Notify::new());
    let (fatal_seen_tx, fatal_seen_rx) = oneshot::channel::<ServerError>();
    let shutdown = shutdown_trigger(fatal_rx, fatal_seen_tx, Arc::clone(&shutdown_started));
    let server = axum::serve(listener, app).with_graceful_shutdown(shutdown);
    let grace = config.shutdown_grace();
    let served = tokio::select! {
        result = server => result.map_err(|e| ServerError::Serve { message: e.to_string() }),
        _ = async { shutdown_started.notified().await; tokio::time::sleep(grace).await } => {
            tracing::warn!(grace_s = grace.as_secs_f64(), "in-flight requests outlived the shutdown grace period");
            Ok(())
        }
    };
    served?;
    match fatal_seen_rx.await {
        Ok(fatal) => Err(fatal),
        Err(_) => {
            tracing::info!("shut down cleanly");
            Ok(())
        }
    }
}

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
