//! CMU Panoptic Studio calibrations (`calibration_<sequence>.json`):
//!
//! ```json
//! {"calibDataSource": "160906_calib_norm",
//!  "cameras": [{"name": "00_00", "type": "hd", "resolution": [1920, 1080],
//!               "panel": 0, "node": 0,
//!               "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
//!               "distCoef": [k1, k2, p1, p2, k3],
//!               "R": [[...], [...], [...]], "t": [[tx], [ty], [tz]]}, ...]}
//! ```
//!
//! `R`, `t` map world to camera (`x = R X + t`, as the Panoptic toolbox's
//! `projectPoints`), `t` in cm, the dataset's unit; `resolution` is `[width, height]`;
//! `distCoef` are OpenCV's `[k1, k2, p1, p2, k3]`. Every camera is imported (VGA
//! `01_01`…, HD `00_00`…, Kinect `50_01`…); callers pick the ones they have images for.

use serde::Deserialize;

use super::{opencv_coefficients, pixel_count, CalibError};
use crate::camera::{CameraSpec, DistortionModel, DistortionSpec};

/// The Panoptic dataset's world unit.
pub const PANOPTIC_UNITS: &str = "cm";

#[derive(Deserialize)]
struct PanopticCalibration {
    cameras: Vec<serde_json::Value>,
}

#[derive(Deserialize)]
#[serde(rename_all = "camelCase")]
struct PanopticCamera {
    name: String,
    resolution: [f64; 2],
    #[serde(rename = "K")]
    intrinsics: [[f64; 3]; 3],
    dist_coef: Vec<f64>,
    #[serde(rename = "R")]
    rotation: [[f64; 3]; 3],
    #[serde(rename = "t")]
    translation: Translation,
}

/// `t` is a 3×1 nested list in the dataset; a flat list is accepted too.
#[derive(Deserialize)]
#[serde(untagged)]
enum Translation {
    Column([[f64; 1]; 3]),
    Flat([f64; 3]),
}

impl Translation {
    fn vector(&self) -> [f64; 3] {
        match self {
            Translation::Column(c) => [c[0][0], c[1][0], c[2][0]],
            Translation::Flat(v) => *v,
        }
    }
}

pub(crate) fn import(file: &str, text: &str) -> Result<Vec<CameraSpec>, CalibError> {
    let calibration: PanopticCalibration = serde_json::from_str(text)
        .map_err(|e| CalibError::syntax(file, format!("not a Panoptic calibration: {e}")))?;
    if calibration.cameras.len() > super::MAX_CAMERAS {
        return Err(CalibError::TooManyCameras {
            file: file.to_owned(),
            count: calibration.cameras.len(),
            limit: super::MAX_CAMERAS,
        });
    }
    calibration
        .cameras
        .iter()
        .enumerate()
        .map(|(index, value)| {
            let field = format!("cameras[{index}]");
            let camera = PanopticCamera::deserialize(value)
                .map_err(|e| CalibError::invalid(file, &field, e.to_string()))?;
            Ok(CameraSpec {
                width: pixel_count(file, &format!("{field}.resolution"), camera.resolution[0])?,
                height: pixel_count(file, &format!("{field}.resolution"), camera.resolution[1])?,
                name: camera.name,
                intrinsics: camera.intrinsics,
                distortion: DistortionSpec {
                    model: DistortionModel::Opencv,
                    coefficients: opencv_coefficients(camera.dist_coef),
                },
                rotation: Some(camera.rotation),
                rvec: None,
                translation: camera.translation.vector(),
                units: Some(PANOPTIC_UNITS.to_owned()),
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn malformed_cameras_are_named() {
        let text = r#"{"cameras": [{"name": "00_00", "resolution": [1920, 1080]}]}"#;
        let err = import("calibration.json", text).unwrap_err().to_string();
        assert!(err.contains("cameras[0]"), "{err}");
        assert!(import("calibration.json", "[]").is_err());
    }
}
