//! The images-in front for sessions: one request's frames through the same
//! plan → image checks → 2D stage as `/v1/poses`, with the BlazePose crops
//! carried in from the session's previous request and handed back, and the
//! keypoints laid out in the rig's camera order (a camera without an image is a
//! view without keypoints), ready for the session's frame buffer.

use super::images::{PosePlan, PosesInput};
use super::persons::map_persons;
use super::poses::{warn_thin_frames, PreparedPoses};
use super::poses_persons::{accepted_persons, persons_blazepose, refuse_person_boxes};
use super::stage2d::{
    clip_keypoints, estimate_2d_persons_tracked, estimate_2d_tracked, person_keypoints,
};
use super::{missing_view, Pipeline, PipelineError, StageTimes};
use crate::density::ResidualModel;
use crate::estimator::{PersonsTracker, Roi, Tracker};
use crate::triangulate::mle::ViewKeypoints;

/// One request's 2D, in rig camera order.
pub struct Live2d {
    /// The joints the keypoints are of (the request's, or the estimator's).
    pub joints: Vec<String>,
    /// `[frame][rig camera]`.
    pub frames: Vec<Vec<ViewKeypoints>>,
    /// The 2D estimator's own density, when it brings one.
    pub image_density: Option<ResidualModel>,
    pub warnings: Vec<String>,
    pub stages: StageTimes,
}

impl Pipeline {
    /// The 2D keypoints of an images-in request's frames, continuing `rois`
    /// (one per rig camera, in `input.cameras` order) and leaving them at the
    /// last frame's crops; a camera without an image in the request detects
    /// afresh next time.
    pub async fn estimate_live_2d(
        &self,
        input: PosesInput,
        rois: &mut [Option<Roi>],
    ) -> Result<Live2d, PipelineError> {
        let rig = rig_names(&input, rois.len())?;
        let PreparedPoses {
            keypoint_threshold,
            pose_threshold,
            stack,
            plan,
            mut warnings,
            ..
        } = self.prepare_poses(input)?;
        let slots = rig_slots(&plan, &rig)?;
        let mut tracker = Tracker::from_rois(slots.iter().map(|&s| rois[s]).collect());
        let (poses, times) =
            estimate_2d_tracked(&stack, &plan, &mut tracker, &mut warnings).await?;
        rois.fill(None);
        for (&slot, roi) in slots.iter().zip(tracker.rois()) {
            rois[slot] = *roi;
        }
        let mut stages = StageTimes::default();
        stages.push("decode", times.decode);
        stages.push("estimator2d", times.estimate);
        warn_thin_frames(&plan, &poses, pose_threshold, &mut warnings);
        let joints = plan.joints.len();
        let frames = clip_keypoints(&plan, &poses, keypoint_threshold, pose_threshold)
            .into_iter()
            .map(|planned| {
                let mut views: Vec<ViewKeypoints> = vec![missing_view(joints); rig.len()];
                for (&slot, view) in slots.iter().zip(planned) {
                    views[slot] = view;
                }
                views
            })
            .collect();
        Ok(Live2d {
            joints: plan.joints,
            frames,
            image_density: stack.image_density(),
            warnings,
            stages,
        })
    }
}

/// One request's people, in rig camera order.
pub struct Live2dPersons {
    pub joints: Vec<String>,
    /// `[frame][rig camera][person]`.
    pub frames: Vec<Vec<Vec<ViewKeypoints>>>,
    pub warnings: Vec<String>,
    pub stages: StageTimes,
}

impl Pipeline {
    /// [`Pipeline::estimate_live_2d`] with up to `max_persons` people per view,
    /// continuing `tracked` (each rig camera's crops of the people it follows).
    pub async fn estimate_live_2d_persons(
        &self,
        input: PosesInput,
        tracked: &mut [Vec<Roi>],
    ) -> Result<Live2dPersons, PipelineError> {
        refuse_person_boxes(&input)?;
        let rig = rig_names(&input, tracked.len())?;
        let PreparedPoses {
            keypoint_threshold,
            pose_threshold,
            max_persons,
            stack,
            plan,
            mut warnings,
            ..
        } = self.prepare_poses(input)?;
        let blazepose = persons_blazepose(&stack)?;
        let slots = rig_slots(&plan, &rig)?;
        let mut tracker =
            PersonsTracker::from_tracked(slots.iter().map(|&s| tracked[s].clone()).collect());
        let (poses, times) =
            estimate_2d_persons_tracked(blazepose, &plan, max_persons, &mut tracker, &mut warnings)
                .await?;
        tracked.iter_mut().for_each(Vec::clear);
        for (&slot, rois) in slots.iter().zip(tracker.tracked()) {
            tracked[slot] = rois.clone();
        }
        let mut stages = StageTimes::default();
        stages.push("decode", times.decode);
        stages.push("estimator2d", times.estimate);
        let accepted = accepted_persons(&poses, pose_threshold);
        let planned = map_persons(&accepted, |p| {
            person_keypoints(&plan, Some(p), keypoint_threshold)
        });
        let frames = planned
            .into_iter()
            .map(|by_plan_camera| {
                let mut views: Vec<Vec<ViewKeypoints>> = vec![Vec::new(); rig.len()];
                for (&slot, persons) in slots.iter().zip(by_plan_camera) {
                    views[slot] = persons;
                }
                views
            })
            .collect();
        Ok(Live2dPersons {
            joints: plan.joints,
            frames,
            warnings,
            stages,
        })
    }
}

/// The rig's camera names, which the session's tracking state must match.
fn rig_names(input: &PosesInput, tracked: usize) -> Result<Vec<String>, PipelineError> {
    if tracked != input.cameras.len() {
        return Err(PipelineError::internal(
            "session crops do not match the rig's cameras",
        ));
    }
    Ok(input.cameras.iter().map(|c| c.name.clone()).collect())
}

/// The rig index of each planned camera.
fn rig_slots(plan: &PosePlan, rig: &[String]) -> Result<Vec<usize>, PipelineError> {
    plan.cameras
        .iter()
        .map(|c| rig.iter().position(|name| name == c.name()))
        .collect::<Option<_>>()
        .ok_or_else(|| PipelineError::internal("a planned camera is not in the rig"))
}
