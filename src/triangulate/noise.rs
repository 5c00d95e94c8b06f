//! The image noise of a clip from its own reprojection residuals
//! (`options.sigma_scale: "auto"`): when a request's sigmas are guesses (from scores,
//! or the 5 px default), how far off their scale is, per joint.
//!
//! A first solve (Gaussian: its points do not depend on the sigmas' scale, and a
//! robust solve at a wrong scale follows a subset of the views, shrinking their
//! residuals) gives each joint's point per frame; its reprojection error in each
//! view, divided by the keypoint's sigma, is a draw of the scaled noise. With `n`
//! views fitting 3 coordinates, `E|r|² = (2n − 3) / (2n) · 2 s²` per view, so each
//! normalized residual is inflated by `√(2n / (2n − 3))`; for a 2D Gaussian of
//! per-axis sd `s`, `E|r|² = 2 s²`, and the median of `|r|` is about `s √(2 ln 2)`.
//! The median gives a first guess that the minority of gross errors cannot move;
//! the mean square of the residuals within 3.5 of its sds, the estimate.

use super::mle::{MleEstimate, ViewKeypoints};

/// Median of `|r|` of a 2D standard normal: `√(2 ln 2)`.
const RAYLEIGH_MEDIAN: f64 = 1.177_410_022_515_474_6;
/// Residual norms beyond this many first-guess sds are gross errors, left out of
/// the mean square (a 2D Gaussian goes that far 0.2 % of the time).
const INLIER_CUTOFF: f64 = 3.5;
/// Fewest residuals a joint needs for a scale of its own; fewer: the clip's.
pub const MIN_JOINT_RESIDUALS: usize = 12;
/// Fewest residuals in the whole clip for any estimate; fewer: scale 1.
pub const MIN_CLIP_RESIDUALS: usize = 8;
/// The estimate is clamped to this range (a factor on the sigmas).
pub const SCALE_RANGE: (f64, f64) = (0.25, 20.0);

/// Per joint, the factor the clip's sigmas should be multiplied by.
pub fn sigma_scales(
    frames: &[Vec<ViewKeypoints>],
    estimates: &[Vec<Option<MleEstimate>>],
) -> Vec<f64> {
    let joints = estimates.first().map_or(0, Vec::len);
    let per_joint: Vec<Vec<f64>> = (0..joints)
        .map(|joint| joint_residuals(frames, estimates, joint))
        .collect();
    let mut pooled: Vec<f64> = per_joint.iter().flatten().copied().collect();
    let clip = (pooled.len() >= MIN_CLIP_RESIDUALS).then(|| scale_of(&mut pooled));
    per_joint
        .into_iter()
        .map(|mut residuals| {
            if residuals.len() >= MIN_JOINT_RESIDUALS {
                scale_of(&mut residuals)
            } else {
                clip.unwrap_or(1.0)
            }
        })
        .collect()
}

/// The joint's normalized, dof-corrected residual norms over every frame and view.
fn joint_residuals(
    frames: &[Vec<ViewKeypoints>],
    estimates: &[Vec<Option<MleEstimate>>],
    joint: usize,
) -> Vec<f64> {
    let mut out = Vec::new();
    for (frame, estimate) in frames.iter().zip(estimates) {
        let Some(estimate) = estimate.get(joint).and_then(Option::as_ref) else {
            continue;
        };
        let errors = &estimate.estimate.reprojection_error_px;
        let n = errors.iter().flatten().count() as f64;
        if n < 2.0 {
            continue;
        }
        let inflation = (2.0 * n / (2.0 * n - 3.0)).sqrt();
        for (view, error) in frame.iter().zip(errors) {
            let (Some(error), Some(sigma)) = (error, view.sigma.get(joint)) else {
                continue;
            };
            let sigma = 0.5 * (sigma[0] + sigma[1]);
            if error.is_finite() && sigma > 0.0 {
                out.push(error / sigma * inflation);
            }
        }
    }
    out
}

/// The per-axis sd of normalized residual norms, clamped to [`SCALE_RANGE`]: the
/// RMS of the residuals within [`INLIER_CUTOFF`] of a median-based first guess.
/// (The median alone reads low: a view's residual is not isotropic once the point
/// is fitted, and the median of a norm depends on that shape; the mean square does
/// not.)
fn scale_of(residuals: &mut [f64]) -> f64 {
    residuals.sort_by(f64::total_cmp);
    let n = residuals.len();
    let median = if n % 2 == 1 {
        residuals[n / 2]
    } else {
        0.5 * (residuals[n / 2 - 1] + residuals[n / 2])
    };
    let guess = median / RAYLEIGH_MEDIAN;
    let inliers: Vec<f64> = residuals
        .iter()
        .copied()
        .filter(|r| *r <= INLIER_CUTOFF * guess)
        .collect();
    let scale = if inliers.is_empty() {
        guess
    } else {
        (inliers.iter().map(|r| r * r).sum::<f64>() / (2.0 * inliers.len() as f64)).sqrt()
    };
    scale.clamp(SCALE_RANGE.0, SCALE_RANGE.1)
}

/// The clip's sigmas times each joint's scale.
pub fn scale_sigmas(frames: &mut [Vec<ViewKeypoints>], scales: &[f64]) {
    for view in frames.iter_mut().flatten() {
        for (sigma, scale) in view.sigma.iter_mut().zip(scales) {
            sigma[0] *= scale;
            sigma[1] *= scale;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::density::{ResidualModel, DEFAULT_STUDENT_DOF};
    use crate::triangulate::mle::{mle_clip, MleParams};
    use crate::triangulate::tests::{test_rig, Normals};
    use nalgebra::Vector3;

    /// `frames` frames of two joints seen by `views` cameras with per-axis pixel
    /// noise `noise_px[joint]`, every sigma claimed as `claimed_px`; a fraction
    /// `gross` of the keypoints 60 px off.
    #[allow(clippy::type_complexity)]
    fn clip(
        views: usize,
        frames: usize,
        noise_px: [f64; 2],
        claimed_px: f64,
        gross: f64,
    ) -> (Vec<Vec<ViewKeypoints>>, Vec<Vec<Option<MleEstimate>>>) {
        let cameras = test_rig(views);
        let mut rng = Normals(11);
        let points = [Vector3::new(0.1, -0.1, 0.3), Vector3::new(-0.2, 0.2, 0.1)];
        let observed: Vec<Vec<ViewKeypoints>> = (0..frames)
            .map(|_| {
                cameras
                    .iter()
                    .map(|c| ViewKeypoints {
                        keypoints: points
                            .iter()
                            .zip(noise_px)
                            .map(|(p, noise)| {
                                let px = c.project(p).unwrap();
                                let off = if rng.uniform() < gross { 60.0 } else { 0.0 };
                                Some([px.x + noise * rng.next() + off, px.y + noise * rng.next()])
                            })
                            .collect(),
                        sigma: vec![[claimed_px; 2]; 2],
                    })
                    .collect()
            })
            .collect();
        let model = ResidualModel::StudentT {
            dof: DEFAULT_STUDENT_DOF,
        };
        let estimates = mle_clip(&cameras, &observed, &model, None, 2, &MleParams::default());
        (observed, estimates)
    }

    /// The pipeline's estimate: residuals of a Gaussian solve.
    fn gaussian_scales(frames: &[Vec<ViewKeypoints>], views: usize) -> Vec<f64> {
        let cameras = test_rig(views);
        let params = MleParams::default();
        let gaussian = mle_clip(&cameras, frames, &ResidualModel::Gaussian, None, 2, &params);
        sigma_scales(frames, &gaussian)
    }

    #[test]
    fn the_scale_of_the_real_noise_is_recovered_per_joint() {
        let (frames, _) = clip(4, 60, [2.0, 8.0], 4.0, 0.0);
        let scales = gaussian_scales(&frames, 4);
        assert!((scales[0] - 0.5).abs() < 0.05, "{scales:?}");
        assert!((scales[1] - 2.0).abs() < 0.2, "{scales:?}");
    }

    #[test]
    fn the_estimate_does_not_depend_on_the_claimed_scale() {
        // (Where no view is discounted: discounting is in units of the claimed sigma.)
        let (frames, _) = clip(4, 30, [3.0, 6.0], 4.0, 0.0);
        let mut claimed_double = frames.clone();
        scale_sigmas(&mut claimed_double, &[2.0, 2.0]);
        let once = gaussian_scales(&frames, 4);
        let twice = gaussian_scales(&claimed_double, 4);
        for (a, b) in once.iter().zip(&twice) {
            assert!((a - 2.0 * b).abs() < 1e-6 * a, "{once:?} vs {twice:?}");
        }
    }

    #[test]
    fn gross_errors_in_a_few_views_barely_move_it() {
        let (clean, _) = clip(4, 60, [4.0, 4.0], 4.0, 0.0);
        let (gross, _) = clip(4, 60, [4.0, 4.0], 4.0, 0.05);
        let (a, b) = (gaussian_scales(&clean, 4), gaussian_scales(&gross, 4));
        for (a, b) in a.iter().zip(&b) {
            assert!(
                (1.0..1.25).contains(&(b / a)),
                "clean {a}, with 5 % gross errors {b}"
            );
        }
    }

    #[test]
    fn a_joint_with_few_residuals_takes_the_clips_scale() {
        let (frames, mut estimates) = clip(4, 6, [3.0, 3.0], 1.0, 0.0);
        for frame in estimates.iter_mut().skip(2) {
            frame[1] = None;
        }
        let scales = sigma_scales(&frames, &estimates);
        // Joint 1 has 2 frames × 4 views < MIN_JOINT_RESIDUALS: the pooled estimate.
        let mut pooled: Vec<f64> = (0..2)
            .flat_map(|j| joint_residuals(&frames, &estimates, j))
            .collect();
        assert_eq!(scales[1], scale_of(&mut pooled));
        assert!((1.5..6.0).contains(&scales[0]), "{scales:?}");
    }

    #[test]
    fn scaling_multiplies_every_sigma_of_the_joint() {
        let (mut frames, _) = clip(3, 2, [1.0, 1.0], 2.0, 0.0);
        scale_sigmas(&mut frames, &[3.0, 0.5]);
        for view in frames.iter().flatten() {
            assert_eq!(view.sigma, vec![[6.0, 6.0], [1.0, 1.0]]);
        }
    }
}
