//! The images-in entry with several people per view (`/v1/poses` with
//! `options.max_persons` > 1): the same checks and plan as one person, then up
//! to `max_persons` BlazePose poses per view (tracked per person), and the
//! multi-person 3D stage of `/v1/triangulate` (`persons`): association,
//! identities, each person's own solve, with the left/right mirror check per
//! person.

use super::clip::solver_3d;
use super::error::PipelineError;
use super::persons::{map_persons, PersonsClip};
use super::poses::{view_2d_output, PreparedPoses};
use super::stage2d::{estimate_2d_persons, person_keypoints, Stack2d};
use super::{Pipeline, StageTimes};
use crate::estimator::PersonPose;
use crate::pipeline::images::{PosePlan, PosesInput};
use crate::schema::{PosesPersonsResponse, View2dOutput};

impl Pipeline {
    /// `/v1/poses` with several people per view: the response (its `timing_ms`
    /// filled) and the time of every stage.
    pub async fn estimate_poses_persons(
        &self,
        input: PosesInput,
    ) -> Result<(PosesPersonsResponse, StageTimes), PipelineError> {
        refuse_person_boxes(&input)?;
        let prepared = self.prepare_poses(input)?;
        let PreparedPoses {
            plan, mut warnings, ..
        } = prepared;
        let blazepose = persons_blazepose(&prepared.stack)?;
        let mut stages = StageTimes::default();
        let (poses, times) =
            estimate_2d_persons(blazepose, &plan, prepared.max_persons, &mut warnings).await?;
        stages.push("decode", times.decode);
        stages.push("estimator2d", times.estimate);

        let accepted = accepted_persons(&poses, prepared.pose_threshold);
        let frames = map_persons(&accepted, |p| {
            person_keypoints(&plan, Some(p), prepared.keypoint_threshold)
        });
        let clip = PersonsClip::new(
            plan.cameras.clone(),
            plan.units.clone(),
            plan.joints.clone(),
            frames,
            solver_3d(prepared.options.solver),
        )
        .with_mirror_check();
        clip.check_association_pairs()?;
        let (_, solved) = self
            .solve_persons(clip, &prepared.options.triangulation())
            .await?;
        stages.extend(solved.stages);
        warnings.extend(solved.warnings);
        let views_2d = prepared
            .options
            .return_2d
            .then(|| persons_views_2d(&plan, &accepted));
        let mut timing_ms = stages.to_ms();
        timing_ms.insert(
            "total".into(),
            prepared.started.elapsed().as_secs_f64() * 1e3,
        );
        let response = PosesPersonsResponse {
            joints: plan.joints,
            units: plan.units,
            method: prepared.options.method,
            frames: solved.frames,
            tracks: solved.tracks,
            views_2d,
            warnings,
            timing_ms,
        };
        Ok((response, stages))
    }
}

/// Per frame and view, the people whose pose score reaches `pose_threshold`.
pub(super) fn accepted_persons(
    poses: &[Vec<Vec<PersonPose>>],
    pose_threshold: f64,
) -> Vec<Vec<Vec<&PersonPose>>> {
    poses
        .iter()
        .map(|frame| {
            frame
                .iter()
                .map(|persons| {
                    persons
                        .iter()
                        .filter(|p| p.pose_score >= pose_threshold)
                        .collect()
                })
                .collect()
        })
        .collect()
}

/// A request whose views give a person box (which crops one person) with several people asked for.
pub(super) fn refuse_person_boxes(input: &PosesInput) -> Result<(), PipelineError> {
    if input
        .frames
        .iter()
        .flatten()
        .any(|view| view.bbox.is_some())
    {
        return Err(PipelineError::invalid(
            "frames[].views[].bbox",
            "a person box crops one person: with `max_persons` > 1 the detector finds every person",
        ));
    }
    Ok(())
}

/// The BlazePose pair of a several-people request (its detector finds them).
pub(super) fn persons_blazepose(
    stack: &Stack2d,
) -> Result<&crate::estimator::BlazePose, PipelineError> {
    match stack {
        Stack2d::BlazePose(blazepose) => Ok(blazepose),
        _ => Err(PipelineError::invalid(
            "options.max_persons",
            "several people per view need the BlazePose estimator (its detector finds them); the rle estimators crop one given box",
        )),
    }
}

/// Per frame, one 2D result per accepted person of each view (`person` its
/// index, as `views_2d` of the 3D persons counts), and one without a person for
/// a view that had an image and nobody in it.
fn persons_views_2d(plan: &PosePlan, accepted: &[Vec<Vec<&PersonPose>>]) -> Vec<Vec<View2dOutput>> {
    accepted
        .iter()
        .enumerate()
        .map(|(f, frame)| {
            frame
                .iter()
                .enumerate()
                .flat_map(|(c, persons)| {
                    let camera = &plan.cameras[c];
                    let had_image = plan.frames[f][c].is_some();
                    let mut out: Vec<View2dOutput> = persons
                        .iter()
                        .enumerate()
                        .map(|(p, person)| {
                            let mut view = view_2d_output(
                                plan,
                                camera,
                                Some(person),
                                Some(person),
                                Some(person.pose_score),
                            );
                            view.person = Some(p);
                            view
                        })
                        .collect();
                    if out.is_empty() && had_image {
                        out.push(view_2d_output(plan, camera, None, None, None));
                    }
                    out
                })
                .collect()
        })
        .collect()
}
