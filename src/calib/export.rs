//! Calibration export: a rig written back as the native JSON camera objects or as
//! anipose / Pose2Sim TOML (what `upose3d refine-rig` writes), in a form the
//! importers of this module read back to the same cameras.

use std::fmt::Write as _;

use nalgebra::{Matrix3, Rotation3};

use super::{CalibError, CalibFormat};
use crate::camera::{CameraSpec, DistortionModel};

/// Coefficients anipose writes for OpenCV lenses (`k1, k2, p1, p2`); more only when set.
const ANIPOSE_OPENCV_COEFFICIENTS: usize = 4;

/// The file text of `specs` in `format` (`json`, `toml` or `pose2sim`).
pub fn export(format: CalibFormat, specs: &[CameraSpec]) -> Result<String, CalibError> {
    match format {
        CalibFormat::Json => Ok(to_json(specs)),
        CalibFormat::Toml | CalibFormat::Pose2Sim => Ok(to_toml(specs)),
        other => Err(CalibError::Unsupported {
            message: format!(
                "writing {} calibrations is not supported; write json or toml (anipose / Pose2Sim)",
                other.name()
            ),
        }),
    }
}

/// `{"cameras": [...]}` with rotations as matrices.
pub fn to_json(specs: &[CameraSpec]) -> String {
    let mut text = serde_json::to_string_pretty(&serde_json::json!({ "cameras": specs }))
        .unwrap_or_else(|_| "{\"cameras\": []}".into());
    text.push('\n');
    text
}

/// anipose / Pose2Sim TOML: one table per camera (Rodrigues rotation), units in
/// `[metadata]` when the rig states them.
pub fn to_toml(specs: &[CameraSpec]) -> String {
    let mut text = String::new();
    for (i, spec) in specs.iter().enumerate() {
        let section = toml_key(&spec.name, i);
        let k = &spec.intrinsics;
        let rotation = rodrigues(spec);
        let fisheye = spec.distortion.model == DistortionModel::Fisheye;
        let _ = writeln!(text, "[{section}]");
        let _ = writeln!(text, "name = {}", toml_string(&spec.name));
        let _ = writeln!(
            text,
            "size = [ {:.1}, {:.1}]",
            f64::from(spec.width),
            f64::from(spec.height)
        );
        let _ = writeln!(
            text,
            "matrix = [ [ {}, {}, {}], [ {}, {}, {}], [ {}, {}, {}]]",
            k[0][0], k[0][1], k[0][2], k[1][0], k[1][1], k[1][2], k[2][0], k[2][1], k[2][2]
        );
        let _ = writeln!(text, "distortions = [ {}]", join(&toml_coefficients(spec)));
        let _ = writeln!(text, "rotation = [ {}]", join(&rotation));
        let _ = writeln!(text, "translation = [ {}]", join(&spec.translation));
        let _ = writeln!(text, "fisheye = {fisheye}");
        text.push('\n');
    }
    text.push_str("[metadata]\nadjusted = true\nerror = 0.0\n");
    if let Some(units) = specs.iter().find_map(|s| s.units.as_deref()) {
        let _ = writeln!(text, "units = {}", toml_string(units));
    }
    text
}

fn rodrigues(spec: &CameraSpec) -> [f64; 3] {
    match (&spec.rotation, &spec.rvec) {
        (Some(r), _) => {
            let matrix = Matrix3::from_fn(|i, j| r[i][j]);
            Rotation3::from_matrix(&matrix).scaled_axis().into()
        }
        (None, Some(rvec)) => *rvec,
        (None, None) => [0.0; 3],
    }
}

/// anipose's coefficient list: 4 for fisheye and for OpenCV lenses without `k3`…`k6`.
fn toml_coefficients(spec: &CameraSpec) -> Vec<f64> {
    let coefficients = &spec.distortion.coefficients;
    match spec.distortion.model {
        DistortionModel::None => vec![0.0; ANIPOSE_OPENCV_COEFFICIENTS],
        DistortionModel::Fisheye => coefficients.clone(),
        DistortionModel::Opencv => {
            let extra_zero = coefficients
                .iter()
                .skip(ANIPOSE_OPENCV_COEFFICIENTS)
                .all(|c| *c == 0.0);
            if extra_zero {
                let mut short: Vec<f64> = coefficients
                    .iter()
                    .take(ANIPOSE_OPENCV_COEFFICIENTS)
                    .copied()
                    .collect();
                short.resize(ANIPOSE_OPENCV_COEFFICIENTS, 0.0);
                short
            } else {
                coefficients.clone()
            }
        }
    }
}

fn join(values: &[f64]) -> String {
    values
        .iter()
        .map(|v| format!("{v:?}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// The table name: the camera's name when it is a bare TOML key, else `cam_N`.
fn toml_key(name: &str, index: usize) -> String {
    let bare = !name.is_empty()
        && name != "metadata"
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
    if bare {
        name.to_string()
    } else {
        format!("cam_{:02}", index + 1)
    }
}

fn toml_string(value: &str) -> String {
    toml::Value::String(value.to_string()).to_string()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{Camera, DistortionSpec};
    use nalgebra::Vector3;

    fn spec(name: &str, model: DistortionModel, coefficients: Vec<f64>) -> CameraSpec {
        CameraSpec {
            name: name.into(),
            width: 1088,
            height: 1920,
            intrinsics: [[1681.2, 0.0, 532.9], [0.0, 1681.0, 948.1], [0.0, 0.0, 1.0]],
            distortion: DistortionSpec {
                model,
                coefficients,
            },
            rotation: None,
            rvec: Some([1.688, 1.048, -0.419]),
            translation: [0.321, 0.956, 2.89],
            units: Some("m".into()),
        }
    }

    fn same_projection(a: &CameraSpec, b: &CameraSpec) {
        let (a, b) = (
            Camera::from_spec(a).expect("a"),
            Camera::from_spec(b).expect("b"),
        );
        for point in [Vector3::new(0.1, 0.2, 0.3), Vector3::new(-0.5, 0.4, 1.2)] {
            let (pa, pb) = (a.project(&point).expect("a"), b.project(&point).expect("b"));
            assert!((pa - pb).norm() < 1e-9, "{pa} vs {pb}");
        }
        assert_eq!(a.name(), b.name());
        assert_eq!(
            (a.width(), a.height(), a.units()),
            (b.width(), b.height(), b.units())
        );
    }

    #[test]
    fn toml_and_json_read_back_to_the_same_cameras() {
        let specs = vec![
            spec(
                "cam_01",
                DistortionModel::Opencv,
                vec![-0.0007, 0.0021, 9.5e-6, 1.1e-5, 0.0],
            ),
            spec(
                "cam 2",
                DistortionModel::Opencv,
                vec![-0.1, 0.02, 0.001, 0.0, 0.003],
            ),
            spec(
                "fish",
                DistortionModel::Fisheye,
                vec![0.01, -0.002, 0.0003, 0.0],
            ),
        ];
        for format in [CalibFormat::Toml, CalibFormat::Json] {
            let text = export(format, &specs).expect("export");
            let back = super::super::import(format, &[("out", text.as_bytes())]).expect("import");
            assert_eq!(back.len(), specs.len());
            for (a, b) in specs.iter().zip(&back) {
                same_projection(a, b);
            }
        }
    }

    #[test]
    fn formats_without_a_writer_are_refused() {
        let error = export(CalibFormat::Qualisys, &[]).expect_err("no writer");
        assert!(error.to_string().contains("json or toml"), "{error}");
    }
}
