//! Request-level policies: the concurrency limit (429 at once instead of an
//! unbounded queue), the request time limit (408), and the metrics/stats record
//! of every response.

use std::sync::Arc;
use std::time::Instant;

use axum::extract::{MatchedPath, Request, State};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::error::{ApiError, ErrorCode};
use super::AppState;

/// Label for requests that matched no route.
const UNMATCHED_ROUTE: &str = "unmatched";

/// Admits a request only if a concurrency permit is free right now.
pub async fn limit_concurrency(
    State(state): State<Arc<AppState>>,
    request: Request,
    next: Next,
) -> Response {
    match state.try_permit() {
        Some(_permit) => next.run(request).await,
        None => ApiError::overloaded(state.limits.max_concurrent).into_response(),
    }
}

/// Answers 408 when the handler takes longer than the configured limit.
pub async fn limit_time(
    State(state): State<Arc<AppState>>,
    request: Request,
    next: Next,
) -> Response {
    let limit = state.limits.request_timeout;
    match tokio::time::timeout(limit, next.run(request)).await {
        Ok(response) => response,
        Err(_) => ApiError::timeout(limit.as_secs_f64()).into_response(),
    }
}

/// Records latency by route and status, the in-flight gauge and error counts.
pub async fn record_metrics(
    State(state): State<Arc<AppState>>,
    request: Request,
    next: Next,
) -> Response {
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_string())
        .unwrap_or_else(|| UNMATCHED_ROUTE.to_string());
    let started = Instant::now();
    let response = {
        let _in_flight = state.telemetry.metrics.track_in_flight();
        next.run(request).await
    };
    let status = response.status().as_u16();
    state
        .telemetry
        .record_request(&route, status, started.elapsed());
    if let Some(ErrorCode(code)) = response.extensions().get::<ErrorCode>() {
        state.telemetry.metrics.count_error(code);
    }
    response
}
