//! The data contract of DESIGN.md ("HTTP API"; `proto/upose3d.proto` carries the
//! same schema): requests, options and per-frame results as they are written in
//! JSON. Shared by the HTTP layer, the pipeline (which validates requests into its
//! own types and answers `FrameOutput`s) and the offline tools' output files.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::camera::CameraSpec;

mod session;
pub use session::{
    SessionFrameOutput, SessionFramesRequest, SessionFramesResponse, SessionImageFramesRequest,
    SessionInfo, SessionOptions, SessionPersonsFrameOutput, SessionPersonsFramesResponse,
    SessionRequest,
};

/// How 3D points are computed.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema, clap::ValueEnum,
)]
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

/// An option that is a number, or `"auto"`: estimated from the request itself
/// (`acceleration_sd`: the prior's strength per joint from the evidence of the
/// per-frame estimates; `sigma_scale`: the image noise from the residuals).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum NumberOrAuto {
    Number(f64),
    Auto,
}

/// The word that asks for the prior from the clip.
const AUTO: &str = "auto";

impl Serialize for NumberOrAuto {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        match self {
            Self::Number(sd) => serializer.serialize_f64(*sd),
            Self::Auto => serializer.serialize_str(AUTO),
        }
    }
}

impl<'de> Deserialize<'de> for NumberOrAuto {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct Visitor;
        impl serde::de::Visitor<'_> for Visitor {
            type Value = NumberOrAuto;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a number or \"auto\"")
            }
            fn visit_f64<E: serde::de::Error>(self, v: f64) -> Result<Self::Value, E> {
                Ok(NumberOrAuto::Number(v))
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<Self::Value, E> {
                Ok(NumberOrAuto::Number(v as f64))
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<Self::Value, E> {
                Ok(NumberOrAuto::Number(v as f64))
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<Self::Value, E> {
                if v == AUTO {
                    Ok(NumberOrAuto::Auto)
                } else {
                    Err(E::invalid_value(serde::de::Unexpected::Str(v), &self))
                }
            }
        }
        deserializer.deserialize_any(Visitor)
    }
}

impl utoipa::PartialSchema for NumberOrAuto {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        use utoipa::openapi::schema::{ObjectBuilder, OneOfBuilder, SchemaType, Type};
        OneOfBuilder::new()
            .item(ObjectBuilder::new().schema_type(SchemaType::Type(Type::Number)))
            .item(
                ObjectBuilder::new()
                    .schema_type(SchemaType::Type(Type::String))
                    .enum_values(Some([AUTO])),
            )
            .description(Some(
                "A number, or \"auto\": estimated from the request itself",
            ))
            .into()
    }
}

impl utoipa::ToSchema for NumberOrAuto {}

impl std::str::FromStr for NumberOrAuto {
    type Err = String;
    /// `auto` or a positive number (command lines).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s == AUTO {
            return Ok(Self::Auto);
        }
        match s.parse::<f64>() {
            Ok(sd) if sd.is_finite() && sd > 0.0 => Ok(Self::Number(sd)),
            _ => Err(format!("{s:?}: expected \"auto\" or a positive number")),
        }
    }
}

impl std::fmt::Display for NumberOrAuto {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Number(sd) => write!(f, "{sd}"),
            Self::Auto => f.write_str(AUTO),
        }
    }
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
    /// `mle`, `upose3d`: a joint whose largest 3D standard deviation exceeds this
    /// (rig units) is null. Default 150 mm (`upose3d`: times √ of its compiler's
    /// `covariance_scale`, on the calibrated covariance).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_sigma_3d: Option<f64>,
    /// `mle`, `upose3d`: solve each joint's trajectory over the request's frames with
    /// a Gaussian prior of this standard deviation on its acceleration per axis (rig
    /// units per frame²), or `"auto"`: the strength each joint's own motion in the
    /// clip supports; absent (and no `acceleration_sd_per_s2`): every frame on its own.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub acceleration_sd: Option<NumberOrAuto>,
    /// The same prior in rig units per second², with `frame_rate`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub acceleration_sd_per_s2: Option<f64>,
    /// Frames per second of the clip (needed by `acceleration_sd_per_s2`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frame_rate: Option<f64>,
    /// `mle`, `upose3d`: every keypoint sigma of the image branch times this, or
    /// `"auto"`: per joint from the clip's own reprojection residuals (a first,
    /// Gaussian solve; the response's `sigma_scale`), for sigmas that are guesses
    /// (from scores or the 5 px default). Default 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma_scale: Option<NumberOrAuto>,
    /// A bone-length prior on the 3D (limbs, shoulder and hip widths): `"fit"`
    /// (each bone's median length over the request's frames) or lengths by bone
    /// name in rig units (`{"left_thigh": 412}`; bones not named get none). Each
    /// bone pulls its ends together with sd 3 % of its length, weighed against
    /// the joints' covariances. Off by default.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Object>)]
    pub bone_lengths: Option<BoneLengths>,
    /// `mle`, `upose3d`: the standard deviation per axis (rig units) of a 3D error
    /// that every view of a joint shares (where the 2D detector puts the joint,
    /// against the joint the answer is compared to: no reprojection residual shows
    /// it), added to each joint's covariance; the points are unchanged. Default:
    /// 30 mm when the request gives no `sigma` and no `scores` anywhere (nothing is
    /// known of the detector; measured on real detections, README), else 0. The
    /// response's `placement_sd` says what was added.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub placement_sd: Option<f64>,
}

impl TriangulateOptions {
    /// Whether the options ask for trajectories (an acceleration prior, per frame²
    /// or per second²).
    pub fn asks_trajectories(&self) -> bool {
        self.acceleration_sd.is_some() || self.acceleration_sd_per_s2.is_some()
    }
}

/// `options.bone_lengths`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum BoneLengths {
    /// `"fit"`.
    Fit(FitWord),
    Given(std::collections::BTreeMap<String, f64>),
}

/// The word `"fit"`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum FitWord {
    #[serde(rename = "fit")]
    Fit,
}

/// One view of one frame: 2D keypoints in raw (distorted) image pixels, of one
/// person (`keypoints`) or of every person the view saw (`persons`).
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ViewInput {
    /// Camera name in the rig.
    pub camera: String,
    /// One `[u, v]` or null per request joint (one person; or give `persons`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Vec<Option<Vec<f64>>>>)]
    pub keypoints: Option<Vec<Option<[f64; 2]>>>,
    /// Every person the view saw, in any order (the server associates them
    /// across views); instead of `keypoints`, `sigma` and `scores`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub persons: Option<Vec<PersonInput>>,
    /// Optional per-axis standard deviation `[su, sv]` in pixels, one per joint.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Vec<Option<Vec<f64>>>>)]
    pub sigma: Option<Vec<Option<[f64; 2]>>>,
    /// Optional detection confidence in [0, 1], one per joint; used when `sigma` is absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scores: Option<Vec<Option<f64>>>,
}

/// One person of a view (`views[].persons[]`): keypoints and their sigma or
/// scores, as a single-person view gives them.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PersonInput {
    /// One `[u, v]` or null per request joint.
    #[schema(value_type = Vec<Option<Vec<f64>>>)]
    pub keypoints: Vec<Option<[f64; 2]>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Vec<Option<Vec<f64>>>>)]
    pub sigma: Option<Vec<Option<[f64; 2]>>>,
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

impl TriangulateRequest {
    /// Whether any view lists `persons` (the answer is then per person).
    pub fn has_persons(&self) -> bool {
        self.frames
            .iter()
            .flat_map(|f| &f.views)
            .any(|v| v.persons.is_some())
    }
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

/// Whether `POST /v1/viewer` fits the skeleton and draws it over the keypoints.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum ViewerSkeleton {
    /// Fit where the joints allow it (the default).
    #[default]
    Auto,
    /// Fit, and answer 422 when it cannot be fitted.
    Fit,
    /// No skeleton.
    None,
}

fn unknown_units() -> String {
    "unknown".into()
}

/// The parts of a result the viewer reads: a `/v1/triangulate` or `/v1/poses`
/// response, or the JSON of `upose3d run` (which also says its frame rate).
#[derive(Debug, Clone, Deserialize, ToSchema)]
pub struct ViewerResult {
    pub joints: Vec<String>,
    #[serde(default = "unknown_units")]
    pub units: String,
    pub frames: Vec<FrameOutput>,
    #[serde(default)]
    pub frame_rate: Option<f64>,
}

/// The body of `POST /v1/viewer`: a result (of `/v1/triangulate`, `/v1/poses`
/// or `upose3d run`) and optionally its cameras, for the frusta and the views.
#[derive(Debug, Clone, Deserialize, ToSchema)]
pub struct ViewerRequest {
    pub result: ViewerResult,
    #[serde(default)]
    pub cameras: Option<Vec<CameraSpec>>,
    /// Id of a registered rig (or give `cameras`, or neither).
    #[serde(default)]
    pub rig: Option<String>,
    /// Frames per second of the timeline (default: the result's, else 30).
    #[serde(default)]
    pub frame_rate: Option<f64>,
    /// Title of the page.
    #[serde(default)]
    pub name: Option<String>,
    #[serde(default)]
    pub skeleton: ViewerSkeleton,
    /// Per camera name, per frame, the frame as a `data:image/jpeg;base64,…` or
    /// `data:image/png;base64,…` URL (or null), drawn under that camera's 2D view.
    #[serde(default)]
    pub images: Option<BTreeMap<String, Vec<Option<String>>>>,
}

/// The symmetric matrix of a covariance upper triangle `[cxx, cxy, cxz, cyy, cyz, czz]`.
pub fn covariance_from_upper(c: &[f64; 6]) -> nalgebra::Matrix3<f64> {
    nalgebra::Matrix3::new(c[0], c[1], c[2], c[1], c[3], c[4], c[2], c[4], c[5])
}

/// The upper triangle `[cxx, cxy, cxz, cyy, cyz, czz]` of a covariance (the wire form).
pub fn upper_from_covariance(c: &nalgebra::Matrix3<f64>) -> [f64; 6] {
    [
        c[(0, 0)],
        c[(0, 1)],
        c[(0, 2)],
        c[(1, 1)],
        c[(1, 2)],
        c[(2, 2)],
    ]
}

/// The response of `/v1/triangulate` and `/v1/poses`.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct TriangulateResponse {
    pub joints: Vec<String>,
    /// World units of the rig (`unknown` when the calibration does not say).
    pub units: String,
    pub method: Method,
    pub frames: Vec<FrameOutput>,
    /// `acceleration_sd: "auto"`: the prior the clip supported.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub temporal_prior: Option<TemporalPriorOutput>,
    /// `sigma_scale: "auto"`: per joint, the factor the clip's residuals put on its sigmas.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma_scale: Option<Vec<f64>>,
    /// The placement sd (rig units) added to every covariance (`options.placement_sd`
    /// or its default); absent when none was.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub placement_sd: Option<f64>,
    /// Things the server noticed and worked around (never silently).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<String>,
    /// Milliseconds per stage and in total.
    pub timing_ms: BTreeMap<String, f64>,
}

/// One 3D person of one frame (requests with `persons`).
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct PersonOutput {
    /// Stable across the request's frames while the person is tracked.
    pub id: u32,
    #[serde(flatten)]
    pub pose: FrameOutput,
    /// Per camera, the index of the 2D person (in that view's `persons`) it took.
    pub views_2d: BTreeMap<String, usize>,
}

/// Why a 2D person made no 3D person.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum UnmatchedReason {
    /// No person of another view is consistent with it (e.g. a bystander seen once).
    NoMatch,
    /// Fewer valid keypoints than the association needs (3).
    TooFewKeypoints,
    /// The same keypoints as an earlier person of the view (`duplicate_of`).
    Duplicate,
}

/// A 2D person that is in no 3D person of its frame.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct UnmatchedOutput {
    pub camera: String,
    /// Its index in that view's `persons`.
    pub person: usize,
    pub reason: UnmatchedReason,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duplicate_of: Option<usize>,
}

/// The 3D persons of one frame.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct PersonsFrameOutput {
    pub persons: Vec<PersonOutput>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub unmatched: Vec<UnmatchedOutput>,
}

/// One person over the request: where it was seen and what its own solve said.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct TrackOutput {
    pub id: u32,
    pub first_frame: usize,
    pub last_frame: usize,
    /// Frames the person was found in.
    pub frames: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub temporal_prior: Option<TemporalPriorOutput>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma_scale: Option<Vec<f64>>,
    /// The placement sd added to this person's covariances, when one was.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub placement_sd: Option<f64>,
}

/// The response of `/v1/triangulate` when its views list `persons`.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct PersonsResponse {
    pub joints: Vec<String>,
    pub units: String,
    pub method: Method,
    pub frames: Vec<PersonsFrameOutput>,
    /// Every person found, by id.
    pub tracks: Vec<TrackOutput>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<String>,
    pub timing_ms: BTreeMap<String, f64>,
}

/// With `acceleration_sd: "auto"`: what the clip said about its own motion.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct TemporalPriorOutput {
    /// How much larger the clip's frame-to-frame scatter is than the per-frame
    /// covariances (variance ratio, on the grid 1/4 … 16).
    pub noise_scale: f64,
    /// Per joint, the acceleration sd the trajectories were refined with (rig units
    /// per frame²); null where a joint had too few frames (left per frame).
    pub acceleration_sd: Vec<Option<f64>>,
}

/// `options` of a `/v1/poses` request; every field is optional.
#[derive(Debug, Clone, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PosesOptions {
    #[serde(default)]
    pub method: Method,
    /// Fewest valid views a joint needs (at least 2; default 2).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_views: Option<usize>,
    /// 2D keypoints whose score (BlazePose: visibility) is below this are left out
    /// of the 3D solve (default 0.3).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub keypoint_score_threshold: Option<f64>,
    /// A view whose pose score is below this has no 2D pose (default 0.5, the
    /// model's own threshold; higher values are stricter).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pose_score_threshold: Option<f64>,
    /// The compiler's temporal window (frames); must be the loaded compiler's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub window: Option<usize>,
    /// The 2D estimator, by model name (default: the shipped BlazePose landmark model).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub estimator: Option<String>,
    /// Return the per-view 2D results (`views_2d`).
    #[serde(default)]
    pub return_2d: bool,
    /// RANSAC inlier threshold, raw pixels (default 15).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ransac_threshold_px: Option<f64>,
    /// `mle`: the density of a keypoint given its sigma (default `student`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub density: Option<Density>,
    /// `mle`, `upose3d`: the 3D refinement (default `newton`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub solver: Option<Solver>,
    /// `mle`, `upose3d`: a joint whose largest 3D standard deviation exceeds this
    /// (rig units) is null. Default 150 mm (`upose3d`: times √ of its compiler's
    /// `covariance_scale`, on the calibrated covariance).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_sigma_3d: Option<f64>,
    /// As in `/v1/triangulate`: trajectories over the request's frames with this
    /// acceleration standard deviation (rig units per frame²), or `"auto"`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub acceleration_sd: Option<NumberOrAuto>,
    /// As in `/v1/triangulate`: the prior in rig units per second², with `frame_rate`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub acceleration_sd_per_s2: Option<f64>,
    /// Frames per second of the clip.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frame_rate: Option<f64>,
    /// As in `/v1/triangulate` (the 2D estimator's sigmas are calibrated: default 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma_scale: Option<NumberOrAuto>,
    /// As in `/v1/triangulate`: `"fit"` or lengths by bone name.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Object>)]
    pub bone_lengths: Option<BoneLengths>,
    /// As in `/v1/triangulate` (the 2D estimator gives sigmas: default 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub placement_sd: Option<f64>,
    /// Most people per view (default 1: one person, `PosesResponse`). Above 1
    /// every person found is associated across views and tracked over the
    /// frames, and the answer is a `PosesPersonsResponse` (at most 16).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_persons: Option<usize>,
}

impl PosesOptions {
    /// Whether the request asks for several people per view.
    pub fn has_persons(&self) -> bool {
        self.max_persons.is_some_and(|n| n > 1)
    }

    /// The options of the 3D stage.
    pub fn triangulation(&self) -> TriangulateOptions {
        TriangulateOptions {
            method: self.method,
            min_views: self.min_views,
            score_threshold: None,
            ransac_threshold_px: self.ransac_threshold_px,
            density: self.density,
            solver: self.solver,
            max_sigma_3d: self.max_sigma_3d,
            acceleration_sd: self.acceleration_sd,
            acceleration_sd_per_s2: self.acceleration_sd_per_s2,
            frame_rate: self.frame_rate,
            sigma_scale: self.sigma_scale,
            bone_lengths: self.bone_lengths.clone(),
            placement_sd: self.placement_sd,
        }
    }
}

/// One view of one frame of `/v1/poses`: the image, inline or as a multipart part.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PoseViewInput {
    /// Camera name in the rig.
    pub camera: String,
    /// Base64 JPEG or PNG (a `data:` URL prefix is accepted). JSON requests only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image: Option<String>,
    /// Multipart requests: the name of the part holding this view's image
    /// (default `"<frame index>:<camera>"`, e.g. `0:cam01`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub part: Option<String>,
    /// Optional person box `[x, y, w, h]`, raw image pixels (skips the detector).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Vec<f64>>)]
    pub bbox: Option<[f64; 4]>,
}

/// One synchronized frame of images.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PoseFrameInput {
    pub views: Vec<PoseViewInput>,
}

/// `POST /v1/poses`: images in, 3D out (JSON; or the `metadata` part of a multipart body).
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PosesRequest {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cameras: Option<Vec<CameraSpec>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rig: Option<String>,
    /// Joints to return (default: every joint of the 2D estimator).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub joints: Option<Vec<String>>,
    /// Consecutive synchronized frames, oldest first.
    pub frames: Vec<PoseFrameInput>,
    #[serde(default)]
    pub options: PosesOptions,
}

/// The 2D result of one view of one frame (`options.return_2d`), raw image pixels.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct View2dOutput {
    pub camera: String,
    #[schema(value_type = Vec<Option<Vec<f64>>>)]
    pub keypoints: Vec<Option<[f64; 2]>>,
    #[schema(value_type = Vec<Option<Vec<f64>>>)]
    pub sigma: Vec<Option<[f64; 2]>>,
    /// Per keypoint confidence (BlazePose: visibility).
    pub scores: Vec<Option<f64>>,
    /// `upose3d`: the compiler's refined keypoints `mu′` and `sigma′`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Vec<Option<Vec<f64>>>>)]
    pub compiler_keypoints: Option<Vec<Option<[f64; 2]>>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Vec<Option<Vec<f64>>>>)]
    pub compiler_sigma: Option<Vec<Option<[f64; 2]>>>,
    /// The person crop's axis-aligned bounds `[x, y, w, h]`.
    #[schema(value_type = Option<Vec<f64>>)]
    pub bbox: Option<[f64; 4]>,
    /// The pose score (BlazePose: the landmark model's pose flag).
    pub score: Option<f64>,
    /// Where the crop came from: `detector`, `tracking` or `box`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub crop: Option<String>,
    /// `max_persons` > 1: the index of this 2D person in its view (what
    /// `persons[].views_2d` refers to).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub person: Option<usize>,
}

/// The response of `/v1/poses` with `options.max_persons` > 1: as
/// `PersonsResponse`, with the 2D persons of every view when asked for.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct PosesPersonsResponse {
    pub joints: Vec<String>,
    pub units: String,
    pub method: Method,
    pub frames: Vec<PersonsFrameOutput>,
    pub tracks: Vec<TrackOutput>,
    /// `options.return_2d`: per frame, one entry per 2D person of each view
    /// (`person` its index in the view; a view with nobody has one entry without).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub views_2d: Option<Vec<Vec<View2dOutput>>>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<String>,
    pub timing_ms: BTreeMap<String, f64>,
}

/// The response of `/v1/poses`.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct PosesResponse {
    pub joints: Vec<String>,
    pub units: String,
    pub method: Method,
    pub frames: Vec<FrameOutput>,
    /// `options.return_2d`: per frame, one entry per view of the request.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub views_2d: Option<Vec<Vec<View2dOutput>>>,
    /// `acceleration_sd: "auto"`: the prior the clip supported.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub temporal_prior: Option<TemporalPriorOutput>,
    /// `sigma_scale: "auto"`: per joint, the factor the clip's residuals put on its sigmas.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma_scale: Option<Vec<f64>>,
    /// The placement sd added to every covariance, when one was.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub placement_sd: Option<f64>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<String>,
    pub timing_ms: BTreeMap<String, f64>,
}

/// `POST /v1/rigs/{id}/refine`: the 2D keypoints of a take (frames as in
/// `/v1/triangulate`, cameras of the rig named in the path).
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RefineRequest {
    /// Joint names, the order of every keypoint list.
    pub joints: Vec<String>,
    /// Synchronized frames of the take (at least 10 with keypoints in two views).
    pub frames: Vec<FrameInput>,
    #[serde(default)]
    pub options: RefineRequestOptions,
}

/// What the refinement may change.
#[derive(Debug, Clone, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RefineRequestOptions {
    /// `"flagged"` (default: the cameras judged off or suspect), `"all"`, or a list
    /// of camera names.
    #[serde(default)]
    #[schema(value_type = Object)]
    pub cameras: CameraSelection,
    /// Also refine one focal-length scale per moving camera.
    #[serde(default)]
    pub focal: bool,
}

/// `"flagged"`, `"all"` or camera names.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(untagged)]
pub enum CameraSelection {
    Keyword(String),
    Names(Vec<String>),
}

impl Default for CameraSelection {
    fn default() -> Self {
        CameraSelection::Keyword("flagged".into())
    }
}
