//! Multi-view geometry on keypoints: the compiler's point clouds (docs/pointcloud.md)
//! and native triangulation (confidence-weighted DLT, RANSAC over camera subsets).
//!
//! - [`build_point_clouds`]: the exact point-cloud construction shared with training.
//! - [`triangulate_dlt`] / [`triangulate_ransac`]: one joint from its observations.
//! - [`triangulate_clip`]: the clip-level entry of `/v1/triangulate` (`dlt`, `ransac`),
//!   parallel over frames × joints. A joint seen by fewer than two valid views, or whose
//!   geometry is degenerate, is `None`, never a made-up point.
//! - [`mle`]: the maximum-likelihood solve, its trajectories and their prior;
//!   [`noise`]: the scale of a clip's image noise from its own residuals.
//!
//! Observation weights are inverse standard deviations in pixels (e.g. `1 / sigma` or a
//! detector score, see [`weight_from_sigma`] and [`weight_from_score`]): the DLT scales
//! each view's equations so that its residual is in pixels times the weight.

pub mod bones;
mod dlt;
mod exclusion;
pub mod mle;
pub mod noise;
mod pointcloud;
mod ransac;

use nalgebra::{Vector2, Vector3};
use rayon::prelude::*;

use crate::camera::{Camera, CameraError};

pub use dlt::{triangulate_dlt, DltParams, DEFAULT_MIN_SINGULAR_VALUE_RATIO};
pub use exclusion::{triangulate_exclusion, ExclusionParams, DEFAULT_EXCLUSION_THRESHOLD_PX};
pub use pointcloud::{
    build_point_clouds, build_point_clouds_from, cloud_sources, PointClouds, FEATURE_COUNT,
    MAX_POINT_CLOUD_VALUES, MIN_BOX_SCALE_PX, POINT_FEATURES,
};
pub use ransac::{triangulate_ransac, RansacParams};

/// Fewest valid views that determine a 3D point.
pub const MIN_VIEWS: usize = 2;

/// Errors of triangulation and point-cloud construction.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TriangulateError {
    /// Fewer valid views than needed.
    #[error("need at least {required} valid views, got {available}")]
    TooFewViews { available: usize, required: usize },
    /// The views do not determine the point (e.g. all camera centres on the ray).
    #[error("degenerate view geometry (singular value ratio {singular_value_ratio:.3e})")]
    Degenerate { singular_value_ratio: f64 },
    /// The least-squares solution is a point at infinity (parallel rays).
    #[error("triangulated point is at infinity (parallel rays)")]
    PointAtInfinity,
    /// The triangulated point lies behind a camera that saw it.
    #[error("triangulated point is behind the camera of view {view}")]
    BehindCamera { view: usize },
    /// No RANSAC hypothesis gathered enough inlier views.
    #[error("no consensus: the best hypothesis has {inliers} inlier views, need {required}")]
    NoConsensus { inliers: usize, required: usize },
    /// An observation names a view that has no camera.
    #[error("observation of view {view}, but there are only {views} cameras")]
    ViewOutOfRange { view: usize, views: usize },
    /// Input arrays do not have the shapes they must have.
    #[error("{field}: {reason}")]
    Shape { field: String, reason: String },
    /// A camera operation failed.
    #[error(transparent)]
    Camera(#[from] CameraError),
}

impl TriangulateError {
    fn shape(field: impl Into<String>, reason: impl Into<String>) -> Self {
        TriangulateError::Shape {
            field: field.into(),
            reason: reason.into(),
        }
    }
}

/// One view's observation of one joint, ready for triangulation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Observation {
    /// Index of the view's camera.
    pub view: usize,
    /// The keypoint in raw (distorted) pixels.
    pub raw_pixel: Vector2<f64>,
    /// The keypoint in undistorted normalized coordinates.
    pub normalized: Vector2<f64>,
    /// Inverse standard deviation in pixels (> 0).
    pub weight: f64,
}

impl Observation {
    /// Undistorts a raw keypoint of `camera` (index `view`).
    pub fn from_raw_pixel(
        camera: &Camera,
        view: usize,
        raw_pixel: Vector2<f64>,
        weight: f64,
    ) -> Result<Self, CameraError> {
        Ok(Observation {
            view,
            raw_pixel,
            normalized: camera.normalized_from_raw_pixel(&raw_pixel)?,
            weight,
        })
    }
}

/// One view of one frame: a raw-pixel keypoint (or `None`) and a weight per joint.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct ViewObservations {
    /// Raw image pixels `[u, v]` per joint; `None` where the joint was not detected.
    pub keypoints: Vec<Option<[f64; 2]>>,
    /// Weight per joint (inverse pixel standard deviation); a non-finite or non-positive
    /// weight makes that observation invalid.
    pub weights: Vec<f64>,
}

impl ViewObservations {
    /// Keypoints with their weights (same length).
    pub fn new(keypoints: Vec<Option<[f64; 2]>>, weights: Vec<f64>) -> Self {
        ViewObservations { keypoints, weights }
    }

    /// Keypoints that all weigh 1.
    pub fn unweighted(keypoints: Vec<Option<[f64; 2]>>) -> Self {
        let weights = vec![1.0; keypoints.len()];
        ViewObservations { keypoints, weights }
    }

    /// A view that saw none of `joints` joints.
    pub fn missing(joints: usize) -> Self {
        ViewObservations {
            keypoints: vec![None; joints],
            weights: vec![0.0; joints],
        }
    }
}

/// Weight of a keypoint with per-axis standard deviation `sigma` (pixels): the inverse
/// of the RMS sigma; `None` when sigma is not finite and positive.
pub fn weight_from_sigma(sigma: [f64; 2]) -> Option<f64> {
    let [su, sv] = sigma;
    let valid = |s: f64| s.is_finite() && s > 0.0;
    (valid(su) && valid(sv)).then(|| (0.5 * (su * su + sv * sv)).sqrt().recip())
}

/// Weight of a keypoint with a detector score in `(0, 1]`: the score itself; `None`
/// outside that range.
pub fn weight_from_score(score: f64) -> Option<f64> {
    (score.is_finite() && score > 0.0 && score <= 1.0).then_some(score)
}

/// The estimate of one joint in one frame.
#[derive(Clone, Debug, PartialEq)]
pub struct JointEstimate {
    /// The 3D point, in world units.
    pub point_in_world: Vector3<f64>,
    /// Reprojection error in raw pixels for every view, in camera order: `None` for a
    /// view without a valid observation (or where the point does not project).
    /// Views rejected as outliers keep their (large) error.
    pub reprojection_error_px: Vec<Option<f64>>,
    /// The views whose observations made the estimate, ascending.
    pub views_used: Vec<usize>,
    /// Mean reprojection error over `views_used`, raw pixels.
    pub mean_reprojection_error_px: f64,
}

impl JointEstimate {
    /// Scores a point against observations: reprojection errors for every view
    /// (`views` cameras), the given views used.
    pub fn from_point(
        cameras: &[Camera],
        observations: &[Observation],
        point_in_world: Vector3<f64>,
        views_used: Vec<usize>,
    ) -> Self {
        let mut reprojection_error_px = vec![None; cameras.len()];
        for observation in observations {
            if let Some(slot) = reprojection_error_px.get_mut(observation.view) {
                *slot = reprojection_error(cameras, observation, &point_in_world);
            }
        }
        let used: Vec<f64> = views_used
            .iter()
            .filter_map(|&v| reprojection_error_px.get(v).copied().flatten())
            .collect();
        let mean_reprojection_error_px = if used.is_empty() {
            f64::NAN
        } else {
            used.iter().sum::<f64>() / used.len() as f64
        };
        JointEstimate {
            point_in_world,
            reprojection_error_px,
            views_used,
            mean_reprojection_error_px,
        }
    }
}

/// Raw-pixel reprojection error of a point in an observation's view; `None` when the
/// point does not project there (behind the camera, outside the lens model).
pub fn reprojection_error(
    cameras: &[Camera],
    observation: &Observation,
    point_in_world: &Vector3<f64>,
) -> Option<f64> {
    let camera = cameras.get(observation.view)?;
    let projected = camera.project(point_in_world).ok()?;
    Some((projected - observation.raw_pixel).norm())
}

/// Triangulation method of `/v1/triangulate` (the native ones).
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub enum Method {
    /// Confidence-weighted DLT over every valid view.
    #[default]
    Dlt,
    /// Robust: best camera pair by inlier count, then weighted DLT on the inliers.
    Ransac(RansacParams),
    /// Pose2Sim's combinatorial view exclusion (a benchmark baseline, not served).
    Exclusion(ExclusionParams),
}

/// Settings shared by the methods.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TriangulationParams {
    pub dlt: DltParams,
    /// Fewest valid views for an estimate (at least [`MIN_VIEWS`]).
    pub min_views: usize,
}

impl Default for TriangulationParams {
    fn default() -> Self {
        TriangulationParams {
            dlt: DltParams::default(),
            min_views: MIN_VIEWS,
        }
    }
}

/// Triangulates every joint of every frame of a clip.
///
/// `frames[t][v]` holds view `v`'s observations at frame `t`, views in camera order
/// (`frames[t].len() == cameras.len()`), and every view of every frame lists the same
/// number of joints. Returns `[frame][joint]`, `None` where a joint has fewer than
/// `params.min_views` valid views or no reliable estimate. An observation is valid when
/// its keypoint is finite, inside its image, has a finite positive weight and its
/// undistortion converged.
pub fn triangulate_clip(
    cameras: &[Camera],
    frames: &[Vec<ViewObservations>],
    method: &Method,
    params: &TriangulationParams,
) -> Result<Vec<Vec<Option<JointEstimate>>>, TriangulateError> {
    let detailed = triangulate_clip_detailed(cameras, frames, method, params)?;
    Ok(detailed
        .into_iter()
        .map(|frame| frame.into_iter().map(Result::ok).collect())
        .collect())
}

/// As [`triangulate_clip`], with the reason for every joint without an estimate.
pub fn triangulate_clip_detailed(
    cameras: &[Camera],
    frames: &[Vec<ViewObservations>],
    method: &Method,
    params: &TriangulationParams,
) -> Result<Vec<Vec<Result<JointEstimate, TriangulateError>>>, TriangulateError> {
    let joints = clip_joint_count(cameras, frames)?;
    let min_views = params.min_views.max(MIN_VIEWS);
    let estimates: Vec<Result<JointEstimate, TriangulateError>> = (0..frames.len() * joints)
        .into_par_iter()
        .map(|task| {
            let (frame, joint) = (task / joints, task % joints);
            let observations = joint_observations(cameras, &frames[frame], joint);
            if observations.len() < min_views {
                return Err(TriangulateError::TooFewViews {
                    available: observations.len(),
                    required: min_views,
                });
            }
            match method {
                Method::Dlt => {
                    let point = triangulate_dlt(cameras, &observations, &params.dlt)?;
                    let views_used = observations.iter().map(|o| o.view).collect();
                    Ok(JointEstimate::from_point(
                        cameras,
                        &observations,
                        point,
                        views_used,
                    ))
                }
                Method::Ransac(ransac) => {
                    let seeded = RansacParams {
                        seed: ransac::stream_seed(ransac.seed, frame, joint),
                        min_inliers: ransac.min_inliers.max(min_views),
                        ..*ransac
                    };
                    triangulate_ransac(cameras, &observations, &seeded, &params.dlt)
                }
                Method::Exclusion(exclusion) => {
                    let exclusion = ExclusionParams {
                        min_views: exclusion.min_views.max(min_views),
                        ..*exclusion
                    };
                    triangulate_exclusion(cameras, &observations, &exclusion, &params.dlt)
                }
            }
        })
        .collect();
    let mut rows = Vec::with_capacity(frames.len());
    let mut estimates = estimates.into_iter();
    for _ in 0..frames.len() {
        rows.push(estimates.by_ref().take(joints).collect());
    }
    Ok(rows)
}

/// The joint count shared by every view of every frame; errors on ragged input.
fn clip_joint_count(
    cameras: &[Camera],
    frames: &[Vec<ViewObservations>],
) -> Result<usize, TriangulateError> {
    let mut joints = None;
    for (t, frame) in frames.iter().enumerate() {
        if frame.len() != cameras.len() {
            return Err(TriangulateError::shape(
                format!("frames[{t}].views"),
                format!(
                    "has {} views, expected one per camera ({})",
                    frame.len(),
                    cameras.len()
                ),
            ));
        }
        for (v, view) in frame.iter().enumerate() {
            let field = format!("frames[{t}].views[{v}]");
            if view.weights.len() != view.keypoints.len() {
                return Err(TriangulateError::shape(
                    field,
                    format!(
                        "{} keypoints but {} weights",
                        view.keypoints.len(),
                        view.weights.len()
                    ),
                ));
            }
            match joints {
                None => joints = Some(view.keypoints.len()),
                Some(j) if j != view.keypoints.len() => {
                    return Err(TriangulateError::shape(
                        format!("{field}.keypoints"),
                        format!("has {} joints, expected {j}", view.keypoints.len()),
                    ))
                }
                Some(_) => {}
            }
        }
    }
    Ok(joints.unwrap_or(0))
}

/// The valid observations of one joint in one frame, in camera order.
fn joint_observations(
    cameras: &[Camera],
    views: &[ViewObservations],
    joint: usize,
) -> Vec<Observation> {
    cameras
        .iter()
        .zip(views)
        .enumerate()
        .filter_map(|(v, (camera, view))| {
            let keypoint = view.keypoints.get(joint).copied().flatten()?;
            let weight = view.weights.get(joint).copied()?;
            valid_observation(camera, v, keypoint, weight)
        })
        .collect()
}

/// An observation when the keypoint is finite and inside the image, the weight finite
/// and positive, and the undistortion converges.
fn valid_observation(
    camera: &Camera,
    view: usize,
    keypoint: [f64; 2],
    weight: f64,
) -> Option<Observation> {
    let raw_pixel = Vector2::from(keypoint);
    if !(weight.is_finite() && weight > 0.0 && camera.contains_pixel(&raw_pixel)) {
        return None;
    }
    Observation::from_raw_pixel(camera, view, raw_pixel, weight).ok()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::CameraSpec;

    fn rig(count: usize) -> Vec<Camera> {
        (0..count)
            .map(|i| {
                let angle = i as f64 * std::f64::consts::TAU / count as f64;
                // Cameras on a circle of radius 4 looking at the origin.
                let centre = Vector3::new(4.0 * angle.cos(), 4.0 * angle.sin(), 1.0);
                look_at(&format!("cam{i}"), centre)
            })
            .collect()
    }

    fn look_at(name: &str, centre: Vector3<f64>) -> Camera {
        let forward = (-centre).normalize();
        let right = forward.cross(&Vector3::z()).normalize();
        let down = forward.cross(&right);
        let r = nalgebra::Matrix3::from_rows(&[
            right.transpose(),
            down.transpose(),
            forward.transpose(),
        ]);
        let t = -(r * centre);
        Camera::from_spec(&CameraSpec {
            name: name.into(),
            width: 1000,
            height: 1000,
            intrinsics: [[800.0, 0.0, 500.0], [0.0, 800.0, 500.0], [0.0, 0.0, 1.0]],
            distortion: Default::default(),
            rotation: Some(std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)]))),
            rvec: None,
            translation: t.into(),
            units: Some("m".into()),
        })
        .unwrap()
    }

    #[test]
    fn clip_marks_joints_with_too_few_views_as_none() {
        let cameras = rig(3);
        let point = Vector3::new(0.1, 0.2, 0.3);
        let pixels: Vec<[f64; 2]> = cameras
            .iter()
            .map(|c| c.project(&point).unwrap().into())
            .collect();
        let frame = vec![
            ViewObservations::unweighted(vec![Some(pixels[0]), Some(pixels[0])]),
            ViewObservations::unweighted(vec![Some(pixels[1]), None]),
            ViewObservations::new(vec![Some(pixels[2]), Some(pixels[2])], vec![1.0, f64::NAN]),
        ];
        let result = triangulate_clip(
            &cameras,
            &[frame],
            &Method::Dlt,
            &TriangulationParams::default(),
        )
        .unwrap();
        let joint0 = result[0][0].as_ref().unwrap();
        assert!((joint0.point_in_world - point).norm() < 1e-9);
        assert_eq!(joint0.views_used, vec![0, 1, 2]);
        assert!(result[0][1].is_none());
    }

    #[test]
    fn ragged_input_is_a_shape_error() {
        let cameras = rig(2);
        let frame = vec![
            ViewObservations::unweighted(vec![None, None]),
            ViewObservations::unweighted(vec![None]),
        ];
        let err = triangulate_clip(
            &cameras,
            &[frame],
            &Method::Dlt,
            &TriangulationParams::default(),
        )
        .unwrap_err();
        assert!(
            matches!(err, TriangulateError::Shape { ref field, .. } if field == "frames[0].views[1].keypoints")
        );
        let err = triangulate_clip(
            &cameras,
            &[vec![ViewObservations::missing(1)]],
            &Method::Dlt,
            &TriangulationParams::default(),
        )
        .unwrap_err();
        assert!(matches!(err, TriangulateError::Shape { .. }));
    }

    #[test]
    fn weights_follow_sigma_and_score() {
        assert_eq!(weight_from_sigma([2.0, 2.0]), Some(0.5));
        assert_eq!(weight_from_sigma([0.0, 2.0]), None);
        assert_eq!(weight_from_score(0.7), Some(0.7));
        assert_eq!(weight_from_score(1.5), None);
    }

    /// A deterministic standard normal stream (Box–Muller on a 64-bit LCG).
    pub(crate) struct Normals(pub u64);

    impl Normals {
        pub fn uniform(&mut self) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((self.0 >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        }
        pub fn next(&mut self) -> f64 {
            let (u, v) = (self.uniform(), self.uniform());
            (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
        }
        pub fn vector(&mut self) -> nalgebra::Vector3<f64> {
            nalgebra::Vector3::new(self.next(), self.next(), self.next())
        }
    }

    pub(crate) fn test_rig(count: usize) -> Vec<Camera> {
        rig(count)
    }

    /// Every camera's exact, unit-weight observation of `point`.
    pub(crate) fn exact_observations(cameras: &[Camera], point: &Vector3<f64>) -> Vec<Observation> {
        cameras
            .iter()
            .enumerate()
            .map(|(v, c)| {
                Observation::from_raw_pixel(c, v, c.project(point).unwrap(), 1.0).unwrap()
            })
            .collect()
    }
}
