//! `options.bone_lengths`: the bone-length prior of `triangulate::bones` on a
//! solved clip: the lengths (fitted over the clip, or given) checked against the
//! joints, the prior applied per frame, and the moved joints' reprojection
//! errors measured again against the clip's 2D.

use nalgebra::Vector3;

use super::{Clip, PipelineError};
use crate::schema::{BoneLengths, FrameOutput, Method, TriangulateOptions};
use crate::triangulate::bones::{apply_to_frame, bones_among, fitted_lengths, BonePrior, BONES};

const FIELD: &str = "options.bone_lengths";

/// The prior a request asks for, checked before the solve.
#[derive(Debug, Clone, PartialEq)]
pub enum BoneSetting {
    /// Lengths from the clip's own solve.
    Fit,
    Given(Vec<BonePrior>),
}

/// `options.bone_lengths` against the clip's joints.
pub fn bone_setting_for(
    options: &TriangulateOptions,
    joints: &[String],
) -> Result<Option<BoneSetting>, PipelineError> {
    let Some(lengths) = &options.bone_lengths else {
        return Ok(None);
    };
    if !matches!(options.method, Method::Mle | Method::Upose3d) {
        return Err(PipelineError::invalid(
            FIELD,
            "applies to methods `mle` and `upose3d` (it needs their covariances)",
        ));
    }
    let available = bones_among(joints);
    if available.is_empty() {
        return Err(PipelineError::invalid(
            FIELD,
            "the joints include no bone of the prior (limbs, shoulder or hip width)",
        ));
    }
    match lengths {
        BoneLengths::Fit(_) => Ok(Some(BoneSetting::Fit)),
        BoneLengths::Given(map) => {
            let mut bones = Vec::new();
            for (name, &length) in map {
                let field = format!("{FIELD}.{name}");
                let Some(&(name, a, b)) = available.iter().find(|(n, _, _)| n == name) else {
                    let known: Vec<&str> = BONES.iter().map(|b| b.0).collect();
                    return Err(PipelineError::invalid(
                        field,
                        format!("not a bone of the prior, or its ends are not among the joints (bones: {})", known.join(", ")),
                    ));
                };
                if !(length.is_finite() && length > 0.0) {
                    return Err(PipelineError::invalid(
                        field,
                        "must be a positive length in rig units",
                    ));
                }
                bones.push(BonePrior { name, a, b, length });
            }
            Ok(Some(BoneSetting::Given(bones)))
        }
    }
}

/// Mean reprojection error of `point` over the named views, raw pixels.
fn reprojection_error(
    clip: &Clip,
    t: usize,
    joint: usize,
    point: &[f64; 3],
    views: &[String],
) -> Option<f64> {
    let errors: Vec<f64> = views
        .iter()
        .filter_map(|name| {
            let v = clip.cameras.iter().position(|c| c.name() == name)?;
            let observed = clip
                .frames
                .get(t)?
                .get(v)?
                .keypoints
                .get(joint)
                .copied()
                .flatten()?;
            let projected = clip.cameras[v].project(&Vector3::from(*point)).ok()?;
            Some((projected - nalgebra::Vector2::from(observed)).norm())
        })
        .collect();
    (!errors.is_empty()).then(|| errors.iter().sum::<f64>() / errors.len() as f64)
}

/// Applies the prior to every frame of a solved clip.
pub fn apply_bone_prior(clip: &Clip, setting: &BoneSetting, frames: &mut [FrameOutput]) {
    let bones = match setting {
        BoneSetting::Fit => fitted_lengths(&clip.joints, frames),
        BoneSetting::Given(bones) => bones.clone(),
    };
    for (t, frame) in frames.iter_mut().enumerate() {
        for j in apply_to_frame(frame, &bones) {
            let (Some(point), Some(views)) = (frame.keypoints3d[j], frame.views_used.get(j)) else {
                continue;
            };
            frame.reprojection_error_px[j] = reprojection_error(clip, t, j, &point, views);
        }
    }
}
