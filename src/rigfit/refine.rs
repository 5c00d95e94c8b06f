//! Bundle adjustment of a rig from a take: the extrinsics (optionally the focal
//! lengths) of the cameras allowed to move, jointly with every 3D keypoint.
//!
//! The keypoints are eliminated by variable projection: for given cameras each
//! point is its own weighted least-squares optimum (a 3-unknown Gauss-Newton), and
//! Levenberg-Marquardt (the `levenberg-marquardt` crate) runs over the camera
//! parameters alone with the projected Jacobian `J_θ − J_X (J_Xᵀ J_X)⁻¹ J_Xᵀ J_θ`, so
//! hundreds of frames cost a dense problem of 6–7 columns per moving camera. The
//! Student-t image density enters as IRLS weights, renewed between LM runs.
//!
//! Gauge: cameras that do not move fix the origin, axes and scale of the original
//! rig; when fewer than two stay fixed, the refined rig is mapped back by the
//! similarity that best aligns its camera centres with the original ones. A
//! refinement that does not lower the robust cost changes nothing.
//!
//! By default only flagged cameras move, and one at a time, worst first, each
//! further one only if it is still flagged once the previous ones are put back.
//! Every moved camera comes with the standard deviation of its new pose (the
//! robust sandwich covariance of the estimate), so a far camera's weakly
//! determined rotation-versus-sideways-shift is stated, not hidden.

// NaN-aware guards: `!(x < bound)` is true for NaN on purpose.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use levenberg_marquardt::{LeastSquaresProblem, LevenbergMarquardt};
use nalgebra::storage::Owned;
use nalgebra::{
    DMatrix, DVector, Dyn, Matrix2, Matrix3, Matrix6, Rotation3, Vector2, Vector3, Vector6,
};
use serde::Serialize;
use utoipa::ToSchema;

use super::health::{health_of_tracks, pose_jacobian, CameraHealth};
use super::{
    frames_with_tracks, projection, robust_cost, robust_weight, solve_point, spans_a_line,
    tracks_of, RigFitError, Sighting, Track, MIN_FRAMES, MIN_OBSERVATIONS, STUDENT_DOF,
};
use crate::camera::Camera;
use crate::triangulate::mle::ViewKeypoints;

/// Most IRLS passes (each one Levenberg-Marquardt run on fixed weights).
const IRLS_PASSES: usize = 20;
/// Gauss-Newton iterations of the resection that starts a moving camera.
const RESECTION_ITERATIONS: usize = 20;
/// Resection step (radians and rig units) that ends it.
const RESECTION_STEP_TOLERANCE: f64 = 1e-9;
/// Relative robust-cost change that ends the passes.
const COST_TOLERANCE: f64 = 1e-7;
/// Pose parameters per moving camera: rotation (3) and translation (3).
const POSE_PARAMETERS: usize = 6;
/// Largest standard deviation of a moving camera's rotation (degrees) that the
/// keypoints must allow, else the motion is degenerate for it.
const MAX_ROTATION_SD_DEG: f64 = 1.0;
/// Largest standard deviation of its position, as a fraction of its distance to
/// the keypoints.
const MAX_POSITION_SD_FRACTION: f64 = 0.1;

/// Which cameras the refinement may move.
#[derive(Clone, Debug, Default, PartialEq)]
pub enum FreeCameras {
    /// Those whose health is `off` or `suspect`.
    #[default]
    Flagged,
    /// Every camera (the gauge then comes from aligning the camera centres).
    All,
    /// These, by name.
    Named(Vec<String>),
}

#[derive(Clone, Debug, Default)]
pub struct RefineOptions {
    pub free: FreeCameras,
    /// Also refine one focal-length scale per moving camera.
    pub focal: bool,
}

/// What the refinement did to one camera.
#[derive(Clone, Debug, Serialize, ToSchema)]
pub struct CameraChange {
    pub camera: String,
    /// Whether the refinement was allowed to move it.
    pub refined: bool,
    /// Angle of the rotation from the original, degrees.
    pub rotation_deg: f64,
    /// Distance its centre moved, rig units.
    pub position: f64,
    /// Change of its focal length, percent.
    pub focal_percent: f64,
    /// Standard deviation of its refined orientation about the least determined
    /// axis, degrees: the robust (sandwich) covariance of the estimate from the
    /// keypoints' residuals, 3D points eliminated. Absent for a camera that did not move, and when fewer than two
    /// cameras stay fixed (the gauge is then a similarity, not the rig).
    pub rotation_sd_deg: Option<f64>,
    /// The same for its centre along the least determined direction, rig units. A
    /// camera far from the person has a rotation and a sideways shift that nearly
    /// cancel over the body's depth: this is where its refinement is least sure.
    pub position_sd: Option<f64>,
}

/// Standard deviations of one refined camera's pose (see `CameraChange`).
#[derive(Clone, Copy, Debug, PartialEq)]
struct PosePrecision {
    rotation_sd_deg: f64,
    position_sd: f64,
}

/// The result of a refinement.
#[derive(Clone, Debug)]
pub struct Refinement {
    /// The refined cameras (the original ones when `applied` is false).
    pub cameras: Vec<Camera>,
    /// Whether anything changed.
    pub applied: bool,
    /// Why nothing changed, when so.
    pub reason: Option<String>,
    pub changes: Vec<CameraChange>,
    pub health_before: Vec<CameraHealth>,
    pub health_after: Vec<CameraHealth>,
    /// The robust (Student-t) cost of every keypoint, before and after.
    pub robust_cost_before: f64,
    pub robust_cost_after: f64,
    /// Mean reprojection error of every keypoint, px, before and after.
    pub reprojection_px_before: f64,
    pub reprojection_px_after: f64,
    pub frames: usize,
    pub observations: usize,
}

/// Refines `cameras` from a take (`[frame][camera]` keypoints with sigma).
pub fn refine_rig(
    cameras: &[Camera],
    frames: &[Vec<ViewKeypoints>],
    options: &RefineOptions,
) -> Result<Refinement, RigFitError> {
    let tracks = tracks_of(frames);
    let frame_count = frames_with_tracks(&tracks);
    if frame_count < MIN_FRAMES {
        return Err(RigFitError::TooFewFrames {
            frames: frame_count,
            required: MIN_FRAMES,
        });
    }
    let health_before = health_of_tracks(cameras, &tracks);
    let free = free_cameras(cameras, &health_before, &options.free)?;
    for &camera in &free {
        let observations = health_before[camera].observations;
        if observations < MIN_OBSERVATIONS {
            return Err(RigFitError::TooFewObservations {
                camera: cameras[camera].name().to_string(),
                observations,
                required: MIN_OBSERVATIONS,
            });
        }
    }
    if options.free == FreeCameras::All && cameras.len() < 3 {
        return Err(RigFitError::Invalid {
            field: "cameras".into(),
            message: "refining every camera needs at least 3 (the gauge comes from their centres)"
                .into(),
        });
    }
    let points = robust_points(cameras, &tracks, None);
    let solved: Vec<Vector3<f64>> = points.iter().flatten().copied().collect();
    if spans_a_line(&solved) {
        return Err(RigFitError::Degenerate {
            reason: "the keypoints lie along a line; refinement needs a person moving through the volume"
                .into(),
        });
    }
    let (cost_before, reprojection_before) = cost_of(cameras, &tracks, &points);
    let observations = tracks.iter().map(|t| t.sightings.len()).sum();
    let unchanged = |reason: String, health_after: Vec<CameraHealth>| Refinement {
        cameras: cameras.to_vec(),
        applied: false,
        reason: Some(reason),
        changes: changes_of(cameras, cameras, &free, &[]),
        health_before: health_before.clone(),
        health_after,
        robust_cost_before: cost_before,
        robust_cost_after: cost_before,
        reprojection_px_before: reprojection_before,
        reprojection_px_after: reprojection_before,
        frames: frame_count,
        observations,
    };
    if free.is_empty() {
        return Ok(unchanged(
            "no camera is flagged: nothing to refine".into(),
            health_before.clone(),
        ));
    }
    // Flagged cameras are freed one at a time, worst first: a camera that is off
    // biases the points the others are judged by, so a neighbour can look flagged
    // until the worst one is put back; it moves only if it is still flagged then.
    let mut moving = match options.free {
        FreeCameras::Flagged => vec![worst_of(&health_before, &free)],
        _ => free.clone(),
    };
    let adjusted = loop {
        let adjusted = adjusted_rig(cameras, &tracks, &points, &moving, options.focal)?;
        let pending: Vec<usize> = free
            .iter()
            .copied()
            .filter(|c| !moving.contains(c) && adjusted.health[*c].is_flagged())
            .collect();
        if pending.is_empty() {
            break adjusted;
        }
        moving.push(worst_of(&adjusted.health, &pending));
    };
    if !(adjusted.cost < cost_before) {
        return Ok(unchanged(
            format!(
                "the refinement does not lower the robust cost ({:.1} vs {cost_before:.1})",
                adjusted.cost
            ),
            health_before.clone(),
        ));
    }
    Ok(Refinement {
        changes: changes_of(cameras, &adjusted.cameras, &moving, &adjusted.precision),
        cameras: adjusted.cameras,
        applied: true,
        reason: None,
        health_before,
        health_after: adjusted.health,
        robust_cost_before: cost_before,
        robust_cost_after: adjusted.cost,
        reprojection_px_before: reprojection_before,
        reprojection_px_after: adjusted.reprojection_px,
        frames: frame_count,
        observations,
    })
}

/// The flagged camera with the largest systematic error (in sigma).
fn worst_of(health: &[CameraHealth], candidates: &[usize]) -> usize {
    candidates
        .iter()
        .copied()
        .max_by(|a, b| health[*a].ratio.total_cmp(&health[*b].ratio))
        .unwrap_or(0)
}

/// One bundle adjustment with `moving` free, and what it leads to.
struct Adjusted {
    cameras: Vec<Camera>,
    cost: f64,
    reprojection_px: f64,
    health: Vec<CameraHealth>,
    /// Per camera; `None` for the fixed ones.
    precision: Vec<Option<PosePrecision>>,
}

/// The rig after adjusting the `moving` cameras from `cameras` (each resected
/// against the fixed ones first when at least two stay fixed), mapped back to the
/// original gauge when fewer than two stay fixed, with its cost and health.
fn adjusted_rig(
    cameras: &[Camera],
    tracks: &[Track],
    points: &[Option<Vector3<f64>>],
    moving: &[usize],
    focal: bool,
) -> Result<Adjusted, RigFitError> {
    let anchors: Vec<bool> = (0..cameras.len()).map(|c| !moving.contains(&c)).collect();
    let anchored = anchors.iter().filter(|a| **a).count() >= 2;
    let mut start = cameras.to_vec();
    if anchored {
        for &camera in moving {
            start[camera] = resected(&start, tracks, camera, &anchors)?;
        }
    }
    let points = robust_points(&start, tracks, Some(points));
    let (mut refined, mut points) = adjust(&start, tracks, points, moving, focal)?;
    if !anchored {
        let similarity = Similarity::aligning(&refined, cameras);
        refined = refined
            .iter()
            .map(|c| similarity.apply_to_camera(c))
            .collect::<Result<_, _>>()?;
        points = points
            .iter()
            .map(|p| p.map(|p| similarity.apply(&p)))
            .collect();
    }
    let points = robust_points(&refined, tracks, Some(&points));
    let (cost, reprojection_px) = cost_of(&refined, tracks, &points);
    let precision = if anchored {
        pose_precision(&refined, tracks, &points, moving, focal)?
    } else {
        vec![None; cameras.len()]
    };
    Ok(Adjusted {
        health: health_of_tracks(&refined, tracks),
        cameras: refined,
        cost,
        reprojection_px,
        precision,
    })
}

/// Standard deviations of the `moving` cameras' poses at `cameras`: the robust
/// (sandwich) covariance `A⁻¹ B A⁻¹` of the Student-t M-estimate, with `A` the
/// Hessian of its cost with every point profiled out (`TrackBlocks`) and `B`
/// the spread of the tracks' scores, so residuals wider or heavier-tailed than
/// their sigma widen it and the down-weighting of good keypoints is paid for.
fn pose_precision(
    cameras: &[Camera],
    tracks: &[Track],
    points: &[Option<Vector3<f64>>],
    moving: &[usize],
    focal: bool,
) -> Result<Vec<Option<PosePrecision>>, RigFitError> {
    let mut precision = vec![None; cameras.len()];
    let weights = irls_weights(cameras, tracks, points);
    let problem = Projected::new(
        cameras.to_vec(),
        tracks,
        &weights,
        points.to_vec(),
        moving,
        focal,
    )?;
    let columns = problem.params.len();
    let mut hessian = DMatrix::zeros(columns, columns);
    let mut scores = DMatrix::zeros(columns, columns);
    for i in 0..tracks.len() {
        let Some(blocks) = problem.track_blocks(i) else {
            return Ok(precision);
        };
        let Some((track_hessian, score)) = blocks.and_then(|b| b.profiled_hessian_and_score())
        else {
            continue;
        };
        hessian += track_hessian;
        scores += &score * score.transpose();
    }
    let Some(inverse) = hessian.try_inverse() else {
        return Ok(precision);
    };
    let covariance = &inverse * scores * &inverse;
    let largest_sd = |start: usize| {
        let block = covariance.view((start, start), (3, 3));
        Matrix3::from_iterator(block.iter().copied())
            .symmetric_eigenvalues()
            .max()
            .max(0.0)
            .sqrt()
    };
    for (camera, slot) in problem.slot.iter().enumerate() {
        if let Some(slot) = slot {
            let start = slot * problem.per_camera;
            precision[camera] = Some(PosePrecision {
                rotation_sd_deg: largest_sd(start).to_degrees(),
                // The centre moves by −Rᵀτ to first order: the same spread as τ.
                position_sd: largest_sd(start + 3),
            });
        }
    }
    Ok(precision)
}

fn free_cameras(
    cameras: &[Camera],
    health: &[CameraHealth],
    free: &FreeCameras,
) -> Result<Vec<usize>, RigFitError> {
    match free {
        FreeCameras::Flagged => Ok((0..cameras.len())
            .filter(|&c| health[c].is_flagged())
            .collect()),
        FreeCameras::All => Ok((0..cameras.len()).collect()),
        FreeCameras::Named(names) => names
            .iter()
            .enumerate()
            .map(|(i, name)| {
                cameras
                    .iter()
                    .position(|c| c.name() == name)
                    .ok_or_else(|| RigFitError::Invalid {
                        field: format!("cameras[{i}]"),
                        message: format!("no camera `{name}` in the rig"),
                    })
            })
            .collect(),
    }
}

/// Every track's robust point (warm started from `start` where given).
fn robust_points(
    cameras: &[Camera],
    tracks: &[Track],
    start: Option<&[Option<Vector3<f64>>]>,
) -> Vec<Option<Vector3<f64>>> {
    tracks
        .iter()
        .enumerate()
        .map(|(i, track)| {
            let start = start.and_then(|s| s[i]);
            solve_point(cameras, track, |_| true, start, None).map(|(p, _)| p)
        })
        .collect()
}

/// The robust cost and the mean reprojection error (px) of every sighting.
fn cost_of(cameras: &[Camera], tracks: &[Track], points: &[Option<Vector3<f64>>]) -> (f64, f64) {
    let (mut cost, mut error, mut count) = (0.0, 0.0, 0usize);
    for (track, point) in tracks.iter().zip(points) {
        for s in &track.sightings {
            let predicted = point.and_then(|p| projection(&cameras[s.camera], &p));
            match predicted {
                Some((pixel, _, _)) => {
                    let residual = s.pixel - pixel;
                    cost += robust_cost(residual.component_div(&s.sigma).norm_squared());
                    error += residual.norm();
                    count += 1;
                }
                // A sighting without a point costs what an outlier of 100 sigma costs.
                None => cost += robust_cost(1e4),
            }
        }
    }
    (cost, error / count.max(1) as f64)
}

fn changes_of(
    original: &[Camera],
    refined: &[Camera],
    free: &[usize],
    precision: &[Option<PosePrecision>],
) -> Vec<CameraChange> {
    original
        .iter()
        .zip(refined)
        .enumerate()
        .map(|(i, (before, after))| {
            let relative = after.rotation_camera_from_world()
                * before.rotation_camera_from_world().transpose();
            let stated = precision.get(i).copied().flatten();
            CameraChange {
                camera: before.name().to_string(),
                refined: free.contains(&i),
                rotation_deg: Rotation3::from_matrix_unchecked(relative)
                    .angle()
                    .to_degrees(),
                position: (after.centre_in_world() - before.centre_in_world()).norm(),
                focal_percent: 100.0 * (after.intrinsics().fx / before.intrinsics().fx - 1.0),
                rotation_sd_deg: stated.map(|p| p.rotation_sd_deg),
                position_sd: stated.map(|p| p.position_sd),
            }
        })
        .collect()
}

/// Every track's point (`None` where it could not be solved).
type Points = Vec<Option<Vector3<f64>>>;

/// IRLS over Levenberg-Marquardt runs: the refined cameras and points.
fn adjust(
    cameras: &[Camera],
    tracks: &[Track],
    mut points: Vec<Option<Vector3<f64>>>,
    free: &[usize],
    focal: bool,
) -> Result<(Vec<Camera>, Points), RigFitError> {
    let mut current = cameras.to_vec();
    let mut previous_cost = cost_of(&current, tracks, &points).0;
    let mut checked = false;
    for _ in 0..IRLS_PASSES {
        let weights = irls_weights(&current, tracks, &points);
        let problem = Projected::new(
            current.clone(),
            tracks,
            &weights,
            points.clone(),
            free,
            focal,
        )?;
        if !checked {
            problem.check_constrained()?;
            checked = true;
        }
        let (problem, _report) = LevenbergMarquardt::new().minimize(problem);
        current = problem.current;
        points = robust_points(&current, tracks, Some(&problem.points));
        let cost = cost_of(&current, tracks, &points).0;
        let settled = (previous_cost - cost).abs() <= COST_TOLERANCE * previous_cost.abs().max(1.0);
        previous_cost = cost;
        if settled {
            break;
        }
    }
    Ok((current, points))
}

/// The Student-t weight of every sighting at the current cameras and points.
fn irls_weights(
    cameras: &[Camera],
    tracks: &[Track],
    points: &[Option<Vector3<f64>>],
) -> Vec<Vec<f64>> {
    tracks
        .iter()
        .zip(points)
        .map(|(track, point)| {
            track
                .sightings
                .iter()
                .map(
                    |s| match point.and_then(|p| projection(&cameras[s.camera], &p)) {
                        Some((pixel, _, _)) => {
                            robust_weight((s.pixel - pixel).component_div(&s.sigma).norm_squared())
                        }
                        None => 0.0,
                    },
                )
                .collect()
        })
        .collect()
}

/// The weighted least-squares problem over the moving cameras' parameters, with
/// every point projected out.
struct Projected<'a> {
    base: Vec<Camera>,
    current: Vec<Camera>,
    /// Camera index → its column block.
    slot: Vec<Option<usize>>,
    per_camera: usize,
    params: DVector<f64>,
    tracks: &'a [Track],
    weights: &'a [Vec<f64>],
    points: Vec<Option<Vector3<f64>>>,
    rows: usize,
    valid: bool,
}

impl<'a> Projected<'a> {
    fn new(
        cameras: Vec<Camera>,
        tracks: &'a [Track],
        weights: &'a [Vec<f64>],
        points: Vec<Option<Vector3<f64>>>,
        free: &[usize],
        focal: bool,
    ) -> Result<Self, RigFitError> {
        let per_camera = POSE_PARAMETERS + usize::from(focal);
        let mut slot = vec![None; cameras.len()];
        for (i, &camera) in free.iter().enumerate() {
            slot[camera] = Some(i);
        }
        let rows = 2 * tracks.iter().map(|t| t.sightings.len()).sum::<usize>();
        Ok(Projected {
            current: cameras.clone(),
            base: cameras,
            slot,
            per_camera,
            params: DVector::zeros(per_camera * free.len()),
            tracks,
            weights,
            points,
            rows,
            valid: true,
        })
    }

    /// Refuses when a moving camera's parameters are barely constrained by the
    /// keypoints (conditional standard deviations over the limits).
    fn check_constrained(&self) -> Result<(), RigFitError> {
        let Some(jacobian) = self.jacobian() else {
            return Err(RigFitError::Degenerate {
                reason: "the keypoints do not project into the cameras".into(),
            });
        };
        let information = jacobian.transpose() * &jacobian;
        for (camera, slot) in self.slot.iter().enumerate() {
            let Some(slot) = slot else { continue };
            let block = information
                .view(
                    (slot * self.per_camera, slot * self.per_camera),
                    (POSE_PARAMETERS, POSE_PARAMETERS),
                )
                .clone_owned();
            let covariance = block.try_inverse();
            let distance = self.mean_distance(camera);
            let constrained = covariance.is_some_and(|c| {
                let rotation_sd = (0..3).map(|i| c[(i, i)]).fold(0.0, f64::max).sqrt();
                let position_sd = (3..6).map(|i| c[(i, i)]).fold(0.0, f64::max).sqrt();
                rotation_sd.to_degrees() <= MAX_ROTATION_SD_DEG
                    && position_sd <= MAX_POSITION_SD_FRACTION * distance
            });
            if !constrained {
                return Err(RigFitError::Degenerate {
                    reason: format!(
                        "the keypoints do not constrain the pose of {} (too few, too close together, or in a line)",
                        self.base[camera].name()
                    ),
                });
            }
        }
        Ok(())
    }

    fn mean_distance(&self, camera: usize) -> f64 {
        let centre = self.base[camera].centre_in_world();
        let distances: Vec<f64> = self
            .points
            .iter()
            .flatten()
            .map(|p| (p - centre).norm())
            .collect();
        distances.iter().sum::<f64>() / distances.len().max(1) as f64
    }

    fn camera_at(&self, camera: usize) -> Result<Camera, RigFitError> {
        match self.slot[camera] {
            None => Ok(self.base[camera].clone()),
            Some(slot) => perturbed(
                &self.base[camera],
                self.params
                    .rows(slot * self.per_camera, self.per_camera)
                    .as_slice(),
            ),
        }
    }

    /// Whitened sighting: `sqrt(w) / σ` per axis.
    fn scale_of(&self, track: usize, sighting: usize) -> Vector2<f64> {
        let s = &self.tracks[track].sightings[sighting];
        s.sigma.map(|v| self.weights[track][sighting].sqrt() / v)
    }
}

impl LeastSquaresProblem<f64, Dyn, Dyn> for Projected<'_> {
    type ResidualStorage = Owned<f64, Dyn>;
    type JacobianStorage = Owned<f64, Dyn, Dyn>;
    type ParameterStorage = Owned<f64, Dyn>;

    fn set_params(&mut self, x: &DVector<f64>) {
        self.params.copy_from(x);
        let cameras: Result<Vec<Camera>, _> =
            (0..self.base.len()).map(|c| self.camera_at(c)).collect();
        match cameras {
            Ok(cameras) => {
                self.current = cameras;
                self.valid = true;
            }
            Err(_) => {
                self.valid = false;
                return;
            }
        }
        for (i, track) in self.tracks.iter().enumerate() {
            let start = self.points[i];
            if let Some((point, _)) = solve_point(
                &self.current,
                track,
                |_| true,
                start,
                Some(&self.weights[i]),
            ) {
                self.points[i] = Some(point);
            }
        }
    }

    fn params(&self) -> DVector<f64> {
        self.params.clone()
    }

    fn residuals(&self) -> Option<DVector<f64>> {
        if !self.valid {
            return None;
        }
        let mut residuals = DVector::zeros(self.rows);
        let mut row = 0;
        for (i, track) in self.tracks.iter().enumerate() {
            for (k, s) in track.sightings.iter().enumerate() {
                if let Some(point) = self.points[i] {
                    if self.weights[i][k] > 0.0 {
                        let (pixel, _, _) = projection(&self.current[s.camera], &point)?;
                        let r = (s.pixel - pixel).component_mul(&self.scale_of(i, k));
                        residuals[row] = r.x;
                        residuals[row + 1] = r.y;
                    }
                }
                row += 2;
            }
        }
        Some(residuals)
    }

    fn jacobian(&self) -> Option<DMatrix<f64>> {
        if !self.valid {
            return None;
        }
        let mut jacobian = DMatrix::zeros(self.rows, self.params.len());
        let mut row = 0;
        for (i, track) in self.tracks.iter().enumerate() {
            let rows = 2 * track.sightings.len();
            if let Some(blocks) = self.track_blocks(i)? {
                jacobian
                    .rows_mut(row, rows)
                    .copy_from(&blocks.points_projected_out());
            }
            row += rows;
        }
        Some(jacobian)
    }
}

/// One track's rows of the weighted problem, before its point is projected out.
struct TrackBlocks {
    /// `d residual / d camera parameters` (2 rows per sighting).
    cameras: DMatrix<f64>,
    /// `d residual / d point`.
    point: DMatrix<f64>,
    /// The weighted residuals.
    residuals: DVector<f64>,
}

impl TrackBlocks {
    /// The camera rows with the point's least-squares response taken out
    /// (`J_θ − J_X (J_Xᵀ J_X)⁻¹ J_Xᵀ J_θ`); unchanged where the sightings do not
    /// fix the point.
    fn points_projected_out(&self) -> DMatrix<f64> {
        let normal = self.point.transpose() * &self.point;
        match normal.try_inverse() {
            Some(inverse) => {
                &self.cameras - &self.point * (inverse * (self.point.transpose() * &self.cameras))
            }
            None => self.cameras.clone(),
        }
    }

    /// The track's share of the Hessian of the Student-t cost over the camera
    /// parameters with the point profiled out, and of the score, or `None`
    /// where the point's own Hessian is not positive definite. Per sighting the
    /// metric is `I − 2/(ν+2) r rᵀ` on the weighted rows (`w I − 2w²/(ν+2) z zᵀ`
    /// on the whitened ones), a rank-one downdate of `JᵀJ`: the IRLS information
    /// `Σ w JᵀJ` alone leaves out how the weights fall with the residual, and
    /// overstates the information by about 1.8× on Gaussian keypoints (ν = 1).
    fn profiled_hessian_and_score(&self) -> Option<(DMatrix<f64>, DVector<f64>)> {
        let curvature = 2.0 / (STUDENT_DOF + 2.0);
        let mut h_cameras = self.cameras.transpose() * &self.cameras;
        let mut h_cross = self.cameras.transpose() * &self.point;
        let mut h_point = self.point.transpose() * &self.point;
        for k in 0..self.residuals.len() / 2 {
            let r = self.residuals.rows(2 * k, 2);
            let along_cameras = self.cameras.rows(2 * k, 2).transpose() * r;
            let along_point = self.point.rows(2 * k, 2).transpose() * r;
            h_cameras -= curvature * &along_cameras * along_cameras.transpose();
            h_cross -= curvature * &along_cameras * along_point.transpose();
            h_point -= curvature * &along_point * along_point.transpose();
        }
        let point_inverse = h_point.cholesky()?.inverse();
        let response = &h_cross * &point_inverse;
        let hessian = h_cameras - &response * h_cross.transpose();
        let score = self.cameras.transpose() * &self.residuals
            - response * (self.point.transpose() * &self.residuals);
        Some((hessian, score))
    }
}

impl Projected<'_> {
    /// Track `i`'s rows (`Some(None)` without a point; `None` where a camera
    /// cannot project it).
    fn track_blocks(&self, i: usize) -> Option<Option<TrackBlocks>> {
        let track = &self.tracks[i];
        let Some(point) = self.points[i] else {
            return Some(None);
        };
        let count = track.sightings.len();
        let mut blocks = TrackBlocks {
            cameras: DMatrix::zeros(2 * count, self.params.len()),
            point: DMatrix::zeros(2 * count, 3),
            residuals: DVector::zeros(2 * count),
        };
        for (k, s) in track.sightings.iter().enumerate() {
            if !(self.weights[i][k] > 0.0) {
                continue;
            }
            let camera = &self.current[s.camera];
            let (pixel, d_world, d_camera) = projection(camera, &point)?;
            let scale_per_axis = self.scale_of(i, k);
            let scale = Matrix2::from_diagonal(&scale_per_axis);
            blocks
                .residuals
                .rows_mut(2 * k, 2)
                .copy_from(&(s.pixel - pixel).component_mul(&scale_per_axis));
            // residual = observed − predicted: derivatives are negated.
            blocks
                .point
                .view_mut((2 * k, 0), (2, 3))
                .copy_from(&(-(scale * d_world)));
            if let Some(slot) = self.slot[s.camera] {
                let start = slot * self.per_camera;
                let pose = pose_jacobian(&d_camera, &camera.point_in_camera(&point));
                blocks
                    .cameras
                    .view_mut((2 * k, start), (2, POSE_PARAMETERS))
                    .copy_from(&(-(scale * pose)));
                if self.per_camera > POSE_PARAMETERS {
                    let intrinsics = camera.intrinsics();
                    let d_focal = -(scale * (pixel - Vector2::new(intrinsics.cx, intrinsics.cy)));
                    blocks
                        .cameras
                        .view_mut((2 * k, start + POSE_PARAMETERS), (2, 1))
                        .copy_from(&d_focal);
                }
            }
        }
        Some(Some(blocks))
    }
}

/// `camera` with `point_in_camera ↦ exp([ω]×) point_in_camera + τ` for
/// `parameters = [ω, τ]`, and its focal lengths × `exp(parameters[6])` when given.
fn perturbed(camera: &Camera, parameters: &[f64]) -> Result<Camera, RigFitError> {
    let p = parameters;
    let rotation = Rotation3::new(Vector3::new(p[0], p[1], p[2])).into_inner();
    let mut spec = camera.to_spec();
    let r = rotation * camera.rotation_camera_from_world();
    spec.rotation = Some(std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)])));
    spec.translation =
        (rotation * camera.translation_camera_from_world() + Vector3::new(p[3], p[4], p[5])).into();
    if let Some(log_scale) = p.get(POSE_PARAMETERS) {
        let scale = log_scale.exp();
        for row in spec.intrinsics.iter_mut().take(2) {
            row[0] *= scale;
            row[1] *= scale;
        }
    }
    Camera::from_spec(&spec).map_err(|source| RigFitError::Camera {
        camera: camera.name().to_string(),
        source,
    })
}

/// The pose of `camera` that best explains its keypoints given the points the
/// `anchors` triangulate (Student-t IRLS Gauss-Newton from its current pose): the
/// start of the joint adjustment, so that a camera that is degrees off does not
/// first drag the points along.
fn resected(
    cameras: &[Camera],
    tracks: &[Track],
    camera: usize,
    anchors: &[bool],
) -> Result<Camera, RigFitError> {
    let fixed: Vec<(Vector3<f64>, Sighting)> = tracks
        .iter()
        .filter_map(|track| {
            let sighting = *track.sightings.iter().find(|s| s.camera == camera)?;
            let (point, _) = solve_point(cameras, track, |c| anchors[c], None, None)?;
            Some((point, sighting))
        })
        .collect();
    let mut current = cameras[camera].clone();
    if fixed.len() < MIN_OBSERVATIONS {
        return Ok(current);
    }
    for _ in 0..RESECTION_ITERATIONS {
        let mut information = Matrix6::zeros();
        let mut gradient = Vector6::zeros();
        for (point, s) in &fixed {
            let Some((pixel, _, d_camera)) = projection(&current, point) else {
                continue;
            };
            let whitening = Matrix2::from_diagonal(&s.sigma.map(|v| 1.0 / v));
            let z = whitening * (s.pixel - pixel);
            let a = whitening * pose_jacobian(&d_camera, &current.point_in_camera(point));
            let w = robust_weight(z.norm_squared());
            information += w * a.transpose() * a;
            gradient += w * a.transpose() * z;
        }
        let Some(factor) = information.cholesky() else {
            break;
        };
        let step = factor.solve(&gradient);
        current = perturbed(&current, step.as_slice())?;
        if step.norm() < RESECTION_STEP_TOLERANCE {
            break;
        }
    }
    Ok(current)
}

/// `point ↦ scale · rotation · point + translation` of the world frame.
struct Similarity {
    scale: f64,
    rotation: Matrix3<f64>,
    translation: Vector3<f64>,
}

impl Similarity {
    /// The similarity taking the rig `from` onto `to`: the rotation that best aligns
    /// the cameras' orientations (their chordal mean), then the scale and shift that
    /// best align their centres. Orientations fix the axes far better than centres,
    /// whose depth along the optical axis is the least determined coordinate.
    fn aligning(from: &[Camera], to: &[Camera]) -> Self {
        let sum = from.iter().zip(to).fold(Matrix3::zeros(), |s, (a, b)| {
            s + b.rotation_camera_from_world().transpose() * a.rotation_camera_from_world()
        });
        let svd = sum.svd(true, true);
        let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
            return Similarity::identity();
        };
        let mut sign = Matrix3::identity();
        if (u * v_t).determinant() < 0.0 {
            sign[(2, 2)] = -1.0;
        }
        let rotation = u * sign * v_t;
        let count = from.len() as f64;
        let rotated: Vec<Vector3<f64>> = from
            .iter()
            .map(|c| rotation * c.centre_in_world())
            .collect();
        let mean_from = rotated.iter().fold(Vector3::zeros(), |s, c| s + c) / count;
        let mean_to = to
            .iter()
            .fold(Vector3::zeros(), |s, c| s + c.centre_in_world())
            / count;
        let (mut covariance, mut variance) = (0.0, 0.0);
        for (a, b) in rotated.iter().zip(to) {
            let da = a - mean_from;
            covariance += da.dot(&(b.centre_in_world() - mean_to));
            variance += da.norm_squared();
        }
        let scale = if variance > 0.0 {
            covariance / variance
        } else {
            1.0
        };
        Similarity {
            scale,
            rotation,
            translation: mean_to - scale * mean_from,
        }
    }

    fn identity() -> Self {
        Similarity {
            scale: 1.0,
            rotation: Matrix3::identity(),
            translation: Vector3::zeros(),
        }
    }

    fn apply(&self, point: &Vector3<f64>) -> Vector3<f64> {
        self.scale * self.rotation * point + self.translation
    }

    /// The same camera in the mapped world: `R' = R Qᵀ`, `t' = s t − R Qᵀ d`.
    fn apply_to_camera(&self, camera: &Camera) -> Result<Camera, RigFitError> {
        let r = camera.rotation_camera_from_world() * self.rotation.transpose();
        let t = self.scale * camera.translation_camera_from_world() - r * self.translation;
        let mut spec = camera.to_spec();
        spec.rotation = Some(std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)])));
        spec.translation = t.into();
        Camera::from_spec(&spec).map_err(|source| RigFitError::Camera {
            camera: camera.name().to_string(),
            source,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::super::testing::*;
    use super::super::Verdict;
    use super::*;

    fn angle_between(a: &Camera, b: &Camera) -> f64 {
        let relative = a.rotation_camera_from_world() * b.rotation_camera_from_world().transpose();
        Rotation3::from_matrix_unchecked(relative)
            .angle()
            .to_degrees()
    }

    #[test]
    fn a_bumped_camera_is_put_back() {
        let truth = ring(4);
        let frames = observe(&truth, &motion(120, 17), 3.0, 0.03, &mut Rng(21));
        let mut believed = truth.clone();
        believed[1] = bumped(
            &truth[1],
            Vector3::new(1.0, -0.5, 0.3),
            2.5,
            Vector3::new(40.0, -60.0, 20.0),
        );
        let result = refine_rig(&believed, &frames, &RefineOptions::default()).expect("refined");
        assert!(result.applied, "{:?}", result.reason);
        assert_eq!(result.health_before[1].verdict, Verdict::Off);
        assert!(
            result.health_after.iter().all(|h| h.verdict == Verdict::Ok),
            "{:#?}",
            result.health_after
        );
        let refined = &result.cameras[1];
        assert!(
            angle_between(refined, &truth[1]) < 0.1,
            "{}",
            angle_between(refined, &truth[1])
        );
        let moved = (refined.centre_in_world() - truth[1].centre_in_world()).norm();
        assert!(moved < 5.0, "{moved} mm");
        for c in [0, 2, 3] {
            assert_eq!(
                result.cameras[c].to_spec(),
                believed[c].to_spec(),
                "fixed cameras do not move"
            );
            assert!(!result.changes[c].refined);
        }
        assert!(result.robust_cost_after < result.robust_cost_before);
        assert!(result.reprojection_px_after < result.reprojection_px_before);
        let change = &result.changes[1];
        let (Some(rotation_sd), Some(position_sd)) = (change.rotation_sd_deg, change.position_sd)
        else {
            panic!("a moved camera states its precision: {change:?}");
        };
        assert!(rotation_sd > 0.0 && position_sd > 0.0, "{change:?}");
        assert!(
            angle_between(refined, &truth[1]) <= 3.0 * rotation_sd && moved <= 3.0 * position_sd,
            "the error is within 3 stated sd: {change:?}, {moved} mm"
        );
        assert!(
            result.changes[0].position_sd.is_none(),
            "fixed cameras state none"
        );
    }

    #[test]
    fn twice_the_noise_doubles_the_stated_precision() {
        let truth = ring(4);
        let frames = observe(&truth, &motion(120, 17), 3.0, 0.0, &mut Rng(4));
        let sd = |frames: &[Vec<ViewKeypoints>]| {
            let options = RefineOptions {
                free: FreeCameras::Named(vec!["cam02".into()]),
                focal: false,
            };
            let result = refine_rig(&truth, frames, &options).expect("refined");
            result.changes[2].position_sd.expect("stated")
        };
        let noisy = observe(&truth, &motion(120, 17), 6.0, 0.0, &mut Rng(4));
        let (quiet, loud) = (sd(&frames), sd(&noisy));
        // Twice the pixel noise, twice the sd (the information scales with 1/σ²).
        assert!((loud / quiet - 2.0).abs() < 0.2, "{quiet} vs {loud}");
    }

    #[test]
    fn the_stated_sd_is_the_spread_of_the_estimate_over_noise_draws() {
        let truth = ring(4);
        let options = RefineOptions {
            free: FreeCameras::Named(vec!["cam02".into()]),
            focal: false,
        };
        // Per draw, the squared error over the squared sd of the least determined
        // axis: its mean is between 1 (one axis holds all the spread) and 3
        // (isotropic) when the sd is honest. The IRLS information as the bread of
        // the sandwich overstated the information about 1.8 times (sd too small
        // by that): the mean of rotation was then 6.9 here, against 2.3 now.
        let draws = 12;
        let (mut rotation, mut position) = (0.0, 0.0);
        for draw in 0..draws {
            let frames = observe(&truth, &motion(30, 17), 3.0, 0.0, &mut Rng(100 + draw));
            let result = refine_rig(&truth, &frames, &options).expect("refined");
            let change = &result.changes[2];
            let rotation_sd = change.rotation_sd_deg.expect("stated");
            let position_sd = change.position_sd.expect("stated");
            let error = (result.cameras[2].centre_in_world() - truth[2].centre_in_world()).norm();
            rotation += (angle_between(&result.cameras[2], &truth[2]) / rotation_sd).powi(2);
            position += (error / position_sd).powi(2);
        }
        let (rotation, position) = (rotation / draws as f64, position / draws as f64);
        assert!((0.4..=3.0).contains(&rotation), "rotation {rotation}");
        assert!((0.4..=3.0).contains(&position), "position {position}");
    }

    #[test]
    fn an_untouched_rig_refined_in_full_barely_moves() {
        let truth = ring(4);
        let frames = observe(&truth, &motion(100, 17), 3.0, 0.02, &mut Rng(5));
        let options = RefineOptions {
            free: FreeCameras::All,
            focal: false,
        };
        let result = refine_rig(&truth, &frames, &options).expect("refined");
        // With every camera free, a rotation of one camera and a sideways shift of
        // θ·distance nearly cancel over a body-sized volume: 100 frames at 3 px pin
        // that mode to a few hundredths of a degree and a few mm, not better.
        for change in &result.changes {
            assert!(change.rotation_deg < 0.08, "{change:?}");
            assert!(change.position < 4.0, "{change:?}");
            assert!(
                change.position_sd.is_none(),
                "no precision without two fixed cameras (the gauge is a similarity)"
            );
        }
        let flagged = refine_rig(&truth, &frames, &RefineOptions::default()).expect("refined");
        assert!(!flagged.applied);
        assert_eq!(
            flagged.reason.as_deref(),
            Some("no camera is flagged: nothing to refine")
        );
    }

    #[test]
    fn a_focal_length_error_is_found_with_the_focal_option() {
        let truth = ring(4);
        let frames = observe(&truth, &motion(100, 17), 2.0, 0.0, &mut Rng(9));
        let mut believed = truth.clone();
        let mut spec = truth[3].to_spec();
        spec.intrinsics[0][0] *= 1.03;
        spec.intrinsics[1][1] *= 1.03;
        believed[3] = Camera::from_spec(&spec).expect("camera");
        let options = RefineOptions {
            free: FreeCameras::Named(vec!["cam03".into()]),
            focal: true,
        };
        let result = refine_rig(&believed, &frames, &options).expect("refined");
        let fx = result.cameras[3].intrinsics().fx;
        assert!((fx / truth[3].intrinsics().fx - 1.0).abs() < 0.003, "{fx}");
    }

    #[test]
    fn bad_takes_are_refused_with_the_reason() {
        let truth = ring(4);
        let few = observe(&truth, &motion(5, 17), 2.0, 0.0, &mut Rng(1));
        assert!(matches!(
            refine_rig(&truth, &few, &RefineOptions::default()),
            Err(RigFitError::TooFewFrames {
                frames: 5,
                required: MIN_FRAMES
            })
        ));
        let line: Vec<Vec<Vector3<f64>>> = (0..30)
            .map(|f| {
                (0..17)
                    .map(|j| Vector3::new(0.0, 0.0, 100.0 * j as f64 + f as f64 * 0.01))
                    .collect()
            })
            .collect();
        let frames = observe(&truth, &line, 2.0, 0.0, &mut Rng(2));
        let error = refine_rig(
            &truth,
            &frames,
            &RefineOptions {
                free: FreeCameras::All,
                focal: false,
            },
        )
        .expect_err("a line");
        assert!(error.to_string().contains("line"), "{error}");
        let mut blind = observe(&truth, &motion(30, 17), 2.0, 0.0, &mut Rng(3));
        for frame in &mut blind {
            frame[2].keypoints.iter_mut().for_each(|k| *k = None);
        }
        let error = refine_rig(
            &truth,
            &blind,
            &RefineOptions {
                free: FreeCameras::Named(vec!["cam02".into()]),
                focal: false,
            },
        )
        .expect_err("no observations");
        assert!(
            matches!(
                error,
                RigFitError::TooFewObservations {
                    observations: 0,
                    ..
                }
            ),
            "{error}"
        );
        let error = refine_rig(
            &truth,
            &blind,
            &RefineOptions {
                free: FreeCameras::Named(vec!["cam9".into()]),
                focal: false,
            },
        )
        .expect_err("unknown camera");
        assert!(error.to_string().contains("cam9"));
    }
}
