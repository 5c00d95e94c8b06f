//! Operational endpoints: liveness, readiness (models loaded and warmed up),
//! Prometheus metrics, latency stats and the list of loaded models.

use std::sync::Arc;

use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Serialize;
use utoipa::ToSchema;

use super::error::{ApiError, ErrorBody};
use super::AppState;
use crate::models::LoadedModel;
use crate::telemetry::StatsSnapshot;

/// Prometheus text exposition content type.
const PROMETHEUS_CONTENT_TYPE: &str = "text/plain; version=0.0.4; charset=utf-8";

#[derive(Debug, Serialize, ToSchema)]
pub struct HealthBody {
    /// `live` or `ready`.
    pub status: String,
    /// Models loaded and warmed up (readiness only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub models: Option<usize>,
}

#[derive(Serialize, ToSchema)]
pub struct ModelsBody {
    #[schema(value_type = Vec<LoadedModel>)]
    pub models: Vec<Arc<LoadedModel>>,
}

/// The process is up and serving HTTP.
#[utoipa::path(get, path = "/health/live", tag = "ops", responses((status = 200, body = HealthBody)))]
pub async fn live() -> Json<HealthBody> {
    Json(HealthBody {
        status: "live".to_string(),
        models: None,
    })
}

/// Every model is loaded and answered a warm-up inference, and the rig store
/// answers (a PostgreSQL store that is down: 503 with the reason).
#[utoipa::path(get, path = "/health/ready", tag = "ops", responses(
    (status = 200, body = HealthBody),
    (status = 503, description = "models still loading, or the rig store unreachable", body = ErrorBody)))]
pub async fn ready(State(state): State<Arc<AppState>>) -> Result<Json<HealthBody>, ApiError> {
    let registry = state
        .registry()
        .ok_or_else(|| ApiError::not_ready("models are still loading"))?;
    state
        .rigs
        .check_ready()
        .await
        .map_err(|e| ApiError::not_ready(e.to_string()))?;
    Ok(Json(HealthBody {
        status: "ready".to_string(),
        models: Some(registry.len()),
    }))
}

/// Open Inference Protocol alias of `/health/live`.
#[utoipa::path(get, path = "/v2/health/live", tag = "ops", responses((status = 200, body = HealthBody)))]
pub async fn v2_live() -> Json<HealthBody> {
    live().await
}

/// Open Inference Protocol alias of `/health/ready`.
#[utoipa::path(get, path = "/v2/health/ready", tag = "ops", responses(
    (status = 200, body = HealthBody),
    (status = 503, description = "models still loading, or the rig store unreachable", body = ErrorBody)))]
pub async fn v2_ready(state: State<Arc<AppState>>) -> Result<Json<HealthBody>, ApiError> {
    ready(state).await
}

/// Prometheus metrics in the text exposition format.
#[utoipa::path(get, path = "/metrics", tag = "ops", responses((status = 200, description = "Prometheus text", content_type = "text/plain")))]
pub async fn metrics(State(state): State<Arc<AppState>>) -> Response {
    let mut text = state.telemetry.metrics.render();
    text.push_str(&session_gauges(&state.sessions));
    if let Some(registry) = state.registry() {
        text.push_str(&model_usage(registry));
    }
    ([(header::CONTENT_TYPE, PROMETHEUS_CONTENT_TYPE)], text).into_response()
}

/// The open sessions and their cap.
fn session_gauges(sessions: &crate::session::SessionStore) -> String {
    format!(
        "# HELP upose3d_sessions_open Live-capture sessions open.\n\
         # TYPE upose3d_sessions_open gauge\n\
         upose3d_sessions_open {}\n\
         # HELP upose3d_sessions_max Most sessions the server opens (--max-sessions).\n\
         # TYPE upose3d_sessions_max gauge\n\
         upose3d_sessions_max {}\n",
        sessions.len(),
        sessions.limits().max_sessions
    )
}

/// Per-model counters of the inferences served (the warm-up is not counted).
fn model_usage(registry: &crate::models::ModelRegistry) -> String {
    use std::fmt::Write;
    let mut out = String::new();
    out.push_str("# HELP upose3d_model_inferences_total ONNX Runtime inferences per model.\n");
    out.push_str("# TYPE upose3d_model_inferences_total counter\n");
    for model in registry.models() {
        let usage = model.pool.usage();
        let _ = writeln!(
            out,
            "upose3d_model_inferences_total{{model=\"{}\"}} {}",
            model.name, usage.inferences
        );
    }
    out.push_str(
        "# HELP upose3d_model_inference_seconds_total Seconds spent in ONNX Runtime per model.\n",
    );
    out.push_str("# TYPE upose3d_model_inference_seconds_total counter\n");
    for model in registry.models() {
        let usage = model.pool.usage();
        let _ = writeln!(
            out,
            "upose3d_model_inference_seconds_total{{model=\"{}\"}} {}",
            model.name, usage.seconds
        );
    }
    out
}

/// Latency percentiles per route and stage, over the last 60 s and the last 1000 samples.
#[utoipa::path(get, path = "/v1/stats", tag = "ops", responses((status = 200, body = StatsSnapshot)))]
pub async fn stats(State(state): State<Arc<AppState>>) -> Json<StatsSnapshot> {
    Json(state.telemetry.stats.snapshot())
}

/// The loaded models with their metadata and signatures.
#[utoipa::path(get, path = "/v1/models", tag = "ops", responses(
    (status = 200, body = ModelsBody),
    (status = 503, description = "models still loading", body = ErrorBody)))]
pub async fn models(State(state): State<Arc<AppState>>) -> Result<Json<ModelsBody>, ApiError> {
    let registry = state
        .registry()
        .ok_or_else(|| ApiError::not_ready("models are still loading"))?;
    state
        .rigs
        .check_ready()
        .await
        .map_err(|e| ApiError::not_ready(e.to_string()))?;
    Ok(Json(ModelsBody {
        models: registry.models().cloned().collect(),
    }))
}
