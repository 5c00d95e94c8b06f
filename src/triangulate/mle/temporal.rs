//! Clip-level refinement of the MLE: each joint's trajectory over the request's
//! frames maximizes the per-frame likelihoods (the same image and compiler terms as
//! the per-frame solve) times a Gaussian prior on its frame-to-frame acceleration,
//! `x(t−1) − 2 x(t) + x(t+1) ~ N(0, sd² I)`. A joint seen in only some frames is
//! tied to its neighbours through the prior; frames where the per-frame solve had no
//! estimate stay `None` (no made-up points). Damped Newton on the banded system
//! (dense: 3 × frames unknowns), the covariance from the full inverse, so smoothing
//! shows in the reported uncertainty.

use nalgebra::{DMatrix, DVector, Matrix3, Vector3};

use super::prior::{clip_prior, ClipPrior};
use super::{
    discounted_views, estimate_of, joint_terms, CompilerBranch, JointLikelihood, MleEstimate,
    ViewKeypoints,
};
use crate::camera::Camera;
use crate::density::ResidualModel;

/// How strong the prior on accelerations is.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum AccelerationPrior {
    /// Standard deviation of a joint's acceleration per axis, rig units per frame².
    Fixed(f64),
    /// Estimated from the clip per joint (`prior::clip_prior`): the evidence of the
    /// per-frame estimates.
    FromClip,
}

/// Settings of the temporal refinement.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TemporalParams {
    pub prior: AccelerationPrior,
    pub max_iterations: usize,
    /// Stop when the largest step of any frame falls below this (rig units).
    pub tolerance: f64,
}

/// Fewest frames a trajectory needs for an acceleration.
const MIN_FRAMES: usize = 3;
/// Halvings of a Newton step before the iteration gives up.
const MAX_BACKTRACKS: usize = 20;

/// One joint's terms in every frame of the span it is refined over.
struct Trajectory<'a> {
    frames: Vec<Option<JointLikelihood<'a>>>,
    inverse_variance: f64,
}

impl Trajectory<'_> {
    fn unknowns(&self) -> usize {
        3 * self.frames.len()
    }

    fn point(x: &DVector<f64>, t: usize) -> Vector3<f64> {
        Vector3::new(x[3 * t], x[3 * t + 1], x[3 * t + 2])
    }

    /// The prior's `½ Σ |a(t)|² / sd²` and, in `gradient` / `hessian`, its terms.
    fn prior(
        &self,
        x: &DVector<f64>,
        gradient: Option<(&mut DVector<f64>, &mut DMatrix<f64>)>,
    ) -> f64 {
        let n = self.frames.len();
        let w = self.inverse_variance;
        let mut value = 0.0;
        let mut sink = gradient;
        for t in 1..n - 1 {
            let a = Self::point(x, t - 1) - 2.0 * Self::point(x, t) + Self::point(x, t + 1);
            value += 0.5 * w * a.norm_squared();
            if let Some((g, h)) = sink.as_mut() {
                let taps = [(t - 1, 1.0), (t, -2.0), (t + 1, 1.0)];
                for &(i, ci) in &taps {
                    for axis in 0..3 {
                        g[3 * i + axis] += w * ci * a[axis];
                    }
                    for &(k, ck) in &taps {
                        for axis in 0..3 {
                            h[(3 * i + axis, 3 * k + axis)] += w * ci * ck;
                        }
                    }
                }
            }
        }
        value
    }

    /// The objective alone; `+inf` outside the likelihood's domain.
    fn value(&self, x: &DVector<f64>) -> f64 {
        let mut total = self.prior(x, None);
        for (t, frame) in self.frames.iter().enumerate() {
            if let Some(likelihood) = frame {
                total += likelihood.value(&Self::point(x, t));
            }
        }
        total
    }

    /// Value, gradient, solver curvature and information of the whole trajectory.
    fn evaluate(
        &self,
        x: &DVector<f64>,
    ) -> Option<(f64, DVector<f64>, DMatrix<f64>, DMatrix<f64>)> {
        let m = self.unknowns();
        let mut gradient = DVector::zeros(m);
        let mut curvature = DMatrix::zeros(m, m);
        let mut value = self.prior(x, Some((&mut gradient, &mut curvature)));
        let mut information = curvature.clone();
        for (t, frame) in self.frames.iter().enumerate() {
            let Some(likelihood) = frame else { continue };
            let e = likelihood.evaluate(&Self::point(x, t))?;
            value += e.value;
            for r in 0..3 {
                gradient[3 * t + r] += e.gradient[r];
                for c in 0..3 {
                    curvature[(3 * t + r, 3 * t + c)] += e.curvature[(r, c)];
                    information[(3 * t + r, 3 * t + c)] += e.information[(r, c)];
                }
            }
        }
        Some((value, gradient, curvature, information))
    }
}

/// The acceleration sd each joint is refined with (`None`: left per frame), and the
/// clip's estimate when the prior comes from the clip.
fn joint_priors(
    estimates: &[Vec<Option<MleEstimate>>],
    prior: AccelerationPrior,
) -> (Vec<Option<f64>>, Option<ClipPrior>) {
    let joints = estimates.first().map_or(0, Vec::len);
    match prior {
        AccelerationPrior::Fixed(sd) if sd.is_finite() && sd > 0.0 => {
            (vec![Some(sd); joints], None)
        }
        AccelerationPrior::Fixed(_) => (vec![None; joints], None),
        AccelerationPrior::FromClip => match clip_prior(estimates) {
            Some(fit) => (fit.acceleration_sd.clone(), Some(fit)),
            None => (vec![None; joints], None),
        },
    }
}

/// Refines every joint's trajectory over the clip in place (frames × joints of
/// `estimates`, as `mle_clip` returns them); with a prior from the clip, returns
/// what the clip said.
pub fn refine_trajectories(
    cameras: &[Camera],
    frames: &[Vec<ViewKeypoints>],
    model: &ResidualModel,
    compiler: Option<&CompilerBranch<'_>>,
    estimates: &mut [Vec<Option<MleEstimate>>],
    params: &TemporalParams,
) -> Option<ClipPrior> {
    use rayon::prelude::*;
    if frames.len() < MIN_FRAMES {
        return None;
    }
    let (sds, fit) = joint_priors(estimates, params.prior);
    let refined: Vec<Vec<(usize, MleEstimate, usize)>> = sds
        .par_iter()
        .enumerate()
        .map(|(joint, sd)| {
            let Some(sd) = *sd else { return Vec::new() };
            let column: Vec<Option<&MleEstimate>> =
                estimates.iter().map(|f| f[joint].as_ref()).collect();
            let fixed = TemporalParams {
                prior: AccelerationPrior::Fixed(sd),
                ..*params
            };
            refine_joint(cameras, frames, model, compiler, &column, joint, &fixed)
        })
        .collect();
    // The clip's scatter exceeds the solver's covariances by the noise scale: the
    // refined covariances grow with it (never shrink: a smooth clip does not make a
    // frame's own evidence stronger than its likelihood says).
    let inflation = fit.as_ref().map_or(1.0, |f| f.noise_scale.max(1.0));
    for (joint, frames) in refined.into_iter().enumerate() {
        for (t, mut estimate, views) in frames {
            estimate.covariance = estimate.covariance.map(|c| c * inflation);
            // A trajectory point that leaves fewer than two views undiscounted is not
            // credible (`mle_clip`): the frame keeps its per-frame answer.
            if super::enough_views(&estimate, views) {
                estimates[t][joint] = Some(estimate);
            }
        }
    }
    fit
}

/// One joint with a fixed prior: the span from its first to its last per-frame estimate.
fn refine_joint(
    cameras: &[Camera],
    frames: &[Vec<ViewKeypoints>],
    model: &ResidualModel,
    compiler: Option<&CompilerBranch<'_>>,
    column: &[Option<&MleEstimate>],
    joint: usize,
    params: &TemporalParams,
) -> Vec<(usize, MleEstimate, usize)> {
    let AccelerationPrior::Fixed(acceleration_sd) = params.prior else {
        return Vec::new();
    };
    let (Some(first), Some(last)) = (
        column.iter().position(Option::is_some),
        column.iter().rposition(Option::is_some),
    ) else {
        return Vec::new();
    };
    if last + 1 - first < MIN_FRAMES {
        return Vec::new();
    }
    let span: Vec<usize> = (first..=last).collect();
    let terms: Vec<Vec<super::MleObservation>> = span
        .iter()
        .map(|&t| {
            if column[t].is_none() {
                return Vec::new();
            }
            let branch = compiler.and_then(|c| c.frame(t));
            joint_terms(cameras, &frames[t], branch, joint, model).0
        })
        .collect();
    let trajectory = Trajectory {
        frames: terms
            .iter()
            .map(|observations| {
                (!observations.is_empty()).then_some(JointLikelihood {
                    cameras,
                    observations,
                })
            })
            .collect(),
        inverse_variance: acceleration_sd.powi(-2),
    };
    let mut x = initial_trajectory(&span, column);
    let mut iterations = 0;
    let mut converged = false;
    for _ in 0..params.max_iterations {
        iterations += 1;
        let Some((value, gradient, curvature, _)) = trajectory.evaluate(&x) else {
            break;
        };
        let Some(step) = curvature.cholesky().map(|c| c.solve(&(-&gradient))) else {
            break;
        };
        let mut scale = 1.0;
        let mut accepted = None;
        for _ in 0..MAX_BACKTRACKS {
            let candidate = &x + &step * scale;
            if trajectory.value(&candidate) <= value {
                accepted = Some(candidate);
                break;
            }
            scale *= 0.5;
        }
        let Some(next) = accepted else { break };
        let moved = (0..span.len())
            .map(|t| (Trajectory::point(&next, t) - Trajectory::point(&x, t)).norm())
            .fold(0.0, f64::max);
        x = next;
        if moved < params.tolerance {
            converged = true;
            break;
        }
    }
    let Some((value, _, _, information)) = trajectory.evaluate(&x) else {
        return Vec::new();
    };
    let covariance = information.cholesky().map(|c| c.inverse());
    span.iter()
        .enumerate()
        .filter(|(_, &t)| column[t].is_some())
        .map(|(i, &t)| {
            let point = Trajectory::point(&x, i);
            let observations = &terms[i];
            let problem = JointLikelihood {
                cameras,
                observations,
            };
            let block = covariance
                .as_ref()
                .map(|c| Matrix3::from_fn(|r, k| c[(3 * i + r, 3 * i + k)]));
            let estimate = MleEstimate {
                estimate: estimate_of(cameras, observations, point),
                covariance: block.filter(|b| b.iter().all(|v| v.is_finite())),
                views_discounted: discounted_views(&problem, &point),
                iterations: iterations as u64,
                converged,
                negative_log_likelihood: value,
            };
            (t, estimate, super::distinct_views(observations))
        })
        .collect()
}

/// Per-frame estimates where there are some, linear interpolation between them.
fn initial_trajectory(span: &[usize], column: &[Option<&MleEstimate>]) -> DVector<f64> {
    let known: Vec<(usize, Vector3<f64>)> = span
        .iter()
        .enumerate()
        .filter_map(|(i, &t)| column[t].map(|e| (i, e.estimate.point_in_world)))
        .collect();
    let mut x = DVector::zeros(3 * span.len());
    for i in 0..span.len() {
        let after = known
            .iter()
            .position(|(k, _)| *k >= i)
            .unwrap_or(known.len() - 1);
        let (k1, p1) = known[after];
        let (k0, p0) = if k1 > i && after > 0 {
            known[after - 1]
        } else {
            (k1, p1)
        };
        let p = if k1 == k0 {
            p1
        } else {
            p0 + (p1 - p0) * ((i - k0) as f64 / (k1 - k0) as f64)
        };
        x.fixed_rows_mut::<3>(3 * i).copy_from(&p);
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::density::DEFAULT_STUDENT_DOF;
    use crate::triangulate::mle::{mle_clip, MleParams};
    use crate::triangulate::tests::test_rig;

    const MODEL: ResidualModel = ResidualModel::StudentT {
        dof: DEFAULT_STUDENT_DOF,
    };

    fn params() -> TemporalParams {
        TemporalParams {
            prior: AccelerationPrior::Fixed(0.01),
            max_iterations: 30,
            tolerance: 1e-9,
        }
    }

    /// One joint moving at constant velocity, seen exactly by every camera.
    fn clip(cameras: &[Camera], frames: usize) -> (Vec<Vector3<f64>>, Vec<Vec<ViewKeypoints>>) {
        let truth: Vec<Vector3<f64>> = (0..frames)
            .map(|t| Vector3::new(0.1, -0.2, 0.3) + Vector3::new(0.02, 0.01, -0.015) * t as f64)
            .collect();
        let observed = truth
            .iter()
            .map(|p| {
                cameras
                    .iter()
                    .map(|c| {
                        let pixel = c.project(p).unwrap();
                        ViewKeypoints {
                            keypoints: vec![Some([pixel.x, pixel.y])],
                            sigma: vec![[1.0, 1.0]],
                        }
                    })
                    .collect()
            })
            .collect();
        (truth, observed)
    }

    fn solve(cameras: &[Camera], frames: &[Vec<ViewKeypoints>]) -> Vec<Vec<Option<MleEstimate>>> {
        mle_clip(cameras, frames, &MODEL, None, 2, &MleParams::default())
    }

    #[test]
    fn a_constant_velocity_track_is_kept_exactly() {
        let cameras = test_rig(4);
        let (truth, frames) = clip(&cameras, 6);
        let mut estimates = solve(&cameras, &frames);
        refine_trajectories(&cameras, &frames, &MODEL, None, &mut estimates, &params());
        for (t, p) in truth.iter().enumerate() {
            let e = estimates[t][0].as_ref().unwrap();
            assert!((e.estimate.point_in_world - p).norm() < 1e-7, "frame {t}");
            assert!(e.covariance.is_some());
        }
    }

    #[test]
    fn noise_in_one_frame_is_pulled_to_the_track_and_a_frame_without_evidence_stays_empty() {
        let cameras = test_rig(3);
        let (truth, mut frames) = clip(&cameras, 7);
        for view in &mut frames[2] {
            view.keypoints[0] = None;
        }
        for (v, view) in frames[4].iter_mut().enumerate() {
            let p = view.keypoints[0].as_mut().unwrap();
            p[0] += [4.0, -3.0, 5.0][v];
            p[1] += [-2.0, 3.0, 1.0][v];
        }
        let mut estimates = solve(&cameras, &frames);
        assert!(estimates[2][0].is_none());
        let before = (estimates[4][0].as_ref().unwrap().estimate.point_in_world - truth[4]).norm();
        let sd_before = estimates[4][0]
            .as_ref()
            .unwrap()
            .covariance
            .unwrap()
            .trace();
        refine_trajectories(&cameras, &frames, &MODEL, None, &mut estimates, &params());
        assert!(estimates[2][0].is_none(), "no evidence, no point");
        let refined = estimates[4][0].as_ref().unwrap();
        let after = (refined.estimate.point_in_world - truth[4]).norm();
        assert!(after < 0.35 * before, "error {before} -> {after}");
        assert!(
            refined.covariance.unwrap().trace() < sd_before,
            "the prior adds information"
        );
    }
}
