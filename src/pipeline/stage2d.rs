//! The 2D stage: per frame, decode the present views, run the 2D stack (BlazePose
//! with tracking per camera, or an `rle` estimator on each view's person box),
//! relabel views mirrored against the others, and turn the poses into the 3D
//! stage's keypoints.

use std::sync::Arc;
use std::time::{Duration, Instant};

use image::RgbImage;
use nalgebra::Vector2;

use super::error::PipelineError;
use super::images::{decode_frame, PosePlan, ViewImage};
use crate::density::ResidualModel;
use crate::estimator::persons::frame_backward_crops;
use crate::estimator::{
    BlazePose, CropRequest, Keypoint2d, MirrorCheck, PersonPose, PersonsTracker, RleEstimator, Roi,
    Tracker, ViewPose,
};
use crate::triangulate::mle::{ViewKeypoints, DEFAULT_SIGMA_PX};
use crate::triangulate::MIN_VIEWS;

/// Seconds the 2D stage spent decoding and estimating.
#[derive(Default)]
pub struct Stage2dTimes {
    pub decode: Duration,
    pub estimate: Duration,
}

/// The 2D stack a request runs: BlazePose alone, or an `rle` estimator (the paper's
/// HRNet/CPN + RLE family) on the person box of each view: the view's `bbox`, else
/// the box of the BlazePose pose (with tracking), as the toolkit's boxes are made.
pub enum Stack2d {
    BlazePose(Arc<BlazePose>),
    Rle {
        estimator: Arc<RleEstimator>,
        boxes: Option<Arc<BlazePose>>,
    },
}

/// The person box of an `rle` view is the box of the BlazePose keypoints that the
/// estimator also has, grown about its centre by this factor (the toolkit's
/// pseudo-label boxes, `make_pseudolabel_coco.py` `BOX_GROWTH`).
pub const PERSON_BOX_GROWTH: f64 = 1.15;

impl Stack2d {
    /// The joints of the keypoints the stack returns.
    pub fn joints(&self) -> &[String] {
        match self {
            Stack2d::BlazePose(bp) => &bp.joints,
            Stack2d::Rle { estimator, .. } => &estimator.joints,
        }
    }

    /// The image branch's density: the `rle` estimator's own flow density (RLE),
    /// else the solver's default.
    pub fn image_density(&self) -> Option<ResidualModel> {
        match self {
            Stack2d::BlazePose(_) => None,
            Stack2d::Rle { estimator, .. } => Some(estimator.density.clone()),
        }
    }

    fn blazepose(&self) -> Option<&Arc<BlazePose>> {
        match self {
            Stack2d::BlazePose(bp) => Some(bp),
            Stack2d::Rle { boxes, .. } => boxes.as_ref(),
        }
    }
}

/// The box `[x, y, w, h]` of the keypoints of `pose` named in `joints`, grown by
/// [`PERSON_BOX_GROWTH`]; `None` without two finite keypoints.
fn person_box(pose: &PersonPose, pose_joints: &[String], joints: &[String]) -> Option<[f64; 4]> {
    let points: Vec<Vector2<f64>> = pose_joints
        .iter()
        .zip(&pose.keypoints)
        .filter(|(name, kp)| joints.contains(name) && kp.xy.iter().all(|v| v.is_finite()))
        .map(|(_, kp)| kp.xy)
        .collect();
    let first = *points.first()?;
    let (lo, hi) = points[1..]
        .iter()
        .fold((first, first), |(lo, hi), p| (lo.inf(p), hi.sup(p)));
    let size = (hi - lo) * PERSON_BOX_GROWTH;
    (points.len() >= MIN_VIEWS && size.x > 0.0 && size.y > 0.0).then(|| {
        let centre = (lo + hi) / 2.0;
        [
            centre.x - size.x / 2.0,
            centre.y - size.y / 2.0,
            size.x,
            size.y,
        ]
    })
}

/// The BlazePose poses of one frame's present views (tracking for the others).
async fn blazepose_frame(
    blazepose: &BlazePose,
    frame: &[Option<ViewImage>],
    tracked: &[CropRequest],
    present: &[usize],
) -> Result<Vec<ViewPose>, PipelineError> {
    let batch: Vec<Arc<RgbImage>> = present
        .iter()
        .filter_map(|&c| frame[c].as_ref().map(|v| Arc::clone(&v.image)))
        .collect();
    let crops: Vec<CropRequest> = present
        .iter()
        .map(|&c| match frame[c].as_ref().and_then(|v| v.bbox) {
            Some(bbox) => CropRequest::Box(bbox),
            None => tracked[c],
        })
        .collect();
    blazepose
        .estimate(&batch, &crops)
        .await
        .map_err(|e| PipelineError::internal(format!("2D estimator: {e}")))
}

/// Replaces each view's keypoints by the `rle` estimator's on its person box (the
/// view's `bbox`, else the BlazePose pose's); a view without a box has no person.
async fn rle_frame(
    estimator: &RleEstimator,
    box_joints: &[String],
    frame: &[Option<ViewImage>],
    poses: &mut [Option<ViewPose>],
) -> Result<(), PipelineError> {
    let mut jobs = Vec::new();
    let mut cameras = Vec::new();
    for (c, view) in frame.iter().enumerate() {
        let Some(view) = view else { continue };
        let from_pose = poses[c]
            .as_ref()
            .and_then(ViewPose::person)
            .and_then(|p| person_box(p, box_joints, &estimator.joints));
        match view.bbox.or(from_pose) {
            Some(bbox) => {
                jobs.push((Arc::clone(&view.image), bbox));
                cameras.push((c, bbox));
            }
            None => {
                poses[c] = Some(ViewPose::NoPerson {
                    reason: "no person box (no bbox given, no BlazePose pose)",
                    pose_score: None,
                })
            }
        }
    }
    let keypoints = estimator.estimate(&jobs).await.map_err(|e| {
        PipelineError::internal(format!("2D estimator {}: {e}", estimator.model.name))
    })?;
    for ((c, bbox), keypoints) in cameras.into_iter().zip(keypoints) {
        let given = frame[c].as_ref().and_then(|v| v.bbox).is_some();
        poses[c] = Some(match poses[c].take() {
            Some(ViewPose::Person(mut person)) if !given => {
                person.keypoints = keypoints;
                person.person_box = Some(bbox);
                ViewPose::Person(person)
            }
            _ => ViewPose::Person(Box::new(PersonPose::from_box(bbox, keypoints))),
        });
    }
    Ok(())
}

/// Frame `f` decoded (the time added to `times.decode`) and the cameras with an image in it.
async fn timed_frame(
    plan: &PosePlan,
    f: usize,
    warnings: &mut Vec<String>,
    times: &mut Stage2dTimes,
) -> Result<(Vec<Option<ViewImage>>, Vec<usize>), PipelineError> {
    let started = Instant::now();
    let frame = decode_frame(plan, f, warnings).await?;
    times.decode += started.elapsed();
    let present = (0..frame.len()).filter(|&c| frame[c].is_some()).collect();
    Ok((frame, present))
}

/// The 2D pose of every view of every frame (camera order), frame by frame so
/// each camera's crop can follow the previous frame's landmarks. Images are
/// decoded one frame at a time, so memory holds one frame of pixels.
pub async fn estimate_2d(
    stack: &Stack2d,
    plan: &PosePlan,
    warnings: &mut Vec<String>,
) -> Result<(Vec<Vec<Option<ViewPose>>>, Stage2dTimes), PipelineError> {
    let mut tracker = Tracker::new(plan.cameras.len());
    estimate_2d_tracked(stack, plan, &mut tracker, warnings).await
}

/// [`estimate_2d`] continuing `tracker` (one crop per plan camera), which is
/// left at the last frame's crops: how a session carries tracking across requests.
pub async fn estimate_2d_tracked(
    stack: &Stack2d,
    plan: &PosePlan,
    tracker: &mut Tracker,
    warnings: &mut Vec<String>,
) -> Result<(Vec<Vec<Option<ViewPose>>>, Stage2dTimes), PipelineError> {
    let cameras = plan.cameras.len();
    let mut times = Stage2dTimes::default();
    let mirror = MirrorCheck::new(&plan.cameras, stack.joints());
    let mut out = Vec::with_capacity(plan.frames.len());
    for f in 0..plan.frames.len() {
        let (frame, present) = timed_frame(plan, f, warnings, &mut times).await?;
        let started = Instant::now();
        let mut by_camera: Vec<Option<ViewPose>> = vec![None; cameras];
        if let Some(blazepose) = stack.blazepose() {
            let poses = blazepose_frame(blazepose, &frame, &tracker.crops(), &present).await?;
            for (&c, pose) in present.iter().zip(poses) {
                by_camera[c] = Some(pose);
            }
            tracker.update(by_camera.iter().map(Option::as_ref));
        }
        if let Stack2d::Rle { estimator, boxes } = stack {
            let box_joints = boxes.as_ref().map_or(&[][..], |bp| bp.joints.as_slice());
            rle_frame(estimator, box_joints, &frame, &mut by_camera).await?;
        }
        for c in relabel_mirrored(&mirror, &mut by_camera) {
            warnings.push(format!(
                "frame {f}, camera {}: left/right labels mirrored against the other views; relabelled",
                plan.cameras[c].name()
            ));
        }
        out.push(by_camera);
        times.estimate += started.elapsed();
    }
    Ok((out, times))
}

/// Up to `max_persons` BlazePose poses of every view of every frame (camera
/// order; empty where a view had no image or nobody), each person's crop
/// tracked from its previous frame, and people found late tracked back
/// ([`track_back`]). Left/right mirrors are checked later, per associated
/// person (`PersonsClip::with_mirror_check`).
pub async fn estimate_2d_persons(
    blazepose: &BlazePose,
    plan: &PosePlan,
    max_persons: usize,
    warnings: &mut Vec<String>,
) -> Result<(Vec<Vec<Vec<PersonPose>>>, Stage2dTimes), PipelineError> {
    let mut tracker = PersonsTracker::new(plan.cameras.len());
    let (mut poses, mut times) =
        estimate_2d_persons_tracked(blazepose, plan, max_persons, &mut tracker, warnings).await?;
    track_back(blazepose, plan, max_persons, &mut poses, &mut times).await?;
    Ok((poses, times))
}

/// People the detector first found after the clip's first frame (a person it
/// missed while they were half hidden or small), tracked back from frame to
/// frame until their crop holds nobody or the view is full: the clip is held
/// whole, so its early frames need not lose whom the forward pass found late.
/// Only frames with such a crop are decoded again.
async fn track_back(
    blazepose: &BlazePose,
    plan: &PosePlan,
    max_persons: usize,
    poses: &mut [Vec<Vec<PersonPose>>],
    times: &mut Stage2dTimes,
) -> Result<(), PipelineError> {
    for f in (0..poses.len().saturating_sub(1)).rev() {
        let Some(crops) = frame_backward_crops(&poses[f + 1], &poses[f], max_persons) else {
            continue;
        };
        // The forward pass already reported this frame's decoding problems.
        let (frame, present) = timed_frame(plan, f, &mut Vec::new(), times).await?;
        let started = Instant::now();
        let images: Vec<Arc<RgbImage>> = present
            .iter()
            .filter_map(|&c| frame[c].as_ref().map(|v| Arc::clone(&v.image)))
            .collect();
        let present_crops: Vec<Vec<Roi>> = present.iter().map(|&c| crops[c].clone()).collect();
        let mut present_poses: Vec<Vec<PersonPose>> = present
            .iter()
            .map(|&c| std::mem::take(&mut poses[f][c]))
            .collect();
        let tracked = blazepose
            .add_tracked_back(&images, &present_crops, &mut present_poses, max_persons)
            .await;
        for (&c, view) in present.iter().zip(present_poses) {
            poses[f][c] = view;
        }
        tracked.map_err(|e| PipelineError::internal(format!("2D estimator: {e}")))?;
        times.estimate += started.elapsed();
    }
    Ok(())
}

/// [`estimate_2d_persons`] continuing `tracker` (its crops per plan camera),
/// left at the last frame's: a session's people tracked across requests.
pub async fn estimate_2d_persons_tracked(
    blazepose: &BlazePose,
    plan: &PosePlan,
    max_persons: usize,
    tracker: &mut PersonsTracker,
    warnings: &mut Vec<String>,
) -> Result<(Vec<Vec<Vec<PersonPose>>>, Stage2dTimes), PipelineError> {
    let cameras = plan.cameras.len();
    let mut times = Stage2dTimes::default();
    let mut out = Vec::with_capacity(plan.frames.len());
    for f in 0..plan.frames.len() {
        let (frame, present) = timed_frame(plan, f, warnings, &mut times).await?;
        let started = Instant::now();
        let images: Vec<Arc<RgbImage>> = present
            .iter()
            .filter_map(|&c| frame[c].as_ref().map(|v| Arc::clone(&v.image)))
            .collect();
        let tracked: Vec<Vec<Roi>> = present
            .iter()
            .map(|&c| tracker.tracked().get(c).cloned().unwrap_or_default())
            .collect();
        let poses = blazepose
            .estimate_persons(&images, &tracked, max_persons)
            .await
            .map_err(|e| PipelineError::internal(format!("2D estimator: {e}")))?;
        let mut by_camera: Vec<Vec<PersonPose>> = vec![Vec::new(); cameras];
        for (&c, persons) in present.iter().zip(poses) {
            by_camera[c] = persons;
        }
        tracker.update(&by_camera);
        out.push(by_camera);
        times.estimate += started.elapsed();
    }
    Ok((out, times))
}

/// Relabels the views whose 2D pose is mirrored against the other views; returns them.
pub fn relabel_mirrored(mirror: &MirrorCheck, poses: &mut [Option<ViewPose>]) -> Vec<usize> {
    let keypoints: Vec<Option<Vec<Keypoint2d>>> = poses
        .iter()
        .map(|p| {
            p.as_ref()
                .and_then(ViewPose::person)
                .map(|p| p.keypoints.clone())
        })
        .collect();
    let mirrored = mirror.mirrored(&keypoints);
    for &c in &mirrored {
        if let Some(ViewPose::Person(person)) = poses[c].as_mut() {
            mirror.relabel(&mut person.keypoints);
        }
    }
    mirrored
}

/// Whether a 2D keypoint goes into the 3D solve.
fn usable(keypoint: &Keypoint2d, threshold: f64) -> bool {
    keypoint.xy.iter().all(|v| v.is_finite())
        && keypoint.sigma.iter().all(|v| v.is_finite() && *v > 0.0)
        && keypoint.score.is_none_or(|s| s >= threshold)
}

/// The view's person, when its pose score reaches `pose_threshold`.
pub fn accepted_person<'a>(
    pose: Option<&'a ViewPose>,
    pose_threshold: f64,
) -> Option<&'a PersonPose> {
    pose.and_then(ViewPose::person)
        .filter(|p| p.pose_score >= pose_threshold)
}

/// The 3D stage's input: keypoints and sigma per frame and camera, request joints.
pub fn clip_keypoints(
    plan: &PosePlan,
    poses: &[Vec<Option<ViewPose>>],
    keypoint_threshold: f64,
    pose_threshold: f64,
) -> Vec<Vec<ViewKeypoints>> {
    poses
        .iter()
        .map(|frame| {
            frame
                .iter()
                .map(|pose| {
                    let person = accepted_person(pose.as_ref(), pose_threshold);
                    person_keypoints(plan, person, keypoint_threshold)
                })
                .collect()
        })
        .collect()
}

/// One person's keypoints of the request joints for the 3D stage (none for no person).
pub fn person_keypoints(
    plan: &PosePlan,
    person: Option<&PersonPose>,
    keypoint_threshold: f64,
) -> ViewKeypoints {
    let (keypoints, sigma) = plan
        .estimator_index
        .iter()
        .map(|&k| match person.and_then(|p| p.keypoints.get(k)) {
            Some(kp) if usable(kp, keypoint_threshold) => {
                (Some([kp.xy.x, kp.xy.y]), [kp.sigma.x, kp.sigma.y])
            }
            _ => (None, [DEFAULT_SIGMA_PX; 2]),
        })
        .unzip();
    ViewKeypoints { keypoints, sigma }
}
