//! Two-view epipolar geometry in undistorted pixels (docs/pointcloud.md, steps 4–5):
//! the fundamental matrix `F_ij` with `x_iᵀ F_ij x_j = 0`, epipolar lines and the
//! closest point on a line.

// NaN-aware guards: `!(x > bound)` is true for NaN on purpose, rejecting it.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use nalgebra::{Matrix3, Vector2, Vector3};

use super::Camera;

/// A line `a u + b v + c = 0` is degenerate when `a² + b² < DEGENERATE_LINE_RATIO ·
/// (c² + DEGENERATE_LINE_FLOOR)` (docs/pointcloud.md, step 5).
pub const DEGENERATE_LINE_RATIO: f64 = 1e-12;
/// See [`DEGENERATE_LINE_RATIO`].
pub const DEGENERATE_LINE_FLOOR: f64 = 1e-300;

/// `F_ij = K_i^-T [t_ij]_x R_ij K_j^-1` with `R_ij = R_i R_jᵀ`, `t_ij = t_i - R_ij t_j`,
/// so that `x_iᵀ F_ij x_j = 0` for undistorted homogeneous pixels of the same world
/// point. Zero when the two cameras share their centre.
pub fn fundamental_matrix(camera_i: &Camera, camera_j: &Camera) -> Matrix3<f64> {
    let r_i = camera_i.rotation_camera_from_world();
    let r_j = camera_j.rotation_camera_from_world();
    let rotation_i_from_j = r_i * r_j.transpose();
    let translation_i_from_j = camera_i.translation_camera_from_world()
        - rotation_i_from_j * camera_j.translation_camera_from_world();
    let essential = translation_i_from_j.cross_matrix() * rotation_i_from_j;
    camera_i.intrinsics().inverse_matrix().transpose()
        * essential
        * camera_j.intrinsics().inverse_matrix()
}

/// The epipolar line `l = F_ij x_j = (a, b, c)` in view i of an undistorted pixel of
/// view j.
pub fn epipolar_line(fundamental_i_from_j: &Matrix3<f64>, pixel_j: &Vector2<f64>) -> Vector3<f64> {
    fundamental_i_from_j * pixel_j.push(1.0)
}

/// The point of line `l = (a, b, c)` closest to `pixel`:
/// `p - (a x + b y + c) / (a² + b²) · (a, b)`; `None` for a degenerate line.
pub fn closest_point_on_line(line: &Vector3<f64>, pixel: &Vector2<f64>) -> Option<Vector2<f64>> {
    let (a, b, c) = (line.x, line.y, line.z);
    let normal_squared = a * a + b * b;
    if !(normal_squared >= DEGENERATE_LINE_RATIO * (c * c + DEGENERATE_LINE_FLOOR)) {
        return None;
    }
    let signed = (a * pixel.x + b * pixel.y + c) / normal_squared;
    let point = Vector2::new(pixel.x - signed * a, pixel.y - signed * b);
    point.iter().all(|v| v.is_finite()).then_some(point)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::CameraSpec;

    fn camera(name: &str, rvec: [f64; 3], t: [f64; 3], skew: f64) -> Camera {
        Camera::from_spec(&CameraSpec {
            name: name.into(),
            width: 1000,
            height: 800,
            intrinsics: [[800.0, skew, 500.0], [0.0, 820.0, 400.0], [0.0, 0.0, 1.0]],
            distortion: Default::default(),
            rotation: None,
            rvec: Some(rvec),
            translation: t,
            units: None,
        })
        .unwrap()
    }

    #[test]
    fn corresponding_pixels_satisfy_the_epipolar_constraint() {
        let ci = camera("i", [0.1, 0.5, -0.05], [0.2, 0.1, 4.0], 2.0);
        let cj = camera("j", [-0.2, -0.6, 0.1], [-0.3, 0.2, 4.5], 0.0);
        let f = fundamental_matrix(&ci, &cj);
        for point in [
            Vector3::new(0.1, 0.2, 0.3),
            Vector3::new(-0.5, 0.4, -0.2),
            Vector3::new(0.0, -0.3, 0.6),
        ] {
            let xi = ci.project_undistorted(&point).unwrap();
            let xj = cj.project_undistorted(&point).unwrap();
            let line = epipolar_line(&f, &xj);
            let normalized_residual = xi.push(1.0).dot(&line) / line.xy().norm();
            assert!(normalized_residual.abs() < 1e-9, "{normalized_residual}");
            let on_line = closest_point_on_line(&line, &xi).unwrap();
            assert!((on_line - xi).norm() < 1e-9);
        }
    }

    #[test]
    fn shared_centre_gives_degenerate_lines() {
        let ci = camera("i", [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 0.0);
        let cj = camera("j", [0.0, 0.3, 0.0], [0.0, 0.0, 0.0], 0.0);
        let f = fundamental_matrix(&ci, &cj);
        let line = epipolar_line(&f, &Vector2::new(10.0, 20.0));
        assert!(closest_point_on_line(&line, &Vector2::new(1.0, 1.0)).is_none());
    }
}
