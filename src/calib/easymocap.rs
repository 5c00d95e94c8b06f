//! OpenCV FileStorage calibrations in EasyMocap's layout: `intri.yml` and `extri.yml`
//! (or one file holding both), keyed by camera name:
//!
//! - `names`: the camera names, in order (else the `K_<name>` keys in file order);
//! - `intri.yml`: `K_<name>` (3×3), `dist_<name>` or `D_<name>` (4, 5 or 8 OpenCV
//!   coefficients, any of 1×N / N×1), `H_<name>` and `W_<name>` (image size);
//! - `extri.yml`: `R_<name>` (Rodrigues 3×1, world → camera; EasyMocap's source of truth),
//!   else `Rot_<name>` (3×3), and `T_<name>` (3×1).
//!
//! Older EasyMocap files lack `H_`/`W_`; the image size is then unknown and the import
//! fails rather than guess it (Pose2Sim guesses `2·(cx, cy)`). The format states no
//! units (EasyMocap's boards are usually in metres): `units` is `None`.

use super::opencv_yaml::{parse, parse_number, FileStorage, OpenCvMatrix, YamlValue};
use super::{opencv_coefficients, pixel_count, CalibError};
use crate::camera::{CameraSpec, DistortionModel, DistortionSpec};

const NAMES_KEY: &str = "names";
const INTRINSICS_PREFIX: &str = "K_";

pub(crate) fn import(files: &[(&str, &str)]) -> Result<Vec<CameraSpec>, CalibError> {
    let label = files
        .iter()
        .map(|(name, _)| *name)
        .collect::<Vec<_>>()
        .join(" + ");
    let mut merged = FileStorage::default();
    let mut names: Option<Vec<String>> = None;
    for (file, text) in files {
        let storage = parse(file, text)?;
        for (key, value) in storage.into_entries() {
            if key == NAMES_KEY {
                let list = name_list(file, &value)?;
                match &names {
                    Some(existing) if *existing != list => {
                        return Err(CalibError::invalid(
                            &label,
                            NAMES_KEY,
                            "the files list different cameras",
                        ))
                    }
                    _ => names = Some(list),
                }
            } else if !merged.insert(key.clone(), value) {
                return Err(CalibError::invalid(
                    &label,
                    &key,
                    "defined in more than one file",
                ));
            }
        }
    }
    let names = names.unwrap_or_else(|| {
        merged
            .entries()
            .iter()
            .filter_map(|(key, _)| key.strip_prefix(INTRINSICS_PREFIX).map(str::to_owned))
            .collect()
    });
    if names.len() > super::MAX_CAMERAS {
        return Err(CalibError::TooManyCameras {
            file: label,
            count: names.len(),
            limit: super::MAX_CAMERAS,
        });
    }
    names
        .iter()
        .map(|name| camera_spec(&label, &merged, name))
        .collect()
}

fn name_list(file: &str, value: &YamlValue) -> Result<Vec<String>, CalibError> {
    match value {
        YamlValue::Sequence(items) => Ok(items.clone()),
        YamlValue::Scalar(s) if s.is_empty() => Ok(Vec::new()),
        _ => Err(CalibError::invalid(
            file,
            NAMES_KEY,
            "must be a list of camera names",
        )),
    }
}

fn camera_spec(file: &str, storage: &FileStorage, name: &str) -> Result<CameraSpec, CalibError> {
    let key = |prefix: &str| format!("{prefix}{name}");
    let intrinsics = matrix_of(file, storage, &key(INTRINSICS_PREFIX), 3, 3)?;
    let coefficients = match (storage.get(&key("dist_")), storage.get(&key("D_"))) {
        (Some(value), _) => vector_of(file, &key("dist_"), value)?,
        (None, Some(value)) => vector_of(file, &key("D_"), value)?,
        (None, None) => {
            return Err(CalibError::invalid(
                file,
                key("dist_"),
                "missing (no dist_ or D_ entry)",
            ))
        }
    };
    let width = scalar_of(file, storage, &key("W_"))?;
    let height = scalar_of(file, storage, &key("H_"))?;
    let (rotation, rvec) = match storage.get(&key("R_")) {
        Some(YamlValue::Matrix(m)) if m.rows * m.cols == 3 => {
            (None, Some([m.data[0], m.data[1], m.data[2]]))
        }
        Some(YamlValue::Matrix(m)) if m.rows == 3 && m.cols == 3 => (Some(rows_of(m)), None),
        Some(_) => {
            return Err(CalibError::invalid(
                file,
                key("R_"),
                "must be a 3x1 Rodrigues vector or a 3x3 matrix",
            ))
        }
        None => (
            Some(rows_of(&matrix_of(file, storage, &key("Rot_"), 3, 3)?)),
            None,
        ),
    };
    let translation = vector_of(file, &key("T_"), required(file, storage, &key("T_"))?)?;
    let translation: [f64; 3] = translation
        .try_into()
        .map_err(|_| CalibError::invalid(file, key("T_"), "must have 3 values"))?;
    Ok(CameraSpec {
        name: name.to_owned(),
        width: pixel_count(file, &key("W_"), width)?,
        height: pixel_count(file, &key("H_"), height)?,
        intrinsics: rows_of(&intrinsics),
        distortion: DistortionSpec {
            model: DistortionModel::Opencv,
            coefficients: opencv_coefficients(coefficients),
        },
        rotation,
        rvec,
        translation,
        units: None,
    })
}

fn required<'a>(
    file: &str,
    storage: &'a FileStorage,
    key: &str,
) -> Result<&'a YamlValue, CalibError> {
    storage
        .get(key)
        .ok_or_else(|| CalibError::invalid(file, key, "missing"))
}

fn matrix_of(
    file: &str,
    storage: &FileStorage,
    key: &str,
    rows: usize,
    cols: usize,
) -> Result<OpenCvMatrix, CalibError> {
    match required(file, storage, key)? {
        YamlValue::Matrix(m) if m.rows == rows && m.cols == cols => Ok(m.clone()),
        _ => Err(CalibError::invalid(
            file,
            key,
            format!("must be a {rows}x{cols} !!opencv-matrix"),
        )),
    }
}

/// A 1×N or N×1 matrix (or a flow sequence) as a vector.
fn vector_of(file: &str, key: &str, value: &YamlValue) -> Result<Vec<f64>, CalibError> {
    match value {
        YamlValue::Matrix(m) if m.rows == 1 || m.cols == 1 => Ok(m.data.clone()),
        YamlValue::Sequence(items) => items
            .iter()
            .map(|item| {
                parse_number(item).ok_or_else(|| {
                    CalibError::invalid(file, key, format!("'{item}' is not a number"))
                })
            })
            .collect(),
        _ => Err(CalibError::invalid(
            file,
            key,
            "must be a vector (1xN or Nx1 matrix)",
        )),
    }
}

/// A numeric scalar (`H_01: 1080`, or a 1×1 matrix).
fn scalar_of(file: &str, storage: &FileStorage, key: &str) -> Result<f64, CalibError> {
    let value = storage.get(key).ok_or_else(|| {
        CalibError::invalid(
            file,
            key,
            "missing: the image size is required and is not guessed",
        )
    })?;
    match value {
        YamlValue::Scalar(text) => parse_number(text)
            .ok_or_else(|| CalibError::invalid(file, key, format!("'{text}' is not a number"))),
        YamlValue::Matrix(m) if m.data.len() == 1 => Ok(m.data[0]),
        _ => Err(CalibError::invalid(file, key, "must be a number")),
    }
}

fn rows_of(m: &OpenCvMatrix) -> [[f64; 3]; 3] {
    std::array::from_fn(|i| {
        std::array::from_fn(|j| m.data.get(i * m.cols + j).copied().unwrap_or(0.0))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const INTRI: &str = "%YAML:1.0\n---\nnames:\n  - \"1\"\nK_1: !!opencv-matrix\n  rows: 3\n  cols: 3\n  dt: d\n  data: [1000.0, 0.0, 640.0, 0.0, 1000.0, 360.0, 0.0, 0.0, 1.0]\nH_1: 720\nW_1: 1280\nD_1: !!opencv-matrix\n  rows: 5\n  cols: 1\n  dt: d\n  data: [0.1, -0.01, 0.0, 0.0, 0.0]\n";
    const EXTRI: &str = "%YAML:1.0\n---\nnames:\n  - \"1\"\nR_1: !!opencv-matrix\n  rows: 3\n  cols: 1\n  dt: d\n  data: [0.0, 0.1, 0.0]\nT_1: !!opencv-matrix\n  rows: 3\n  cols: 1\n  dt: d\n  data: [0.0, 0.0, 3.0]\n";

    #[test]
    fn merges_intrinsics_and_extrinsics() {
        let cameras = import(&[("extri.yml", EXTRI), ("intri.yml", INTRI)]).unwrap();
        assert_eq!(cameras.len(), 1);
        assert_eq!(cameras[0].name, "1");
        assert_eq!((cameras[0].width, cameras[0].height), (1280, 720));
        assert_eq!(cameras[0].rvec, Some([0.0, 0.1, 0.0]));
        assert_eq!(cameras[0].units, None);
    }

    #[test]
    fn missing_pieces_are_named() {
        let err = import(&[("intri.yml", INTRI)]).unwrap_err().to_string();
        assert!(err.contains("Rot_1"), "{err}");
        let no_size = INTRI.replace("H_1: 720\n", "");
        let err = import(&[("intri.yml", &no_size), ("extri.yml", EXTRI)])
            .unwrap_err()
            .to_string();
        assert!(err.contains("H_1") && err.contains("not guessed"), "{err}");
        let other_names = EXTRI.replace("- \"1\"", "- \"2\"");
        assert!(import(&[("intri.yml", INTRI), ("extri.yml", &other_names)]).is_err());
    }
}
