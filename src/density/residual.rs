//! `−log P(x)` of one keypoint for each residual model, in pixels: the value, its
//! gradient in `x`, and a positive semi-definite curvature.

use std::sync::Arc;

use nalgebra::{Matrix2, Vector2};

use super::table::FlowTable;

/// Laplace scale `b` of RLE's residual base (`|x − mu| / (√2 sigma)`).
pub const RLE_LAPLACE_SCALE: f64 = std::f64::consts::FRAC_1_SQRT_2;
/// Half-width (in sigma units) of the C² rounding of the Laplace kink at zero:
/// `|y|` becomes `sqrt(y² + δ²) − δ`, at most δ away from it (a tenth of a sigma, far
/// below any keypoint's real uncertainty), so gradient-based solvers see a smooth
/// objective.
pub const LAPLACE_SMOOTHING: f64 = 0.1;
/// Degrees of freedom of the Student-t density given to sigma-only keypoints: heavy
/// enough tails that a gross outlier view is rejected, close enough to Gaussian that
/// inliers lose little (`benches/mle_accuracy.rs`).
pub const DEFAULT_STUDENT_DOF: f64 = 3.0;
const LOG_TWO_PI: f64 = 1.837_877_066_409_345_5;

/// The shape of a keypoint's density in normalized residual units `y = (x − mu) / sigma`.
#[derive(Clone)]
pub enum ResidualModel {
    /// Standard normal per axis.
    Gaussian,
    /// Laplace with scale `b` per axis (`−log Q = log 2b + |y| / b`).
    Laplace { scale: f64 },
    /// Bivariate Student-t with `dof` degrees of freedom: heavy tails whose influence
    /// redescends, so a gross outlier view stops pulling the solution at all.
    StudentT { dof: f64 },
    /// RLE: Laplace `Q` (scale `b`) times the flow density `G`, tabulated.
    Rle { scale: f64, flow: Arc<FlowTable> },
}

/// `−log P`, its gradient and two PSD curvatures at one point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NegLogDensity {
    pub value: f64,
    pub gradient: Vector2<f64>,
    /// For the solver: the IRLS / majorizer weights `ρ'(y) / y` of the Laplace part
    /// (a quadratic upper bound, so full steps on it decrease the objective) plus the
    /// PSD part of the flow's Hessian.
    pub curvature: Matrix2<f64>,
    /// For the covariance: the Fisher information of the Laplace part near the mode
    /// (`1 / b²`), decaying like `1 / |y|` for outlying residuals, plus the PSD part
    /// of the flow's Hessian.
    pub information: Matrix2<f64>,
}

/// `sqrt(y² + δ²) − δ`, its derivative, its majorizer weight `ρ'(y) / y`, and the
/// information weight `1 / sqrt(y² + b²)` (in units of `1 / b`).
fn smooth_abs(y: f64, scale: f64) -> [f64; 4] {
    let r = (y * y + LAPLACE_SMOOTHING * LAPLACE_SMOOTHING).sqrt();
    [
        r - LAPLACE_SMOOTHING,
        y / r,
        1.0 / r,
        1.0 / (y * y + scale * scale).sqrt(),
    ]
}

fn laplace_terms(y: &Vector2<f64>, scale: f64) -> NegLogDensity {
    let [ax, gx, wx, ix] = smooth_abs(y.x, scale);
    let [ay, gy, wy, iy] = smooth_abs(y.y, scale);
    NegLogDensity {
        value: 2.0 * (2.0 * scale).ln() + (ax + ay) / scale,
        gradient: Vector2::new(gx, gy) / scale,
        curvature: Matrix2::new(wx, 0.0, 0.0, wy) / scale,
        information: Matrix2::new(ix, 0.0, 0.0, iy) / scale,
    }
}

/// `−log` of the bivariate Student-t: `log 2π + (ν + 2)/2 · log(1 + |y|²/ν)`.
/// Solver curvature: the IRLS / majorizer weight `(ν + 2) / (ν + |y|²)`. Information:
/// the Fisher information `(ν + 2) / (ν + 4)` at the mode, decaying like `1/|y|²`.
fn student_terms(y: &Vector2<f64>, dof: f64) -> NegLogDensity {
    let r2 = y.norm_squared();
    let weight = (dof + 2.0) / (dof + r2);
    let information = dof * (dof + 2.0) / ((dof + 4.0) * (dof + r2));
    NegLogDensity {
        value: LOG_TWO_PI + 0.5 * (dof + 2.0) * (r2 / dof).ln_1p(),
        gradient: y * weight,
        curvature: Matrix2::identity() * weight,
        information: Matrix2::identity() * information,
    }
}

/// The PSD part of a symmetric 2×2 matrix (negative eigenvalues set to zero).
pub(crate) fn psd_part(m: &Matrix2<f64>) -> Matrix2<f64> {
    let (a, b, c) = (m[(0, 0)], 0.5 * (m[(0, 1)] + m[(1, 0)]), m[(1, 1)]);
    let mean = 0.5 * (a + c);
    let radius = (0.25 * (a - c) * (a - c) + b * b).sqrt();
    let (high, low) = (mean + radius, mean - radius);
    if low >= 0.0 {
        Matrix2::new(a, b, b, c)
    } else if high <= 0.0 {
        Matrix2::zeros()
    } else {
        // high · (projector onto the eigenvector of `high`) = high (M − low I) / (high − low)
        (Matrix2::new(a, b, b, c) - Matrix2::identity() * low) * (high / (high - low))
    }
}

impl ResidualModel {
    /// `−log P` in normalized units, without the `Σ log sigma` Jacobian term.
    pub fn evaluate(&self, y: &Vector2<f64>) -> NegLogDensity {
        match self {
            ResidualModel::Gaussian => NegLogDensity {
                value: 0.5 * y.norm_squared() + LOG_TWO_PI,
                gradient: *y,
                curvature: Matrix2::identity(),
                information: Matrix2::identity(),
            },
            ResidualModel::StudentT { dof } => student_terms(y, *dof),
            ResidualModel::Laplace { scale } => laplace_terms(y, *scale),
            ResidualModel::Rle { scale, flow } => {
                let q = laplace_terms(y, *scale);
                let (log_g, grad_log_g, hess_log_g) = flow.log_density_gradient_hessian(y);
                let flow_curvature = psd_part(&(-hess_log_g));
                NegLogDensity {
                    value: q.value - log_g,
                    gradient: q.gradient - grad_log_g,
                    curvature: q.curvature + flow_curvature,
                    information: q.information + flow_curvature,
                }
            }
        }
    }
}

/// The density of one keypoint observation: `mu` and `sigma` in pixels.
#[derive(Clone)]
pub struct KeypointDensity {
    pub mu: Vector2<f64>,
    inverse_sigma: Vector2<f64>,
    log_sigma_sum: f64,
    pub model: ResidualModel,
}

impl KeypointDensity {
    /// `None` when sigma is not finite and positive.
    pub fn new(mu: Vector2<f64>, sigma: Vector2<f64>, model: ResidualModel) -> Option<Self> {
        let valid =
            sigma.iter().all(|s| s.is_finite() && *s > 0.0) && mu.iter().all(|m| m.is_finite());
        valid.then(|| Self {
            mu,
            inverse_sigma: sigma.map(f64::recip),
            log_sigma_sum: sigma.x.ln() + sigma.y.ln(),
            model,
        })
    }

    /// The normalized residual of `x`.
    pub fn residual(&self, x: &Vector2<f64>) -> Vector2<f64> {
        (x - self.mu).component_mul(&self.inverse_sigma)
    }

    /// `−log P(x)` in pixels, gradient in `x`, curvature in `x`.
    pub fn evaluate(&self, x: &Vector2<f64>) -> NegLogDensity {
        let y = self.residual(x);
        let n = self.model.evaluate(&y);
        let d = Matrix2::from_diagonal(&self.inverse_sigma);
        NegLogDensity {
            value: n.value + self.log_sigma_sum,
            gradient: n.gradient.component_mul(&self.inverse_sigma),
            curvature: d * n.curvature * d,
            information: d * n.information * d,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn finite_difference_gradient(density: &KeypointDensity, x: &Vector2<f64>) -> Vector2<f64> {
        let h = 1e-6;
        Vector2::new(
            (density.evaluate(&(x + Vector2::new(h, 0.0))).value
                - density.evaluate(&(x - Vector2::new(h, 0.0))).value)
                / (2.0 * h),
            (density.evaluate(&(x + Vector2::new(0.0, h))).value
                - density.evaluate(&(x - Vector2::new(0.0, h))).value)
                / (2.0 * h),
        )
    }

    #[test]
    fn gaussian_and_laplace_gradients_match_finite_differences() {
        for model in [
            ResidualModel::Gaussian,
            ResidualModel::Laplace {
                scale: RLE_LAPLACE_SCALE,
            },
        ] {
            let density =
                KeypointDensity::new(Vector2::new(100.0, 50.0), Vector2::new(2.0, 3.5), model)
                    .unwrap();
            for x in [
                Vector2::new(103.0, 41.0),
                Vector2::new(99.5, 50.2),
                Vector2::new(140.0, 80.0),
            ] {
                let analytic = density.evaluate(&x).gradient;
                let numeric = finite_difference_gradient(&density, &x);
                assert!(
                    (analytic - numeric).norm() <= 1e-6 * analytic.norm().max(1.0),
                    "{analytic} vs {numeric}"
                );
            }
        }
    }

    #[test]
    fn gaussian_is_the_normal_log_density() {
        let density = KeypointDensity::new(
            Vector2::zeros(),
            Vector2::new(2.0, 2.0),
            ResidualModel::Gaussian,
        )
        .unwrap();
        let x = Vector2::new(2.0, -4.0);
        // N(x; 0, 4 I) = exp(-|x|²/8) / (2π · 4)
        let expected = 20.0 / 8.0 + (2.0 * std::f64::consts::PI * 4.0).ln();
        assert!((density.evaluate(&x).value - expected).abs() < 1e-12);
    }

    #[test]
    fn laplace_curvature_decays_for_outliers() {
        let model = ResidualModel::Laplace {
            scale: RLE_LAPLACE_SCALE,
        };
        let inlier = model.evaluate(&Vector2::new(0.1, 0.1)).information[(0, 0)];
        let outlier = model.evaluate(&Vector2::new(30.0, 0.1)).information[(0, 0)];
        assert!(outlier < inlier / 20.0);
    }

    #[test]
    fn psd_part_keeps_the_positive_eigen_directions() {
        let m = Matrix2::new(2.0, 1.5, 1.5, -1.0);
        let eigen = m.symmetric_eigen();
        let expected = {
            let clamped = eigen.eigenvalues.map(|v: f64| v.max(0.0));
            eigen.eigenvectors * Matrix2::from_diagonal(&clamped) * eigen.eigenvectors.transpose()
        };
        assert!((psd_part(&m) - expected).norm() < 1e-12);
        assert_eq!(
            psd_part(&Matrix2::new(-1.0, 0.0, 0.0, -2.0)),
            Matrix2::zeros()
        );
        let spd = Matrix2::new(2.0, 0.5, 0.5, 1.0);
        assert_eq!(psd_part(&spd), spd);
    }

    #[test]
    fn invalid_sigma_is_refused() {
        assert!(KeypointDensity::new(
            Vector2::zeros(),
            Vector2::new(0.0, 1.0),
            ResidualModel::Gaussian
        )
        .is_none());
        assert!(KeypointDensity::new(
            Vector2::zeros(),
            Vector2::new(f64::NAN, 1.0),
            ResidualModel::Gaussian
        )
        .is_none());
    }
}
