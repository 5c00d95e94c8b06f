//! The calibrated camera model (DESIGN.md, "Conventions").
//!
//! This module owns everything about one camera and pairs of cameras:
//!
//! - [`CameraSpec`]: the wire type of the camera object of the HTTP API and of the
//!   native calibration format, with validation that names the offending field
//!   (`cameras[2].K`).
//! - [`Camera`]: a validated camera built from a spec. World → camera is
//!   `point_in_camera = R · point_in_world + t`; intrinsics `K = [[fx, s, cx], [0, fy, cy],
//!   [0, 0, 1]]`; pixel (0, 0) is the centre of the top-left pixel. It projects world
//!   points to raw (distorted) pixels and to undistorted pixels, both with analytic
//!   Jacobians, undistorts raw pixels iteratively with a convergence check, and gives the
//!   camera centre, rays and the projection matrix `P = K [R | t]`.
//! - [`Distortion`]: the lens models `none`, `opencv` (`[k1, k2, p1, p2, k3 (, k4, k5,
//!   k6)]`, OpenCV's formulas including the rational model) and `fisheye` (`[k1, k2, k3,
//!   k4]`, as `cv2.fisheye`), all acting on normalized camera coordinates.
//! - [`fundamental_matrix`]: `F_ij` with `x_i^T F_ij x_j = 0` for undistorted pixels
//!   (docs/pointcloud.md, step 4).

mod distortion;
mod epipolar;
mod model;
mod spec;

pub use distortion::{Distortion, FisheyeCoefficients, OpenCvCoefficients};
pub use epipolar::{closest_point_on_line, epipolar_line, fundamental_matrix};
pub use model::{rotation_from_rodrigues, Camera, Intrinsics, Ray};
pub use spec::{cameras_from_specs, CameraSpec, DistortionModel, DistortionSpec};

/// Errors of camera validation and of the camera's geometric operations.
///
/// Validation errors carry the full path of the offending field (`cameras[2].K`);
/// operation errors are cheap (no allocation) because they can occur in hot loops.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CameraError {
    /// A field of a camera object is missing, malformed or out of range.
    #[error("{field}: {reason}")]
    InvalidField { field: String, reason: String },
    /// Two cameras of one rig share a name.
    #[error("{field}: duplicate camera name '{name}' (first used by cameras[{first_index}])")]
    DuplicateName {
        field: String,
        name: String,
        first_index: usize,
    },
    /// The point lies on or behind the camera's image plane (depth <= 0).
    #[error("point is behind the camera (depth {depth})")]
    BehindCamera { depth: f64 },
    /// The point projects where the lens model is not invertible (past the fold of the
    /// distortion polynomial, or a vanishing rational denominator): the pixel would be
    /// meaningless.
    #[error("point is outside the valid domain of the lens distortion model")]
    OutsideDistortionDomain,
    /// Iterative undistortion of a pixel did not converge.
    #[error("undistortion did not converge after {iterations} iterations (residual {residual:e})")]
    UndistortionNotConverged { iterations: usize, residual: f64 },
}

impl CameraError {
    /// The same error with `prefix.` put in front of its field path (no-op for operation
    /// errors). Used to turn `K` into `cameras[2].K`.
    pub fn within(self, prefix: &str) -> Self {
        match self {
            CameraError::InvalidField { field, reason } => CameraError::InvalidField {
                field: join_field(prefix, &field),
                reason,
            },
            CameraError::DuplicateName {
                field,
                name,
                first_index,
            } => CameraError::DuplicateName {
                field: join_field(prefix, &field),
                name,
                first_index,
            },
            other => other,
        }
    }

    /// The field path of a validation error, `None` for operation errors.
    pub fn field(&self) -> Option<&str> {
        match self {
            CameraError::InvalidField { field, .. } | CameraError::DuplicateName { field, .. } => {
                Some(field)
            }
            _ => None,
        }
    }

    pub(crate) fn invalid(field: &str, reason: impl Into<String>) -> Self {
        CameraError::InvalidField {
            field: field.to_owned(),
            reason: reason.into(),
        }
    }
}

fn join_field(prefix: &str, field: &str) -> String {
    if prefix.is_empty() {
        field.to_owned()
    } else if field.is_empty() {
        prefix.to_owned()
    } else {
        format!("{prefix}.{field}")
    }
}
