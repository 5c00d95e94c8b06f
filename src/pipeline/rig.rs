//! Rig health and refinement on a validated clip: the one entry that
//! `POST /v1/rigs/{id}/refine`, `upose3d refine-rig` and `upose3d run` share, and
//! the health warnings every solve carries.

use crate::rigfit::{
    self, CameraHealth, RefineOptions, Refinement, RigFitError, Verdict, MIN_OBSERVATIONS,
};

use super::{Clip, PipelineError};

/// Most (frame, joint) points a solve's health check reads; longer clips are
/// read at an even stride (refinement reads every point).
pub const MAX_HEALTH_POINTS: usize = 1500;

/// The health of every camera from the clip's keypoints (at most
/// `MAX_HEALTH_POINTS` frames × joints, evenly spread).
pub fn clip_health(clip: &Clip) -> Vec<CameraHealth> {
    let joints = clip.joints.len().max(1);
    if clip.frames.len() * joints < MIN_OBSERVATIONS {
        // No camera can reach the keypoints a verdict needs: every one is `unknown`.
        return rigfit::camera_health(&clip.cameras, &[]);
    }
    let stride = (clip.frames.len() * joints)
        .div_ceil(MAX_HEALTH_POINTS)
        .max(1);
    if stride == 1 {
        return rigfit::camera_health(&clip.cameras, &clip.frames);
    }
    let frames: Vec<_> = clip.frames.iter().step_by(stride).cloned().collect();
    rigfit::camera_health(&clip.cameras, &frames)
}

/// One warning per camera judged `off` (a request's few frames make `suspect`
/// too weak to warn about; `upose3d refine-rig` and the refine endpoint report it).
pub fn health_warnings(health: &[CameraHealth]) -> Vec<String> {
    health
        .iter()
        .filter(|h| h.verdict == Verdict::Off)
        .map(|h| {
            format!(
                "camera {} looks off: its keypoints sit {:.1} px ({:.1} sigma) from where the other cameras put them \
                 (pose error {:.2} deg, {:.1} rig units; {} keypoints); refine the rig (POST /v1/rigs/{{id}}/refine, \
                 upose3d refine-rig) or recalibrate",
                h.camera, h.systematic_px, h.ratio, h.pose_error.rotation_deg, h.pose_error.translation, h.observations
            )
        })
        .collect()
}

/// Refines the clip's rig on the blocking pool.
pub async fn refine_clip(clip: Clip, options: RefineOptions) -> Result<Refinement, PipelineError> {
    tokio::task::spawn_blocking(move || refine_clip_now(&clip, &options))
        .await
        .map_err(|e| PipelineError::internal(format!("refinement task failed: {e}")))?
}

/// Refines the clip's rig on the calling thread.
pub fn refine_clip_now(clip: &Clip, options: &RefineOptions) -> Result<Refinement, PipelineError> {
    rigfit::refine_rig(&clip.cameras, &clip.frames, options).map_err(refine_error)
}

fn refine_error(error: RigFitError) -> PipelineError {
    match error {
        RigFitError::Invalid { field, message } => {
            PipelineError::invalid(format!("options.{field}"), message)
        }
        RigFitError::Camera { .. } => PipelineError::internal(error.to_string()),
        RigFitError::TooFewFrames { .. }
        | RigFitError::TooFewObservations { .. }
        | RigFitError::Degenerate { .. } => PipelineError::invalid("frames", error.to_string()),
    }
}
