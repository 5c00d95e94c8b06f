//! The fusion calibration of a compiler model (`<model>.fusion.json` beside it),
//! fitted on synthetic validation data so the fused answer is honest (`upose3d eval
//! --compiler-sigma-scale / --compiler-covariance-scale`, the model card): the
//! temperature its sigmas get in the MLE, and the factor on the fused covariance.
//! The compiler's keypoints are made from the same image keypoints the image branch
//! uses, so adding both branches' information counts shared evidence twice; the
//! covariance factor gives that information back. Absent file: both 1.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// File format tag.
pub const FUSION_FORMAT: &str = "upose3d-compiler-fusion-v1";
/// Suffix of the calibration beside `<model>.onnx`.
pub const FUSION_SUFFIX: &str = ".fusion.json";

/// What `<model>.fusion.json` holds: the scale and how it was fitted.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct FusionCalibration {
    pub format: String,
    /// Every compiler sigma is multiplied by this in the MLE (≥ 1 inflates).
    pub compiler_sigma_scale: f64,
    /// The fused (`upose3d`) covariance is multiplied by this.
    #[serde(default = "unit")]
    pub covariance_scale: f64,
    /// The same for trajectories (`acceleration_sd`), whose prior adds temporal
    /// evidence on top of what a multi-frame compiler already drew from the same
    /// frames; absent: `covariance_scale`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub temporal_covariance_scale: Option<f64>,
    /// Where and how it was fitted (free text and figures, for the model card).
    #[serde(default)]
    pub fitted_on: serde_json::Value,
}

fn unit() -> f64 {
    1.0
}

/// The factors of a calibration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fusion {
    pub sigma_scale: f64,
    pub covariance_scale: f64,
    pub temporal_covariance_scale: f64,
}

impl Default for Fusion {
    fn default() -> Self {
        Self {
            sigma_scale: 1.0,
            covariance_scale: 1.0,
            temporal_covariance_scale: 1.0,
        }
    }
}

/// `<dir>/<model>.fusion.json` for `<dir>/<model>.onnx`.
pub fn fusion_path(model_path: &Path) -> PathBuf {
    let stem = model_path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    model_path.with_file_name(format!("{stem}{FUSION_SUFFIX}"))
}

/// The model's calibration: both factors 1 without a file; an error for a file that
/// is unreadable, of another format, or with a factor that is not a finite positive number.
pub fn calibration(model_path: &Path) -> Result<Fusion, String> {
    let path = fusion_path(model_path);
    let text = match std::fs::read_to_string(&path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Fusion::default()),
        Err(e) => return Err(format!("{}: {e}", path.display())),
    };
    let calibration: FusionCalibration =
        serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
    if calibration.format != FUSION_FORMAT {
        return Err(format!(
            "{}: format `{}`, expected `{FUSION_FORMAT}`",
            path.display(),
            calibration.format
        ));
    }
    let temporal = calibration
        .temporal_covariance_scale
        .unwrap_or(calibration.covariance_scale);
    for (name, value) in [
        ("compiler_sigma_scale", calibration.compiler_sigma_scale),
        ("covariance_scale", calibration.covariance_scale),
        ("temporal_covariance_scale", temporal),
    ] {
        if !(value.is_finite() && value > 0.0) {
            return Err(format!(
                "{}: {name} {value} is not a positive number",
                path.display()
            ));
        }
    }
    Ok(Fusion {
        sigma_scale: calibration.compiler_sigma_scale,
        covariance_scale: calibration.covariance_scale,
        temporal_covariance_scale: temporal,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, text: &str) -> PathBuf {
        let model = dir.join("m.onnx");
        std::fs::write(dir.join("m.fusion.json"), text).expect("write");
        model
    }

    #[test]
    fn no_file_means_no_temperature() {
        let dir = tempfile::tempdir().expect("tempdir");
        assert_eq!(
            calibration(&dir.path().join("m.onnx")),
            Ok(Fusion::default())
        );
    }

    #[test]
    fn the_scale_is_read_and_bad_files_are_errors() {
        let dir = tempfile::tempdir().expect("tempdir");
        let good = format!(r#"{{"format": "{FUSION_FORMAT}", "compiler_sigma_scale": 2.5}}"#);
        let read = calibration(&write(dir.path(), &good)).expect("valid");
        assert_eq!((read.sigma_scale, read.covariance_scale), (2.5, 1.0));
        let both = format!(
            r#"{{"format": "{FUSION_FORMAT}", "compiler_sigma_scale": 1, "covariance_scale": 4}}"#
        );
        let read = calibration(&write(dir.path(), &both)).expect("valid");
        assert_eq!((read.sigma_scale, read.covariance_scale), (1.0, 4.0));
        assert_eq!(
            read.temporal_covariance_scale, 4.0,
            "defaults to covariance_scale"
        );
        let path = write(
            dir.path(),
            &format!(
                r#"{{"format": "{FUSION_FORMAT}", "compiler_sigma_scale": 1, "covariance_scale": 2, "temporal_covariance_scale": 5}}"#
            ),
        );
        let read = calibration(&path).unwrap();
        assert_eq!(
            (read.covariance_scale, read.temporal_covariance_scale),
            (2.0, 5.0)
        );
        for bad in [
            r#"{"format": "other", "compiler_sigma_scale": 2.5}"#.to_string(),
            format!(r#"{{"format": "{FUSION_FORMAT}", "compiler_sigma_scale": -1}}"#),
            format!(r#"{{"format": "{FUSION_FORMAT}", "compiler_sigma_scale": 0}}"#),
            format!(
                r#"{{"format": "{FUSION_FORMAT}", "compiler_sigma_scale": 1, "covariance_scale": 0}}"#
            ),
            "not json".to_string(),
        ] {
            assert!(calibration(&write(dir.path(), &bad)).is_err(), "{bad}");
        }
    }
}
