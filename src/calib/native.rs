//! The native JSON calibration: `{"cameras": [Camera, ...], "units"?: "mm"}` or a bare
//! list `[Camera, ...]` of DESIGN.md camera objects. A top-level `units` applies to the
//! cameras that do not state their own; units are otherwise as written (absent = not
//! stated).

use serde::Deserialize;

use super::CalibError;
use crate::camera::CameraSpec;

pub(crate) fn import(file: &str, text: &str) -> Result<Vec<CameraSpec>, CalibError> {
    let value: serde_json::Value = serde_json::from_str(text)
        .map_err(|e| CalibError::syntax(file, format!("invalid JSON: {e}")))?;
    let (list, units) = match &value {
        serde_json::Value::Array(list) => (list, None),
        serde_json::Value::Object(object) => {
            let Some(serde_json::Value::Array(list)) = object.get("cameras") else {
                return Err(CalibError::syntax(file, SHAPE));
            };
            let units = match object.get("units") {
                None | Some(serde_json::Value::Null) => None,
                Some(serde_json::Value::String(units)) => Some(units.clone()),
                Some(_) => return Err(CalibError::invalid(file, "units", "must be a string")),
            };
            (list, units)
        }
        _ => return Err(CalibError::syntax(file, SHAPE)),
    };
    list.iter()
        .enumerate()
        .map(|(index, camera)| {
            let mut spec = CameraSpec::deserialize(camera).map_err(|e| {
                CalibError::invalid(file, format!("cameras[{index}]"), e.to_string())
            })?;
            if spec.units.is_none() {
                spec.units.clone_from(&units);
            }
            Ok(spec)
        })
        .collect()
}

const SHAPE: &str = "expected {\"cameras\": [...]} or a list of camera objects";

#[cfg(test)]
mod tests {
    use super::*;

    const CAMERA: &str = r#"{"name": "c1", "width": 640, "height": 480,
        "K": [[500, 0, 320], [0, 500, 240], [0, 0, 1]],
        "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "t": [0, 0, 0]}"#;

    #[test]
    fn reads_both_shapes_and_top_level_units() {
        let rig = format!(r#"{{"units": "mm", "cameras": [{CAMERA}]}}"#);
        let cameras = import("rig.json", &rig).unwrap();
        assert_eq!(cameras[0].units.as_deref(), Some("mm"));
        let list = format!("[{CAMERA}]");
        let cameras = import("rig.json", &list).unwrap();
        assert_eq!(cameras[0].units, None);
    }

    #[test]
    fn errors_point_at_the_camera() {
        let bad = r#"[{"name": "c1", "width": 640}]"#;
        let err = import("rig.json", bad).unwrap_err();
        assert!(err.to_string().contains("cameras[0]"), "{err}");
        assert!(import("rig.json", "{\"cameras\": 3}").is_err());
        assert!(import("rig.json", "{").is_err());
    }
}
