//! `POST /v1/triangulate`: 2D keypoints of calibrated views in, 3D out. Resolves
//! the request's cameras (inline or a registered rig), hands the request to the
//! pipeline (`validate` + `solve_clip`) and records the stages it timed. [`answer`]
//! is the transport-neutral part, shared with the gRPC `Triangulate`.

use std::sync::Arc;
use std::time::Instant;

use axum::extract::State;
use axum::response::{IntoResponse, Response};
use axum::Json;

use super::error::{ApiError, ApiJson, ErrorBody};
use super::AppState;
use crate::camera::CameraSpec;
use crate::pipeline::{validate, validate_persons, StageTimes};
use crate::schema::{PersonsResponse, TriangulateRequest, TriangulateResponse};

/// Triangulate 2D keypoints of calibrated views into 3D: one person per view
/// (`keypoints`), or every person of each view (`persons`), associated across
/// views and tracked over the frames.
#[utoipa::path(post, path = "/v1/triangulate", tag = "pose", request_body = TriangulateRequest, responses(
    (status = 200, description = "`TriangulateResponse`; `PersonsResponse` when the views list `persons`", content(
        (TriangulateResponse = "application/json"),
        (PersonsResponse = "application/json"))),
    (status = 400, description = "malformed JSON", body = ErrorBody),
    (status = 413, description = "too large", body = ErrorBody),
    (status = 422, description = "semantically invalid; `field` names the JSON path", body = ErrorBody),
    (status = 429, description = "overloaded", body = ErrorBody)))]
pub async fn triangulate(
    State(state): State<Arc<AppState>>,
    ApiJson(request): ApiJson<TriangulateRequest>,
) -> Result<Response, ApiError> {
    Ok(match answer(&state, request).await? {
        TriangulateAnswer::Single(response) => Json(response).into_response(),
        TriangulateAnswer::Persons(response) => Json(response).into_response(),
    })
}

/// What a triangulation answers: one person per view, or every person.
#[derive(Debug)]
pub enum TriangulateAnswer {
    Single(TriangulateResponse),
    Persons(PersonsResponse),
}

/// The answer of `/v1/triangulate` (and of the gRPC `Triangulate`): resolves the
/// cameras, validates, solves and records the stages it timed.
pub async fn answer(
    state: &AppState,
    request: TriangulateRequest,
) -> Result<TriangulateAnswer, ApiError> {
    let started = Instant::now();
    let specs = resolve_cameras(state, request.cameras.as_ref(), request.rig.as_ref()).await?;
    if request.has_persons() {
        return triangulate_persons(state, specs, &request, started)
            .await
            .map(TriangulateAnswer::Persons);
    }
    let method = request.options.method;
    let clip = validate(specs, &request)?;
    let (clip, solved) = state.pipeline.solve_clip(clip, &request.options).await?;
    record_stages(state, &solved.stages);
    Ok(TriangulateAnswer::Single(TriangulateResponse {
        joints: clip.joints,
        units: clip.units,
        method,
        frames: solved.frames,
        temporal_prior: solved.temporal_prior,
        sigma_scale: solved.sigma_scale,
        placement_sd: solved.placement_sd,
        warnings: solved.warnings,
        timing_ms: timing_ms(&solved.stages, started),
    }))
}

/// The multi-person answer: every person of every frame, with stable ids.
async fn triangulate_persons(
    state: &AppState,
    specs: Vec<CameraSpec>,
    request: &TriangulateRequest,
    started: Instant,
) -> Result<PersonsResponse, ApiError> {
    let clip = validate_persons(specs, request)?;
    let (clip, solved) = state.pipeline.solve_persons(clip, &request.options).await?;
    record_stages(state, &solved.stages);
    Ok(PersonsResponse {
        joints: clip.joints,
        units: clip.units,
        method: request.options.method,
        frames: solved.frames,
        tracks: solved.tracks,
        warnings: solved.warnings,
        timing_ms: timing_ms(&solved.stages, started),
    })
}

/// Milliseconds per stage and in total since `started`.
pub(super) fn timing_ms(
    stages: &StageTimes,
    started: Instant,
) -> std::collections::BTreeMap<String, f64> {
    let mut timing_ms = stages.to_ms();
    timing_ms.insert("total".to_string(), started.elapsed().as_secs_f64() * 1e3);
    timing_ms
}

/// Records every stage a request ran in the metrics and the latency statistics.
pub(super) fn record_stages(state: &AppState, stages: &StageTimes) {
    for (stage, elapsed) in stages.iter() {
        state.telemetry.record_stage(stage, elapsed);
    }
}

/// The cameras of a request: inline, or the registered rig it names.
pub async fn resolve_cameras(
    state: &AppState,
    cameras: Option<&Vec<CameraSpec>>,
    rig: Option<&String>,
) -> Result<Vec<CameraSpec>, ApiError> {
    resolve_rig(state, cameras, rig)
        .await
        .map(|(cameras, _)| cameras)
}

/// [`resolve_cameras`], with the version of the registered rig when the request names one.
pub async fn resolve_rig(
    state: &AppState,
    cameras: Option<&Vec<CameraSpec>>,
    rig: Option<&String>,
) -> Result<(Vec<CameraSpec>, Option<u64>), ApiError> {
    match (cameras, rig) {
        (Some(_), Some(_)) => Err(ApiError::invalid(
            "rig",
            "give either `cameras` or `rig`, not both",
        )),
        (Some(cameras), None) => Ok((cameras.clone(), None)),
        (None, Some(id)) => state
            .rigs
            .get_rig(id)
            .await
            .map(|stored| (stored.cameras, Some(stored.version)))
            .map_err(|e| ApiError::from_rig(e, "rig")),
        (None, None) => Err(ApiError::invalid(
            "cameras",
            "give `cameras` or the id of a registered `rig`",
        )),
    }
}
