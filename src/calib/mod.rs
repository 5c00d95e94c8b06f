//! Calibration importers: real-world calibration files → `Vec<CameraSpec>`.
//!
//! Formats ([`CalibFormat`]), each documented in its module:
//!
//! | name | files | units |
//! |---|---|---|
//! | `json` | native `{"cameras": [Camera, ...]}` (optional top-level `"units"`) or a bare list | as written |
//! | `toml` | anipose / Pose2Sim TOML (`[cam_N]` with `matrix`, `distortions`, Rodrigues `rotation`, `translation`) | `units` key if present, else not stated |
//! | `pose2sim` | the same TOML, written by Pose2Sim | metres (Pose2Sim always writes metres) unless a `units` key says otherwise |
//! | `qualisys` | Qualisys QTM `.qca.txt` XML | mm (QTM's unit) |
//! | `opencv` | OpenCV FileStorage YAML, EasyMocap `intri.yml` + `extri.yml` | not stated |
//! | `panoptic` | CMU Panoptic `calibration_<seq>.json` | cm |
//!
//! Units are carried, never guessed: where a format does not fix them and the file
//! does not say, `units` is `None`. Every importer returns validated cameras (the
//! checks of `Camera::from_spec`) and rejects hostile input with an error, never a
//! panic: input size, camera count and nesting are bounded.

mod anipose;
mod easymocap;
mod export;
mod native;
mod opencv_yaml;
mod panoptic;
mod qualisys;

pub use export::{export, to_json, to_toml};

use crate::camera::{cameras_from_specs, CameraError, CameraSpec};

/// Largest accepted calibration file, bytes.
pub const MAX_CALIBRATION_BYTES: usize = 16 << 20;
/// Most cameras in one calibration (CMU Panoptic has 521).
pub const MAX_CAMERAS: usize = 1024;

/// A calibration file format.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum CalibFormat {
    /// The native JSON camera objects.
    Json,
    /// anipose-style TOML; units not stated unless the file has a `units` key.
    Toml,
    /// anipose-style TOML written by Pose2Sim: metres.
    Pose2Sim,
    /// Qualisys `.qca.txt` XML: mm.
    Qualisys,
    /// OpenCV FileStorage YAML (EasyMocap `intri.yml` + `extri.yml`).
    OpenCv,
    /// CMU Panoptic `calibration_*.json`: cm.
    Panoptic,
}

impl CalibFormat {
    /// Every format.
    pub const ALL: [CalibFormat; 6] = [
        CalibFormat::Json,
        CalibFormat::Toml,
        CalibFormat::Pose2Sim,
        CalibFormat::Qualisys,
        CalibFormat::OpenCv,
        CalibFormat::Panoptic,
    ];

    /// The format of a name (case-insensitive): `json`, `toml` (`anipose`), `pose2sim`,
    /// `qualisys` (`qca`), `opencv` (`easymocap`, `yaml`, `yml`), `panoptic`.
    pub fn from_name(name: &str) -> Result<Self, CalibError> {
        let format = match name.trim().to_ascii_lowercase().as_str() {
            "json" | "native" => CalibFormat::Json,
            "toml" | "anipose" => CalibFormat::Toml,
            "pose2sim" => CalibFormat::Pose2Sim,
            "qualisys" | "qca" => CalibFormat::Qualisys,
            "opencv" | "easymocap" | "yaml" | "yml" => CalibFormat::OpenCv,
            "panoptic" | "cmu-panoptic" | "cmu_panoptic" => CalibFormat::Panoptic,
            _ => {
                return Err(CalibError::UnknownFormat {
                    name: name.chars().take(64).collect(),
                })
            }
        };
        Ok(format)
    }

    /// The canonical name (`from_name(f.name()) == f`).
    pub fn name(self) -> &'static str {
        match self {
            CalibFormat::Json => "json",
            CalibFormat::Toml => "toml",
            CalibFormat::Pose2Sim => "pose2sim",
            CalibFormat::Qualisys => "qualisys",
            CalibFormat::OpenCv => "opencv",
            CalibFormat::Panoptic => "panoptic",
        }
    }

    /// The units a format fixes, if it does.
    pub fn default_units(self) -> Option<&'static str> {
        match self {
            CalibFormat::Pose2Sim => Some("m"),
            CalibFormat::Qualisys => Some("mm"),
            CalibFormat::Panoptic => Some("cm"),
            CalibFormat::Json | CalibFormat::Toml | CalibFormat::OpenCv => None,
        }
    }

    /// The format of a MIME type (parameters such as `; charset=utf-8` ignored).
    /// `application/json` is the native format (Panoptic is told apart by content, see
    /// [`CalibFormat::guess`]).
    pub fn from_content_type(content_type: &str) -> Option<Self> {
        let mime = content_type
            .split(';')
            .next()
            .unwrap_or_default()
            .trim()
            .to_ascii_lowercase();
        match mime.as_str() {
            "application/json" | "text/json" => Some(CalibFormat::Json),
            "application/toml" | "text/toml" | "text/x-toml" => Some(CalibFormat::Toml),
            "application/xml" | "text/xml" => Some(CalibFormat::Qualisys),
            "application/yaml" | "application/x-yaml" | "text/yaml" | "text/x-yaml" => {
                Some(CalibFormat::OpenCv)
            }
            _ => None,
        }
    }

    /// Guesses a format from a file name and its first bytes: `.qca.txt`/`.qca`/XML →
    /// qualisys, `.toml` → toml, `.yml`/`.yaml`/`%YAML` → opencv, JSON with
    /// `"distCoef"` → panoptic, other JSON → json. `None` when nothing matches.
    pub fn guess(file_name: &str, content: &[u8]) -> Option<Self> {
        let name = file_name.to_ascii_lowercase();
        let head = leading_text(content);
        let is_json = name.ends_with(".json") || head.starts_with('{') || head.starts_with('[');
        if name.ends_with(".qca.txt") || name.ends_with(".qca") || head.starts_with('<') {
            Some(CalibFormat::Qualisys)
        } else if name.ends_with(".toml") {
            Some(CalibFormat::Toml)
        } else if name.ends_with(".yml") || name.ends_with(".yaml") || head.starts_with("%YAML") {
            Some(CalibFormat::OpenCv)
        } else if is_json && contains(content, b"\"distCoef\"") {
            Some(CalibFormat::Panoptic)
        } else if is_json {
            Some(CalibFormat::Json)
        } else {
            None
        }
    }
}

/// The start of a file as text, without a BOM or leading whitespace.
fn leading_text(content: &[u8]) -> &str {
    let head = &content[..content.len().min(256)];
    let text = match std::str::from_utf8(head) {
        Ok(text) => text,
        Err(e) => std::str::from_utf8(&head[..e.valid_up_to()]).unwrap_or_default(),
    };
    text.trim_start_matches('\u{feff}').trim_start()
}

fn contains(haystack: &[u8], needle: &[u8]) -> bool {
    haystack.windows(needle.len()).any(|w| w == needle)
}

/// Errors of calibration import. Each names the file (and where possible the line or
/// field) it is about.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibError {
    #[error("unknown calibration format '{name}' (expected json, toml, pose2sim, qualisys, opencv or panoptic)")]
    UnknownFormat { name: String },
    #[error("no calibration file given")]
    NoFiles,
    #[error("format '{format}' takes {expected}, got {got} files")]
    FileCount {
        format: &'static str,
        expected: &'static str,
        got: usize,
    },
    #[error("{file}: {size} bytes exceeds the limit of {limit} bytes")]
    TooLarge {
        file: String,
        size: usize,
        limit: usize,
    },
    #[error("{file}: not UTF-8 text")]
    NotText { file: String },
    #[error("{file}: {message}")]
    Syntax { file: String, message: String },
    #[error("{file}: {field}: {reason}")]
    Invalid {
        file: String,
        field: String,
        reason: String,
    },
    #[error("{file}: no cameras found{detail}")]
    NoCameras { file: String, detail: String },
    #[error("{file}: {count} cameras exceed the limit of {limit}")]
    TooManyCameras {
        file: String,
        count: usize,
        limit: usize,
    },
    #[error("{file}: {source}")]
    Camera {
        file: String,
        #[source]
        source: CameraError,
    },
    #[error("{message}")]
    Unsupported { message: String },
}

impl CalibError {
    pub(crate) fn syntax(file: &str, message: impl Into<String>) -> Self {
        CalibError::Syntax {
            file: file.to_owned(),
            message: message.into(),
        }
    }

    pub(crate) fn invalid(file: &str, field: impl Into<String>, reason: impl Into<String>) -> Self {
        CalibError::Invalid {
            file: file.to_owned(),
            field: field.into(),
            reason: reason.into(),
        }
    }
}

/// Imports a calibration. `files` are `(file name, content)`: one file for every
/// format but `opencv`, which takes one or two (EasyMocap's `intri.yml` and
/// `extri.yml`, in any order). Returns validated camera specs in file order.
pub fn import(format: CalibFormat, files: &[(&str, &[u8])]) -> Result<Vec<CameraSpec>, CalibError> {
    if files.is_empty() {
        return Err(CalibError::NoFiles);
    }
    let mut texts = Vec::with_capacity(files.len());
    for (name, content) in files {
        texts.push((*name, file_text(name, content)?));
    }
    let label = texts
        .iter()
        .map(|(name, _)| *name)
        .collect::<Vec<_>>()
        .join(" + ");
    let specs = match (format, texts.as_slice()) {
        (CalibFormat::OpenCv, [_] | [_, _]) => easymocap::import(&texts)?,
        (CalibFormat::OpenCv, _) => {
            return Err(file_count_error(format, "1 or 2 files", texts.len()))
        }
        (_, [(name, text)]) => import_one(format, name, text)?,
        (_, _) => return Err(file_count_error(format, "1 file", texts.len())),
    };
    validated(&label, specs)
}

/// Imports a single-file calibration.
fn import_one(format: CalibFormat, name: &str, text: &str) -> Result<Vec<CameraSpec>, CalibError> {
    match format {
        CalibFormat::Json => native::import(name, text),
        CalibFormat::Toml => anipose::import(name, text, None),
        CalibFormat::Pose2Sim => anipose::import(name, text, format.default_units()),
        CalibFormat::Qualisys => qualisys::import(name, text),
        CalibFormat::OpenCv => easymocap::import(&[(name, text)]),
        CalibFormat::Panoptic => panoptic::import(name, text),
    }
}

fn file_count_error(format: CalibFormat, expected: &'static str, got: usize) -> CalibError {
    CalibError::FileCount {
        format: format.name(),
        expected,
        got,
    }
}

fn file_text<'a>(name: &str, content: &'a [u8]) -> Result<&'a str, CalibError> {
    if content.len() > MAX_CALIBRATION_BYTES {
        return Err(CalibError::TooLarge {
            file: name.to_owned(),
            size: content.len(),
            limit: MAX_CALIBRATION_BYTES,
        });
    }
    let text = std::str::from_utf8(content).map_err(|_| CalibError::NotText {
        file: name.to_owned(),
    })?;
    Ok(text.trim_start_matches('\u{feff}'))
}

/// Checks the count and every camera (unique names, `Camera::from_spec`).
fn validated(file: &str, specs: Vec<CameraSpec>) -> Result<Vec<CameraSpec>, CalibError> {
    if specs.is_empty() {
        return Err(CalibError::NoCameras {
            file: file.to_owned(),
            detail: String::new(),
        });
    }
    if specs.len() > MAX_CAMERAS {
        return Err(CalibError::TooManyCameras {
            file: file.to_owned(),
            count: specs.len(),
            limit: MAX_CAMERAS,
        });
    }
    cameras_from_specs(&specs).map_err(|source| CalibError::Camera {
        file: file.to_owned(),
        source,
    })?;
    Ok(specs)
}

/// An integral image side from a float field (`1088.0`).
pub(crate) fn pixel_count(file: &str, field: &str, value: f64) -> Result<u32, CalibError> {
    if value.is_finite() && value.fract() == 0.0 && value >= 1.0 && value <= f64::from(u32::MAX) {
        // Exact: integral and in range.
        Ok(value as u32)
    } else {
        Err(CalibError::invalid(
            file,
            field,
            format!("{value} is not a whole, positive number of pixels"),
        ))
    }
}

/// OpenCV coefficients in DESIGN.md's form: 4 coefficients gain a zero `k3`.
pub(crate) fn opencv_coefficients(mut coefficients: Vec<f64>) -> Vec<f64> {
    const WITHOUT_K3: usize = 4;
    if coefficients.len() == WITHOUT_K3 {
        coefficients.push(0.0);
    }
    coefficients
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn format_names_round_trip() {
        for format in CalibFormat::ALL {
            assert_eq!(CalibFormat::from_name(format.name()).unwrap(), format);
        }
        assert_eq!(
            CalibFormat::from_name("EasyMocap").unwrap(),
            CalibFormat::OpenCv
        );
        assert!(matches!(
            CalibFormat::from_name("vicon"),
            Err(CalibError::UnknownFormat { .. })
        ));
    }

    #[test]
    fn formats_are_guessed_from_names_types_and_content() {
        assert_eq!(
            CalibFormat::guess("Calib.qca.txt", b""),
            Some(CalibFormat::Qualisys)
        );
        assert_eq!(
            CalibFormat::guess("x.txt", b"<?xml version='1.0'?>"),
            Some(CalibFormat::Qualisys)
        );
        assert_eq!(
            CalibFormat::guess("Calib.toml", b"[cam_01]"),
            Some(CalibFormat::Toml)
        );
        assert_eq!(
            CalibFormat::guess("intri.yml", b""),
            Some(CalibFormat::OpenCv)
        );
        assert_eq!(
            CalibFormat::guess("upload", b"%YAML:1.0\n"),
            Some(CalibFormat::OpenCv)
        );
        assert_eq!(
            CalibFormat::guess(
                "calibration_171204_pose1.json",
                b"{\"cameras\":[{\"distCoef\":[]}]}"
            ),
            Some(CalibFormat::Panoptic)
        );
        assert_eq!(
            CalibFormat::guess("rig.json", b"{\"cameras\":[]}"),
            Some(CalibFormat::Json)
        );
        assert_eq!(CalibFormat::guess("blob.bin", &[0xff, 0xfe, 0x00]), None);
        assert_eq!(
            CalibFormat::from_content_type("application/json; charset=utf-8"),
            Some(CalibFormat::Json)
        );
        assert_eq!(
            CalibFormat::from_content_type("text/x-yaml"),
            Some(CalibFormat::OpenCv)
        );
        assert_eq!(CalibFormat::from_content_type("image/png"), None);
    }

    #[test]
    fn file_count_size_and_encoding_are_checked() {
        assert_eq!(import(CalibFormat::Json, &[]), Err(CalibError::NoFiles));
        let json: &[u8] = b"[]";
        assert!(matches!(
            import(CalibFormat::Json, &[("a.json", json), ("b.json", json)]),
            Err(CalibError::FileCount { .. })
        ));
        assert!(matches!(
            import(CalibFormat::Json, &[("a.json", &[0xff, 0xfe][..])]),
            Err(CalibError::NotText { .. })
        ));
        let big = vec![b' '; MAX_CALIBRATION_BYTES + 1];
        assert!(matches!(
            import(CalibFormat::Toml, &[("big.toml", &big)]),
            Err(CalibError::TooLarge { .. })
        ));
        assert!(matches!(
            import(CalibFormat::Json, &[("a.json", json)]),
            Err(CalibError::NoCameras { .. })
        ));
    }
}
