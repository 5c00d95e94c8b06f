//! `Camera`: a validated calibrated camera — projection of world points to raw and
//! undistorted pixels with analytic Jacobians, undistortion of raw pixels, rays, the
//! camera centre and the projection matrix.
//!
//! Frames and spaces:
//! - world → camera: `point_in_camera = R · point_in_world + t`;
//! - normalized coordinates: `(x/z, y/z)` of a point in camera, before distortion
//!   ("undistorted normalized") or after it ("distorted normalized");
//! - undistorted pixel: `K · undistorted normalized`; raw pixel: `K · distorted
//!   normalized` (what the image shows).

// NaN-aware guards: `!(x > bound)` is true for NaN on purpose, rejecting it.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use nalgebra::{Matrix2, Matrix2x3, Matrix3, Matrix3x4, Rotation3, Vector2, Vector3};

use super::distortion::Distortion;
use super::spec::CameraSpec;
use super::CameraError;

/// Pixel (0, 0) is the centre of the top-left pixel, so the image spans
/// `[-0.5, side - 0.5]` on each axis.
pub const PIXEL_CENTRE_OFFSET: f64 = 0.5;

/// Intrinsics `K = [[fx, skew, cx], [0, fy, cy], [0, 0, 1]]`, pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub skew: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    /// The intrinsics of a validated `K` (see `CameraSpec::validate`).
    pub fn from_matrix(k: &[[f64; 3]; 3]) -> Self {
        Intrinsics {
            fx: k[0][0],
            fy: k[1][1],
            skew: k[0][1],
            cx: k[0][2],
            cy: k[1][2],
        }
    }

    /// `K` as a matrix.
    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(
            self.fx, self.skew, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0,
        )
    }

    /// `K⁻¹`, in closed form.
    pub fn inverse_matrix(&self) -> Matrix3<f64> {
        let fxy = self.fx * self.fy;
        Matrix3::new(
            1.0 / self.fx,
            -self.skew / fxy,
            (self.skew * self.cy - self.cx * self.fy) / fxy,
            0.0,
            1.0 / self.fy,
            -self.cy / self.fy,
            0.0,
            0.0,
            1.0,
        )
    }

    /// The pixel of a normalized point: `K · [x, y, 1]`.
    #[inline]
    pub fn pixel_from_normalized(&self, normalized: &Vector2<f64>) -> Vector2<f64> {
        Vector2::new(
            self.fx * normalized.x + self.skew * normalized.y + self.cx,
            self.fy * normalized.y + self.cy,
        )
    }

    /// The normalized point of a pixel: `K⁻¹ · [u, v, 1]`.
    pub fn normalized_from_pixel(&self, pixel: &Vector2<f64>) -> Vector2<f64> {
        let y = (pixel.y - self.cy) / self.fy;
        Vector2::new((pixel.x - self.cx - self.skew * y) / self.fx, y)
    }

    /// `d(pixel)/d(normalized)`: the upper-left 2×2 block of `K`.
    pub fn pixel_jacobian(&self) -> Matrix2<f64> {
        Matrix2::new(self.fx, self.skew, 0.0, self.fy)
    }

    /// Mean focal length, pixels per normalized unit.
    pub fn mean_focal_length(&self) -> f64 {
        0.5 * (self.fx + self.fy)
    }
}

/// A ray in the world frame: `origin + s · direction`, `s >= 0`, `|direction| = 1`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Ray {
    pub origin_in_world: Vector3<f64>,
    pub direction_in_world: Vector3<f64>,
}

impl Ray {
    /// The point at distance `s` along the ray.
    pub fn point_at(&self, s: f64) -> Vector3<f64> {
        self.origin_in_world + self.direction_in_world * s
    }
}

/// A calibrated camera.
#[derive(Clone, Debug)]
pub struct Camera {
    name: String,
    width: u32,
    height: u32,
    units: Option<String>,
    intrinsics: Intrinsics,
    distortion: Distortion,
    rotation_camera_from_world: Matrix3<f64>,
    translation_camera_from_world: Vector3<f64>,
    centre_in_world: Vector3<f64>,
}

impl Camera {
    /// Validates a spec and builds its camera; errors name the field relative to the
    /// camera object (`K`, `rvec`, ...).
    pub fn from_spec(spec: &CameraSpec) -> Result<Self, CameraError> {
        spec.validate()?;
        let rotation_camera_from_world = match (&spec.rotation, &spec.rvec) {
            (Some(r), _) => Matrix3::from_fn(|i, j| r[i][j]),
            (None, Some(rvec)) => rotation_from_rodrigues(&Vector3::from(*rvec)),
            (None, None) => return Err(CameraError::invalid("R", "missing: give R or rvec")),
        };
        let translation_camera_from_world = Vector3::from(spec.translation);
        let centre_in_world =
            -(rotation_camera_from_world.transpose() * translation_camera_from_world);
        Ok(Camera {
            name: spec.name.clone(),
            width: spec.width,
            height: spec.height,
            units: spec.units.clone(),
            intrinsics: Intrinsics::from_matrix(&spec.intrinsics),
            distortion: Distortion::from_spec(&spec.distortion)?,
            rotation_camera_from_world,
            translation_camera_from_world,
            centre_in_world,
        })
    }

    /// The wire form of this camera (rotation as the matrix `R`).
    pub fn to_spec(&self) -> CameraSpec {
        let k = self.intrinsics.matrix();
        let r = &self.rotation_camera_from_world;
        CameraSpec {
            name: self.name.clone(),
            width: self.width,
            height: self.height,
            intrinsics: std::array::from_fn(|i| std::array::from_fn(|j| k[(i, j)])),
            distortion: self.distortion.to_spec(),
            rotation: Some(std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)]))),
            rvec: None,
            translation: self.translation_camera_from_world.into(),
            units: self.units.clone(),
        }
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn width(&self) -> u32 {
        self.width
    }

    pub fn height(&self) -> u32 {
        self.height
    }

    /// World units of the calibration, `None` when it does not say.
    pub fn units(&self) -> Option<&str> {
        self.units.as_deref()
    }

    pub fn intrinsics(&self) -> &Intrinsics {
        &self.intrinsics
    }

    /// `K`.
    pub fn intrinsic_matrix(&self) -> Matrix3<f64> {
        self.intrinsics.matrix()
    }

    pub fn distortion(&self) -> &Distortion {
        &self.distortion
    }

    /// `R`: world → camera rotation.
    pub fn rotation_camera_from_world(&self) -> &Matrix3<f64> {
        &self.rotation_camera_from_world
    }

    /// `t`: world → camera translation.
    pub fn translation_camera_from_world(&self) -> &Vector3<f64> {
        &self.translation_camera_from_world
    }

    /// The optical centre in the world frame, `-Rᵀ t`.
    pub fn centre_in_world(&self) -> &Vector3<f64> {
        &self.centre_in_world
    }

    /// `[R | t]`: world → undistorted normalized coordinates (homogeneous).
    pub fn normalized_projection_matrix(&self) -> Matrix3x4<f64> {
        let mut p = Matrix3x4::zeros();
        p.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&self.rotation_camera_from_world);
        p.set_column(3, &self.translation_camera_from_world);
        p
    }

    /// `P = K [R | t]`: world → undistorted pixels (homogeneous).
    pub fn projection_matrix(&self) -> Matrix3x4<f64> {
        self.intrinsics.matrix() * self.normalized_projection_matrix()
    }

    /// `R · point_in_world + t`.
    #[inline]
    pub fn point_in_camera(&self, point_in_world: &Vector3<f64>) -> Vector3<f64> {
        self.rotation_camera_from_world * point_in_world + self.translation_camera_from_world
    }

    /// Whether a pixel lies inside the image: `-0.5 <= u <= width - 0.5` and the same
    /// for `v` (false for non-finite pixels).
    pub fn contains_pixel(&self, pixel: &Vector2<f64>) -> bool {
        let inside = |value: f64, side: u32| {
            value >= -PIXEL_CENTRE_OFFSET && value <= f64::from(side) - PIXEL_CENTRE_OFFSET
        };
        inside(pixel.x, self.width) && inside(pixel.y, self.height)
    }

    /// Raw (distorted) pixel of a world point.
    pub fn project(&self, point_in_world: &Vector3<f64>) -> Result<Vector2<f64>, CameraError> {
        let normalized = self.undistorted_normalized_of(point_in_world)?;
        let distorted = self.distortion.distort(&normalized)?;
        Ok(self.intrinsics.pixel_from_normalized(&distorted))
    }

    /// Raw pixel of a world point and `d(raw pixel)/d(point_in_world)` (2×3).
    pub fn project_with_jacobian(
        &self,
        point_in_world: &Vector3<f64>,
    ) -> Result<(Vector2<f64>, Matrix2x3<f64>), CameraError> {
        let point_in_camera = self.point_in_camera(point_in_world);
        let (normalized, d_normalized_d_camera) = normalized_with_jacobian(&point_in_camera)?;
        let (distorted, d_distorted_d_normalized) =
            self.distortion.distort_with_jacobian(&normalized)?;
        let pixel = self.intrinsics.pixel_from_normalized(&distorted);
        let jacobian = self.intrinsics.pixel_jacobian()
            * d_distorted_d_normalized
            * d_normalized_d_camera
            * self.rotation_camera_from_world;
        Ok((pixel, jacobian))
    }

    /// Undistorted pixel of a world point (`P · [X; 1]` dehomogenized).
    #[inline]
    pub fn project_undistorted(
        &self,
        point_in_world: &Vector3<f64>,
    ) -> Result<Vector2<f64>, CameraError> {
        let normalized = self.undistorted_normalized_of(point_in_world)?;
        Ok(self.intrinsics.pixel_from_normalized(&normalized))
    }

    /// Undistorted pixel of a world point and `d(undistorted pixel)/d(point_in_world)`.
    pub fn project_undistorted_with_jacobian(
        &self,
        point_in_world: &Vector3<f64>,
    ) -> Result<(Vector2<f64>, Matrix2x3<f64>), CameraError> {
        let point_in_camera = self.point_in_camera(point_in_world);
        let (normalized, d_normalized_d_camera) = normalized_with_jacobian(&point_in_camera)?;
        let pixel = self.intrinsics.pixel_from_normalized(&normalized);
        let jacobian = self.intrinsics.pixel_jacobian()
            * d_normalized_d_camera
            * self.rotation_camera_from_world;
        Ok((pixel, jacobian))
    }

    /// Undistorted normalized coordinates of a raw pixel (iterative undistortion).
    pub fn normalized_from_raw_pixel(
        &self,
        raw_pixel: &Vector2<f64>,
    ) -> Result<Vector2<f64>, CameraError> {
        let distorted = self.intrinsics.normalized_from_pixel(raw_pixel);
        self.distortion.undistort(&distorted)
    }

    /// Undistorted pixel of a raw pixel: `K · undistort(K⁻¹ · raw)`.
    pub fn undistorted_from_raw_pixel(
        &self,
        raw_pixel: &Vector2<f64>,
    ) -> Result<Vector2<f64>, CameraError> {
        let normalized = self.normalized_from_raw_pixel(raw_pixel)?;
        Ok(self.intrinsics.pixel_from_normalized(&normalized))
    }

    /// Raw pixel of an undistorted pixel: `K · distort(K⁻¹ · undistorted)`.
    pub fn raw_from_undistorted_pixel(
        &self,
        undistorted_pixel: &Vector2<f64>,
    ) -> Result<Vector2<f64>, CameraError> {
        let normalized = self.intrinsics.normalized_from_pixel(undistorted_pixel);
        let distorted = self.distortion.distort(&normalized)?;
        Ok(self.intrinsics.pixel_from_normalized(&distorted))
    }

    /// The world ray through a raw pixel, from the camera centre.
    pub fn ray_through_raw_pixel(&self, raw_pixel: &Vector2<f64>) -> Result<Ray, CameraError> {
        let normalized = self.normalized_from_raw_pixel(raw_pixel)?;
        Ok(self.ray_through_normalized(&normalized))
    }

    /// The world ray through undistorted normalized coordinates.
    pub fn ray_through_normalized(&self, normalized: &Vector2<f64>) -> Ray {
        let direction_in_camera = Vector3::new(normalized.x, normalized.y, 1.0).normalize();
        Ray {
            origin_in_world: self.centre_in_world,
            direction_in_world: self.rotation_camera_from_world.transpose() * direction_in_camera,
        }
    }

    #[inline]
    fn undistorted_normalized_of(
        &self,
        point_in_world: &Vector3<f64>,
    ) -> Result<Vector2<f64>, CameraError> {
        let point_in_camera = self.point_in_camera(point_in_world);
        let depth = point_in_camera.z;
        if !(depth > 0.0) {
            return Err(CameraError::BehindCamera { depth });
        }
        let normalized = Vector2::new(point_in_camera.x / depth, point_in_camera.y / depth);
        if !normalized.iter().all(|v| v.is_finite()) {
            return Err(CameraError::BehindCamera { depth });
        }
        Ok(normalized)
    }
}

/// `(x/z, y/z)` of a point in camera and its Jacobian `[[1/z, 0, -x/z²], [0, 1/z, -y/z²]]`.
fn normalized_with_jacobian(
    point_in_camera: &Vector3<f64>,
) -> Result<(Vector2<f64>, Matrix2x3<f64>), CameraError> {
    let depth = point_in_camera.z;
    if !(depth > 0.0) {
        return Err(CameraError::BehindCamera { depth });
    }
    let inverse_depth = 1.0 / depth;
    let normalized = Vector2::new(
        point_in_camera.x * inverse_depth,
        point_in_camera.y * inverse_depth,
    );
    if !normalized.iter().all(|v| v.is_finite()) {
        return Err(CameraError::BehindCamera { depth });
    }
    let jacobian = Matrix2x3::new(
        inverse_depth,
        0.0,
        -normalized.x * inverse_depth,
        0.0,
        inverse_depth,
        -normalized.y * inverse_depth,
    );
    Ok((normalized, jacobian))
}

/// Rotation matrix of a Rodrigues vector (axis · angle, radians), as `cv2.Rodrigues`.
pub fn rotation_from_rodrigues(rvec: &Vector3<f64>) -> Matrix3<f64> {
    Rotation3::new(*rvec).into_inner()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::spec::{DistortionModel, DistortionSpec};

    const FD_STEP: f64 = 1e-5;

    fn spec(distortion: DistortionSpec) -> CameraSpec {
        CameraSpec {
            name: "cam".into(),
            width: 1280,
            height: 800,
            intrinsics: [[900.0, 1.5, 640.0], [0.0, 910.0, 400.0], [0.0, 0.0, 1.0]],
            distortion,
            rotation: None,
            rvec: Some([0.2, -0.4, 0.1]),
            translation: [0.1, -0.2, 3.0],
            units: Some("m".into()),
        }
    }

    fn cameras() -> Vec<Camera> {
        [
            DistortionSpec::default(),
            DistortionSpec {
                model: DistortionModel::Opencv,
                coefficients: vec![-0.3, 0.1, 0.001, -0.002, -0.02, 0.02, 0.004, 0.001],
            },
            DistortionSpec {
                model: DistortionModel::Fisheye,
                coefficients: vec![-0.02, 0.003, -0.001, 0.0002],
            },
        ]
        .into_iter()
        .map(|d| Camera::from_spec(&spec(d)).unwrap())
        .collect()
    }

    #[test]
    fn projection_jacobians_match_finite_differences() {
        let point = Vector3::new(0.3, 0.2, 0.4);
        for camera in cameras() {
            let (_, analytic) = camera.project_with_jacobian(&point).unwrap();
            let (_, analytic_und) = camera.project_undistorted_with_jacobian(&point).unwrap();
            let mut numeric = Matrix2x3::zeros();
            let mut numeric_und = Matrix2x3::zeros();
            for axis in 0..3 {
                let mut plus = point;
                let mut minus = point;
                plus[axis] += FD_STEP;
                minus[axis] -= FD_STEP;
                numeric.set_column(
                    axis,
                    &((camera.project(&plus).unwrap() - camera.project(&minus).unwrap())
                        / (2.0 * FD_STEP)),
                );
                numeric_und.set_column(
                    axis,
                    &((camera.project_undistorted(&plus).unwrap()
                        - camera.project_undistorted(&minus).unwrap())
                        / (2.0 * FD_STEP)),
                );
            }
            let scale = analytic.amax();
            assert!(
                (analytic - numeric).amax() < 1e-6 * scale,
                "{analytic} {numeric}"
            );
            assert!((analytic_und - numeric_und).amax() < 1e-6 * scale);
        }
    }

    #[test]
    fn points_behind_the_camera_are_errors() {
        for camera in cameras() {
            let behind = camera.centre_in_world()
                - camera.rotation_camera_from_world().transpose() * Vector3::new(0.0, 0.0, 1.0);
            assert!(matches!(
                camera.project(&behind),
                Err(CameraError::BehindCamera { .. })
            ));
            assert!(camera.project_with_jacobian(&behind).is_err());
            assert!(camera.project_undistorted(&behind).is_err());
        }
    }

    #[test]
    fn projection_matrix_agrees_with_projection() {
        let camera = &cameras()[0];
        let point = Vector3::new(-0.2, 0.1, 0.3);
        let h = camera.projection_matrix() * point.push(1.0);
        let via_matrix = Vector2::new(h.x / h.z, h.y / h.z);
        assert!((via_matrix - camera.project_undistorted(&point).unwrap()).amax() < 1e-9);
        assert!(
            (camera.intrinsics().inverse_matrix() * camera.intrinsic_matrix()
                - Matrix3::identity())
            .amax()
                < 1e-15
        );
    }

    #[test]
    fn rays_pass_through_the_point() {
        for camera in cameras() {
            let point = Vector3::new(0.1, -0.3, 0.2);
            let pixel = camera.project(&point).unwrap();
            let ray = camera.ray_through_raw_pixel(&pixel).unwrap();
            let along = (point - ray.origin_in_world).dot(&ray.direction_in_world);
            assert!((ray.point_at(along) - point).norm() < 1e-9);
        }
    }

    #[test]
    fn to_spec_round_trips() {
        for camera in cameras() {
            let again = Camera::from_spec(&camera.to_spec()).unwrap();
            let point = Vector3::new(0.1, 0.1, 0.1);
            assert!(
                (again.project(&point).unwrap() - camera.project(&point).unwrap()).amax() < 1e-9
            );
        }
    }

    #[test]
    fn pixel_bounds_follow_the_pixel_centre_convention() {
        let camera = &cameras()[0];
        assert!(camera.contains_pixel(&Vector2::new(-0.5, -0.5)));
        assert!(camera.contains_pixel(&Vector2::new(1279.5, 799.5)));
        assert!(!camera.contains_pixel(&Vector2::new(1279.6, 10.0)));
        assert!(!camera.contains_pixel(&Vector2::new(f64::NAN, 10.0)));
    }
}
