//! The HTTP surface: routes, shared state, and the layers every request passes
//! (request id, tracing, panic catching, metrics, CORS, body limit, concurrency
//! and time limits). Handlers translate HTTP to the library and back; they hold
//! no pose logic of their own.

pub mod auth;
pub mod error;
pub mod grpc;
mod middleware;
pub mod openapi;
pub mod ops;
pub mod poses;
pub mod refine;
pub mod rigs;
pub mod sessions;
pub mod triangulate;
pub mod viewer;

use std::sync::{Arc, OnceLock};
use std::time::Duration;

use axum::extract::DefaultBodyLimit;
use axum::http::{HeaderName, HeaderValue, Method, Request};
use axum::response::IntoResponse;
use axum::routing::{get, post, put};
use axum::Router;
use tokio::sync::Semaphore;
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::cors::{AllowOrigin, Any, CorsLayer};
use tower_http::request_id::{
    MakeRequestUuid, PropagateRequestIdLayer, RequestId, SetRequestIdLayer,
};
use tower_http::trace::TraceLayer;

use crate::models::ModelRegistry;
use crate::pipeline::{Models, Pipeline};
use crate::rigs::RigStore;
use crate::session::{SessionLimits, SessionStore};
use crate::telemetry::Telemetry;
use auth::ApiKeys;
use error::ApiError;

/// Header carrying the request id, accepted from the client or generated.
pub const REQUEST_ID_HEADER: &str = "x-request-id";

/// The request limits the layers enforce.
#[derive(Debug, Clone)]
pub struct Limits {
    pub max_body_bytes: usize,
    pub max_concurrent: usize,
    pub request_timeout: Duration,
}

/// State shared by every handler.
pub struct AppState {
    pub limits: Limits,
    pub telemetry: Telemetry,
    pub rigs: RigStore,
    /// The pose pipeline every work route calls.
    pub pipeline: Pipeline,
    /// The open live-capture sessions.
    pub sessions: SessionStore,
    limiter: Arc<Semaphore>,
    registry: OnceLock<Arc<ModelRegistry>>,
    auth: Option<Auth>,
}

/// Authentication settings: the keys, and whether health, metrics and the
/// OpenAPI document need one too.
#[derive(Debug, Clone)]
pub struct Auth {
    pub keys: Arc<ApiKeys>,
    pub protect_ops: bool,
}

/// Everything the model loader hands over when the service becomes ready.
pub struct LoadedModels {
    pub registry: ModelRegistry,
    pub models: Models,
}

impl AppState {
    pub fn new(limits: Limits, rigs: RigStore) -> Self {
        let limiter = Arc::new(Semaphore::new(limits.max_concurrent.max(1)));
        Self {
            limits,
            telemetry: Telemetry::default(),
            rigs,
            pipeline: Pipeline::loading(),
            sessions: SessionStore::new(SessionLimits::default()),
            limiter,
            registry: OnceLock::new(),
            auth: None,
        }
    }

    /// Requires an API key on the routes (no keys: no authentication).
    pub fn with_auth(mut self, keys: ApiKeys, protect_ops: bool) -> Self {
        self.auth = (!keys.is_empty()).then(|| Auth {
            keys: Arc::new(keys),
            protect_ops,
        });
        self
    }

    /// Caps the sessions at `limits`, their ids starting with `replica` when
    /// given (replacing the default store; before serving).
    pub fn with_sessions(mut self, limits: SessionLimits, replica: Option<String>) -> Self {
        self.sessions = SessionStore::for_replica(limits, replica);
        self
    }

    /// A concurrency permit of the work routes (HTTP and gRPC share them), if one is free now.
    pub fn try_permit(&self) -> Option<tokio::sync::OwnedSemaphorePermit> {
        Arc::clone(&self.limiter).try_acquire_owned().ok()
    }

    /// Whether the health, metrics and OpenAPI routes (HTTP and gRPC) need a key too.
    pub fn ops_need_key(&self) -> bool {
        self.auth.as_ref().is_some_and(|a| a.protect_ops)
    }

    /// The API keys, when authentication is on.
    pub fn api_keys(&self) -> Option<&ApiKeys> {
        self.auth.as_ref().map(|a| a.keys.as_ref())
    }

    /// Marks the service ready with its loaded models (once): the pipeline gets
    /// them first, readiness follows.
    pub fn set_models(&self, models: LoadedModels) {
        self.pipeline.set_models(models.models);
        let _ = self.registry.set(Arc::new(models.registry));
    }

    /// The models, once every one is loaded and warmed up; `None` while loading.
    pub fn registry(&self) -> Option<&Arc<ModelRegistry>> {
        self.registry.get()
    }
}

/// The routes that do work: bounded in concurrency and time.
fn work_routes(state: &Arc<AppState>) -> Router<Arc<AppState>> {
    Router::new()
        .route("/v1/triangulate", post(triangulate::triangulate))
        .route("/v1/poses", post(poses::poses))
        .route("/v1/rigs", get(rigs::list_rigs))
        .route(
            "/v1/rigs/{id}",
            put(rigs::put_rig)
                .get(rigs::get_rig)
                .delete(rigs::delete_rig),
        )
        .route("/v1/rigs/{id}/refine", post(refine::refine_rig))
        .route("/v1/sessions", post(sessions::create_session))
        .route(
            "/v1/sessions/{id}",
            get(sessions::get_session).delete(sessions::delete_session),
        )
        .route("/v1/sessions/{id}/frames", post(sessions::append_frames))
        .route(
            "/v1/viewer",
            get(viewer::empty_viewer).post(viewer::posted_viewer),
        )
        .route_layer(axum::middleware::from_fn_with_state(
            Arc::clone(state),
            middleware::limit_time,
        ))
        .route_layer(axum::middleware::from_fn_with_state(
            Arc::clone(state),
            middleware::limit_concurrency,
        ))
        .merge(
            Router::new()
                .route("/v1/stats", get(ops::stats))
                .route("/v1/models", get(ops::models)),
        )
        // Outermost: a request without a valid key takes no concurrency permit.
        .route_layer(axum::middleware::from_fn_with_state(
            Arc::clone(state),
            auth::require_key,
        ))
}

/// Health, metrics and the OpenAPI document: open unless `--auth-all`.
fn ops_routes(state: &Arc<AppState>) -> Router<Arc<AppState>> {
    let routes = Router::new()
        .route("/health/live", get(ops::live))
        .route("/health/ready", get(ops::ready))
        .route("/v2/health/live", get(ops::v2_live))
        .route("/v2/health/ready", get(ops::v2_ready))
        .route("/metrics", get(ops::metrics))
        .route("/openapi.json", get(openapi::openapi_json));
    if state.ops_need_key() {
        routes.route_layer(axum::middleware::from_fn_with_state(
            Arc::clone(state),
            auth::require_key,
        ))
    } else {
        routes
    }
}

fn cors_layer(origins: &[String]) -> Option<CorsLayer> {
    if origins.is_empty() {
        return None;
    }
    let allow_origin = if origins.iter().any(|o| o == "*") {
        AllowOrigin::from(Any)
    } else {
        AllowOrigin::list(origins.iter().filter_map(|o| HeaderValue::from_str(o).ok()))
    };
    Some(
        CorsLayer::new()
            .allow_origin(allow_origin)
            .allow_methods([Method::GET, Method::POST, Method::PUT, Method::DELETE])
            .allow_headers(Any),
    )
}

async fn not_found() -> impl IntoResponse {
    ApiError::not_found("no such route")
}

async fn method_not_allowed() -> impl IntoResponse {
    ApiError::new(
        axum::http::StatusCode::METHOD_NOT_ALLOWED,
        "method_not_allowed",
        "method not allowed on this route",
    )
}

fn panic_response(_: Box<dyn std::any::Any + Send + 'static>) -> axum::response::Response {
    tracing::error!("a handler panicked; answered 500");
    ApiError::internal("internal error").into_response()
}

/// The complete application.
pub fn router(state: Arc<AppState>, cors_origins: &[String]) -> Router {
    let request_id = HeaderName::from_static(REQUEST_ID_HEADER);
    let trace = TraceLayer::new_for_http().make_span_with(|request: &Request<_>| {
        let id = request
            .extensions()
            .get::<RequestId>()
            .and_then(|id| id.header_value().to_str().ok())
            .unwrap_or("-")
            .to_string();
        tracing::info_span!("request", method = %request.method(), uri = %request.uri().path(), request_id = %id)
    });
    let mut app = Router::new()
        .merge(ops_routes(&state))
        .merge(work_routes(&state))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(DefaultBodyLimit::max(state.limits.max_body_bytes))
        .layer(axum::middleware::from_fn_with_state(
            Arc::clone(&state),
            middleware::record_metrics,
        ))
        .layer(CatchPanicLayer::custom(panic_response));
    if let Some(cors) = cors_layer(cors_origins) {
        app = app.layer(cors);
    }
    app.layer(PropagateRequestIdLayer::new(request_id.clone()))
        .layer(trace)
        .layer(SetRequestIdLayer::new(request_id, MakeRequestUuid))
        .with_state(state)
}
