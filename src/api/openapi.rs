//! The OpenAPI document, generated from the handlers' annotations so it cannot
//! drift from the code.

use axum::Json;
use utoipa::OpenApi;

use super::error::{ErrorBody, ErrorDetail};
use super::{ops, poses, refine, rigs, sessions, triangulate, viewer};

#[derive(OpenApi)]
#[openapi(
    info(title = "upose3d", description = "Multi-view 3D human pose estimation with uncertainty (UPose3D)."),
    paths(
        ops::live, ops::ready, ops::v2_live, ops::v2_ready, ops::metrics, ops::stats, ops::models,
        openapi_json, triangulate::triangulate, poses::poses,
        rigs::put_rig, rigs::get_rig, rigs::delete_rig, rigs::list_rigs, refine::refine_rig,
        sessions::create_session, sessions::get_session, sessions::delete_session,
        sessions::append_frames,
        viewer::empty_viewer, viewer::posted_viewer,
    ),
    components(schemas(
        ErrorBody, ErrorDetail, ops::HealthBody, crate::schema::SessionImageFramesRequest,
        crate::schema::SessionPersonsFramesResponse
    )),
    tags(
        (name = "pose", description = "3D pose from calibrated views"),
        (name = "rigs", description = "Registered camera rigs"),
        (name = "sessions", description = "Live capture: temporal state across requests"),
        (name = "viewer", description = "A page that plays a result"),
        (name = "ops", description = "Health, metrics and introspection"),
    )
)]
pub struct ApiDoc;

/// This document.
#[utoipa::path(get, path = "/openapi.json", tag = "ops", responses((status = 200, description = "OpenAPI 3.1 document")))]
pub async fn openapi_json() -> Json<utoipa::openapi::OpenApi> {
    Json(ApiDoc::openapi())
}
