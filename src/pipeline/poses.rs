//! The images-in entry of the pipeline (`/v1/poses`, and what `upose3d run` shares
//! with it): plan → image checks → 2D stage → clip → the same 3D solve as the
//! 2D-in entry, and the response with the 2D results when asked for.

use std::sync::Arc;
use std::time::Instant;

use nalgebra::Vector2;

use super::clip::{solver_3d, validate_min_views, Clip};
use super::error::PipelineError;
use super::images::{check_images, plan, PosePlan, PosesInput};
use super::output::null_frames;
use super::persons::MAX_PERSONS_PER_VIEW;
use super::solve::Solved;
use super::stage2d::{accepted_person, clip_keypoints, estimate_2d, Stack2d};
use super::{Pipeline, StageTimes};
use crate::camera::Camera;
use crate::compiler::RefinedClip;
use crate::estimator::{Keypoint2d, PersonPose, RoiSource, ViewPose};
use crate::schema::{PosesOptions, PosesResponse, View2dOutput};
use crate::triangulate::MIN_VIEWS;

/// An images-in request after its checks, before the 2D stage.
pub(super) struct PreparedPoses {
    pub started: Instant,
    pub options: PosesOptions,
    pub keypoint_threshold: f64,
    pub pose_threshold: f64,
    /// `options.max_persons`, checked (1 to [`MAX_PERSONS_PER_VIEW`]).
    pub max_persons: usize,
    pub stack: Stack2d,
    pub plan: PosePlan,
    pub warnings: Vec<String>,
}

/// Default `keypoint_score_threshold`.
pub const DEFAULT_KEYPOINT_SCORE: f64 = 0.3;

/// `options.max_persons`, checked (default 1).
fn max_persons(value: Option<usize>) -> Result<usize, PipelineError> {
    match value.unwrap_or(1) {
        n @ 1..=MAX_PERSONS_PER_VIEW => Ok(n),
        n => Err(PipelineError::invalid(
            "options.max_persons",
            format!("{n}: must be 1 to {MAX_PERSONS_PER_VIEW}"),
        )),
    }
}

fn threshold(value: Option<f64>, default: f64, field: &str) -> Result<f64, PipelineError> {
    match value {
        None => Ok(default),
        Some(t) if t.is_finite() && (0.0..=1.0).contains(&t) => Ok(t),
        Some(_) => Err(PipelineError::invalid(field, "must be in [0, 1]")),
    }
}

impl Pipeline {
    /// The 2D stack the request asks for: `options.estimator` names the BlazePose
    /// landmark model (the default) or a loaded `rle` estimator.
    pub fn stack_for(&self, options: &PosesOptions) -> Result<Stack2d, PipelineError> {
        let blazepose = match self.blazepose() {
            None => return Err(PipelineError::NotReady),
            Some(bp) => bp.cloned(),
        };
        let rle = self.rle_estimators();
        let available = || {
            blazepose
                .iter()
                .map(|bp| bp.landmark.name.as_str())
                .chain(rle.iter().map(|r| r.model.name.as_str()))
                .map(|n| format!("`{n}`"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        match (&options.estimator, &blazepose) {
            (None, Some(bp)) => Ok(Stack2d::BlazePose(Arc::clone(bp))),
            (Some(name), Some(bp)) if *name == bp.landmark.name => {
                Ok(Stack2d::BlazePose(Arc::clone(bp)))
            }
            (Some(name), _) => match rle.iter().find(|r| r.model.name == *name) {
                Some(estimator) => Ok(Stack2d::Rle {
                    estimator: Arc::clone(estimator),
                    boxes: blazepose,
                }),
                None => Err(PipelineError::invalid(
                    "options.estimator",
                    format!("no 2D estimator `{name}` is served; available: {}", available()),
                )),
            },
            (None, None) => Err(PipelineError::invalid(
                "options.estimator",
                match rle.is_empty() {
                    true => "no 2D estimator is loaded (models/ needs the BlazePose detector and landmark model)".to_string(),
                    false => format!("name a 2D estimator; available: {}", available()),
                },
            )),
        }
    }

    fn check_window(&self, options: &PosesOptions) -> Result<(), PipelineError> {
        let Some(window) = options.window else {
            return Ok(());
        };
        let loaded = self.compiler().flatten().map(|c| c.window);
        match loaded {
            Some(w) if w == window => Ok(()),
            Some(w) => Err(PipelineError::invalid(
                "options.window",
                format!("the loaded compiler's window is {w} frames, not {window}"),
            )),
            None => Err(PipelineError::invalid(
                "options.window",
                "no compiler is loaded",
            )),
        }
    }

    /// What every images-in request does first: options checked, the 2D stack
    /// chosen, the plan made and its images checked.
    pub(super) fn prepare_poses(&self, input: PosesInput) -> Result<PreparedPoses, PipelineError> {
        let started = Instant::now();
        let options = input.options.clone();
        let keypoint_threshold = threshold(
            options.keypoint_score_threshold,
            DEFAULT_KEYPOINT_SCORE,
            "options.keypoint_score_threshold",
        )?;
        let pose_threshold = threshold(
            options.pose_score_threshold,
            crate::estimator::landmarks::MIN_POSE_SCORE,
            "options.pose_score_threshold",
        )?;
        validate_min_views(options.min_views)?;
        let max_persons = max_persons(options.max_persons)?;
        self.check_window(&options)?;
        let stack = self.stack_for(&options)?;
        let mut plan = plan(input, stack.joints())?;
        let mut warnings = Vec::new();
        check_images(&mut plan, &mut warnings)?;
        plan.keep_cameras_with_images();
        Ok(PreparedPoses {
            started,
            options,
            keypoint_threshold,
            pose_threshold,
            max_persons,
            stack,
            plan,
            warnings,
        })
    }

    /// The whole images-in pipeline on gathered images: the response (its
    /// `timing_ms` filled, `total` included) and the time of every stage.
    pub async fn estimate_poses(
        &self,
        input: PosesInput,
    ) -> Result<(PosesResponse, StageTimes), PipelineError> {
        let PreparedPoses {
            started,
            options,
            keypoint_threshold,
            pose_threshold,
            stack,
            plan,
            mut warnings,
            ..
        } = self.prepare_poses(input)?;
        let mut stages = StageTimes::default();
        let (poses, times) = estimate_2d(&stack, &plan, &mut warnings).await?;
        stages.push("decode", times.decode);
        stages.push("estimator2d", times.estimate);

        let frames = clip_keypoints(&plan, &poses, keypoint_threshold, pose_threshold);
        warn_thin_frames(&plan, &poses, pose_threshold, &mut warnings);
        let solved = if plan.cameras.len() < MIN_VIEWS {
            warnings.push(
                "fewer than 2 cameras with a usable image: 2D results only, 3D is null".into(),
            );
            Solved::without_3d(null_frames(frames.len(), plan.joints.len()))
        } else {
            let clip = Clip {
                cameras: plan.cameras.clone(),
                units: plan.units.clone(),
                joints: plan.joints.clone(),
                frames,
                solver: solver_3d(options.solver),
                image_density: stack.image_density(),
                noise_unstated: false,
            };
            self.solve_clip(clip, &options.triangulation()).await?.1
        };
        let Solved {
            frames: frames_out,
            refined,
            stages: solve_stages,
            temporal_prior,
            sigma_scale,
            placement_sd,
            warnings: health_warnings,
            ..
        } = solved;
        warnings.extend(health_warnings);
        stages.extend(solve_stages);
        let views_2d = options
            .return_2d
            .then(|| views_2d(&plan, &poses, refined.as_ref(), pose_threshold));
        let mut timing_ms = stages.to_ms();
        timing_ms.insert("total".into(), started.elapsed().as_secs_f64() * 1e3);
        let response = PosesResponse {
            joints: plan.joints,
            units: plan.units,
            method: options.method,
            frames: frames_out,
            views_2d,
            temporal_prior,
            sigma_scale,
            placement_sd,
            warnings,
            timing_ms,
        };
        Ok((response, stages))
    }
}

/// A warning for every frame with fewer than two views that gave a pose.
pub(super) fn warn_thin_frames(
    plan: &PosePlan,
    poses: &[Vec<Option<ViewPose>>],
    pose_threshold: f64,
    warnings: &mut Vec<String>,
) {
    for (f, frame) in poses.iter().enumerate() {
        let with_pose: Vec<&str> = frame
            .iter()
            .enumerate()
            .filter(|(_, p)| accepted_person(p.as_ref(), pose_threshold).is_some())
            .map(|(c, _)| plan.cameras[c].name())
            .collect();
        if with_pose.len() < MIN_VIEWS && plan.cameras.len() >= MIN_VIEWS {
            warnings.push(format!(
                "frame {f}: {} view(s) with a pose ({}): fewer than 2, its 3D is null",
                with_pose.len(),
                with_pose.join(", ")
            ));
        }
    }
}

/// Axis-aligned bounds of a (rotated) ROI.
fn roi_bounds(roi: &crate::estimator::Roi) -> [f64; 4] {
    let corners = [(-0.5, -0.5), (0.5, -0.5), (-0.5, 0.5), (0.5, 0.5)]
        .map(|(x, y)| roi.image_from_normalized(Vector2::new(x + 0.5, y + 0.5)));
    let (mut lo, mut hi) = (corners[0], corners[0]);
    for c in &corners[1..] {
        lo = lo.inf(c);
        hi = hi.sup(c);
    }
    [lo.x, lo.y, hi.x - lo.x, hi.y - lo.y]
}

fn views_2d(
    plan: &PosePlan,
    poses: &[Vec<Option<ViewPose>>],
    refined: Option<&RefinedClip>,
    pose_threshold: f64,
) -> Vec<Vec<View2dOutput>> {
    poses
        .iter()
        .enumerate()
        .map(|(f, frame)| {
            frame
                .iter()
                .enumerate()
                .filter_map(|(c, pose)| {
                    let pose = pose.as_ref()?;
                    let camera = &plan.cameras[c];
                    let person = accepted_person(Some(pose), pose_threshold);
                    let compiler = refined.and_then(|r| r.get(f)).and_then(|r| r.get(c));
                    let compiler_points = compiler.map(|joints| {
                        joints
                            .iter()
                            .map(|j| {
                                j.and_then(|(mu, sigma)| {
                                    camera
                                        .raw_from_undistorted_pixel(&Vector2::from(mu))
                                        .ok()
                                        .map(|p| ([p.x, p.y], sigma))
                                })
                            })
                            .collect::<Vec<_>>()
                    });
                    let mut out = view_2d_output(
                        plan,
                        camera,
                        person,
                        pose.person(),
                        match pose {
                            ViewPose::Person(p) => Some(p.pose_score),
                            ViewPose::NoPerson { pose_score, .. } => *pose_score,
                        },
                    );
                    out.compiler_keypoints = compiler_points
                        .as_ref()
                        .map(|v| v.iter().map(|p| p.map(|p| p.0)).collect());
                    out.compiler_sigma = compiler_points
                        .as_ref()
                        .map(|v| v.iter().map(|p| p.map(|p| p.1)).collect());
                    Some(out)
                })
                .collect()
        })
        .collect()
}

/// One view's 2D result: `accepted` the person whose keypoints count (none
/// under the pose threshold), `found` the crop the estimator ran on.
pub(super) fn view_2d_output(
    plan: &PosePlan,
    camera: &Camera,
    accepted: Option<&PersonPose>,
    found: Option<&PersonPose>,
    score: Option<f64>,
) -> View2dOutput {
    let pick = |k: usize| accepted.and_then(|p| p.keypoints.get(k));
    let per_joint = |f: &dyn Fn(&Keypoint2d) -> Option<[f64; 2]>| {
        plan.estimator_index
            .iter()
            .map(|&k| pick(k).and_then(f))
            .collect()
    };
    View2dOutput {
        camera: camera.name().to_string(),
        keypoints: per_joint(&|kp| Some([kp.xy.x, kp.xy.y])),
        sigma: per_joint(&|kp| Some([kp.sigma.x, kp.sigma.y])),
        scores: plan
            .estimator_index
            .iter()
            .map(|&k| pick(k).and_then(|kp| kp.score))
            .collect(),
        compiler_keypoints: None,
        compiler_sigma: None,
        bbox: found.map(|p| p.person_box.unwrap_or_else(|| roi_bounds(&p.roi))),
        score,
        crop: found.map(|p| {
            match p.source {
                RoiSource::Detector => "detector",
                RoiSource::Tracking => "tracking",
                RoiSource::Box => "box",
            }
            .to_string()
        }),
        person: None,
    }
}
