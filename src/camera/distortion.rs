//! Lens distortion models acting on normalized camera coordinates (`x/z`, `y/z`):
//! forward distortion with its analytic 2×2 Jacobian, and iterative undistortion with a
//! convergence check.
//!
//! - `opencv`: `[k1, k2, p1, p2, k3, k4, k5, k6]` (missing trailing terms are zero), as
//!   `cv::projectPoints`:
//!   `radial = (1 + k1 r² + k2 r⁴ + k3 r⁶) / (1 + k4 r² + k5 r⁴ + k6 r⁶)`,
//!   `x_d = x·radial + 2 p1 x y + p2 (r² + 2 x²)`, `y_d = y·radial + p1 (r² + 2 y²) + 2 p2 x y`.
//! - `fisheye`: `[k1, k2, k3, k4]`, as `cv::fisheye::projectPoints`:
//!   `θ = atan(r)`, `θ_d = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸)`, `x_d = (θ_d / r) x`.
//!
//! A distorted point is only meaningful where the model is locally invertible (positive
//! radial factor and Jacobian determinant): past the fold of the polynomial, distinct
//! rays land on the same pixel. Forward distortion reports such points as
//! [`CameraError::OutsideDistortionDomain`].
//!
//! Undistortion follows docs/pointcloud.md step 2 to the letter, because whether it
//! converges decides whether a keypoint is valid (the same rule as the training
//! toolkit's `camera.undistort_normalized`): residual `|distort(x) - x_d|_inf`;
//! `opencv` by Newton from `x_d`, each step halved up to 30 times until it lowers the
//! residual (a singular Jacobian falls back to a fixed-point step), at most 100 steps,
//! converged when the residual is `<= 1e-12` on the unfolded branch; `fisheye` by Newton
//! on `θ_d(θ) = |x_d|` from `θ = |x_d|`, iterates clamped to `[0, π/2)`, at most 100
//! steps, converged when `|θ_d(θ) - |x_d|| <= 1e-12` with `θ_d'(θ) > 0`.

// NaN-aware guards: `!(x > bound)` is true for NaN on purpose, rejecting it.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use nalgebra::{Matrix2, Vector2};

use super::spec::{DistortionModel, DistortionSpec};
use super::CameraError;

/// Convergence tolerance of undistortion: max-norm residual in normalized coordinates
/// (1e-12 normalized ≈ 1e-9 px at f = 1000 px).
pub const UNDISTORTION_TOLERANCE: f64 = 1e-12;
/// Newton steps before undistortion gives up.
pub const MAX_UNDISTORTION_ITERATIONS: usize = 100;
/// Step halvings tried by the damped Newton iteration of the `opencv` undistortion.
const MAX_STEP_HALVINGS: usize = 30;
/// `|det J|` below which a Newton step falls back to a fixed-point step.
const SINGULAR_DETERMINANT: f64 = 1e-300;
/// Below this normalized radius the fisheye model uses its Taylor limit.
const FISHEYE_SMALL_RADIUS: f64 = 1e-8;
/// Largest incidence angle of a fisheye ray: the double just below π/2 (points in front
/// of the camera have θ < π/2).
const FISHEYE_MAX_THETA: f64 = f64::from_bits(std::f64::consts::FRAC_PI_2.to_bits() - 1);

/// OpenCV radial-tangential coefficients (rational model when any of k4..k6 ≠ 0).
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct OpenCvCoefficients {
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
    pub k3: f64,
    pub k4: f64,
    pub k5: f64,
    pub k6: f64,
}

/// `cv2.fisheye` coefficients.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct FisheyeCoefficients {
    pub k1: f64,
    pub k2: f64,
    pub k3: f64,
    pub k4: f64,
}

/// A lens distortion model with its coefficients.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub enum Distortion {
    /// Ideal pinhole: distorted = undistorted.
    #[default]
    None,
    OpenCv(OpenCvCoefficients),
    Fisheye(FisheyeCoefficients),
}

impl Distortion {
    /// The model of a validated spec (see `CameraSpec::validate`).
    pub fn from_spec(spec: &DistortionSpec) -> Result<Self, CameraError> {
        let c = &spec.coefficients;
        let field = "distortion.coefficients";
        match spec.model {
            DistortionModel::None => Ok(Distortion::None),
            DistortionModel::Opencv => {
                if !matches!(c.len(), 4 | 5 | 8) {
                    return Err(CameraError::invalid(
                        field,
                        format!(
                            "model 'opencv' takes 4, 5 or 8 coefficients, got {}",
                            c.len()
                        ),
                    ));
                }
                let at = |i: usize| c.get(i).copied().unwrap_or(0.0);
                Ok(Distortion::OpenCv(OpenCvCoefficients {
                    k1: at(0),
                    k2: at(1),
                    p1: at(2),
                    p2: at(3),
                    k3: at(4),
                    k4: at(5),
                    k5: at(6),
                    k6: at(7),
                }))
            }
            DistortionModel::Fisheye => match c.as_slice() {
                &[k1, k2, k3, k4] => {
                    Ok(Distortion::Fisheye(FisheyeCoefficients { k1, k2, k3, k4 }))
                }
                _ => Err(CameraError::invalid(
                    field,
                    format!("model 'fisheye' takes 4 coefficients, got {}", c.len()),
                )),
            },
        }
    }

    /// The wire form of this model.
    pub fn to_spec(&self) -> DistortionSpec {
        match self {
            Distortion::None => DistortionSpec::default(),
            Distortion::OpenCv(c) => {
                let mut coefficients = vec![c.k1, c.k2, c.p1, c.p2, c.k3];
                if c.k4 != 0.0 || c.k5 != 0.0 || c.k6 != 0.0 {
                    coefficients.extend([c.k4, c.k5, c.k6]);
                }
                DistortionSpec {
                    model: DistortionModel::Opencv,
                    coefficients,
                }
            }
            Distortion::Fisheye(c) => DistortionSpec {
                model: DistortionModel::Fisheye,
                coefficients: vec![c.k1, c.k2, c.k3, c.k4],
            },
        }
    }

    /// Distorted normalized coordinates of an undistorted normalized point.
    pub fn distort(&self, undistorted: &Vector2<f64>) -> Result<Vector2<f64>, CameraError> {
        self.distort_with_jacobian(undistorted).map(|(d, _)| d)
    }

    /// Distorted normalized coordinates and `d(distorted)/d(undistorted)` (2×2); an
    /// error outside the model's domain (non-positive radial factor or Jacobian
    /// determinant, or a non-finite result).
    pub fn distort_with_jacobian(
        &self,
        undistorted: &Vector2<f64>,
    ) -> Result<(Vector2<f64>, Matrix2<f64>), CameraError> {
        let (distorted, jacobian) = match self {
            Distortion::None => (*undistorted, Matrix2::identity()),
            Distortion::OpenCv(c) => {
                let (distorted, jacobian, radial) = opencv_distort_with_jacobian(c, undistorted);
                if !(radial > 0.0) {
                    return Err(CameraError::OutsideDistortionDomain);
                }
                (distorted, jacobian)
            }
            Distortion::Fisheye(c) => fisheye_distort_with_jacobian(c, undistorted),
        };
        if !(jacobian.determinant() > 0.0)
            || !distorted
                .iter()
                .chain(jacobian.iter())
                .all(|v| v.is_finite())
        {
            return Err(CameraError::OutsideDistortionDomain);
        }
        Ok((distorted, jacobian))
    }

    /// Undistorted normalized coordinates of a distorted normalized point, by the
    /// iteration of docs/pointcloud.md step 2; fails when it does not converge to a
    /// point inside the model's domain.
    pub fn undistort(&self, distorted: &Vector2<f64>) -> Result<Vector2<f64>, CameraError> {
        if !distorted.iter().all(|v| v.is_finite()) {
            return Err(not_converged(0, f64::INFINITY));
        }
        match self {
            Distortion::None => Ok(*distorted),
            Distortion::OpenCv(c) => opencv_undistort(c, distorted),
            Distortion::Fisheye(c) => fisheye_undistort(c, distorted),
        }
    }
}

/// Damped Newton iteration on the 2-D map, started at the distorted point.
fn opencv_undistort(
    c: &OpenCvCoefficients,
    distorted: &Vector2<f64>,
) -> Result<Vector2<f64>, CameraError> {
    let residual_of = |x: &Vector2<f64>| opencv_distort_with_jacobian(c, x).0 - distorted;
    let mut estimate = *distorted;
    let mut residual = residual_of(&estimate);
    let mut residual_norm = max_norm(&residual);
    let mut iterations = 0;
    while iterations < MAX_UNDISTORTION_ITERATIONS && residual_norm > UNDISTORTION_TOLERANCE {
        iterations += 1;
        let (_, jacobian, _) = opencv_distort_with_jacobian(c, &estimate);
        let step = newton_step(&jacobian, &residual);
        let mut scale = 1.0;
        let mut improved = false;
        for _ in 0..MAX_STEP_HALVINGS {
            let trial = estimate + step * scale;
            let trial_residual = residual_of(&trial);
            let trial_norm = max_norm(&trial_residual);
            if trial_norm < residual_norm {
                (estimate, residual, residual_norm) = (trial, trial_residual, trial_norm);
                improved = true;
                break;
            }
            scale *= 0.5;
        }
        if !improved {
            break;
        }
    }
    let (_, jacobian, radial) = opencv_distort_with_jacobian(c, &estimate);
    let on_principal_branch = radial > 0.0 && jacobian.determinant() > 0.0;
    if residual_norm <= UNDISTORTION_TOLERANCE && on_principal_branch {
        Ok(estimate)
    } else {
        Err(not_converged(iterations, residual_norm))
    }
}

/// `-J⁻¹ r`, or the fixed-point step `-r` where `J` is singular or not finite.
fn newton_step(jacobian: &Matrix2<f64>, residual: &Vector2<f64>) -> Vector2<f64> {
    let determinant = jacobian.determinant();
    if determinant.is_finite() && determinant.abs() >= SINGULAR_DETERMINANT {
        if let Some(inverse) = jacobian.try_inverse() {
            let step = -(inverse * residual);
            if step.iter().all(|v| v.is_finite()) {
                return step;
            }
        }
    }
    -residual
}

/// `|v|_inf`, infinite when not finite (so that it never counts as converged).
fn max_norm(v: &Vector2<f64>) -> f64 {
    let norm = v.x.abs().max(v.y.abs());
    if v.iter().all(|x| x.is_finite()) {
        norm
    } else {
        f64::INFINITY
    }
}

fn not_converged(iterations: usize, residual: f64) -> CameraError {
    CameraError::UndistortionNotConverged {
        iterations,
        residual,
    }
}

/// Distortion, Jacobian and radial factor, unchecked (may be non-finite).
fn opencv_distort_with_jacobian(
    c: &OpenCvCoefficients,
    point: &Vector2<f64>,
) -> (Vector2<f64>, Matrix2<f64>, f64) {
    let (x, y) = (point.x, point.y);
    let r2 = x * x + y * y;
    let numerator = 1.0 + r2 * (c.k1 + r2 * (c.k2 + r2 * c.k3));
    let denominator = 1.0 + r2 * (c.k4 + r2 * (c.k5 + r2 * c.k6));
    let radial = numerator / denominator;
    let d_numerator = c.k1 + r2 * (2.0 * c.k2 + 3.0 * c.k3 * r2);
    let d_denominator = c.k4 + r2 * (2.0 * c.k5 + 3.0 * c.k6 * r2);
    let d_radial_d_r2 =
        (d_numerator * denominator - numerator * d_denominator) / (denominator * denominator);
    let xy = x * y;
    let distorted = Vector2::new(
        x * radial + 2.0 * c.p1 * xy + c.p2 * (r2 + 2.0 * x * x),
        y * radial + c.p1 * (r2 + 2.0 * y * y) + 2.0 * c.p2 * xy,
    );
    let off_diagonal = 2.0 * xy * d_radial_d_r2 + 2.0 * c.p1 * x + 2.0 * c.p2 * y;
    let jacobian = Matrix2::new(
        radial + 2.0 * x * x * d_radial_d_r2 + 2.0 * c.p1 * y + 6.0 * c.p2 * x,
        off_diagonal,
        off_diagonal,
        radial + 2.0 * y * y * d_radial_d_r2 + 6.0 * c.p1 * y + 2.0 * c.p2 * x,
    );
    (distorted, jacobian, radial)
}

/// `θ_d(θ)` and `dθ_d/dθ` of the fisheye polynomial.
fn fisheye_theta_distorted(c: &FisheyeCoefficients, theta: f64) -> (f64, f64) {
    let t2 = theta * theta;
    let poly = 1.0 + t2 * (c.k1 + t2 * (c.k2 + t2 * (c.k3 + t2 * c.k4)));
    let d_poly = 1.0 + t2 * (3.0 * c.k1 + t2 * (5.0 * c.k2 + t2 * (7.0 * c.k3 + t2 * 9.0 * c.k4)));
    (theta * poly, d_poly)
}

/// Distortion and Jacobian, unchecked (the caller checks the determinant, which is
/// positive exactly where `θ_d > 0` and `θ_d'(θ) > 0`).
fn fisheye_distort_with_jacobian(
    c: &FisheyeCoefficients,
    point: &Vector2<f64>,
) -> (Vector2<f64>, Matrix2<f64>) {
    let r = point.norm();
    // scale = θ_d / r and (d scale / d r) / r, the two terms of the Jacobian
    // J = scale · I + ((d scale / d r) / r) · p pᵀ.
    let (scale, d_scale_over_r) = if r < FISHEYE_SMALL_RADIUS {
        (1.0, 2.0 * (c.k1 - 1.0 / 3.0))
    } else {
        let theta = r.atan();
        let (theta_d, d_theta_d) = fisheye_theta_distorted(c, theta);
        let d_theta_d_d_r = d_theta_d / (1.0 + r * r);
        (theta_d / r, (d_theta_d_d_r * r - theta_d) / (r * r * r))
    };
    let distorted = point * scale;
    let jacobian = Matrix2::identity() * scale + (point * point.transpose()) * d_scale_over_r;
    (distorted, jacobian)
}

/// Newton on `θ_d(θ) = ρ = |x_d|` from `θ = ρ`, iterates clamped to `[0, π/2)`; then
/// `x = x_d · tan(θ) / ρ`.
fn fisheye_undistort(
    c: &FisheyeCoefficients,
    distorted: &Vector2<f64>,
) -> Result<Vector2<f64>, CameraError> {
    let rho = distorted.norm();
    let mut theta = rho.min(FISHEYE_MAX_THETA);
    let mut iterations = 0;
    while iterations < MAX_UNDISTORTION_ITERATIONS {
        let (value, slope) = fisheye_theta_distorted(c, theta);
        let residual = value - rho;
        if !(residual.abs() > UNDISTORTION_TOLERANCE) {
            break;
        }
        iterations += 1;
        let step = if slope > 0.0 { -residual / slope } else { 0.0 };
        theta = (theta + step).clamp(0.0, FISHEYE_MAX_THETA);
    }
    let (value, slope) = fisheye_theta_distorted(c, theta);
    let residual = (value - rho).abs();
    let converged = residual <= UNDISTORTION_TOLERANCE
        && (0.0..std::f64::consts::FRAC_PI_2).contains(&theta)
        && slope > 0.0;
    if !converged {
        return Err(not_converged(iterations, residual));
    }
    if rho < FISHEYE_SMALL_RADIUS {
        // tan(θ)/ρ = 1 + O(ρ²): exactly the distorted point at this radius.
        return Ok(*distorted);
    }
    Ok(distorted * (theta.tan() / rho))
}

#[cfg(test)]
mod tests {
    use super::*;

    const FD_STEP: f64 = 1e-7;

    fn rational() -> Distortion {
        Distortion::OpenCv(OpenCvCoefficients {
            k1: -0.28,
            k2: 0.09,
            p1: 0.0012,
            p2: -0.0009,
            k3: -0.012,
            k4: 0.05,
            k5: 0.01,
            k6: 0.002,
        })
    }

    fn fisheye() -> Distortion {
        Distortion::Fisheye(FisheyeCoefficients {
            k1: -0.013,
            k2: 0.0021,
            k3: -0.0009,
            k4: 0.0001,
        })
    }

    fn finite_difference_jacobian(d: &Distortion, p: &Vector2<f64>) -> Matrix2<f64> {
        let mut j = Matrix2::zeros();
        for axis in 0..2 {
            let mut plus = *p;
            let mut minus = *p;
            plus[axis] += FD_STEP;
            minus[axis] -= FD_STEP;
            let column = (d.distort(&plus).unwrap() - d.distort(&minus).unwrap()) / (2.0 * FD_STEP);
            j.set_column(axis, &column);
        }
        j
    }

    #[test]
    fn jacobians_match_finite_differences() {
        let models = [rational(), fisheye(), Distortion::None];
        let points = [
            Vector2::new(0.3, -0.2),
            Vector2::new(-0.45, 0.1),
            Vector2::new(1e-10, -2e-10),
            Vector2::new(0.0, 0.0),
        ];
        for model in &models {
            for p in &points {
                let (_, analytic) = model.distort_with_jacobian(p).unwrap();
                let numeric = finite_difference_jacobian(model, p);
                assert!(
                    (analytic - numeric).amax() < 1e-7,
                    "{model:?} at {p}: {analytic} vs {numeric}"
                );
            }
        }
    }

    #[test]
    fn undistort_inverts_distort() {
        for model in [rational(), fisheye()] {
            for i in -6..=6 {
                for j in -6..=6 {
                    let p = Vector2::new(f64::from(i) * 0.08, f64::from(j) * 0.07);
                    let d = model.distort(&p).unwrap();
                    let back = model.undistort(&d).unwrap();
                    assert!((back - p).amax() < 1e-11, "{model:?} {p} -> {back}");
                }
            }
        }
    }

    #[test]
    fn points_past_the_fold_are_rejected() {
        // Strong barrel distortion folds back at r² = 1/(3·0.5).
        let barrel = Distortion::OpenCv(OpenCvCoefficients {
            k1: -0.5,
            ..Default::default()
        });
        assert_eq!(
            barrel.distort(&Vector2::new(1.2, 0.0)),
            Err(CameraError::OutsideDistortionDomain)
        );
        // The largest distorted radius is reached at the fold; beyond it there is no
        // pre-image and undistortion must report failure, not a garbage point.
        let fold = (1.0_f64 / 1.5).sqrt();
        let max_distorted = fold * (1.0 - 0.5 * fold * fold);
        let err = barrel.undistort(&Vector2::new(max_distorted * 1.05, 0.0));
        assert!(matches!(
            err,
            Err(CameraError::UndistortionNotConverged { .. })
        ));
        assert!(barrel.undistort(&Vector2::new(f64::NAN, 0.0)).is_err());
    }

    #[test]
    fn fisheye_beyond_the_hemisphere_is_rejected() {
        let d = Distortion::Fisheye(FisheyeCoefficients::default());
        // θ_d = θ for zero coefficients, and θ < π/2 for points in front of the camera.
        assert!(d.undistort(&Vector2::new(1.6, 0.0)).is_err());
        assert!(d.undistort(&Vector2::new(1.5, 0.0)).is_ok());
    }
}
