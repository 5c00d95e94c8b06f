//! `POST /v1/rigs/{id}/refine`: a take's 2D keypoints in; every camera's health,
//! the refined rig and the change per camera out; `?apply=true` stores the refined
//! rig as the rig's next version (only when the refinement lowered the robust cost).

use std::sync::Arc;

use axum::extract::{Path, Query, State};
use axum::Json;
use serde::Deserialize;
use utoipa::IntoParams;

use super::error::{ApiError, ApiJson, ErrorBody};
use super::AppState;
use crate::pipeline::{refine_clip, validate};
use crate::rigfile::RefineReport;
use crate::rigfit::{FreeCameras, RefineOptions};
use crate::rigs::RigError;
use crate::schema::{CameraSelection, RefineRequest, TriangulateOptions, TriangulateRequest};

#[derive(Debug, Deserialize, IntoParams)]
pub struct RefineQuery {
    /// Store the refined rig as the next version (default false: report only).
    #[serde(default)]
    pub apply: bool,
}

/// Rig health and refinement from a take's 2D keypoints.
#[utoipa::path(post, path = "/v1/rigs/{id}/refine", tag = "rigs",
    params(("id" = String, Path, description = "rig id"), RefineQuery),
    request_body = RefineRequest,
    responses(
        (status = 200, body = RefineReport),
        (status = 404, description = "no such rig", body = ErrorBody),
        (status = 422, description = "too few frames or keypoints, degenerate motion, unknown camera", body = ErrorBody)))]
pub async fn refine_rig(
    State(state): State<Arc<AppState>>,
    Path(id): Path<String>,
    Query(query): Query<RefineQuery>,
    ApiJson(request): ApiJson<RefineRequest>,
) -> Result<Json<RefineReport>, ApiError> {
    let rig = state.rigs.get_rig(&id).await.map_err(|e| match e {
        RigError::NotFound { .. } => ApiError::not_found(e.to_string()),
        other => ApiError::from_rig(other, "id"),
    })?;
    let options = RefineOptions {
        free: free_cameras(&request.options.cameras)?,
        focal: request.options.focal,
    };
    let triangulate = TriangulateRequest {
        cameras: None,
        rig: None,
        joints: request.joints,
        frames: request.frames,
        options: TriangulateOptions::default(),
    };
    let clip = validate(rig.cameras.clone(), &triangulate)?;
    let refinement = refine_clip(clip, options).await?;
    let mut report = RefineReport::from_refinement(&refinement, &rig.cameras);
    if query.apply && refinement.applied {
        let (stored, _) = state
            .rigs
            .put_version(&id, report.cameras.clone())
            .await
            .map_err(|e| ApiError::from_rig(e, "id"))?;
        report.version = Some(stored.version);
    }
    Ok(Json(report))
}

fn free_cameras(selection: &CameraSelection) -> Result<FreeCameras, ApiError> {
    match selection {
        CameraSelection::Keyword(k) if k == "flagged" => Ok(FreeCameras::Flagged),
        CameraSelection::Keyword(k) if k == "all" => Ok(FreeCameras::All),
        CameraSelection::Keyword(k) => Err(ApiError::invalid(
            "options.cameras",
            format!("`{k}`: give \"flagged\", \"all\" or a list of camera names"),
        )),
        CameraSelection::Names(names) => Ok(FreeCameras::Named(names.clone())),
    }
}
