//! Maximum-likelihood triangulation of one joint (UPose3D Eq. 1): minimize
//! `Σ −log P(π_i(U))` over the 3D point `U`, summing views and branches — the image
//! branch at the full distorted projection, the compiler branch at the undistorted
//! projection. Initialized by the weighted DLT, refined by a damped Newton method on
//! the analytic Gauss-Newton curvature (default) or argmin's L-BFGS; reports `U`, its
//! covariance (inverse curvature at the optimum), reprojection errors, and which
//! views the solution discounted.

use argmin::core::{
    CostFunction, Error as ArgminError, Executor, Gradient, IterState, Problem, Solver, State,
    TerminationReason, TerminationStatus, KV,
};
use argmin::solver::linesearch::MoreThuenteLineSearch;
use argmin::solver::quasinewton::LBFGS;
use nalgebra::{Matrix2x3, Matrix3, Vector2, Vector3};

use super::{JointEstimate, TriangulateError};

mod prior;
mod temporal;
use crate::camera::Camera;
use crate::density::{KeypointDensity, ResidualModel};
pub use prior::{clip_prior, ClipPrior};
pub use temporal::{refine_trajectories, AccelerationPrior, TemporalParams};

/// Default step tolerance, in millimetres (scaled to the rig's units).
pub const DEFAULT_TOLERANCE_MM: f64 = 1e-3;
/// Default iteration cap.
pub const DEFAULT_MAX_ITERATIONS: u64 = 50;
/// L-BFGS history length.
const LBFGS_MEMORY: usize = 5;
/// A view is discounted when its normalized residual exceeds this many scale units
/// on either axis: far in the tail, where its curvature weight has decayed.
pub const DISCOUNT_RESIDUAL: f64 = 4.0;
/// Levenberg-Marquardt damping of the Newton variant, relative to the curvature's diagonal.
const NEWTON_DAMPING: f64 = 1e-6;
/// Backtracking halvings per Newton step.
const NEWTON_BACKTRACKS: usize = 20;
/// An answer needs at least this many views that the solution does not discount:
/// with one view left, the other views' evidence has been thrown away and the depth
/// along its ray is unconstrained, however small the covariance comes out.
pub const MIN_CREDIBLE_VIEWS: usize = 2;
/// A solution further than this from both starts (the DLT and the RANSAC point of the
/// image keypoints), in millimetres (scaled to the rig's units) ...
pub const FAR_JUMP_MM: f64 = 1000.0;
/// ... and further than this many of its own largest standard deviations (or with
/// no covariance), is not credible: it is answered null, never as a confident point.
pub const FAR_JUMP_SIGMAS: f64 = 10.0;

/// Which projection a density is evaluated at.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Branch {
    /// The 2D estimator's keypoint, in raw (distorted) pixels.
    Image,
    /// The compiler's keypoint, in undistorted pixels.
    Compiler,
}

/// One likelihood term: a keypoint density of one view and branch.
#[derive(Clone)]
pub struct MleObservation {
    pub view: usize,
    pub branch: Branch,
    pub density: KeypointDensity,
}

/// The refinement after the DLT start. Newton is the default: on the analytic
/// curvature it needs fewer evaluations than L-BFGS's line searches (0.44 vs 4.6 ms
/// for 17 joints × 4 views × 2 branches, `benches/mle.rs`) at the same optimum.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Solver3d {
    /// argmin's L-BFGS with a Moré-Thuente line search, whitened by the curvature at
    /// the start.
    Lbfgs,
    /// Damped Newton / IRLS on the Gauss-Newton curvature, with backtracking.
    #[default]
    Newton,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MleParams {
    /// Stop when the step `|ΔU|` falls below this (rig units).
    pub tolerance: f64,
    pub max_iterations: u64,
    pub solver: Solver3d,
    /// [`FAR_JUMP_MM`] in the rig's units.
    pub far_jump: f64,
}

impl MleParams {
    /// The defaults with the tolerance converted from millimetres to `units`
    /// (`mm`, `cm`, `m`; anything else is taken as millimetres).
    pub fn for_units(units: &str) -> Self {
        let per_mm = match units {
            "m" => 1e-3,
            "cm" => 1e-1,
            _ => 1.0,
        };
        Self {
            tolerance: DEFAULT_TOLERANCE_MM * per_mm,
            far_jump: FAR_JUMP_MM * per_mm,
            ..Self::default()
        }
    }
}

impl Default for MleParams {
    fn default() -> Self {
        Self {
            tolerance: DEFAULT_TOLERANCE_MM,
            max_iterations: DEFAULT_MAX_ITERATIONS,
            solver: Solver3d::Newton,
            far_jump: FAR_JUMP_MM,
        }
    }
}

/// The maximum-likelihood estimate of one joint.
#[derive(Debug, Clone)]
pub struct MleEstimate {
    pub estimate: JointEstimate,
    /// Inverse of the curvature at the optimum; `None` when that is not positive definite.
    pub covariance: Option<Matrix3<f64>>,
    /// Views whose every term lies beyond [`DISCOUNT_RESIDUAL`] at the optimum.
    pub views_discounted: Vec<usize>,
    pub iterations: u64,
    pub converged: bool,
    /// The objective (negative log-likelihood) at the returned point.
    pub negative_log_likelihood: f64,
}

/// Objective value, gradient, solver curvature and information at a point.
struct Evaluation {
    value: f64,
    gradient: Vector3<f64>,
    curvature: Matrix3<f64>,
    information: Matrix3<f64>,
}

/// The negative log-likelihood of one joint over its observations.
pub struct JointLikelihood<'a> {
    pub cameras: &'a [Camera],
    pub observations: &'a [MleObservation],
}

impl JointLikelihood<'_> {
    fn project(
        &self,
        observation: &MleObservation,
        point: &Vector3<f64>,
    ) -> Option<(Vector2<f64>, Matrix2x3<f64>)> {
        let camera = self.cameras.get(observation.view)?;
        match observation.branch {
            Branch::Image => camera.project_with_jacobian(point).ok(),
            Branch::Compiler => camera.project_undistorted_with_jacobian(point).ok(),
        }
    }

    /// `None` when the point does not project into some view (behind it): such a point
    /// is outside the domain of the likelihood.
    fn evaluate(&self, point: &Vector3<f64>) -> Option<Evaluation> {
        let mut total = Evaluation {
            value: 0.0,
            gradient: Vector3::zeros(),
            curvature: Matrix3::zeros(),
            information: Matrix3::zeros(),
        };
        for observation in self.observations {
            let (pixel, jacobian) = self.project(observation, point)?;
            let term = observation.density.evaluate(&pixel);
            total.value += term.value;
            total.gradient += jacobian.transpose() * term.gradient;
            total.curvature += jacobian.transpose() * term.curvature * jacobian;
            total.information += jacobian.transpose() * term.information * jacobian;
        }
        Some(total)
    }

    /// The objective alone (line searches): `+inf` outside the domain.
    fn value(&self, point: &Vector3<f64>) -> f64 {
        let mut total = 0.0;
        for observation in self.observations {
            let Some(camera) = self.cameras.get(observation.view) else {
                return f64::INFINITY;
            };
            let pixel = match observation.branch {
                Branch::Image => camera.project(point),
                Branch::Compiler => camera.project_undistorted(point),
            };
            match pixel {
                Ok(pixel) => total += observation.density.evaluate(&pixel).value,
                Err(_) => return f64::INFINITY,
            }
        }
        total
    }
}

/// The likelihood in whitened coordinates `δ`, `U = origin + map · δ` with
/// `map = L⁻ᵀ` for the Cholesky factor `L` of the curvature at the start: there the
/// problem is unit-free and well conditioned (identity curvature), so L-BFGS's first
/// step has the right length whether the rig is in metres or millimetres.
struct Whitened<'a> {
    likelihood: &'a JointLikelihood<'a>,
    origin: Vector3<f64>,
    map: Matrix3<f64>,
}

impl Whitened<'_> {
    fn point(&self, delta: &Vector3<f64>) -> Vector3<f64> {
        self.origin + self.map * delta
    }
}

impl CostFunction for Whitened<'_> {
    type Param = Vector3<f64>;
    type Output = f64;

    fn cost(&self, delta: &Self::Param) -> Result<Self::Output, ArgminError> {
        Ok(self.likelihood.value(&self.point(delta)))
    }
}

impl Gradient for Whitened<'_> {
    type Param = Vector3<f64>;
    type Gradient = Vector3<f64>;

    fn gradient(&self, delta: &Self::Param) -> Result<Self::Gradient, ArgminError> {
        // Outside the domain the cost is +inf; a zero gradient keeps the line search
        // from stepping further out.
        let gradient = self
            .likelihood
            .evaluate(&self.point(delta))
            .map_or_else(Vector3::zeros, |e| e.gradient);
        Ok(self.map.transpose() * gradient)
    }
}

/// Stops a solver when the step in world units, `|map · Δδ|`, falls below a tolerance.
struct StepTolerance<S> {
    inner: S,
    tolerance: f64,
    map: Matrix3<f64>,
}

type LikelihoodState = IterState<Vector3<f64>, Vector3<f64>, (), (), (), f64>;

impl<O, S> Solver<O, LikelihoodState> for StepTolerance<S>
where
    S: Solver<O, LikelihoodState>,
{
    fn name(&self) -> &str {
        self.inner.name()
    }

    fn init(
        &mut self,
        problem: &mut Problem<O>,
        state: LikelihoodState,
    ) -> Result<(LikelihoodState, Option<KV>), ArgminError> {
        self.inner.init(problem, state)
    }

    fn next_iter(
        &mut self,
        problem: &mut Problem<O>,
        state: LikelihoodState,
    ) -> Result<(LikelihoodState, Option<KV>), ArgminError> {
        self.inner.next_iter(problem, state)
    }

    fn terminate(&mut self, state: &LikelihoodState) -> TerminationStatus {
        if let (Some(now), Some(before)) = (state.get_param(), state.get_prev_param()) {
            if (self.map * (now - before)).norm() < self.tolerance {
                return TerminationStatus::Terminated(TerminationReason::SolverConverged);
            }
        }
        self.inner.terminate(state)
    }
}

/// `L⁻ᵀ` for the curvature `L Lᵀ` (damped so it always factors).
fn whitening_map(curvature: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    let scale = curvature.diagonal().amax().max(f64::MIN_POSITIVE);
    let damped = curvature + Matrix3::identity() * (scale * NEWTON_DAMPING);
    let l = damped.cholesky()?.l();
    l.transpose().try_inverse()
}

fn solve_lbfgs(
    problem: &JointLikelihood<'_>,
    init: Vector3<f64>,
    start: &Evaluation,
    params: &MleParams,
) -> Option<(Vector3<f64>, u64, bool)> {
    let map = whitening_map(&start.curvature)?;
    let whitened = Whitened {
        likelihood: problem,
        origin: init,
        map,
    };
    let linesearch = MoreThuenteLineSearch::new();
    let lbfgs = LBFGS::new(linesearch, LBFGS_MEMORY)
        .with_tolerance_grad(f64::EPSILON)
        .ok()?;
    let solver = StepTolerance {
        inner: lbfgs,
        tolerance: params.tolerance,
        map,
    };
    let result = Executor::new(whitened, solver)
        .configure(|state| {
            state
                .param(Vector3::zeros())
                .max_iters(params.max_iterations)
        })
        .run()
        .ok()?;
    let state = result.state();
    let converged = matches!(
        state.get_termination_reason(),
        Some(TerminationReason::SolverConverged)
    );
    let best = state
        .get_best_param()
        .copied()
        .or_else(|| state.get_param().copied())?;
    Some((init + map * best, state.get_iter(), converged))
}

fn solve_newton(
    problem: &JointLikelihood<'_>,
    init: Vector3<f64>,
    params: &MleParams,
) -> Option<(Vector3<f64>, u64, bool)> {
    let mut point = init;
    let mut current = problem.evaluate(&point)?;
    for iteration in 1..=params.max_iterations {
        let damping = Matrix3::from_diagonal(&current.curvature.diagonal()) * NEWTON_DAMPING;
        let step = (current.curvature + damping)
            .cholesky()?
            .solve(&(-current.gradient));
        let mut scale = 1.0;
        let mut accepted = None;
        for attempt in 0..NEWTON_BACKTRACKS {
            let candidate = point + step * scale;
            // The full step is nearly always taken: evaluate it completely at once;
            // shortened steps are first checked on the objective alone.
            if attempt == 0 {
                if let Some(evaluation) = problem
                    .evaluate(&candidate)
                    .filter(|e| e.value <= current.value)
                {
                    accepted = Some((candidate, evaluation));
                    break;
                }
            } else if problem.value(&candidate) <= current.value {
                accepted = problem
                    .evaluate(&candidate)
                    .map(|evaluation| (candidate, evaluation));
                break;
            }
            scale *= 0.5;
        }
        let Some((next, evaluation)) = accepted else {
            return Some((point, iteration, true));
        };
        let moved = (next - point).norm();
        point = next;
        current = evaluation;
        if moved < params.tolerance {
            return Some((point, iteration, true));
        }
    }
    Some((point, params.max_iterations, false))
}

/// Refines `init` (the weighted DLT) to the maximum-likelihood point.
pub fn solve_joint(
    cameras: &[Camera],
    observations: &[MleObservation],
    init: Vector3<f64>,
    params: &MleParams,
) -> Result<MleEstimate, TriangulateError> {
    let problem = JointLikelihood {
        cameras,
        observations,
    };
    let start = problem
        .evaluate(&init)
        .ok_or(TriangulateError::BehindCamera {
            view: observations.first().map_or(0, |o| o.view),
        })?;
    let solved = match params.solver {
        Solver3d::Lbfgs => solve_lbfgs(&problem, init, &start, params),
        Solver3d::Newton => solve_newton(&problem, init, params),
    };
    let (mut point, iterations, converged) = solved.unwrap_or((init, 0, false));
    let mut at_optimum = problem.evaluate(&point);
    if at_optimum.as_ref().is_none_or(|e| e.value > start.value) {
        point = init;
        at_optimum = Some(start);
    }
    let negative_log_likelihood = at_optimum.as_ref().map_or(f64::INFINITY, |e| e.value);
    let covariance = at_optimum.and_then(|e| covariance_of(&e.information));
    Ok(MleEstimate {
        negative_log_likelihood,
        estimate: estimate_of(cameras, observations, point),
        covariance,
        views_discounted: discounted_views(&problem, &point),
        iterations,
        converged,
    })
}

/// The inverse curvature, when it is symmetric positive definite.
fn covariance_of(curvature: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    let symmetric = 0.5 * (curvature + curvature.transpose());
    let inverse = symmetric.cholesky()?.inverse();
    inverse.iter().all(|v| v.is_finite()).then_some(inverse)
}

/// Views all of whose terms lie beyond [`DISCOUNT_RESIDUAL`].
fn discounted_views(problem: &JointLikelihood<'_>, point: &Vector3<f64>) -> Vec<usize> {
    let mut views: Vec<usize> = problem.observations.iter().map(|o| o.view).collect();
    views.sort_unstable();
    views.dedup();
    views
        .into_iter()
        .filter(|&view| {
            problem
                .observations
                .iter()
                .filter(|o| o.view == view)
                .all(|o| {
                    problem.project(o, point).is_none_or(|(pixel, _)| {
                        o.density.residual(&pixel).amax() > DISCOUNT_RESIDUAL
                    })
                })
        })
        .collect()
}

/// Reprojection errors (raw pixels, image branch) and the views the estimate rests on.
fn estimate_of(
    cameras: &[Camera],
    observations: &[MleObservation],
    point: Vector3<f64>,
) -> JointEstimate {
    let mut reprojection_error_px = vec![None; cameras.len()];
    for o in observations.iter().filter(|o| o.branch == Branch::Image) {
        if let (Some(slot), Some(camera)) =
            (reprojection_error_px.get_mut(o.view), cameras.get(o.view))
        {
            *slot = camera
                .project(&point)
                .ok()
                .map(|p| (p - o.density.mu).norm());
        }
    }
    let mut views_used: Vec<usize> = observations.iter().map(|o| o.view).collect();
    views_used.sort_unstable();
    views_used.dedup();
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
        point_in_world: point,
        reprojection_error_px,
        views_used,
        mean_reprojection_error_px,
    }
}

/// Sigma (pixels) given to a keypoint that has only a detection score: `SCORE_SIGMA_PX
/// / score`, the score floored at [`MIN_SCORE_FOR_SIGMA`] (so at most 60 px).
pub const SCORE_SIGMA_PX: f64 = 3.0;
/// Floor of the score in the score → sigma mapping.
pub const MIN_SCORE_FOR_SIGMA: f64 = 0.05;
/// Sigma (pixels) of a keypoint that has neither sigma nor score.
pub const DEFAULT_SIGMA_PX: f64 = 5.0;

/// The documented score → sigma mapping.
pub fn sigma_from_score(score: f64) -> f64 {
    SCORE_SIGMA_PX / score.max(MIN_SCORE_FOR_SIGMA)
}

/// One view of one frame for the image-branch MLE: keypoints (raw pixels) and their
/// per-axis sigma (pixels), per joint.
#[derive(Clone, Debug, Default)]
pub struct ViewKeypoints {
    pub keypoints: Vec<Option<[f64; 2]>>,
    pub sigma: Vec<[f64; 2]>,
}

/// The compiler's refined keypoint of one view and joint: `(mu, sigma)` in
/// undistorted pixels.
pub type CompilerKeypoint = Option<([f64; 2], [f64; 2])>;

/// The compiler branch of a clip: `[frame][view][joint]` keypoints and their density.
pub struct CompilerBranch<'a> {
    pub keypoints: &'a [Vec<Vec<CompilerKeypoint>>],
    pub model: &'a ResidualModel,
    /// The fusion temperature: every compiler sigma is multiplied by this before its
    /// density enters the likelihood. The compiler's keypoints are made from the same
    /// image keypoints the image branch uses, so the two branches are not independent
    /// evidence; a scale above 1 keeps their sum from being overconfident (fitted per
    /// model, `<model>.fusion.json`).
    pub sigma_scale: f64,
}

/// One frame of the compiler branch as `joint_terms` takes it: keypoints per view
/// and joint, their density, the fusion sigma scale.
type FrameBranch<'a> = (&'a [Vec<CompilerKeypoint>], &'a ResidualModel, f64);

impl CompilerBranch<'_> {
    /// Frame `t` of the branch.
    fn frame(&self, t: usize) -> Option<FrameBranch<'_>> {
        self.keypoints
            .get(t)
            .map(|k| (k.as_slice(), self.model, self.sigma_scale))
    }
}

/// The likelihood terms and DLT observations of one joint in one frame.
fn joint_terms(
    cameras: &[Camera],
    frame: &[ViewKeypoints],
    compiler: Option<FrameBranch<'_>>,
    joint: usize,
    model: &ResidualModel,
) -> (
    Vec<MleObservation>,
    Vec<super::Observation>,
    Vec<super::Observation>,
) {
    let mut terms = Vec::with_capacity(2 * frame.len());
    let (mut image_init, mut compiler_init) = (Vec::new(), Vec::new());
    for (view, camera) in cameras.iter().enumerate() {
        if let Some(keypoints) = frame.get(view) {
            if let (Some(Some(pixel)), Some(sigma)) =
                (keypoints.keypoints.get(joint), keypoints.sigma.get(joint))
            {
                let pixel = Vector2::from(*pixel);
                let observation = super::weight_from_sigma(*sigma)
                    .filter(|_| camera.contains_pixel(&pixel))
                    .and_then(|w| super::Observation::from_raw_pixel(camera, view, pixel, w).ok());
                let density = KeypointDensity::new(pixel, Vector2::from(*sigma), model.clone());
                if let (Some(observation), Some(density)) = (observation, density) {
                    image_init.push(observation);
                    terms.push(MleObservation {
                        view,
                        branch: Branch::Image,
                        density,
                    });
                }
            }
        }
        let Some((refined, compiler_model, sigma_scale)) = compiler else {
            continue;
        };
        let Some(Some((mu, sigma))) = refined.get(view).and_then(|v| v.get(joint)) else {
            continue;
        };
        let (mu, sigma) = (Vector2::from(*mu), Vector2::from(*sigma));
        let Some(density) = KeypointDensity::new(mu, sigma * sigma_scale, compiler_model.clone())
        else {
            continue;
        };
        if let (Some(weight), Ok(raw)) = (
            super::weight_from_sigma([sigma.x, sigma.y]),
            camera.raw_from_undistorted_pixel(&mu),
        ) {
            let normalized = camera.intrinsics().normalized_from_pixel(&mu);
            compiler_init.push(super::Observation {
                view,
                raw_pixel: raw,
                normalized,
                weight,
            });
        }
        terms.push(MleObservation {
            view,
            branch: Branch::Compiler,
            density,
        });
    }
    (terms, image_init, compiler_init)
}

fn distinct_views(terms: &[MleObservation]) -> usize {
    let mut views: Vec<usize> = terms.iter().map(|t| t.view).collect();
    views.sort_unstable();
    views.dedup();
    views.len()
}

/// A restart closer than this fraction of the start's distance from the origin to
/// the DLT start would find the same optimum, so it is skipped.
const RESTART_MIN_DISTANCE_FRACTION: f64 = 1e-6;

/// Whether at least [`MIN_CREDIBLE_VIEWS`] of the `views` that gave terms are not
/// discounted by the solution.
pub fn enough_views(estimate: &MleEstimate, views: usize) -> bool {
    views.saturating_sub(estimate.views_discounted.len()) >= MIN_CREDIBLE_VIEWS
}

/// Whether a solution `jump` away from its start is explained by its own
/// uncertainty: within `far_jump`, or within [`FAR_JUMP_SIGMAS`] standard deviations.
fn explained_jump(estimate: &MleEstimate, jump: f64, far_jump: f64) -> bool {
    if jump <= far_jump {
        return true;
    }
    estimate.covariance.as_ref().is_some_and(|c| {
        let sd = c.symmetric_eigen().eigenvalues.max().max(0.0).sqrt();
        jump <= FAR_JUMP_SIGMAS * sd
    })
}

/// The credibility test of an MLE answer (issue 16): enough undiscounted views, and
/// no unexplained jump of metres from the DLT start — or, when there is one, from
/// the RANSAC point of the image keypoints (computed only when the DLT start is far).
fn credible(
    estimate: &MleEstimate,
    views: usize,
    init: &Vector3<f64>,
    robust: impl FnOnce() -> Option<Vector3<f64>>,
    far_jump: f64,
) -> bool {
    if !enough_views(estimate, views) {
        return false;
    }
    let point = estimate.estimate.point_in_world;
    explained_jump(estimate, (point - init).norm(), far_jump)
        || robust().is_some_and(|start| explained_jump(estimate, (point - start).norm(), far_jump))
}

/// The RANSAC point of a joint's image observations (at least three views), the
/// second start of the MLE.
fn robust_start(
    cameras: &[Camera],
    observations: &[super::Observation],
    frame: usize,
    joint: usize,
) -> Option<Vector3<f64>> {
    if observations.len() < 3 {
        return None;
    }
    let defaults = super::RansacParams::default();
    let params = super::RansacParams {
        seed: super::ransac::stream_seed(defaults.seed, frame, joint),
        ..defaults
    };
    super::triangulate_ransac(cameras, observations, &params, &super::DltParams::default())
        .ok()
        .map(|e| e.point_in_world)
}

/// MLE of every joint of every frame, parallel over frames × joints: the image
/// branch (request keypoints with `model`) and, when given, the compiler branch.
/// Starts from the DLT of the image keypoints (weights `1 / sigma`), or of the
/// compiler's keypoints where fewer than two views detected the joint. When that
/// solution discounts a view as an outlier (a gross outlier can pull the DLT start
/// into the wrong basin), it is solved again from the RANSAC point of the image
/// keypoints and the more likely of the two is kept. `None` where a joint has
/// evidence from fewer than `min_views` views, no estimate, or no credible one:
/// fewer than two views left undiscounted, or metres from both starts with a
/// covariance that does not explain it (never a confident far-away point).
pub fn mle_clip(
    cameras: &[Camera],
    frames: &[Vec<ViewKeypoints>],
    model: &ResidualModel,
    compiler: Option<&CompilerBranch<'_>>,
    min_views: usize,
    params: &MleParams,
) -> Vec<Vec<Option<MleEstimate>>> {
    use rayon::prelude::*;
    let joints = frames
        .first()
        .and_then(|f| f.first())
        .map_or(0, |v| v.keypoints.len())
        .max(1);
    let solve = |t: usize, joint: usize| -> Option<MleEstimate> {
        let branch = compiler.and_then(|c| c.frame(t));
        let (terms, image_init, compiler_init) =
            joint_terms(cameras, &frames[t], branch, joint, model);
        if distinct_views(&terms) < min_views.max(super::MIN_VIEWS) {
            return None;
        }
        let dlt = |observations: &[super::Observation]| {
            super::triangulate_dlt(cameras, observations, &super::DltParams::default()).ok()
        };
        let init = dlt(&image_init).or_else(|| dlt(&compiler_init))?;
        let views = distinct_views(&terms);
        let robust = || robust_start(cameras, &image_init, t, joint);
        let first = solve_joint(cameras, &terms, init, params).ok();
        if first
            .as_ref()
            .is_some_and(|e| e.views_discounted.is_empty())
        {
            return first.filter(|e| credible(e, views, &init, robust, params.far_jump));
        }
        let start = robust();
        let restarted = start
            .filter(|start| {
                (start - init).norm() > RESTART_MIN_DISTANCE_FRACTION * start.norm().max(1.0)
            })
            .and_then(|start| solve_joint(cameras, &terms, start, params).ok());
        let chosen = match (first, restarted) {
            (Some(a), Some(b)) => Some(if b.negative_log_likelihood < a.negative_log_likelihood {
                b
            } else {
                a
            }),
            (a, b) => a.or(b),
        };
        chosen.filter(|e| credible(e, views, &init, || start, params.far_jump))
    };
    let flat: Vec<Option<MleEstimate>> = (0..frames.len() * joints)
        .into_par_iter()
        .map(|task| solve(task / joints, task % joints))
        .collect();
    flat.chunks(joints)
        .map(<[Option<MleEstimate>]>::to_vec)
        .take(frames.len())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An estimate at `point` with an isotropic covariance of standard deviation `sd`
    /// (none when `sd` is `None`) and the given discounted views.
    fn estimate(point: Vector3<f64>, sd: Option<f64>, discounted: Vec<usize>) -> MleEstimate {
        MleEstimate {
            estimate: JointEstimate {
                point_in_world: point,
                reprojection_error_px: Vec::new(),
                views_used: vec![0, 1, 2, 3],
                mean_reprojection_error_px: 1.0,
            },
            covariance: sd.map(|sd| Matrix3::identity() * sd * sd),
            views_discounted: discounted,
            iterations: 1,
            converged: true,
            negative_log_likelihood: 0.0,
        }
    }

    #[test]
    fn an_answer_needs_two_views_left_undiscounted() {
        let point = Vector3::new(0.0, 0.0, 3000.0);
        assert!(enough_views(&estimate(point, Some(5.0), vec![0, 1]), 4));
        assert!(!enough_views(&estimate(point, Some(5.0), vec![0, 1, 3]), 4));
        assert!(!enough_views(&estimate(point, Some(5.0), vec![]), 1));
    }

    #[test]
    fn a_far_jump_is_credible_only_when_its_covariance_explains_it() {
        let start = Vector3::zeros();
        let far = Vector3::new(0.0, 0.0, 2.0 * FAR_JUMP_MM);
        let near = Vector3::new(0.0, 0.0, 0.5 * FAR_JUMP_MM);
        let none = || None;
        // Within the jump limit: credible whatever the covariance.
        assert!(credible(
            &estimate(near, Some(1.0), vec![]),
            4,
            &start,
            none,
            FAR_JUMP_MM
        ));
        // Metres away with a few millimetres of uncertainty: not credible.
        assert!(!credible(
            &estimate(far, Some(2.0), vec![]),
            4,
            &start,
            none,
            FAR_JUMP_MM
        ));
        // Metres away without a covariance: not credible either.
        assert!(!credible(
            &estimate(far, None, vec![]),
            4,
            &start,
            none,
            FAR_JUMP_MM
        ));
        // Metres away but within FAR_JUMP_SIGMAS of its own uncertainty: credible.
        let sd = 2.0 * FAR_JUMP_MM / FAR_JUMP_SIGMAS;
        assert!(credible(
            &estimate(far, Some(sd * 1.01), vec![]),
            4,
            &start,
            none,
            FAR_JUMP_MM
        ));
        // Far from the DLT start but near the RANSAC point: credible.
        let robust = || Some(far + Vector3::new(10.0, 0.0, 0.0));
        assert!(credible(
            &estimate(far, Some(2.0), vec![]),
            4,
            &start,
            robust,
            FAR_JUMP_MM
        ));
        // Near the start but on one view: not credible.
        assert!(!credible(
            &estimate(near, Some(1.0), vec![1, 2, 3]),
            4,
            &start,
            none,
            FAR_JUMP_MM
        ));
    }
}
