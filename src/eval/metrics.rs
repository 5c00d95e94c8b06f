//! Accuracy measures of the benchmark: per-joint errors, similarity-aligned errors
//! (PA-MPJPE), PCK, summary statistics and the calibration of returned covariances.

use nalgebra::{Matrix3, Vector3};
use serde::Serialize;

/// PCK threshold, mm.
pub const PCK_THRESHOLD_MM: f64 = 50.0;
/// χ² quantiles with 3 degrees of freedom: median and 95 %.
pub const CHI2_3_MEDIAN: f64 = 2.3660;
pub const CHI2_3_95: f64 = 7.8147;
/// Fewest joints a similarity alignment is computed from.
const MIN_ALIGNED_JOINTS: usize = 3;

/// Count, mean, median, 90th percentile and maximum of a sample.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Stats {
    pub n: usize,
    pub mean: Option<f64>,
    pub median: Option<f64>,
    pub p90: Option<f64>,
    pub max: Option<f64>,
}

impl Stats {
    /// The statistics of the finite values.
    pub fn of(values: &[f64]) -> Stats {
        let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
        if v.is_empty() {
            return Stats::default();
        }
        v.sort_by(f64::total_cmp);
        Stats {
            n: v.len(),
            mean: Some(v.iter().sum::<f64>() / v.len() as f64),
            median: Some(quantile(&v, 0.5)),
            p90: Some(quantile(&v, 0.9)),
            max: v.last().copied(),
        }
    }
}

/// Linear-interpolated quantile of sorted values (numpy's default).
pub fn quantile(sorted: &[f64], q: f64) -> f64 {
    let position = q.clamp(0.0, 1.0) * (sorted.len() - 1) as f64;
    let below = position.floor() as usize;
    let above = position.ceil() as usize;
    let t = position - below as f64;
    sorted[below] * (1.0 - t) + sorted[above] * t
}

/// Fraction of errors below `threshold`; `None` for no errors.
pub fn pck(errors: &[f64], threshold: f64) -> Option<f64> {
    (!errors.is_empty())
        .then(|| errors.iter().filter(|&&e| e < threshold).count() as f64 / errors.len() as f64)
}

/// Per-joint errors after the similarity transform (scale, rotation, translation)
/// that maps `predicted` onto `truth` best in least squares (Umeyama); `None` with
/// fewer than three joints or a degenerate prediction.
pub fn similarity_aligned_errors(
    predicted: &[Vector3<f64>],
    truth: &[Vector3<f64>],
) -> Option<Vec<f64>> {
    let n = predicted.len();
    if n < MIN_ALIGNED_JOINTS || truth.len() != n {
        return None;
    }
    let mean = |p: &[Vector3<f64>]| p.iter().sum::<Vector3<f64>>() / n as f64;
    let (mu_p, mu_t) = (mean(predicted), mean(truth));
    let variance: f64 = predicted.iter().map(|p| (p - mu_p).norm_squared()).sum();
    if variance <= 0.0 {
        return None;
    }
    let cross: Matrix3<f64> = predicted
        .iter()
        .zip(truth)
        .map(|(p, t)| (t - mu_t) * (p - mu_p).transpose())
        .sum();
    let svd = cross.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let sign = (u * v_t).determinant().signum();
    let d = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, sign));
    let rotation = u * d * v_t;
    let scale = (svd.singular_values.component_mul(&d.diagonal())).sum() / variance;
    Some(
        predicted
            .iter()
            .zip(truth)
            .map(|(p, t)| (scale * rotation * (p - mu_p) + mu_t - t).norm())
            .collect(),
    )
}

/// `eᵀ C⁻¹ e` for an upper-triangle covariance `[xx, xy, xz, yy, yz, zz]`; `None`
/// when it is not positive definite.
pub fn mahalanobis_squared(error: &Vector3<f64>, covariance: &[f64; 6]) -> Option<f64> {
    let [xx, xy, xz, yy, yz, zz] = *covariance;
    let c = Matrix3::new(xx, xy, xz, xy, yy, yz, xz, yz, zz);
    let cholesky = c.cholesky()?;
    Some(error.dot(&cholesky.solve(error)))
}

/// How honest returned covariances are: if calibrated, `eᵀ C⁻¹ e` is χ²(3).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CovarianceCalibration {
    pub joints_with_covariance: usize,
    pub not_positive_definite: usize,
    pub mahalanobis_sq_median: Option<f64>,
    pub fraction_within_chi2_95: Option<f64>,
    pub expected_mahalanobis_sq_median: f64,
    pub expected_fraction_within_chi2_95: f64,
}

impl CovarianceCalibration {
    /// From (error, covariance) pairs; `None` when no joint has a covariance.
    pub fn of(pairs: &[(Vector3<f64>, [f64; 6])]) -> Option<Self> {
        if pairs.is_empty() {
            return None;
        }
        let d2: Vec<f64> = pairs
            .iter()
            .filter_map(|(e, c)| mahalanobis_squared(e, c))
            .collect();
        Some(CovarianceCalibration {
            joints_with_covariance: pairs.len(),
            not_positive_definite: pairs.len() - d2.len(),
            mahalanobis_sq_median: Stats::of(&d2).median,
            fraction_within_chi2_95: pck(&d2, CHI2_3_95 + f64::EPSILON),
            expected_mahalanobis_sq_median: CHI2_3_MEDIAN,
            expected_fraction_within_chi2_95: 0.95,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    fn skeleton() -> Vec<Vector3<f64>> {
        vec![
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(100.0, 0.0, 10.0),
            Vector3::new(0.0, 200.0, -30.0),
            Vector3::new(40.0, -50.0, 300.0),
            Vector3::new(-80.0, 20.0, 90.0),
        ]
    }

    #[test]
    fn stats_match_numpy_quantiles() {
        let s = Stats::of(&[4.0, 1.0, f64::NAN, 3.0, 2.0]);
        assert_eq!(s.n, 4);
        assert_eq!(s.mean, Some(2.5));
        assert_eq!(s.median, Some(2.5));
        assert!((s.p90.unwrap() - 3.7).abs() < 1e-12);
        assert_eq!(s.max, Some(4.0));
        assert_eq!(Stats::of(&[]).mean, None);
    }

    #[test]
    fn a_similar_copy_aligns_to_zero_error() {
        let truth = skeleton();
        let rotation = Rotation3::from_euler_angles(0.3, -1.1, 2.0);
        let predicted: Vec<Vector3<f64>> = truth
            .iter()
            .map(|p| 0.7 * (rotation * p) + Vector3::new(5.0, -9.0, 1000.0))
            .collect();
        let errors = similarity_aligned_errors(&predicted, &truth).unwrap();
        assert!(errors.iter().all(|e| *e < 1e-9), "{errors:?}");
    }

    #[test]
    fn a_mirror_image_is_not_aligned_away() {
        let truth = skeleton();
        let mirrored: Vec<Vector3<f64>> =
            truth.iter().map(|p| Vector3::new(-p.x, p.y, p.z)).collect();
        let errors = similarity_aligned_errors(&mirrored, &truth).unwrap();
        assert!(errors.iter().any(|e| *e > 1.0), "{errors:?}");
    }

    #[test]
    fn too_few_joints_have_no_alignment() {
        let truth = skeleton();
        assert!(similarity_aligned_errors(&truth[..2], &truth[..2]).is_none());
    }

    #[test]
    fn pck_counts_errors_strictly_below_the_threshold() {
        assert_eq!(pck(&[10.0, 50.0, 49.9, 80.0], PCK_THRESHOLD_MM), Some(0.5));
        assert_eq!(pck(&[], PCK_THRESHOLD_MM), None);
    }

    #[test]
    fn mahalanobis_of_an_isotropic_covariance_is_the_scaled_norm() {
        let e = Vector3::new(3.0, 0.0, 4.0);
        let d2 = mahalanobis_squared(&e, &[4.0, 0.0, 0.0, 4.0, 0.0, 4.0]).unwrap();
        assert!((d2 - 25.0 / 4.0).abs() < 1e-12);
        assert!(mahalanobis_squared(&e, &[1.0, 0.0, 0.0, -1.0, 0.0, 1.0]).is_none());
    }
}
