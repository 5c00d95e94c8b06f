//! Wire types of the pose API (DESIGN.md "HTTP API"; `proto/upose3d.proto`
//! carries the same schema).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::camera::CameraSpec;

/// How 3D points are computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// Pose compiler plus image-branch MLE (the default).
    #[default]
    Upose3d,
    /// Flow-based maximum likelihood, image branch only.
    Mle,
    /// Confidence-weighted DLT.
    Dlt,
    /// Robust subset DLT.
    Ransac,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Self::Upose3d => "upose3d",
            Self::Mle => "mle",
            Self::Dlt => "dlt",
            Self::Ransac => "ransac",
        }
    }
}

/// The density of an image-branch keypoint for `mle` (sigma from the request).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Density {
    /// Bivariate Student-t (3 degrees of freedom): heavy tails whose pull redescends,
    /// so a confidently wrong view is rejected (default).
    #[default]
    Student,
    /// Laplace with RLE's residual scale.
    Laplace,
    /// Gaussian: weighted least squares in pixels.
    Gaussian,
}

/// The 3D refinement of `mle` and `upose3d`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Solver {
    /// Damped Newton on the analytic curvature (default).
    #[default]
    Newton,
    /// argmin's L-BFGS.
    Lbfgs,
}

/// `options` of a triangulation request; every field is optional.
#[derive(Debug, Clone, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TriangulateOptions {
    #[serde(default)]
    pub method: Method,
    /// Fewest valid views a joint needs (at least 2; default 2).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_views: Option<usize>,
    /// Keypoints whose score is below this are treated as missing (default 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub score_threshold: Option<f64>,
    /// RANSAC inlier threshold, raw pixels (default 15).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ransac_threshold_px: Option<f64>,
    /// `mle`: the density of a keypoint given its sigma (default `student`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub density: Option<Density>,
    /// `mle`, `upose3d`: the 3D refinement (default `newton`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub solver: Option<Solver>,
    /// upose3d: a joint whose largest 3D standard deviation exceeds this (rig units) is null.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_sigma_3d: Option<f64>,
}

/// One view of one frame: 2D keypoints in raw (distorted) image pixels.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ViewInput {
    /// Camera name in the rig.
    pub camera: String,
    /// One `[u, v]` or null per request joint.
    #[schema(value_type = Vec<Option<Vec<f64>>>)]
    pub keypoints: Vec<Option<[f64; 2]>>,
    /// Optional per-axis standard deviation `[su, sv]` in pixels, one per joint.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Vec<Option<Vec<f64>>>>)]
    pub sigma: Option<Vec<Option<[f64; 2]>>>,
    /// Optional detection confidence in [0, 1], one per joint; used when `sigma` is absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scores: Option<Vec<Option<f64>>>,
}

/// One synchronized frame.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct FrameInput {
    pub views: Vec<ViewInput>,
}

/// `POST /v1/triangulate`: 2D keypoints in, 3D out.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TriangulateRequest {
    /// Inline cameras (or give `rig`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cameras: Option<Vec<CameraSpec>>,
    /// Id of a rig registered with `PUT /v1/rigs/{id}` (or give `cameras`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rig: Option<String>,
    /// Joint names (canonical names, DESIGN.md), the order of every keypoint list.
    pub joints: Vec<String>,
    /// Consecutive synchronized frames, oldest first.
    pub frames: Vec<FrameInput>,
    #[serde(default)]
    pub options: TriangulateOptions,
}

/// 3D results of one frame; every list has one entry per joint.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct FrameOutput {
    #[schema(value_type = Vec<Option<Vec<f64>>>)]
    pub keypoints3d: Vec<Option<[f64; 3]>>,
    /// Upper triangle `[cxx, cxy, cxz, cyy, cyz, czz]` in squared rig units.
    #[schema(value_type = Vec<Option<Vec<f64>>>)]
    pub covariance: Vec<Option<[f64; 6]>>,
    /// Mean reprojection error over the views used, raw pixels.
    pub reprojection_error_px: Vec<Option<f64>>,
    /// Cameras that the estimate of each joint rests on.
    pub views_used: Vec<Vec<String>>,
    /// `mle`, `upose3d`: cameras whose observation of the joint the solution treated
    /// as an outlier (residual beyond 4 scale units); empty lists are omitted.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub views_discounted: Vec<Vec<String>>,
}

/// The response of `/v1/triangulate` and `/v1/poses`.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct TriangulateResponse {
    pub joints: Vec<String>,
    /// World units of the rig (`unknown` when the calibration does not say).
    pub units: String,
    pub method: Method,
    pub frames: Vec<FrameOutput>,
    /// Things the server noticed and worked around (never silently).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<String>,
    /// Milliseconds per stage and in total.
    pub timing_ms: BTreeMap<String, f64>,
}
