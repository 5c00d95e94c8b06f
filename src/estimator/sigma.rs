//! Keypoint uncertainty for BlazePose: the calibration that turns the heatmap's
//! local covariance into a per-axis sigma in image pixels that predicts the real
//! error scale (`<model>.sigma.json` beside the landmark model, fitted by
//! `training/scripts/calibrate_blazepose_sigma.py`; `docs/blazepose.md` §4).

use std::path::{Path, PathBuf};

use nalgebra::{Matrix2, Vector2};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::landmarks::{Landmark, LANDMARK_INPUT};
use super::roi::Roi;

/// The `format` this server reads.
pub const CALIBRATION_FORMAT: &str = "upose3d-sigma-calibration/1";
/// File suffix of a calibration beside its model: `<stem>.sigma.json`.
pub const CALIBRATION_SUFFIX: &str = "sigma.json";

#[derive(Debug, Error)]
pub enum SigmaError {
    #[error("sigma calibration {path}: {message}")]
    Invalid { path: PathBuf, message: String },
}

/// `Σ = (scale²·Σ_heatmap + floor²·I) · max(visibility, visibility_floor)^(−2·visibility_exponent)`
/// in crop pixels², then turned and scaled into the image by the ROI.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SigmaCalibration {
    pub format: String,
    pub scale: f64,
    pub floor_crop_px: f64,
    pub visibility_floor: f64,
    pub visibility_exponent: f64,
    /// The kernel the calibration was fitted with; must be the server's.
    pub heatmap_kernel: usize,
    /// Where the numbers come from (free text, shown in `/v1/models`).
    #[serde(default)]
    pub fitted_on: String,
}

impl SigmaCalibration {
    /// The heatmap's own spread, uncalibrated (scale 1, no floor, no visibility term).
    pub fn uncalibrated() -> Self {
        Self {
            format: CALIBRATION_FORMAT.into(),
            scale: 1.0,
            floor_crop_px: 0.0,
            visibility_floor: 1.0,
            visibility_exponent: 0.0,
            heatmap_kernel: super::landmarks::HEATMAP_KERNEL,
            fitted_on: "uncalibrated heatmap spread".into(),
        }
    }

    /// Reads and checks a calibration file.
    pub fn from_file(path: &Path) -> Result<Self, SigmaError> {
        let fail = |message: String| SigmaError::Invalid {
            path: path.to_path_buf(),
            message,
        };
        let text = std::fs::read_to_string(path).map_err(|e| fail(e.to_string()))?;
        let calibration: Self = serde_json::from_str(&text).map_err(|e| fail(e.to_string()))?;
        calibration.validate().map_err(fail)?;
        Ok(calibration)
    }

    fn validate(&self) -> Result<(), String> {
        if self.format != CALIBRATION_FORMAT {
            return Err(format!(
                "format `{}`, this server reads `{CALIBRATION_FORMAT}`",
                self.format
            ));
        }
        if self.heatmap_kernel != super::landmarks::HEATMAP_KERNEL {
            return Err(format!(
                "fitted with heatmap kernel {}, the server refines with {}",
                self.heatmap_kernel,
                super::landmarks::HEATMAP_KERNEL
            ));
        }
        let positive = [self.scale, self.visibility_floor];
        if positive.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
            return Err("scale and visibility_floor must be finite and > 0".into());
        }
        if !(self.floor_crop_px.is_finite() && self.floor_crop_px >= 0.0)
            || !self.visibility_exponent.is_finite()
        {
            return Err("floor_crop_px must be finite and ≥ 0, visibility_exponent finite".into());
        }
        Ok(())
    }

    /// The calibrated covariance in crop pixels².
    pub fn covariance_in_crop(&self, landmark: &Landmark) -> Matrix2<f64> {
        let visibility = landmark.visibility.max(self.visibility_floor);
        let inflation = visibility.powf(-2.0 * self.visibility_exponent);
        (landmark.covariance_in_crop * self.scale.powi(2)
            + Matrix2::identity() * self.floor_crop_px.powi(2))
            * inflation
    }

    /// Per-axis sigma in image pixels: `sqrt(diag)` of the covariance carried into the image.
    pub fn sigma_in_image(&self, landmark: &Landmark, roi: &Roi) -> Vector2<f64> {
        axis_sigma(&roi.image_covariance(
            &self.covariance_in_crop(landmark),
            LANDMARK_INPUT,
            LANDMARK_INPUT,
        ))
    }
}

/// `sqrt` of a covariance's diagonal.
pub fn axis_sigma(covariance: &Matrix2<f64>) -> Vector2<f64> {
    Vector2::new(covariance[(0, 0)].sqrt(), covariance[(1, 1)].sqrt())
}

/// `models/<stem>.sigma.json` for `models/<stem>.onnx`.
pub fn calibration_path(model_path: &Path) -> PathBuf {
    model_path.with_extension(CALIBRATION_SUFFIX)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn landmark(visibility: f64) -> Landmark {
        Landmark {
            xy: Vector2::zeros(),
            z: 0.0,
            visibility,
            presence: 1.0,
            refined: true,
            covariance_in_crop: Matrix2::new(4.0, 0.0, 0.0, 9.0),
        }
    }

    fn calibration() -> SigmaCalibration {
        SigmaCalibration {
            scale: 2.0,
            floor_crop_px: 3.0,
            visibility_floor: 0.05,
            visibility_exponent: 0.5,
            ..SigmaCalibration::uncalibrated()
        }
    }

    #[test]
    fn scale_floor_and_visibility_combine_as_documented() {
        let c = calibration();
        let full = c.covariance_in_crop(&landmark(1.0));
        assert!((full - Matrix2::new(16.0 + 9.0, 0.0, 0.0, 36.0 + 9.0)).norm() < 1e-12);
        // Visibility 0.25, exponent 0.5: variance × 4.
        let dim = c.covariance_in_crop(&landmark(0.25));
        assert!((dim - full * 4.0).norm() < 1e-9);
        // Below the floor, the floor applies.
        assert_eq!(
            c.covariance_in_crop(&landmark(0.0)),
            c.covariance_in_crop(&landmark(0.05))
        );
    }

    #[test]
    fn image_sigma_scales_with_the_roi() {
        let roi = Roi {
            centre: [0.0, 0.0],
            width: 512.0,
            height: 512.0,
            rotation: 0.0,
        };
        let sigma = SigmaCalibration::uncalibrated().sigma_in_image(&landmark(1.0), &roi);
        assert!((sigma - Vector2::new(4.0, 6.0)).norm() < 1e-12);
    }

    #[test]
    fn bad_files_are_refused_with_their_path() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("m.sigma.json");
        let mut wrong = serde_json::to_value(calibration()).expect("json");
        wrong["scale"] = serde_json::json!(-1.0);
        std::fs::write(&path, wrong.to_string()).expect("write");
        let err = SigmaCalibration::from_file(&path).expect_err("negative scale");
        assert!(err.to_string().contains("m.sigma.json"), "{err}");
        std::fs::write(&path, serde_json::to_string(&calibration()).expect("json")).expect("write");
        assert_eq!(
            SigmaCalibration::from_file(&path).expect("valid"),
            calibration()
        );
    }

    #[test]
    fn the_calibration_sits_beside_its_model() {
        assert_eq!(
            calibration_path(Path::new("models/blazepose-landmark-full.onnx")),
            PathBuf::from("models/blazepose-landmark-full.sigma.json")
        );
    }
}
