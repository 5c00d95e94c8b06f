//! `/v1/sessions`: live capture over HTTP. Create a session on a rig, append
//! frames (2D keypoints as `/v1/triangulate` frames, or images as `/v1/poses`
//! frames, JSON or multipart) and get back the frames that became final, delete
//! it. The state and the solves are the session layer's (`crate::session`).

use std::sync::Arc;
use std::time::Instant;

use axum::extract::{FromRequest, Multipart, Path, Request, State};
use axum::http::header::LOCATION;
use axum::http::{HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::de::DeserializeOwned;
use serde_json::Value;

use super::error::{ApiBytes, ApiError, ApiJson, ErrorBody};
use super::poses::{gather_frames, is_multipart, read_multipart};
use super::triangulate::{record_stages, resolve_rig, timing_ms};
use super::AppState;
use crate::rigs::RigError;
use crate::schema::{
    SessionFramesRequest, SessionFramesResponse, SessionImageFramesRequest, SessionInfo,
    SessionPersonsFramesResponse, SessionRequest,
};
use crate::session::{Answer, AppendAt, RigVersion, Session, SessionError, SessionSpec, Shape};

/// Open a live-capture session on a rig.
#[utoipa::path(post, path = "/v1/sessions", tag = "sessions", request_body = SessionRequest, responses(
    (status = 201, description = "the session", body = SessionInfo),
    (status = 422, description = "unknown rig, bad options", body = ErrorBody),
    (status = 429, description = "the server holds its most sessions", body = ErrorBody)))]
pub async fn create_session(
    State(state): State<Arc<AppState>>,
    ApiJson(request): ApiJson<SessionRequest>,
) -> Result<Response, ApiError> {
    let info = open(&state, request).await?;
    let location = format!("/v1/sessions/{}", info.id);
    let mut response = (StatusCode::CREATED, Json(info)).into_response();
    if let Ok(location) = HeaderValue::from_str(&location) {
        response.headers_mut().insert(LOCATION, location);
    }
    Ok(response)
}

/// A session's state.
#[utoipa::path(get, path = "/v1/sessions/{id}", tag = "sessions", responses(
    (status = 200, description = "the session", body = SessionInfo),
    (status = 404, description = "unknown or expired", body = ErrorBody)))]
pub async fn get_session(
    State(state): State<Arc<AppState>>,
    Path(id): Path<String>,
) -> Result<Json<SessionInfo>, ApiError> {
    info(&state, &id).await.map(Json)
}

/// End a session (its pending frames are dropped; append with `flush` first to get them).
#[utoipa::path(delete, path = "/v1/sessions/{id}", tag = "sessions", responses(
    (status = 204, description = "deleted"),
    (status = 404, description = "unknown or expired", body = ErrorBody)))]
pub async fn delete_session(
    State(state): State<Arc<AppState>>,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    close(&state, &id)?;
    Ok(StatusCode::NO_CONTENT)
}

/// Ends session `id`.
pub fn close(state: &AppState, id: &str) -> Result<(), ApiError> {
    state.sessions.remove(id)?;
    Ok(())
}

/// Append frames to a session; the answer holds the frames that became final.
#[utoipa::path(post, path = "/v1/sessions/{id}/frames", tag = "sessions",
    request_body(content = SessionFramesRequest,
        description = "2D keypoint frames as `/v1/triangulate`'s; or `SessionImageFramesRequest` (images as `/v1/poses`'s: JSON with base64 images, or multipart with a `metadata` part)"),
    responses(
        (status = 200, description = "the frames that became final: `SessionFramesResponse`; `SessionPersonsFramesResponse` in a multi-person session", body = SessionFramesResponse),
    (status = 404, description = "unknown or expired session", body = ErrorBody),
    (status = 409, description = "frames repeat or skip indices; the rig changed", body = ErrorBody),
    (status = 413, description = "too many frames in one append", body = ErrorBody),
    (status = 422, description = "semantically invalid", body = ErrorBody)))]
pub async fn append_frames(
    State(state): State<Arc<AppState>>,
    Path(id): Path<String>,
    request: Request,
) -> Result<Response, ApiError> {
    // An unknown session is 404 before its body is read.
    state.sessions.get(&id)?;
    let body = AppendBody::read(&state, request).await?;
    Ok(match append(&state, &id, body).await? {
        SessionAnswer::Single(response) => Json(response).into_response(),
        SessionAnswer::Persons(response) => Json(response).into_response(),
    })
}

/// Opens a session (the part of `POST /v1/sessions` shared with gRPC).
pub async fn open(state: &AppState, request: SessionRequest) -> Result<SessionInfo, ApiError> {
    let (cameras, version) =
        resolve_rig(state, request.cameras.as_ref(), request.rig.as_ref()).await?;
    let rig = request
        .rig
        .zip(version)
        .map(|(id, version)| RigVersion { id, version });
    let spec = SessionSpec {
        rig,
        cameras,
        joints: request.joints,
        options: request.options,
    };
    let window = state.pipeline.compiler().flatten().map(|c| c.window);
    let session = Session::new(state.sessions.new_id(), spec, window)?;
    let info = session.info(state.sessions.limits().idle.as_secs_f64());
    state.sessions.insert(session)?;
    Ok(info)
}

/// A session's state.
pub async fn info(state: &AppState, id: &str) -> Result<SessionInfo, ApiError> {
    let session = state.sessions.get(id)?;
    let session = session.lock().await;
    Ok(session.info(state.sessions.expires_in_s(id)))
}

/// What an append answers: the final frames of a one-person or a multi-person session.
#[derive(Debug)]
pub enum SessionAnswer {
    Single(SessionFramesResponse),
    Persons(SessionPersonsFramesResponse),
}

/// Appends `body` to session `id`: the frames that became final.
pub async fn append(
    state: &AppState,
    id: &str,
    body: AppendBody,
) -> Result<SessionAnswer, ApiError> {
    let started = Instant::now();
    let session = state.sessions.get(id)?;
    let mut session = session.lock().await;
    check_rig(state, &session).await?;
    let answer = match body {
        AppendBody::Keypoints(request) => {
            let at = AppendAt {
                first_index: request.first_index,
                flush: request.flush,
            };
            session
                .append_keypoints(&state.pipeline, request.frames, at)
                .await?
        }
        AppendBody::Images(request, parts) => {
            let at = AppendAt {
                first_index: request.first_index,
                flush: request.flush,
            };
            let frames = gather_frames(request.frames, parts)?;
            session.append_images(&state.pipeline, frames, at).await?
        }
    };
    state.sessions.touch(id);
    record_stages(state, &answer.stages);
    if session.shape() == Some(Shape::Persons) {
        return Ok(SessionAnswer::Persons(persons_response(
            &session, answer, started,
        )));
    }
    Ok(SessionAnswer::Single(frames_response(
        &session, answer, started,
    )))
}

/// The body of an append, by what its views carry (images: with the parts
/// their views name, from a multipart body or a gRPC message).
pub enum AppendBody {
    Keypoints(SessionFramesRequest),
    Images(
        SessionImageFramesRequest,
        Option<std::collections::HashMap<String, axum::body::Bytes>>,
    ),
}

impl AppendBody {
    /// Multipart is images; JSON is images when a view carries an `image` or
    /// names a `part`, keypoints otherwise.
    async fn read(state: &Arc<AppState>, request: Request) -> Result<Self, ApiError> {
        if is_multipart(&request) {
            let form = Multipart::from_request(request, state)
                .await
                .map_err(|e| ApiError::new(e.status(), "malformed_request", e.body_text()))?;
            let (request, parts) = read_multipart::<SessionImageFramesRequest>(form).await?;
            return Ok(AppendBody::Images(request, parts));
        }
        let ApiBytes(bytes) = ApiBytes::from_request(request, state).await?;
        let value: Value = serde_json::from_slice(&bytes).map_err(|e| {
            ApiError::new(
                StatusCode::BAD_REQUEST,
                "malformed_json",
                format!("malformed JSON: {e}"),
            )
        })?;
        if has_images(&value) {
            Ok(AppendBody::Images(typed(value)?, None))
        } else {
            Ok(AppendBody::Keypoints(typed(value)?))
        }
    }
}

/// Whether any view of a JSON body carries an image or names a part (a
/// `/v1/poses`-style body; else `/v1/triangulate`-style).
pub fn has_images(value: &Value) -> bool {
    value["frames"].as_array().is_some_and(|frames| {
        frames.iter().any(|f| {
            f["views"].as_array().is_some_and(|views| {
                views
                    .iter()
                    .any(|v| v.get("image").is_some() || v.get("part").is_some())
            })
        })
    })
}

/// The wire type `T` of a JSON body already parsed (422 when it does not match);
/// also the gRPC messages' last step (`grpc::convert`).
pub fn typed<T: DeserializeOwned>(value: Value) -> Result<T, ApiError> {
    serde_json::from_value(value).map_err(|e| {
        ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_request",
            format!("the JSON does not match the schema: {e}"),
        )
    })
}

/// A session started on a registered rig stops taking frames once the rig is
/// rewritten or deleted (its answers would mix two calibrations).
async fn check_rig(state: &AppState, session: &Session) -> Result<(), ApiError> {
    let Some(rig) = session.rig() else {
        return Ok(());
    };
    match state.rigs.get_rig(&rig.id).await {
        Ok(current) if current.version == rig.version => Ok(()),
        Ok(current) => Err(SessionError::RigChanged {
            rig: rig.id.clone(),
            started: rig.version,
            current: current.version,
        }
        .into()),
        Err(RigError::NotFound { .. }) => Err(SessionError::RigDeleted {
            rig: rig.id.clone(),
        }
        .into()),
        Err(e) => Err(ApiError::from_rig(e, "rig")),
    }
}

fn frames_response(session: &Session, answer: Answer, started: Instant) -> SessionFramesResponse {
    let info = session.info(0.0);
    SessionFramesResponse {
        id: session.id.clone(),
        joints: session.joints().to_vec(),
        units: session.units().to_string(),
        method: session.method(),
        frames: answer.frames,
        next_index: info.next_index,
        pending: info.pending,
        temporal_prior: answer.temporal_prior,
        placement_sd: answer.placement_sd,
        warnings: answer.warnings,
        timing_ms: timing_ms(&answer.stages, started),
    }
}

fn persons_response(
    session: &Session,
    answer: Answer,
    started: Instant,
) -> SessionPersonsFramesResponse {
    let info = session.info(0.0);
    SessionPersonsFramesResponse {
        id: session.id.clone(),
        joints: session.joints().to_vec(),
        units: session.units().to_string(),
        method: session.method(),
        frames: answer.persons,
        next_index: info.next_index,
        pending: info.pending,
        warnings: answer.warnings,
        timing_ms: timing_ms(&answer.stages, started),
    }
}
