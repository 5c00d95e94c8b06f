//! Robust triangulation: hypotheses from camera pairs, scored by raw-pixel reprojection
//! error, then a weighted DLT refit on the inliers.
//!
//! With at most `exhaustive_max_views` valid views every pair is tried; beyond that,
//! `random_hypotheses` pairs are drawn from a seeded SplitMix64 stream, so results are
//! deterministic for a given seed (the clip entry derives one stream per frame and
//! joint, independent of thread scheduling). The best hypothesis has the most inliers
//! (error ≤ `inlier_threshold_px`), ties broken by the lower truncated squared error
//! (MSAC). The refit is repeated while its inlier set changes (at most
//! `MAX_REFITS` times).

use nalgebra::Vector3;

use super::dlt::{triangulate_dlt, DltParams};
use super::{reprojection_error, JointEstimate, Observation, TriangulateError, MIN_VIEWS};
use crate::camera::Camera;

/// Default inlier threshold, raw pixels.
pub const DEFAULT_INLIER_THRESHOLD_PX: f64 = 15.0;
/// Default view count up to which every pair is tried (45 pairs at 10 views).
pub const DEFAULT_EXHAUSTIVE_MAX_VIEWS: usize = 10;
/// Default number of random pairs beyond `exhaustive_max_views`.
pub const DEFAULT_RANDOM_HYPOTHESES: usize = 64;
/// Default seed of the hypothesis stream.
pub const DEFAULT_SEED: u64 = 0x5eed_0fba_5e00_0001;
/// Refits on the inliers until their set is stable, at most this many times.
const MAX_REFITS: usize = 3;

/// Settings of RANSAC.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RansacParams {
    /// A view is an inlier when the raw-pixel reprojection error is at most this.
    pub inlier_threshold_px: f64,
    /// Up to this many valid views, every pair is a hypothesis.
    pub exhaustive_max_views: usize,
    /// Beyond `exhaustive_max_views`, this many random pairs are tried.
    pub random_hypotheses: usize,
    /// Seed of the hypothesis stream.
    pub seed: u64,
    /// Fewest inlier views for an estimate (at least 2).
    pub min_inliers: usize,
}

impl Default for RansacParams {
    fn default() -> Self {
        RansacParams {
            inlier_threshold_px: DEFAULT_INLIER_THRESHOLD_PX,
            exhaustive_max_views: DEFAULT_EXHAUSTIVE_MAX_VIEWS,
            random_hypotheses: DEFAULT_RANDOM_HYPOTHESES,
            seed: DEFAULT_SEED,
            min_inliers: MIN_VIEWS,
        }
    }
}

/// Robustly triangulates one point; the estimate's `views_used` are the inliers.
pub fn triangulate_ransac(
    cameras: &[Camera],
    observations: &[Observation],
    params: &RansacParams,
    dlt: &DltParams,
) -> Result<JointEstimate, TriangulateError> {
    let required = params.min_inliers.max(MIN_VIEWS);
    if observations.len() < required {
        return Err(TriangulateError::TooFewViews {
            available: observations.len(),
            required,
        });
    }
    let threshold = if params.inlier_threshold_px.is_finite() && params.inlier_threshold_px > 0.0 {
        params.inlier_threshold_px
    } else {
        DEFAULT_INLIER_THRESHOLD_PX
    };
    let hypothesis_dlt = DltParams {
        depth_reweighting_passes: 0,
        ..*dlt
    };
    let mut best: Option<Consensus> = None;
    for (a, b) in hypothesis_pairs(observations.len(), params) {
        let pair = [observations[a], observations[b]];
        let Ok(point) = triangulate_dlt(cameras, &pair, &hypothesis_dlt) else {
            continue;
        };
        let consensus = Consensus::of(cameras, observations, point, threshold);
        if best.as_ref().is_none_or(|b| consensus.is_better_than(b)) {
            best = Some(consensus);
        }
    }
    let Some(mut best) = best else {
        return Err(TriangulateError::NoConsensus {
            inliers: 0,
            required,
        });
    };
    for _ in 0..MAX_REFITS {
        if best.inliers.len() < MIN_VIEWS {
            break;
        }
        let inlier_observations: Vec<Observation> =
            best.inliers.iter().map(|&i| observations[i]).collect();
        let Ok(point) = triangulate_dlt(cameras, &inlier_observations, dlt) else {
            break;
        };
        let refit = Consensus::of(cameras, observations, point, threshold);
        let stable = refit.inliers == best.inliers;
        if refit.inliers.len() >= best.inliers.len() {
            best = refit;
        }
        if stable {
            break;
        }
    }
    if best.inliers.len() < required {
        return Err(TriangulateError::NoConsensus {
            inliers: best.inliers.len(),
            required,
        });
    }
    let mut views_used: Vec<usize> = best.inliers.iter().map(|&i| observations[i].view).collect();
    views_used.sort_unstable();
    views_used.dedup();
    Ok(JointEstimate::from_point(
        cameras,
        observations,
        best.point,
        views_used,
    ))
}

/// A hypothesis: its point, inlier observation indices and truncated cost.
struct Consensus {
    point: Vector3<f64>,
    inliers: Vec<usize>,
    truncated_cost: f64,
}

impl Consensus {
    fn of(
        cameras: &[Camera],
        observations: &[Observation],
        point: Vector3<f64>,
        threshold: f64,
    ) -> Self {
        let mut inliers = Vec::with_capacity(observations.len());
        let mut truncated_cost = 0.0;
        let threshold_squared = threshold * threshold;
        for (index, observation) in observations.iter().enumerate() {
            let error = reprojection_error(cameras, observation, &point).unwrap_or(f64::INFINITY);
            if error <= threshold {
                inliers.push(index);
            }
            truncated_cost += (error * error).min(threshold_squared);
        }
        Consensus {
            point,
            inliers,
            truncated_cost,
        }
    }

    fn is_better_than(&self, other: &Consensus) -> bool {
        self.inliers.len() > other.inliers.len()
            || (self.inliers.len() == other.inliers.len()
                && self.truncated_cost < other.truncated_cost)
    }
}

/// Every pair when `count` is small enough, else `random_hypotheses` seeded random
/// pairs (`a < b`).
fn hypothesis_pairs(count: usize, params: &RansacParams) -> Vec<(usize, usize)> {
    if count <= params.exhaustive_max_views.max(MIN_VIEWS) {
        return (0..count)
            .flat_map(|a| (a + 1..count).map(move |b| (a, b)))
            .collect();
    }
    let mut stream = SplitMix64::new(params.seed);
    (0..params.random_hypotheses.max(1))
        .map(|_| {
            let a = stream.below(count);
            let b = (a + 1 + stream.below(count - 1)) % count;
            (a.min(b), a.max(b))
        })
        .collect()
}

/// The seed of the hypothesis stream of one frame and joint.
pub(crate) fn stream_seed(seed: u64, frame: usize, joint: usize) -> u64 {
    let mut stream = SplitMix64::new(seed ^ (frame as u64).rotate_left(32) ^ joint as u64);
    stream.next_u64()
}

/// SplitMix64 (Steele, Lea & Flood 2014): a tiny, fast, well-mixed deterministic stream.
struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    const GAMMA: u64 = 0x9e37_79b9_7f4a_7c15;

    fn new(seed: u64) -> Self {
        SplitMix64 { state: seed }
    }

    fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(Self::GAMMA);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in `0..bound` (`bound > 0`), by Lemire's multiply-shift.
    fn below(&mut self, bound: usize) -> usize {
        ((u128::from(self.next_u64()) * bound as u128) >> 64) as usize
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::triangulate::tests::test_rig;
    use nalgebra::Vector2;

    use crate::triangulate::tests::exact_observations as observations;

    #[test]
    fn removes_a_planted_outlier_view() {
        for count in [4, 6, 16] {
            let cameras = test_rig(count);
            let point = Vector3::new(0.2, -0.1, 0.4);
            let mut obs = observations(&cameras, &point);
            let outlier = count / 2;
            let moved = obs[outlier].raw_pixel + Vector2::new(80.0, -60.0);
            obs[outlier] =
                Observation::from_raw_pixel(&cameras[outlier], outlier, moved, 1.0).unwrap();
            let estimate = triangulate_ransac(
                &cameras,
                &obs,
                &RansacParams::default(),
                &DltParams::default(),
            )
            .unwrap();
            assert!(
                !estimate.views_used.contains(&outlier),
                "{count}: {:?}",
                estimate.views_used
            );
            assert_eq!(estimate.views_used.len(), count - 1);
            assert!((estimate.point_in_world - point).norm() < 1e-9);
            assert!(estimate.reprojection_error_px[outlier].unwrap() > 50.0);
            assert!(estimate.mean_reprojection_error_px < 1e-6);
        }
    }

    #[test]
    fn is_deterministic_for_a_seed() {
        let cameras = test_rig(16);
        let point = Vector3::new(0.0, 0.0, 0.3);
        let obs = observations(&cameras, &point);
        let params = RansacParams {
            exhaustive_max_views: 4,
            random_hypotheses: 8,
            ..Default::default()
        };
        let a = hypothesis_pairs(obs.len(), &params);
        let b = hypothesis_pairs(obs.len(), &params);
        assert_eq!(a, b);
        assert!(a.iter().all(|&(x, y)| x < y && y < 16));
        let other = hypothesis_pairs(obs.len(), &RansacParams { seed: 1, ..params });
        assert_ne!(a, other);
    }

    #[test]
    fn two_disagreeing_views_have_no_consensus() {
        let cameras = test_rig(2);
        let point = Vector3::new(0.0, 0.0, 0.3);
        let mut obs = observations(&cameras, &point);
        let moved = obs[1].raw_pixel + Vector2::new(200.0, 0.0);
        obs[1] = Observation::from_raw_pixel(&cameras[1], 1, moved, 1.0).unwrap();
        let result = triangulate_ransac(
            &cameras,
            &obs,
            &RansacParams::default(),
            &DltParams::default(),
        );
        assert!(
            matches!(result, Err(TriangulateError::NoConsensus { .. })),
            "{result:?}"
        );
    }
}
