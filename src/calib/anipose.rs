//! anipose / Pose2Sim TOML calibrations.
//!
//! ```toml
//! [cam_01]
//! name = "cam_01"
//! size = [ 1088.0, 1920.0]                       # width, height
//! matrix = [ [ fx, 0.0, cx], [ 0.0, fy, cy], [ 0.0, 0.0, 1.0]]
//! distortions = [ k1, k2, p1, p2]                # (+ k3); 4 for fisheye
//! rotation = [ rx, ry, rz]                       # Rodrigues, world -> camera
//! translation = [ tx, ty, tz]                    # world -> camera
//! fisheye = false
//!
//! [metadata]
//! adjusted = false
//! error = 0.0
//! ```
//!
//! Every table except `[metadata]` is a camera, in file order. The format has no unit
//! field: anipose writes the unit of its board's square size (often mm), Pose2Sim
//! always metres. A `units` key, in `[metadata]` or in a camera table, wins; otherwise
//! the caller's default applies (`None` for `toml`, `"m"` for `pose2sim`).

use super::{opencv_coefficients, pixel_count, CalibError};
use crate::camera::{CameraSpec, DistortionModel, DistortionSpec};

const METADATA_TABLE: &str = "metadata";

pub(crate) fn import(
    file: &str,
    text: &str,
    default_units: Option<&str>,
) -> Result<Vec<CameraSpec>, CalibError> {
    let document: toml::Table = text
        .parse()
        .map_err(|e: toml::de::Error| CalibError::syntax(file, format!("invalid TOML: {e}")))?;
    let metadata_units = match document.get(METADATA_TABLE) {
        Some(toml::Value::Table(metadata)) => {
            optional_string(file, METADATA_TABLE, metadata, "units")?
        }
        Some(_) => return Err(CalibError::invalid(file, METADATA_TABLE, "must be a table")),
        None => None,
    };
    let units = metadata_units.or(default_units.map(str::to_owned));
    document
        .iter()
        .filter(|(key, _)| key.as_str() != METADATA_TABLE)
        .map(|(key, value)| match value {
            toml::Value::Table(table) => camera_spec(file, key, table, units.as_deref()),
            _ => Err(CalibError::invalid(
                file,
                key.as_str(),
                "expected a camera table ([cam_N]) or [metadata]",
            )),
        })
        .collect()
}

fn camera_spec(
    file: &str,
    section: &str,
    table: &toml::Table,
    units: Option<&str>,
) -> Result<CameraSpec, CalibError> {
    let field = |name: &str| format!("[{section}].{name}");
    let name = optional_string(file, section, table, "name")?.unwrap_or_else(|| section.to_owned());
    let size: [f64; 2] = fixed_numbers(
        file,
        &field("size"),
        required(file, section, table, "size")?,
    )?;
    let matrix_rows: [toml::Value; 3] = fixed_values(
        file,
        &field("matrix"),
        required(file, section, table, "matrix")?,
    )?;
    let mut intrinsics = [[0.0; 3]; 3];
    for (row, value) in intrinsics.iter_mut().zip(&matrix_rows) {
        *row = fixed_numbers(file, &field("matrix"), value)?;
    }
    let fisheye = match table.get("fisheye") {
        None => false,
        Some(toml::Value::Boolean(b)) => *b,
        Some(_) => {
            return Err(CalibError::invalid(
                file,
                field("fisheye"),
                "must be true or false",
            ))
        }
    };
    let coefficients = numbers(
        file,
        &field("distortions"),
        required(file, section, table, "distortions")?,
    )?;
    let distortion = if fisheye {
        DistortionSpec {
            model: DistortionModel::Fisheye,
            coefficients,
        }
    } else {
        DistortionSpec {
            model: DistortionModel::Opencv,
            coefficients: opencv_coefficients(coefficients),
        }
    };
    let camera_units = optional_string(file, section, table, "units")?;
    Ok(CameraSpec {
        name,
        width: pixel_count(file, &field("size"), size[0])?,
        height: pixel_count(file, &field("size"), size[1])?,
        intrinsics,
        distortion,
        rotation: None,
        rvec: Some(fixed_numbers(
            file,
            &field("rotation"),
            required(file, section, table, "rotation")?,
        )?),
        translation: fixed_numbers(
            file,
            &field("translation"),
            required(file, section, table, "translation")?,
        )?,
        units: camera_units.or(units.map(str::to_owned)),
    })
}

fn required<'a>(
    file: &str,
    section: &str,
    table: &'a toml::Table,
    key: &str,
) -> Result<&'a toml::Value, CalibError> {
    table
        .get(key)
        .ok_or_else(|| CalibError::invalid(file, format!("[{section}].{key}"), "missing"))
}

fn optional_string(
    file: &str,
    section: &str,
    table: &toml::Table,
    key: &str,
) -> Result<Option<String>, CalibError> {
    match table.get(key) {
        None => Ok(None),
        Some(toml::Value::String(s)) => Ok(Some(s.clone())),
        Some(_) => Err(CalibError::invalid(
            file,
            format!("[{section}].{key}"),
            "must be a string",
        )),
    }
}

fn values<'a>(
    file: &str,
    field: &str,
    value: &'a toml::Value,
) -> Result<&'a [toml::Value], CalibError> {
    match value {
        toml::Value::Array(items) => Ok(items),
        _ => Err(CalibError::invalid(file, field, "must be an array")),
    }
}

fn fixed_values<const N: usize>(
    file: &str,
    field: &str,
    value: &toml::Value,
) -> Result<[toml::Value; N], CalibError> {
    let items = values(file, field, value)?;
    <[toml::Value; N]>::try_from(items.to_vec()).map_err(|items| {
        CalibError::invalid(
            file,
            field,
            format!("expected {N} entries, got {}", items.len()),
        )
    })
}

fn number(file: &str, field: &str, value: &toml::Value) -> Result<f64, CalibError> {
    match value {
        toml::Value::Float(f) => Ok(*f),
        // TOML integers are i64; calibration values are far inside f64's exact range.
        toml::Value::Integer(i) => Ok(*i as f64),
        _ => Err(CalibError::invalid(file, field, "entries must be numbers")),
    }
}

fn numbers(file: &str, field: &str, value: &toml::Value) -> Result<Vec<f64>, CalibError> {
    values(file, field, value)?
        .iter()
        .map(|v| number(file, field, v))
        .collect()
}

fn fixed_numbers<const N: usize>(
    file: &str,
    field: &str,
    value: &toml::Value,
) -> Result<[f64; N], CalibError> {
    let list = numbers(file, field, value)?;
    <[f64; N]>::try_from(list.as_slice()).map_err(|_| {
        CalibError::invalid(
            file,
            field,
            format!("expected {N} numbers, got {}", list.len()),
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const TWO_CAMERAS: &str = r#"
[cam_2]
size = [ 640.0, 480.0]
matrix = [ [ 500.0, 0.0, 320.0], [ 0.0, 500.0, 240.0], [ 0.0, 0.0, 1.0]]
distortions = [ 0.01, 0.0, 0.0, 0.0]
rotation = [ 0.0, 0.1, 0.0]
translation = [ 10, 0, 2000]
fisheye = false

[cam_10]
name = "fish"
size = [ 640, 480]
matrix = [ [ 300.0, 0.0, 320.0], [ 0.0, 300.0, 240.0], [ 0.0, 0.0, 1.0]]
distortions = [ 0.01, 0.0, 0.0, 0.0]
rotation = [ 0.0, -0.1, 0.0]
translation = [ -10, 0, 2000]
fisheye = true
units = "mm"

[metadata]
adjusted = false
error = 0.0
"#;

    #[test]
    fn reads_cameras_in_file_order_with_units_only_where_stated() {
        let cameras = import("calib.toml", TWO_CAMERAS, None).unwrap();
        assert_eq!(cameras.len(), 2);
        assert_eq!(cameras[0].name, "cam_2");
        assert_eq!(cameras[0].units, None);
        assert_eq!(cameras[0].distortion.coefficients.len(), 5);
        assert_eq!(cameras[1].name, "fish");
        assert_eq!(cameras[1].distortion.model, DistortionModel::Fisheye);
        assert_eq!(cameras[1].units.as_deref(), Some("mm"));
        let pose2sim = import("calib.toml", TWO_CAMERAS, Some("m")).unwrap();
        assert_eq!(pose2sim[0].units.as_deref(), Some("m"));
    }

    #[test]
    fn malformed_fields_are_named() {
        let broken = TWO_CAMERAS.replace("matrix = [ [ 500.0, 0.0, 320.0],", "matrix = [");
        let err = import("calib.toml", &broken, None).unwrap_err();
        assert!(err.to_string().contains("[cam_2].matrix"), "{err}");
        let missing = TWO_CAMERAS.replace("translation = [ 10, 0, 2000]", "");
        let err = import("calib.toml", &missing, None).unwrap_err();
        assert!(err.to_string().contains("[cam_2].translation"), "{err}");
        let fractional = TWO_CAMERAS.replace("640.0, 480.0", "640.5, 480.0");
        assert!(import("calib.toml", &fractional, None).is_err());
        assert!(import("calib.toml", "[cam", None).is_err());
        assert!(import("calib.toml", "x = 1", None).is_err());
    }
}
