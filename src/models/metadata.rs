//! Parsing and validation of the `metadata_props` every model carries, and of
//! its input/output signature, per DESIGN.md "Model files".

use std::collections::BTreeMap;

use serde::Serialize;
use utoipa::ToSchema;

use super::ModelError;

/// What a model is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum ModelKind {
    Detector,
    Estimator2d,
    Compiler,
}

impl ModelKind {
    fn parse(model: &str, value: &str) -> Result<Self, ModelError> {
        match value {
            "detector" => Ok(Self::Detector),
            "estimator2d" => Ok(Self::Estimator2d),
            "compiler" => Ok(Self::Compiler),
            other => Err(invalid(
                model,
                "kind",
                format!("`{other}` is not detector, estimator2d or compiler"),
            )),
        }
    }
}

/// Image preprocessing of detectors and 2D estimators: `input = (pixel / 255 - mean) / std`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct Preprocessing {
    /// `[height, width]` of the network input.
    pub input_size: [usize; 2],
    /// `NCHW` or `NHWC`.
    pub layout: String,
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

/// The per-kind part of the metadata.
#[derive(Debug, Clone, Serialize, ToSchema)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum KindDetails {
    Detector {
        preprocessing: Preprocessing,
        family: Option<String>,
    },
    Estimator2d {
        preprocessing: Preprocessing,
        family: String,
    },
    Compiler {
        window: usize,
        point_features: Vec<String>,
        normalization: String,
    },
}

/// The validated metadata of one model.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct ModelMetadata {
    pub kind: ModelKind,
    pub joint_names: Vec<String>,
    pub version: String,
    pub license: String,
    pub trained_on: String,
    /// File name of the RLE flow (`<model>.flow.json`), when the model has an RLE head.
    pub flow: Option<String>,
    pub details: KindDetails,
    /// Every metadata property as stored in the file.
    pub raw: BTreeMap<String, String>,
}

/// One input or output of a model: its name and shape (`-1` for dynamic axes).
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct TensorSpec {
    pub name: String,
    pub shape: Vec<i64>,
    pub element_type: String,
}

const LAYOUTS: [&str; 2] = ["NCHW", "NHWC"];

fn invalid(model: &str, key: &'static str, message: impl Into<String>) -> ModelError {
    ModelError::InvalidMetadata {
        model: model.to_string(),
        key,
        message: message.into(),
    }
}

fn required<'a>(
    model: &str,
    raw: &'a BTreeMap<String, String>,
    key: &'static str,
) -> Result<&'a str, ModelError> {
    raw.get(key)
        .map(String::as_str)
        .filter(|v| !v.trim().is_empty())
        .ok_or(ModelError::MissingMetadata {
            model: model.to_string(),
            key,
        })
}

fn json_value<T: serde::de::DeserializeOwned>(
    model: &str,
    raw: &BTreeMap<String, String>,
    key: &'static str,
) -> Result<T, ModelError> {
    let text = required(model, raw, key)?;
    serde_json::from_str(text).map_err(|e| invalid(model, key, e.to_string()))
}

fn joint_names(model: &str, raw: &BTreeMap<String, String>) -> Result<Vec<String>, ModelError> {
    let names: Vec<String> = json_value(model, raw, "joint_names")?;
    if names.is_empty() {
        return Err(invalid(model, "joint_names", "empty list"));
    }
    let mut seen = std::collections::BTreeSet::new();
    if let Some(dup) = names.iter().find(|n| !seen.insert(n.as_str())) {
        return Err(invalid(
            model,
            "joint_names",
            format!("`{dup}` appears twice"),
        ));
    }
    Ok(names)
}

fn preprocessing(model: &str, raw: &BTreeMap<String, String>) -> Result<Preprocessing, ModelError> {
    let input_size: [usize; 2] = json_value(model, raw, "input_size")?;
    if input_size.contains(&0) {
        return Err(invalid(model, "input_size", "zero dimension"));
    }
    let layout = required(model, raw, "layout")?.to_string();
    if !LAYOUTS.contains(&layout.as_str()) {
        return Err(invalid(
            model,
            "layout",
            format!("`{layout}` is not NCHW or NHWC"),
        ));
    }
    let mean: Vec<f32> = json_value(model, raw, "mean")?;
    let std: Vec<f32> = json_value(model, raw, "std")?;
    if mean.len() != std.len() || mean.is_empty() {
        return Err(invalid(
            model,
            "std",
            "mean and std must be non-empty lists of the same length",
        ));
    }
    if std.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
        return Err(invalid(model, "std", "every std must be finite and > 0"));
    }
    Ok(Preprocessing {
        input_size,
        layout,
        mean,
        std,
    })
}

fn compiler_details(
    model: &str,
    raw: &BTreeMap<String, String>,
) -> Result<KindDetails, ModelError> {
    let window: usize = json_value(model, raw, "window")?;
    if window == 0 || window % 2 == 0 {
        return Err(invalid(
            model,
            "window",
            "the window must be a positive odd number of frames",
        ));
    }
    let point_features: Vec<String> = json_value(model, raw, "point_features")?;
    if point_features.is_empty() {
        return Err(invalid(model, "point_features", "empty list"));
    }
    let normalization = required(model, raw, "normalization")?.to_string();
    Ok(KindDetails::Compiler {
        window,
        point_features,
        normalization,
    })
}

impl ModelMetadata {
    /// Validates the raw `metadata_props` of the model named `model`.
    pub fn parse(model: &str, raw: BTreeMap<String, String>) -> Result<Self, ModelError> {
        let kind = ModelKind::parse(model, required(model, &raw, "kind")?)?;
        let details = match kind {
            ModelKind::Detector => KindDetails::Detector {
                preprocessing: preprocessing(model, &raw)?,
                family: raw.get("family").cloned(),
            },
            ModelKind::Estimator2d => KindDetails::Estimator2d {
                preprocessing: preprocessing(model, &raw)?,
                family: required(model, &raw, "family")?.to_string(),
            },
            ModelKind::Compiler => compiler_details(model, &raw)?,
        };
        Ok(Self {
            kind,
            joint_names: joint_names(model, &raw)?,
            version: required(model, &raw, "version")?.to_string(),
            license: required(model, &raw, "license")?.to_string(),
            trained_on: required(model, &raw, "trained_on")?.to_string(),
            flow: raw.get("flow").filter(|f| !f.is_empty()).cloned(),
            details,
            raw,
        })
    }

    /// Checks that the model's inputs and outputs are what its kind promises.
    pub fn check_signature(
        &self,
        model: &str,
        inputs: &[TensorSpec],
        outputs: &[TensorSpec],
    ) -> Result<(), ModelError> {
        let fail = |message: String| ModelError::InvalidSignature {
            model: model.to_string(),
            message,
        };
        let find =
            |specs: &[TensorSpec], name: &str, rank: usize, what: &str| -> Result<(), ModelError> {
                match specs.iter().find(|s| s.name == name) {
                    None => Err(fail(format!("{what} `{name}` is missing"))),
                    Some(s) if s.shape.len() != rank => Err(fail(format!(
                        "{what} `{name}` has rank {}, expected {rank}",
                        s.shape.len()
                    ))),
                    Some(_) => Ok(()),
                }
            };
        if let Some(bad) = inputs.iter().find(|s| s.element_type != "f32") {
            return Err(fail(format!(
                "input `{}` is {}, only f32 inputs are supported",
                bad.name, bad.element_type
            )));
        }
        match &self.details {
            KindDetails::Compiler { point_features, .. } => {
                find(inputs, "points", 5, "input")?;
                find(inputs, "mask", 4, "input")?;
                find(outputs, "mu", 4, "output")?;
                find(outputs, "sigma", 4, "output")?;
                let features = inputs
                    .iter()
                    .find(|s| s.name == "points")
                    .and_then(|s| s.shape.last().copied());
                match features {
                    Some(f) if f > 0 && f as usize != point_features.len() => Err(fail(format!(
                        "input `points` has {f} features but metadata point_features lists {}",
                        point_features.len()
                    ))),
                    _ => Ok(()),
                }
            }
            KindDetails::Estimator2d { family, .. } if family == "rle" => {
                find(inputs, "image", 4, "input")?;
                find(outputs, "mu", 3, "output")?;
                find(outputs, "sigma", 3, "output")
            }
            KindDetails::Estimator2d { .. } | KindDetails::Detector { .. } => {
                if inputs.len() == 1 && inputs[0].shape.len() == 4 {
                    Ok(())
                } else {
                    Err(fail(
                        "an image model must have exactly one rank-4 image input".to_string(),
                    ))
                }
            }
        }
    }

    /// The concrete shape used for a warm-up inference: static axes as declared,
    /// dynamic axes filled from the metadata (window, joints, input size), else 1.
    pub fn warm_up_shape(&self, spec: &TensorSpec) -> Vec<usize> {
        const WARM_UP_VIEWS: usize = 2;
        const IMAGE_CHANNELS: usize = 3;
        let hints: Vec<usize> = match &self.details {
            KindDetails::Compiler {
                window,
                point_features,
                ..
            } => {
                vec![
                    1,
                    *window,
                    self.joint_names.len(),
                    WARM_UP_VIEWS,
                    point_features.len(),
                ]
            }
            KindDetails::Estimator2d { preprocessing, .. }
            | KindDetails::Detector { preprocessing, .. } => {
                let [h, w] = preprocessing.input_size;
                if preprocessing.layout == "NHWC" {
                    vec![1, h, w, IMAGE_CHANNELS]
                } else {
                    vec![1, IMAGE_CHANNELS, h, w]
                }
            }
        };
        spec.shape
            .iter()
            .enumerate()
            .map(|(axis, &dim)| {
                if dim > 0 {
                    dim as usize
                } else {
                    hints.get(axis).copied().unwrap_or(1)
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn compiler_raw() -> BTreeMap<String, String> {
        [
            ("kind", "compiler"),
            ("joint_names", r#"["nose","left_eye"]"#),
            ("version", "1"),
            ("license", "test"),
            ("trained_on", "nothing"),
            ("window", "9"),
            (
                "point_features",
                r#"["x","y","sigma_x","sigma_y","is_reference"]"#,
            ),
            ("normalization", "box"),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect()
    }

    #[test]
    fn parses_a_complete_compiler_record() {
        let meta = ModelMetadata::parse("c", compiler_raw()).expect("valid metadata");
        assert_eq!(meta.kind, ModelKind::Compiler);
        assert!(matches!(
            meta.details,
            KindDetails::Compiler { window: 9, .. }
        ));
    }

    #[test]
    fn names_the_missing_key() {
        let mut raw = compiler_raw();
        raw.remove("license");
        let err = ModelMetadata::parse("c", raw).unwrap_err();
        assert!(
            matches!(err, ModelError::MissingMetadata { key: "license", .. }),
            "{err}"
        );
    }

    #[test]
    fn rejects_duplicate_joints_and_even_windows() {
        let mut raw = compiler_raw();
        raw.insert("joint_names".into(), r#"["a","a"]"#.into());
        assert!(ModelMetadata::parse("c", raw).is_err());
        let mut raw = compiler_raw();
        raw.insert("window".into(), "4".into());
        assert!(ModelMetadata::parse("c", raw).is_err());
    }

    #[test]
    fn warm_up_shape_fills_dynamic_axes_from_metadata() {
        let meta = ModelMetadata::parse("c", compiler_raw()).expect("valid metadata");
        let spec = TensorSpec {
            name: "points".into(),
            shape: vec![-1, 9, 2, -1, 5],
            element_type: "f32".into(),
        };
        assert_eq!(meta.warm_up_shape(&spec), vec![1, 9, 2, 2, 5]);
    }
}
