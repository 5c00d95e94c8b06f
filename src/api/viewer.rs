//! `GET /v1/viewer`: the viewer page, which opens a result file chosen on the
//! viewer's machine; `POST /v1/viewer`: the page with a posted result embedded.
//! Both pages make no request of their own (their Content-Security-Policy
//! forbids any).

use std::sync::Arc;

use axum::extract::State;
use axum::response::Html;

use super::error::{ApiError, ApiJson, ErrorBody};
use super::triangulate::resolve_cameras;
use super::AppState;
use crate::export::viewer::viewer_page;
use crate::pipeline::result_page;
use crate::schema::ViewerRequest;

/// The timeline's rate when neither the request nor its result says.
const DEFAULT_FRAME_RATE: f64 = 30.0;

/// The empty viewer: open a result JSON with its file picker.
#[utoipa::path(get, path = "/v1/viewer", tag = "viewer",
    responses((status = 200, description = "HTML page", content_type = "text/html")))]
pub async fn empty_viewer() -> Result<Html<String>, ApiError> {
    viewer_page(None)
        .map(Html)
        .map_err(|e| ApiError::from(crate::pipeline::PipelineError::internal(e.to_string())))
}

/// The viewer with a result embedded: skeleton, 95 % ellipsoids, frusta, timeline.
#[utoipa::path(post, path = "/v1/viewer", tag = "viewer",
    request_body = ViewerRequest,
    responses(
        (status = 200, description = "HTML page", content_type = "text/html"),
        (status = 422, description = "result lists that do not match its joints, an unknown rig, a bad camera or rate", body = ErrorBody)))]
pub async fn posted_viewer(
    State(state): State<Arc<AppState>>,
    ApiJson(request): ApiJson<ViewerRequest>,
) -> Result<Html<String>, ApiError> {
    let cameras = match (&request.cameras, &request.rig) {
        (None, None) => Vec::new(),
        (cameras, rig) => resolve_cameras(&state, cameras.as_ref(), rig.as_ref()).await?,
    };
    let page = tokio::task::spawn_blocking(move || {
        let name = request.name.as_deref().unwrap_or("upose3d result");
        let rate = request
            .frame_rate
            .or(request.result.frame_rate)
            .unwrap_or(DEFAULT_FRAME_RATE);
        result_page(
            name,
            &request.result,
            &cameras,
            rate,
            request.skeleton,
            request.images.as_ref(),
        )
    })
    .await
    .map_err(|e| ApiError::from(crate::pipeline::PipelineError::internal(e.to_string())))??;
    Ok(Html(page))
}
