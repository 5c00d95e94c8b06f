//! `CameraSpec`: the camera object of the wire format (DESIGN.md, "HTTP API") and its
//! validation.
//!
//! ```json
//! {"name": "cam01", "width": 1088, "height": 1920,
//!  "K": [[fx, s, cx], [0, fy, cy], [0, 0, 1]],
//!  "distortion": {"model": "none" | "opencv" | "fisheye", "coefficients": [...]},
//!  "R": [[...], [...], [...]] | "rvec": [rx, ry, rz],
//!  "t": [tx, ty, tz], "units": "mm"}
//! ```
//!
//! `R`/`rvec` and `t` map world to camera: `point_in_camera = R · point_in_world + t`.
//! `rvec` is a Rodrigues vector (axis · angle, radians). `distortion` defaults to
//! `none`; `units` is optional (absent = not stated by the calibration).

use serde::{Deserialize, Deserializer, Serialize};
use utoipa::ToSchema;

use super::CameraError;

/// Longest accepted camera name, in bytes.
pub const MAX_CAMERA_NAME_BYTES: usize = 256;
/// Longest accepted `units` string, in bytes.
pub const MAX_UNITS_BYTES: usize = 32;
/// Largest accepted image side, in pixels.
pub const MAX_IMAGE_SIDE_PX: u32 = 65_536;
/// How far `R^T R` may be from the identity (max abs entry) for `R` to count as a
/// rotation. Loose enough for matrices printed with 6 decimals.
pub const ROTATION_ORTHONORMALITY_TOLERANCE: f64 = 1e-5;
/// How far the last row of `K` and its lower-left entries may be from `[0, 0, 1]` /
/// zero.
pub const INTRINSICS_STRUCTURE_TOLERANCE: f64 = 1e-9;

/// A camera as it travels on the wire and in the native calibration format.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, ToSchema)]
pub struct CameraSpec {
    /// Unique name of the camera within its rig (e.g. `cam01`).
    pub name: String,
    /// Image width in pixels.
    #[serde(deserialize_with = "deserialize_pixel_count")]
    #[schema(minimum = 1)]
    pub width: u32,
    /// Image height in pixels.
    #[serde(deserialize_with = "deserialize_pixel_count")]
    #[schema(minimum = 1)]
    pub height: u32,
    /// Intrinsic matrix `[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`, pixels.
    #[serde(rename = "K")]
    pub intrinsics: [[f64; 3]; 3],
    /// Lens distortion; absent means `none`.
    #[serde(default)]
    pub distortion: DistortionSpec,
    /// World → camera rotation matrix (give exactly one of `R` and `rvec`).
    #[serde(rename = "R", default, skip_serializing_if = "Option::is_none")]
    pub rotation: Option<[[f64; 3]; 3]>,
    /// World → camera rotation as a Rodrigues vector, radians (give exactly one of `R`
    /// and `rvec`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rvec: Option<[f64; 3]>,
    /// World → camera translation, in world units.
    #[serde(rename = "t")]
    pub translation: [f64; 3],
    /// World units of the calibration (`mm`, `cm`, `m`), absent when not stated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub units: Option<String>,
}

/// Lens distortion of a camera: model name and its coefficients.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Default, ToSchema)]
pub struct DistortionSpec {
    pub model: DistortionModel,
    /// `opencv`: `[k1, k2, p1, p2]`, `[k1, k2, p1, p2, k3]` or `[k1, k2, p1, p2, k3, k4,
    /// k5, k6]`; `fisheye`: `[k1, k2, k3, k4]`; `none`: empty (or all zero).
    #[serde(default)]
    pub coefficients: Vec<f64>,
}

/// Name of a lens distortion model.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum DistortionModel {
    /// Ideal pinhole.
    #[default]
    None,
    /// OpenCV's radial-tangential model, optionally rational.
    Opencv,
    /// OpenCV's fisheye (equidistant with polynomial) model.
    Fisheye,
}

impl DistortionModel {
    /// The wire name of the model.
    pub fn name(self) -> &'static str {
        match self {
            DistortionModel::None => "none",
            DistortionModel::Opencv => "opencv",
            DistortionModel::Fisheye => "fisheye",
        }
    }
}

impl CameraSpec {
    /// Checks every field; errors name the field relative to the camera object
    /// (`K`, `distortion.coefficients`, ...). Use [`CameraError::within`] to prefix it.
    pub fn validate(&self) -> Result<(), CameraError> {
        validate_name(&self.name)?;
        validate_image_side("width", self.width)?;
        validate_image_side("height", self.height)?;
        validate_intrinsics(&self.intrinsics)?;
        validate_distortion(&self.distortion)?;
        validate_rotation(self.rotation.as_ref(), self.rvec.as_ref())?;
        validate_finite_vector("t", &self.translation)?;
        validate_units(self.units.as_deref())?;
        Ok(())
    }
}

/// Builds the cameras of a rig from their specs, in order, checking that names are
/// unique. Errors name the field as `cameras[i].<field>`.
pub fn cameras_from_specs(specs: &[CameraSpec]) -> Result<Vec<super::Camera>, CameraError> {
    let mut cameras = Vec::with_capacity(specs.len());
    for (index, spec) in specs.iter().enumerate() {
        let prefix = format!("cameras[{index}]");
        if let Some(first_index) = specs[..index].iter().position(|s| s.name == spec.name) {
            return Err(CameraError::DuplicateName {
                field: format!("{prefix}.name"),
                name: spec.name.clone(),
                first_index,
            });
        }
        let camera = super::Camera::from_spec(spec).map_err(|e| e.within(&prefix))?;
        cameras.push(camera);
    }
    Ok(cameras)
}

fn validate_name(name: &str) -> Result<(), CameraError> {
    if name.trim().is_empty() {
        return Err(CameraError::invalid("name", "must not be empty"));
    }
    if name.len() > MAX_CAMERA_NAME_BYTES {
        return Err(CameraError::invalid(
            "name",
            format!("longer than {MAX_CAMERA_NAME_BYTES} bytes"),
        ));
    }
    if name.chars().any(char::is_control) {
        return Err(CameraError::invalid("name", "contains control characters"));
    }
    Ok(())
}

fn validate_image_side(field: &str, side: u32) -> Result<(), CameraError> {
    if side == 0 || side > MAX_IMAGE_SIDE_PX {
        return Err(CameraError::invalid(
            field,
            format!("must be between 1 and {MAX_IMAGE_SIDE_PX} pixels, got {side}"),
        ));
    }
    Ok(())
}

fn validate_intrinsics(k: &[[f64; 3]; 3]) -> Result<(), CameraError> {
    if k.iter().flatten().any(|v| !v.is_finite()) {
        return Err(CameraError::invalid(
            "K",
            "all entries must be finite numbers",
        ));
    }
    let structural = [k[1][0], k[2][0], k[2][1], k[2][2] - 1.0];
    if structural
        .iter()
        .any(|v| v.abs() > INTRINSICS_STRUCTURE_TOLERANCE)
    {
        return Err(CameraError::invalid(
            "K",
            "must have the form [[fx, s, cx], [0, fy, cy], [0, 0, 1]]",
        ));
    }
    if k[0][0] <= 0.0 || k[1][1] <= 0.0 {
        return Err(CameraError::invalid(
            "K",
            format!(
                "focal lengths must be positive, got fx={} fy={}",
                k[0][0], k[1][1]
            ),
        ));
    }
    Ok(())
}

fn validate_distortion(distortion: &DistortionSpec) -> Result<(), CameraError> {
    let field = "distortion.coefficients";
    let coefficients = &distortion.coefficients;
    if coefficients.iter().any(|v| !v.is_finite()) {
        return Err(CameraError::invalid(
            field,
            "all coefficients must be finite numbers",
        ));
    }
    let count = coefficients.len();
    let count_ok = match distortion.model {
        DistortionModel::None => coefficients.iter().all(|&v| v == 0.0),
        DistortionModel::Opencv => matches!(count, 4 | 5 | 8),
        DistortionModel::Fisheye => count == 4,
    };
    if !count_ok {
        let expected = match distortion.model {
            DistortionModel::None => "no (or only zero) coefficients",
            DistortionModel::Opencv => {
                "4, 5 or 8 coefficients [k1, k2, p1, p2 (, k3 (, k4, k5, k6))]"
            }
            DistortionModel::Fisheye => "4 coefficients [k1, k2, k3, k4]",
        };
        return Err(CameraError::invalid(
            field,
            format!(
                "model '{}' takes {expected}, got {count}",
                distortion.model.name()
            ),
        ));
    }
    Ok(())
}

fn validate_rotation(
    rotation: Option<&[[f64; 3]; 3]>,
    rvec: Option<&[f64; 3]>,
) -> Result<(), CameraError> {
    match (rotation, rvec) {
        (Some(_), Some(_)) => Err(CameraError::invalid("R", "give either R or rvec, not both")),
        (None, None) => Err(CameraError::invalid(
            "R",
            "missing: give R (3x3) or rvec (3)",
        )),
        (None, Some(rvec)) => {
            validate_finite_vector("rvec", rvec)?;
            let angle = rvec.iter().map(|v| v * v).sum::<f64>().sqrt();
            if !angle.is_finite() {
                return Err(CameraError::invalid("rvec", "rotation angle overflows"));
            }
            Ok(())
        }
        (Some(r), None) => validate_rotation_matrix(r),
    }
}

fn validate_rotation_matrix(r: &[[f64; 3]; 3]) -> Result<(), CameraError> {
    if r.iter().flatten().any(|v| !v.is_finite()) {
        return Err(CameraError::invalid(
            "R",
            "all entries must be finite numbers",
        ));
    }
    let m = nalgebra::Matrix3::from_fn(|i, j| r[i][j]);
    let deviation = (m.transpose() * m - nalgebra::Matrix3::identity())
        .abs()
        .max();
    if deviation > ROTATION_ORTHONORMALITY_TOLERANCE {
        return Err(CameraError::invalid(
            "R",
            format!("is not orthonormal (max |R^T R - I| = {deviation:.3e})"),
        ));
    }
    if m.determinant() <= 0.0 {
        return Err(CameraError::invalid(
            "R",
            "has determinant -1: a reflection, not a rotation",
        ));
    }
    Ok(())
}

fn validate_finite_vector(field: &str, v: &[f64; 3]) -> Result<(), CameraError> {
    if v.iter().any(|x| !x.is_finite()) {
        return Err(CameraError::invalid(
            field,
            "all entries must be finite numbers",
        ));
    }
    Ok(())
}

fn validate_units(units: Option<&str>) -> Result<(), CameraError> {
    let Some(units) = units else { return Ok(()) };
    if units.trim().is_empty() || units.len() > MAX_UNITS_BYTES {
        return Err(CameraError::invalid(
            "units",
            format!("must be a non-empty string of at most {MAX_UNITS_BYTES} bytes"),
        ));
    }
    if units.chars().any(char::is_control) {
        return Err(CameraError::invalid("units", "contains control characters"));
    }
    Ok(())
}

/// Accepts an image side as a JSON integer or as an integral float (`1088.0`, as
/// numpy-based writers produce).
fn deserialize_pixel_count<'de, D: Deserializer<'de>>(deserializer: D) -> Result<u32, D::Error> {
    struct PixelCount;
    impl serde::de::Visitor<'_> for PixelCount {
        type Value = u32;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("a whole number of pixels")
        }
        fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<u32, E> {
            u32::try_from(v).map_err(|_| E::custom(format!("{v} pixels is too large")))
        }
        fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<u32, E> {
            u32::try_from(v).map_err(|_| E::custom(format!("{v} is not a valid pixel count")))
        }
        fn visit_f64<E: serde::de::Error>(self, v: f64) -> Result<u32, E> {
            if v.is_finite() && v.fract() == 0.0 && v >= 0.0 && v <= f64::from(u32::MAX) {
                // Exact: integral and in range.
                Ok(v as u32)
            } else {
                Err(E::custom(format!("{v} is not a whole number of pixels")))
            }
        }
    }
    deserializer.deserialize_any(PixelCount)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec_json() -> serde_json::Value {
        serde_json::json!({
            "name": "cam01", "width": 1920, "height": 1080,
            "K": [[1000.0, 0.0, 960.0], [0.0, 1000.0, 540.0], [0.0, 0.0, 1.0]],
            "distortion": {"model": "opencv", "coefficients": [0.1, -0.05, 0.001, 0.0, 0.01]},
            "rvec": [0.1, 0.2, 0.3], "t": [1.0, 2.0, 3.0], "units": "mm"
        })
    }

    #[test]
    fn parses_and_validates_a_camera_object() {
        let spec: CameraSpec = serde_json::from_value(spec_json()).unwrap();
        assert_eq!(spec.distortion.model, DistortionModel::Opencv);
        spec.validate().unwrap();
        let round_trip: CameraSpec =
            serde_json::from_str(&serde_json::to_string(&spec).unwrap()).unwrap();
        assert_eq!(round_trip, spec);
    }

    #[test]
    fn accepts_integral_float_sizes_and_missing_distortion() {
        let mut value = spec_json();
        value["width"] = serde_json::json!(1920.0);
        value.as_object_mut().unwrap().remove("distortion");
        let spec: CameraSpec = serde_json::from_value(value).unwrap();
        assert_eq!(spec.width, 1920);
        assert_eq!(spec.distortion.model, DistortionModel::None);
        let mut value = spec_json();
        value["width"] = serde_json::json!(1920.5);
        assert!(serde_json::from_value::<CameraSpec>(value).is_err());
    }

    #[test]
    fn errors_name_the_field() {
        let mut spec: CameraSpec = serde_json::from_value(spec_json()).unwrap();
        spec.intrinsics[0][0] = -1.0;
        let err = spec.validate().unwrap_err().within("cameras[2]");
        assert_eq!(err.field(), Some("cameras[2].K"));

        let mut spec: CameraSpec = serde_json::from_value(spec_json()).unwrap();
        spec.distortion.coefficients.push(0.0);
        assert_eq!(
            spec.validate().unwrap_err().field(),
            Some("distortion.coefficients")
        );

        let mut spec: CameraSpec = serde_json::from_value(spec_json()).unwrap();
        spec.rotation = Some([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);
        assert_eq!(spec.validate().unwrap_err().field(), Some("R"));

        let mut spec: CameraSpec = serde_json::from_value(spec_json()).unwrap();
        spec.rvec = None;
        spec.rotation = Some([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]);
        assert!(spec
            .validate()
            .unwrap_err()
            .to_string()
            .contains("reflection"));

        let mut spec: CameraSpec = serde_json::from_value(spec_json()).unwrap();
        spec.translation[1] = f64::NAN;
        assert_eq!(spec.validate().unwrap_err().field(), Some("t"));
    }

    #[test]
    fn duplicate_names_are_rejected_with_both_indices() {
        let spec: CameraSpec = serde_json::from_value(spec_json()).unwrap();
        let err = cameras_from_specs(&[spec.clone(), spec]).unwrap_err();
        assert_eq!(err.field(), Some("cameras[1].name"));
        assert!(err.to_string().contains("cameras[0]"));
    }
}
