//! Combinatorial view exclusion, as Pose2Sim triangulates: the weighted DLT over all
//! valid views; while its mean reprojection error is above a threshold, every subset
//! with one more view left out is tried, the best subset kept. A benchmark baseline
//! (`upose3d eval`): its cost is the number of subsets, which grows combinatorially
//! with the view count (`Σ C(n, k)` DLTs in the worst case), where RANSAC and the MLE
//! stay linear.

use super::dlt::{triangulate_dlt, DltParams};
use super::{JointEstimate, Observation, TriangulateError, MIN_VIEWS};
use crate::camera::Camera;

/// Pose2Sim's default `reproj_error_threshold_triangulation`, raw pixels.
pub const DEFAULT_EXCLUSION_THRESHOLD_PX: f64 = 15.0;

/// Settings of the view exclusion.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ExclusionParams {
    /// A subset is accepted once its mean reprojection error is at most this.
    pub threshold_px: f64,
    /// Fewest views a subset keeps (at least 2).
    pub min_views: usize,
}

impl Default for ExclusionParams {
    fn default() -> Self {
        ExclusionParams {
            threshold_px: DEFAULT_EXCLUSION_THRESHOLD_PX,
            min_views: MIN_VIEWS,
        }
    }
}

/// Triangulates one point by excluding ever more views until the reprojection error
/// is below the threshold. Errors when no subset of at least `min_views` views gets
/// there (Pose2Sim then leaves the point empty).
pub fn triangulate_exclusion(
    cameras: &[Camera],
    observations: &[Observation],
    params: &ExclusionParams,
    dlt: &DltParams,
) -> Result<JointEstimate, TriangulateError> {
    let keep_at_least = params.min_views.max(MIN_VIEWS);
    let n = observations.len();
    if n < keep_at_least {
        return Err(TriangulateError::TooFewViews {
            available: n,
            required: keep_at_least,
        });
    }
    let mut best_rejected: Option<usize> = None;
    for kept in (keep_at_least..=n).rev() {
        let mut best: Option<JointEstimate> = None;
        for subset in Combinations::new(n, kept) {
            let chosen: Vec<Observation> = subset.iter().map(|&i| observations[i]).collect();
            let Ok(point) = triangulate_dlt(cameras, &chosen, dlt) else {
                continue;
            };
            let views_used = chosen.iter().map(|o| o.view).collect();
            let estimate = JointEstimate::from_point(cameras, &chosen, point, views_used);
            let error = estimate.mean_reprojection_error_px;
            if error.is_finite()
                && best
                    .as_ref()
                    .is_none_or(|b| error < b.mean_reprojection_error_px)
            {
                best = Some(estimate);
            }
        }
        if let Some(best) = best {
            if best.mean_reprojection_error_px <= params.threshold_px {
                return Ok(JointEstimate::from_point(
                    cameras,
                    observations,
                    best.point_in_world,
                    best.views_used,
                ));
            }
            best_rejected = Some(best.views_used.len());
        }
    }
    Err(TriangulateError::NoConsensus {
        inliers: best_rejected.unwrap_or(0),
        required: keep_at_least,
    })
}

/// The `k`-element subsets of `0..n` in lexicographic order.
struct Combinations {
    indices: Vec<usize>,
    n: usize,
    done: bool,
}

impl Combinations {
    fn new(n: usize, k: usize) -> Self {
        Combinations {
            indices: (0..k).collect(),
            n,
            done: k > n,
        }
    }
}

impl Iterator for Combinations {
    type Item = Vec<usize>;

    fn next(&mut self) -> Option<Vec<usize>> {
        if self.done {
            return None;
        }
        let current = self.indices.clone();
        let k = self.indices.len();
        match (0..k).rev().find(|&i| self.indices[i] < self.n - k + i) {
            None => self.done = true,
            Some(i) => {
                self.indices[i] += 1;
                for j in i + 1..k {
                    self.indices[j] = self.indices[j - 1] + 1;
                }
            }
        }
        Some(current)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::triangulate::tests::test_rig;
    use nalgebra::{Vector2, Vector3};

    fn binomial(n: usize, k: usize) -> usize {
        (0..k).fold(1, |acc, i| acc * (n - i) / (i + 1))
    }

    use crate::triangulate::tests::exact_observations as observations;

    /// Exact observations of a fixed point by a ring of `count` cameras.
    fn scene(count: usize) -> (Vec<Camera>, Vector3<f64>, Vec<Observation>) {
        let cameras = test_rig(count);
        let point = Vector3::new(0.2, -0.1, 0.4);
        let obs = observations(&cameras, &point);
        (cameras, point, obs)
    }

    fn solve(
        cameras: &[Camera],
        obs: &[Observation],
        params: &ExclusionParams,
    ) -> Result<JointEstimate, TriangulateError> {
        triangulate_exclusion(cameras, obs, params, &DltParams::default())
    }

    fn moved(cameras: &[Camera], obs: &mut [Observation], view: usize, by: Vector2<f64>) {
        let raw = obs[view].raw_pixel + by;
        obs[view] = Observation::from_raw_pixel(&cameras[view], view, raw, 1.0).unwrap();
    }

    #[test]
    fn keeps_every_view_of_a_consistent_point() {
        let (cameras, point, obs) = scene(5);
        let estimate = solve(&cameras, &obs, &ExclusionParams::default()).unwrap();
        assert_eq!(estimate.views_used, vec![0, 1, 2, 3, 4]);
        assert!((estimate.point_in_world - point).norm() < 1e-9);
    }

    #[test]
    fn leaves_out_two_planted_outlier_views() {
        let (cameras, point, mut obs) = scene(6);
        moved(&cameras, &mut obs, 1, Vector2::new(90.0, -40.0));
        moved(&cameras, &mut obs, 4, Vector2::new(-70.0, 120.0));
        let estimate = solve(&cameras, &obs, &ExclusionParams::default()).unwrap();
        assert_eq!(estimate.views_used, vec![0, 2, 3, 5]);
        assert!((estimate.point_in_world - point).norm() < 1e-9);
        assert!(estimate.reprojection_error_px[1].unwrap() > 40.0);
    }

    #[test]
    fn no_subset_under_the_threshold_is_an_error_not_a_point() {
        let (cameras, _, mut obs) = scene(3);
        moved(&cameras, &mut obs, 0, Vector2::new(200.0, 0.0));
        moved(&cameras, &mut obs, 1, Vector2::new(0.0, -200.0));
        let params = ExclusionParams {
            threshold_px: 1e-6,
            ..Default::default()
        };
        // Any two views triangulate exactly, so demand three.
        let params = ExclusionParams {
            min_views: 3,
            ..params
        };
        let result = triangulate_exclusion(&cameras, &obs, &params, &DltParams::default());
        assert!(
            matches!(result, Err(TriangulateError::NoConsensus { .. })),
            "{result:?}"
        );
    }

    #[test]
    fn combinations_are_every_subset_once_in_order() {
        for n in 0..8 {
            for k in 0..=n {
                let all: Vec<Vec<usize>> = Combinations::new(n, k).collect();
                assert_eq!(all.len(), binomial(n, k), "C({n},{k})");
                assert!(all.windows(2).all(|w| w[0] < w[1]));
                assert!(all.iter().all(|s| s.windows(2).all(|p| p[0] < p[1])));
            }
        }
        assert_eq!(Combinations::new(2, 3).count(), 0);
    }
}
