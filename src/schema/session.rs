//! The wire types of sessions (DESIGN.md "Sessions"): create, append frames,
//! the final frames with their absolute indices, and a session's state.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::{
    FrameInput, FrameOutput, Method, PersonsFrameOutput, PoseFrameInput, PosesOptions,
    TemporalPriorOutput,
};
use crate::camera::CameraSpec;

/// `options` of `POST /v1/sessions`: the options of `/v1/poses` (which include
/// every 3D option of `/v1/triangulate`), plus how final frames are made.
#[derive(Debug, Clone, Default, Serialize, Deserialize, ToSchema)]
pub struct SessionOptions {
    /// Frames a frame waits for before it is final: 0 (default) answers every
    /// frame as soon as it arrives (causal); `lag` frames of future make a
    /// fixed-lag smoother (with `acceleration_sd` or the compiler's window).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lag: Option<usize>,
    /// Frames before the first unanswered one that each solve sees again (the
    /// temporal prior's and the compiler's past context). Default: 16 with a
    /// temporal prior, the compiler's window − 1 for `upose3d`, else 0.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub history: Option<usize>,
    /// Keypoint frames: scores below this count as missing (as `/v1/triangulate`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub score_threshold: Option<f64>,
    /// Everything `/v1/poses` takes (method, 2D estimator, 3D options).
    #[serde(flatten)]
    pub poses: PosesOptions,
    /// Names matching no option (collected to be refused: a flattened struct
    /// cannot refuse them itself).
    #[serde(flatten, default, skip_serializing)]
    #[schema(ignore)]
    pub unknown: BTreeMap<String, serde_json::Value>,
}

impl SessionOptions {
    /// The option names that match nothing, if any.
    pub fn unknown_names(&self) -> Option<String> {
        (!self.unknown.is_empty()).then(|| {
            self.unknown
                .keys()
                .map(|k| format!("`{k}`"))
                .collect::<Vec<_>>()
                .join(", ")
        })
    }
}

/// `POST /v1/sessions`.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SessionRequest {
    /// Id of a registered rig (or give `cameras`). The session keeps the version
    /// it started with; a rig rewritten since ends the session's appends (409).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rig: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cameras: Option<Vec<CameraSpec>>,
    /// Joint names: required for keypoint frames; for image frames the joints
    /// returned (default every joint of the 2D estimator).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub joints: Option<Vec<String>>,
    #[serde(default)]
    pub options: SessionOptions,
}

/// The answer of `POST /v1/sessions` and `GET /v1/sessions/{id}`.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct SessionInfo {
    pub id: String,
    /// Seconds of idleness after which the session is deleted.
    pub expires_in_s: f64,
    pub method: Method,
    pub lag: usize,
    pub history: usize,
    /// Absolute index of the next frame the session expects.
    pub next_index: u64,
    /// Frames received but not final yet.
    pub pending: usize,
    /// Frames the session holds (history + pending), and its cap.
    pub buffered: usize,
    pub max_buffered: usize,
    /// `keypoints` or `images` once the first frames arrived.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub input: Option<String>,
}

/// `POST /v1/sessions/{id}/frames` with 2D keypoints (frames as `/v1/triangulate`).
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SessionFramesRequest {
    /// The absolute index of the first frame; when given it must be the
    /// session's `next_index` (a repeat or a gap is refused with 409).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub first_index: Option<u64>,
    #[serde(default)]
    pub frames: Vec<FrameInput>,
    /// The take ends here: every pending frame becomes final now.
    #[serde(default)]
    pub flush: bool,
}

/// `POST /v1/sessions/{id}/frames` with images (frames as `/v1/poses`; JSON with
/// base64 images, or the `metadata` part of a multipart body).
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SessionImageFramesRequest {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub first_index: Option<u64>,
    pub frames: Vec<PoseFrameInput>,
    #[serde(default)]
    pub flush: bool,
}

/// One final frame of a session.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct SessionFrameOutput {
    /// Absolute index in the session (0 = its first frame).
    pub index: u64,
    #[serde(flatten)]
    pub frame: FrameOutput,
}

/// The answer of `POST /v1/sessions/{id}/frames`: the frames that became final.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct SessionFramesResponse {
    pub id: String,
    pub joints: Vec<String>,
    pub units: String,
    pub method: Method,
    /// Oldest first; each frame is answered once, in order, over the session.
    pub frames: Vec<SessionFrameOutput>,
    pub next_index: u64,
    /// Frames received and not final yet (at most `lag`, 0 after `flush`).
    pub pending: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub temporal_prior: Option<TemporalPriorOutput>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub placement_sd: Option<f64>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<String>,
    pub timing_ms: BTreeMap<String, f64>,
}

/// One final frame of a multi-person session (frames with `persons`, or
/// `max_persons` > 1): ids stable over the session while a person is tracked.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct SessionPersonsFrameOutput {
    pub index: u64,
    #[serde(flatten)]
    pub frame: PersonsFrameOutput,
}

/// The answer of an append to a multi-person session.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct SessionPersonsFramesResponse {
    pub id: String,
    pub joints: Vec<String>,
    pub units: String,
    pub method: Method,
    pub frames: Vec<SessionPersonsFrameOutput>,
    pub next_index: u64,
    pub pending: usize,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<String>,
    pub timing_ms: BTreeMap<String, f64>,
}
