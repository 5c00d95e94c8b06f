//! `/v1/rigs`: register, read, list and delete named rigs. A rig is given as
//! native JSON cameras or as a calibration file of a supported format (chosen by
//! the `format` query parameter, else by content type).

use std::sync::Arc;

use axum::extract::{FromRequest, Multipart, Path, Query, Request, State};
use axum::http::{header, StatusCode};
use axum::Json;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use super::error::{ApiBytes, ApiError, ErrorBody};
use super::AppState;
use crate::calib::{self, CalibFormat};
use crate::rigs::Rig;

/// File name given to a plain (non-multipart) rig body.
const BODY_FILE_NAME: &str = "body";
/// Most files in one multipart rig upload.
const MAX_CALIBRATION_FILES: usize = 4;

#[derive(Debug, Deserialize, IntoParams)]
pub struct RigQuery {
    /// Calibration format of the body: `json`, `toml` (anipose), `pose2sim` (its TOML,
    /// metres), `qualisys` (.qca.txt XML), `opencv` (EasyMocap intri.yml + extri.yml as
    /// two multipart files), `panoptic` (CMU Panoptic JSON). Default: from the content
    /// type, else guessed from the file.
    pub format: Option<String>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct RigList {
    pub rigs: Vec<Rig>,
}

/// Body parts of a rig upload: one `(file name, bytes)` per calibration file.
async fn uploaded_files(request: Request) -> Result<Vec<(String, Vec<u8>)>, ApiError> {
    let content_type = request
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    if !content_type.starts_with("multipart/form-data") {
        let ApiBytes(body) = ApiBytes::from_request(request, &()).await?;
        return Ok(vec![(BODY_FILE_NAME.to_string(), body.to_vec())]);
    }
    let mut multipart = Multipart::from_request(request, &())
        .await
        .map_err(|e| ApiError::bad_request(format!("malformed multipart body: {e}")))?;
    let mut files = Vec::new();
    while let Some(field) = multipart.next_field().await.map_err(multipart_error)? {
        if files.len() == MAX_CALIBRATION_FILES {
            return Err(ApiError::invalid(
                "body",
                format!("at most {MAX_CALIBRATION_FILES} calibration files"),
            ));
        }
        let name = field
            .file_name()
            .or(field.name())
            .unwrap_or(BODY_FILE_NAME)
            .to_string();
        let bytes = field.bytes().await.map_err(multipart_error)?;
        files.push((name, bytes.to_vec()));
    }
    Ok(files)
}

fn multipart_error(error: axum::extract::multipart::MultipartError) -> ApiError {
    if error.status() == StatusCode::PAYLOAD_TOO_LARGE {
        ApiError::payload_too_large(error.body_text())
    } else {
        ApiError::bad_request(format!("malformed multipart body: {}", error.body_text()))
    }
}

/// The calibration format: the `format` parameter, else the content type, else a
/// guess from the first file's name and content, else native JSON.
fn calibration_format(
    query: &RigQuery,
    content_type: &str,
    files: &[(String, Vec<u8>)],
) -> Result<CalibFormat, ApiError> {
    if let Some(name) = &query.format {
        return CalibFormat::from_name(name)
            .map_err(|e| ApiError::invalid("format", e.to_string()));
    }
    let guessed = files
        .first()
        .and_then(|(name, bytes)| CalibFormat::guess(name, bytes));
    Ok(CalibFormat::from_content_type(content_type)
        .filter(|f| *f != CalibFormat::Json || guessed != Some(CalibFormat::Panoptic))
        .or(guessed)
        .unwrap_or(CalibFormat::Json))
}

/// Register (or replace) a rig.
#[utoipa::path(put, path = "/v1/rigs/{id}", tag = "rigs", params(("id" = String, Path, description = "rig id"), RigQuery),
    request_body(content = String, description = "cameras as JSON, or a calibration file"),
    responses((status = 201, body = Rig), (status = 200, body = Rig), (status = 422, body = ErrorBody)))]
pub async fn put_rig(
    State(state): State<Arc<AppState>>,
    Path(id): Path<String>,
    Query(query): Query<RigQuery>,
    request: Request,
) -> Result<(StatusCode, Json<Rig>), ApiError> {
    let content_type = request
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_string();
    let files = uploaded_files(request).await?;
    let format = calibration_format(&query, &content_type, &files)?;
    let borrowed: Vec<(&str, &[u8])> = files
        .iter()
        .map(|(n, b)| (n.as_str(), b.as_slice()))
        .collect();
    let cameras =
        calib::import(format, &borrowed).map_err(|e| ApiError::invalid("body", e.to_string()))?;
    let (rig, created) = state
        .rigs
        .put_version(&id, cameras)
        .await
        .map_err(|e| ApiError::from_rig(e, "id"))?;
    let status = if created {
        StatusCode::CREATED
    } else {
        StatusCode::OK
    };
    Ok((status, Json(rig)))
}

#[derive(Debug, Deserialize, IntoParams)]
pub struct VersionQuery {
    /// A version of the rig (default: the current one).
    pub version: Option<u64>,
}

/// Read a rig (its current version, or `?version=N`).
#[utoipa::path(get, path = "/v1/rigs/{id}", tag = "rigs", params(("id" = String, Path, description = "rig id"), VersionQuery),
    responses((status = 200, body = Rig), (status = 404, body = ErrorBody)))]
pub async fn get_rig(
    State(state): State<Arc<AppState>>,
    Path(id): Path<String>,
    Query(query): Query<VersionQuery>,
) -> Result<Json<Rig>, ApiError> {
    let rig = match query.version {
        None => state.rigs.get_rig(&id).await,
        Some(version) => state.rigs.get_version(&id, version).await,
    };
    Ok(Json(rig.map_err(not_found)?))
}

/// Delete a rig.
#[utoipa::path(delete, path = "/v1/rigs/{id}", tag = "rigs", params(("id" = String, Path, description = "rig id")),
    responses((status = 204), (status = 404, body = ErrorBody)))]
pub async fn delete_rig(
    State(state): State<Arc<AppState>>,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    state.rigs.delete(&id).await.map_err(not_found)?;
    Ok(StatusCode::NO_CONTENT)
}

/// List every rig.
#[utoipa::path(get, path = "/v1/rigs", tag = "rigs", responses((status = 200, body = RigList)))]
pub async fn list_rigs(State(state): State<Arc<AppState>>) -> Result<Json<RigList>, ApiError> {
    let rigs = state
        .rigs
        .list()
        .await
        .map_err(|e| ApiError::from_rig(e, "id"))?;
    Ok(Json(RigList { rigs }))
}

fn not_found(error: crate::rigs::RigError) -> ApiError {
    match error {
        crate::rigs::RigError::NotFound { .. } => ApiError::not_found(error.to_string()),
        other => ApiError::from_rig(other, "id"),
    }
}
