//! `POST /v1/poses`: synchronized images of calibrated views in, 3D out. Reads
//! the JSON (base64 images) or multipart form (a `metadata` part plus one binary
//! part per view image), gathers each view's image bytes into the pipeline's
//! `PosesInput`, and hands it to `Pipeline::estimate_poses` (image checks,
//! decoding, the 2D stage, the same 3D solve as `/v1/triangulate`).

use std::collections::HashMap;
use std::sync::Arc;

use axum::body::Bytes;
use axum::extract::{FromRequest, Multipart, Request, State};
use axum::http::header::CONTENT_TYPE;
use axum::response::{IntoResponse, Response};
use axum::Json;
use base64::Engine;
use serde::de::DeserializeOwned;

use super::error::{ApiError, ApiJson, ErrorBody};
use super::triangulate::{record_stages, resolve_cameras};
use super::AppState;
use crate::camera::CameraSpec;
use crate::pipeline::{ImageSource, PosesInput, ViewImageInput, MAX_VIEW_IMAGES};
use crate::schema::{PoseFrameInput, PosesPersonsResponse, PosesRequest, PosesResponse};

/// Multipart part holding the request's JSON.
pub const METADATA_PART: &str = "metadata";

/// Estimate 3D poses from synchronized images of calibrated cameras.
#[utoipa::path(post, path = "/v1/poses", tag = "pose", request_body(content = PosesRequest,
    description = "JSON with base64 images, or multipart/form-data: a `metadata` part with this JSON (views name their image `part`) and one binary JPEG/PNG part per view image"),
    responses(
    (status = 200, description = "`PosesResponse`; `PosesPersonsResponse` when `options.max_persons` > 1", content(
        (PosesResponse = "application/json"),
        (PosesPersonsResponse = "application/json"))),
    (status = 400, description = "malformed JSON or multipart body", body = ErrorBody),
    (status = 413, description = "too large: body, pixels, or frames × views", body = ErrorBody),
    (status = 422, description = "semantically invalid; `field` names the JSON path", body = ErrorBody),
    (status = 429, description = "overloaded", body = ErrorBody),
    (status = 503, description = "models still loading", body = ErrorBody)))]
pub async fn poses(
    State(state): State<Arc<AppState>>,
    request: Request,
) -> Result<Response, ApiError> {
    let (request, parts) = if is_multipart(&request) {
        let form = Multipart::from_request(request, &state)
            .await
            .map_err(|e| ApiError::new(e.status(), "malformed_request", e.body_text()))?;
        read_multipart(form).await?
    } else {
        let ApiJson(request) = ApiJson::<PosesRequest>::from_request(request, &state).await?;
        (request, None)
    };
    Ok(match answer(&state, request, parts).await? {
        PosesAnswer::Single(response) => Json(response).into_response(),
        PosesAnswer::Persons(response) => Json(response).into_response(),
    })
}

/// What a poses request answers: one person, or every person (`max_persons` > 1).
#[derive(Debug)]
pub enum PosesAnswer {
    Single(PosesResponse),
    Persons(PosesPersonsResponse),
}

/// The answer of `/v1/poses` (and of the gRPC `Poses`): `parts` holds the images
/// the views name with `part` (multipart, gRPC), else they are inline base64.
pub async fn answer(
    state: &AppState,
    request: PosesRequest,
    parts: Option<HashMap<String, Bytes>>,
) -> Result<PosesAnswer, ApiError> {
    let cameras = resolve_cameras(state, request.cameras.as_ref(), request.rig.as_ref()).await?;
    let persons = request.options.has_persons();
    let input = gather_images(request, cameras, parts)?;
    if persons {
        let (response, stages) = state.pipeline.estimate_poses_persons(input).await?;
        record_stages(state, &stages);
        return Ok(PosesAnswer::Persons(response));
    }
    let (response, stages) = state.pipeline.estimate_poses(input).await?;
    record_stages(state, &stages);
    Ok(PosesAnswer::Single(response))
}

/// Whether the request's body is multipart/form-data.
pub fn is_multipart(request: &Request) -> bool {
    request
        .headers()
        .get(CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("multipart/form-data"))
}

/// Reads every part of a multipart body: the `metadata` JSON and the image parts by name.
pub async fn read_multipart<T: DeserializeOwned>(
    mut form: Multipart,
) -> Result<(T, Option<HashMap<String, Bytes>>), ApiError> {
    let mut metadata = None;
    let mut parts = HashMap::new();
    while let Some(field) = form
        .next_field()
        .await
        .map_err(|e| ApiError::new(e.status(), "malformed_request", e.body_text()))?
    {
        let Some(name) = field.name().map(str::to_string) else {
            return Err(ApiError::bad_request(
                "a multipart part without a name (Content-Disposition: form-data; name=...)",
            ));
        };
        let bytes = field
            .bytes()
            .await
            .map_err(|e| ApiError::new(e.status(), "malformed_request", e.body_text()))?;
        if name == METADATA_PART {
            metadata = Some(serde_json::from_slice::<T>(&bytes).map_err(|e| {
                ApiError::new(
                    axum::http::StatusCode::UNPROCESSABLE_ENTITY,
                    "invalid_request",
                    format!("the `metadata` part does not match the schema: {e}"),
                )
                .with_field(METADATA_PART)
            })?);
        } else if parts.insert(name.clone(), bytes).is_some() {
            return Err(ApiError::invalid(name, "a part name appears twice"));
        }
    }
    let metadata = metadata.ok_or_else(|| {
        ApiError::invalid(
            METADATA_PART,
            "a multipart request needs a `metadata` part (JSON)",
        )
    })?;
    Ok((metadata, Some(parts)))
}

/// The images of every view: inline base64 (JSON) or the named part (multipart).
pub fn gather_images(
    request: PosesRequest,
    cameras: Vec<CameraSpec>,
    parts: Option<HashMap<String, Bytes>>,
) -> Result<PosesInput, ApiError> {
    Ok(PosesInput {
        cameras,
        joints: request.joints,
        frames: gather_frames(request.frames, parts)?,
        options: request.options,
    })
}

/// The images of every view of `frames`: inline base64 (JSON) or the named part (multipart).
pub fn gather_frames(
    request_frames: Vec<PoseFrameInput>,
    mut parts: Option<HashMap<String, Bytes>>,
) -> Result<Vec<Vec<ViewImageInput>>, ApiError> {
    let views: usize = request_frames.iter().map(|f| f.views.len()).sum();
    if views > MAX_VIEW_IMAGES {
        return Err(ApiError::payload_too_large(format!(
            "{views} view images (frames × views); at most {MAX_VIEW_IMAGES} per request"
        ))
        .with_field("frames"));
    }
    let mut frames = Vec::with_capacity(request_frames.len());
    for (f, frame) in request_frames.into_iter().enumerate() {
        let mut views = Vec::with_capacity(frame.views.len());
        for (v, view) in frame.views.into_iter().enumerate() {
            let path = format!("frames[{f}].views[{v}]");
            let source = match (&mut parts, view.image) {
                (None, Some(text)) => ImageSource::Encoded(decode_base64(&text, &path)?),
                (None, None) => {
                    return Err(ApiError::invalid(
                        format!("{path}.image"),
                        "each view needs its `image` (base64 JPEG or PNG)",
                    ))
                }
                (Some(_), Some(_)) => {
                    return Err(ApiError::invalid(
                        format!("{path}.image"),
                        "multipart requests carry images as parts; name them with `part`",
                    ))
                }
                (Some(parts), None) => {
                    let name = view
                        .part
                        .clone()
                        .unwrap_or_else(|| default_part_name(f, &view.camera));
                    let bytes = parts.remove(&name).ok_or_else(|| {
                        ApiError::invalid(
                            format!("{path}.part"),
                            format!("no part named `{name}` in the multipart body"),
                        )
                    })?;
                    ImageSource::Encoded(bytes)
                }
            };
            if let Some(bbox) = view.bbox {
                if !(bbox.iter().all(|v| v.is_finite()) && bbox[2] > 0.0 && bbox[3] > 0.0) {
                    return Err(ApiError::invalid(
                        format!("{path}.bbox"),
                        "a box is [x, y, w, h] with finite values and w, h > 0",
                    ));
                }
            }
            views.push(ViewImageInput {
                camera: view.camera,
                source,
                bbox: view.bbox,
            });
        }
        frames.push(views);
    }
    Ok(frames)
}

/// The part a view's image is in when the view does not name one: `"<frame>:<camera>"`.
pub fn default_part_name(frame: usize, camera: &str) -> String {
    format!("{frame}:{camera}")
}

fn decode_base64(text: &str, path: &str) -> Result<Bytes, ApiError> {
    let payload = match text.strip_prefix("data:") {
        Some(url) => url.split_once(',').map_or(url, |(_, data)| data),
        None => text,
    };
    base64::engine::general_purpose::STANDARD
        .decode(payload.trim())
        .map(Bytes::from)
        .map_err(|e| ApiError::invalid(format!("{path}.image"), format!("not base64: {e}")))
}
