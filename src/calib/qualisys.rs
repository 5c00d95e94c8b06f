//! Qualisys QTM `.qca.txt` calibrations (XML), converted exactly as Pose2Sim's
//! `calib_qca_fun` / `read_qca` do, so that a `.qca.txt` and the `Calib_qualisys.toml`
//! Pose2Sim made from it give the same cameras (the translation stays in mm here).
//!
//! ```xml
//! <calibration ...><cameras>
//!   <camera serial="cam_01" model="none" video_resolution="1080p"? ...>
//!     <fov_video left="0" top="0" right="1087" bottom="1919"/>
//!     <transform x=".." y=".." z=".." r11=".." ... r33=".."/>
//!     <intrinsic focalLengthU=".." focalLengthV=".." centerPointU=".." centerPointV=".."
//!                radialDistortion1..3=".." tangentalDistortion1..2=".." skew=".."/>
//!   </camera> ...
//! </cameras></calibration>
//! ```
//!
//! Conversion (QTM → DESIGN.md):
//! - Only video cameras are kept (`model` containing `video` or `none`, as Pose2Sim);
//!   marker-only cameras have no images to pose-estimate.
//! - Image size: `fov_video` `(right - left + 1) × (bottom - top + 1)`.
//! - Intrinsics are stored in sub-pixels (64 per pixel, cf. `sensorMaxU = 64 · 1087`):
//!   `fx = focalLengthU / 64`, `cx = centerPointU / 64 - fov_video.left` (the principal
//!   point is on the sensor, the image starts at the video window), likewise v.
//! - Distortion `[k1, k2, p1, p2, k3] = [radial1, radial2, tangental1, tangental2,
//!   radial3] / 64`: Pose2Sim scales the coefficients by the same 64 (it drops `k3`,
//!   zero in every file seen). We follow it so both files agree; on the Pose2Sim s00
//!   trial the choice moves triangulation reprojection errors by about 0.01 px.
//! - `video_resolution="720p"` (newer QTM): sizes and intrinsics scale by `720 / 1080`,
//!   as newer Pose2Sim versions do; absent or `N/A` means 1080p (no scaling).
//! - Pose: `transform` holds the camera position `C = (x, y, z)` (mm) and a matrix
//!   `M = [[r11, r12, r13], [r21, r22, r23], [r31, r32, r33]]` with `M · (X - C)` in
//!   QTM's camera frame (y up, looking down -z). OpenCV's frame is QTM's rotated by π
//!   about x: `R = diag(1, -1, -1) · M`, `t = -R · C`.
//! - Units: mm, QTM's unit. A non-zero `skew` is refused: its sub-pixel convention is
//!   not documented and Pose2Sim ignores it.

use std::collections::HashMap;

use nalgebra::{Matrix3, Vector3};
use quick_xml::events::{BytesStart, Event};
use quick_xml::Reader;

use super::{opencv_coefficients, pixel_count, CalibError};
use crate::camera::{CameraSpec, DistortionModel, DistortionSpec};

/// QTM stores image-plane quantities in sub-pixels, 64 per pixel.
pub const QUALISYS_SUBPIXELS_PER_PIXEL: f64 = 64.0;
/// QTM's world unit.
pub const QUALISYS_UNITS: &str = "mm";
/// `video_resolution` that needs no scaling.
const REFERENCE_VIDEO_ROWS: f64 = 1080.0;
/// Most attributes kept from one element (QTM writes at most 16 on `intrinsic`).
const MAX_ATTRIBUTES: usize = 64;

/// The raw attributes of one `<camera>` element and of its children.
#[derive(Default)]
struct QcaCamera {
    attributes: HashMap<String, String>,
    fov_video: Option<HashMap<String, String>>,
    transform: Option<HashMap<String, String>>,
    intrinsic: Option<HashMap<String, String>>,
}

pub(crate) fn import(file: &str, text: &str) -> Result<Vec<CameraSpec>, CalibError> {
    let cameras = qca_cameras(file, text)?;
    let total = cameras.len();
    let specs: Vec<CameraSpec> = cameras
        .iter()
        .enumerate()
        .filter(|(_, camera)| is_video_camera(camera))
        .map(|(index, camera)| camera_spec(file, index, camera))
        .collect::<Result<_, _>>()?;
    if specs.is_empty() {
        return Err(CalibError::NoCameras {
            file: file.to_owned(),
            detail: format!(" ({total} <camera> elements, none a video camera)"),
        });
    }
    Ok(specs)
}

/// Pose2Sim keeps the cameras whose `model` contains `video` or `none`.
fn is_video_camera(camera: &QcaCamera) -> bool {
    let model = camera
        .attributes
        .get("model")
        .map(|m| m.to_ascii_lowercase())
        .unwrap_or_default();
    model.contains("video") || model.contains("none")
}

/// Every `<camera>` of the document with its `fov_video`, `transform` and `intrinsic`.
fn qca_cameras(file: &str, text: &str) -> Result<Vec<QcaCamera>, CalibError> {
    let mut reader = Reader::from_str(text);
    reader.config_mut().trim_text(true);
    let mut cameras = Vec::new();
    let mut current: Option<QcaCamera> = None;
    loop {
        let event = reader.read_event().map_err(|e| {
            CalibError::syntax(
                file,
                format!("invalid XML at byte {}: {e}", reader.error_position()),
            )
        })?;
        match event {
            Event::Start(ref element) | Event::Empty(ref element)
                if element.name().as_ref() == b"camera" =>
            {
                if current.is_some() {
                    return Err(CalibError::syntax(file, "nested <camera> elements"));
                }
                let camera = QcaCamera {
                    attributes: attributes(file, element)?,
                    ..Default::default()
                };
                if matches!(event, Event::Empty(_)) {
                    cameras.push(camera);
                } else {
                    current = Some(camera);
                }
                if cameras.len() > super::MAX_CAMERAS {
                    return Err(CalibError::TooManyCameras {
                        file: file.to_owned(),
                        count: cameras.len(),
                        limit: super::MAX_CAMERAS,
                    });
                }
            }
            Event::Start(element) | Event::Empty(element) => {
                if let Some(camera) = current.as_mut() {
                    let slot = match element.name().as_ref() {
                        b"fov_video" => &mut camera.fov_video,
                        b"transform" => &mut camera.transform,
                        b"intrinsic" => &mut camera.intrinsic,
                        _ => continue,
                    };
                    *slot = Some(attributes(file, &element)?);
                }
            }
            Event::End(element) if element.name().as_ref() == b"camera" => {
                if let Some(camera) = current.take() {
                    cameras.push(camera);
                }
            }
            Event::Eof => break,
            _ => {}
        }
    }
    if current.is_some() {
        return Err(CalibError::syntax(file, "unterminated <camera> element"));
    }
    Ok(cameras)
}

fn attributes(file: &str, element: &BytesStart) -> Result<HashMap<String, String>, CalibError> {
    let mut map = HashMap::new();
    for attribute in element.attributes() {
        let attribute = attribute
            .map_err(|e| CalibError::syntax(file, format!("invalid XML attribute: {e}")))?;
        let key = String::from_utf8_lossy(attribute.key.as_ref()).into_owned();
        let value = attribute
            .unescape_value()
            .map_err(|e| CalibError::syntax(file, format!("invalid XML attribute value: {e}")))?
            .into_owned();
        map.insert(key, value);
        if map.len() > MAX_ATTRIBUTES {
            return Err(CalibError::syntax(
                file,
                "too many XML attributes on one element",
            ));
        }
    }
    Ok(map)
}

/// Reads numeric attributes of one element of one camera.
struct Attributes<'a> {
    file: &'a str,
    element: String,
    map: &'a HashMap<String, String>,
}

impl Attributes<'_> {
    fn number(&self, key: &str) -> Result<f64, CalibError> {
        let field = format!("{}.{key}", self.element);
        let text = self
            .map
            .get(key)
            .ok_or_else(|| CalibError::invalid(self.file, &field, "missing"))?;
        let value: f64 = text.trim().parse().map_err(|_| {
            CalibError::invalid(self.file, &field, format!("'{text}' is not a number"))
        })?;
        if !value.is_finite() {
            return Err(CalibError::invalid(self.file, &field, "must be finite"));
        }
        Ok(value)
    }

    /// Optional numeric attribute, zero when absent (QTM omits unused distortion terms).
    fn number_or_zero(&self, key: &str) -> Result<f64, CalibError> {
        if self.map.contains_key(key) {
            self.number(key)
        } else {
            Ok(0.0)
        }
    }
}

fn camera_spec<'a>(
    file: &'a str,
    index: usize,
    camera: &'a QcaCamera,
) -> Result<CameraSpec, CalibError> {
    let label = format!("cameras[{index}]");
    let name = camera
        .attributes
        .get("serial")
        .cloned()
        .filter(|s| !s.trim().is_empty())
        .ok_or_else(|| CalibError::invalid(file, format!("{label}.serial"), "missing"))?;
    let label = format!("{label} ({name})");
    let element = |element: &str, map: &'a Option<HashMap<String, String>>| {
        map.as_ref()
            .map(|map| Attributes {
                file,
                element: format!("{label}.{element}"),
                map,
            })
            .ok_or_else(|| CalibError::invalid(file, format!("{label}.{element}"), "missing"))
    };
    let fov = element("fov_video", &camera.fov_video)?;
    let transform = element("transform", &camera.transform)?;
    let intrinsic = element("intrinsic", &camera.intrinsic)?;

    let resolution_scale = resolution_scale(file, &label, &camera.attributes)?;
    let (left, top) = (fov.number("left")?, fov.number("top")?);
    let width = (fov.number("right")? - left + 1.0) * resolution_scale;
    let height = (fov.number("bottom")? - top + 1.0) * resolution_scale;

    if intrinsic.number_or_zero("skew")? != 0.0 {
        return Err(CalibError::invalid(
            file,
            format!("{label}.intrinsic.skew"),
            "non-zero skew is not supported (its QTM convention is not documented)",
        ));
    }
    let subpixels = |key: &str| -> Result<f64, CalibError> {
        Ok(intrinsic.number(key)? / QUALISYS_SUBPIXELS_PER_PIXEL)
    };
    let fx = subpixels("focalLengthU")? * resolution_scale;
    let fy = subpixels("focalLengthV")? * resolution_scale;
    let cx = (subpixels("centerPointU")? - left) * resolution_scale;
    let cy = (subpixels("centerPointV")? - top) * resolution_scale;
    let distortion_term = |key: &str| -> Result<f64, CalibError> {
        Ok(intrinsic.number_or_zero(key)? / QUALISYS_SUBPIXELS_PER_PIXEL)
    };
    let coefficients = vec![
        distortion_term("radialDistortion1")?,
        distortion_term("radialDistortion2")?,
        distortion_term("tangentalDistortion1")?,
        distortion_term("tangentalDistortion2")?,
        distortion_term("radialDistortion3")?,
    ];

    let mut rotation_qtm = Matrix3::zeros();
    for i in 0..3 {
        for j in 0..3 {
            rotation_qtm[(i, j)] = transform.number(&format!("r{}{}", i + 1, j + 1))?;
        }
    }
    let centre_in_world = Vector3::new(
        transform.number("x")?,
        transform.number("y")?,
        transform.number("z")?,
    );
    let opencv_from_qtm_camera = Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0));
    let rotation = opencv_from_qtm_camera * rotation_qtm;
    let translation = -(rotation * centre_in_world);

    Ok(CameraSpec {
        name,
        width: pixel_count(file, &format!("{label}.fov_video"), width)?,
        height: pixel_count(file, &format!("{label}.fov_video"), height)?,
        intrinsics: [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]],
        distortion: DistortionSpec {
            model: DistortionModel::Opencv,
            coefficients: opencv_coefficients(coefficients),
        },
        rotation: Some(std::array::from_fn(|i| {
            std::array::from_fn(|j| rotation[(i, j)])
        })),
        rvec: None,
        translation: translation.into(),
        units: Some(QUALISYS_UNITS.to_owned()),
    })
}

/// `rows / 1080` of `video_resolution="<rows>p"`; 1 when absent or `N/A`.
fn resolution_scale(
    file: &str,
    label: &str,
    attributes: &HashMap<String, String>,
) -> Result<f64, CalibError> {
    let Some(resolution) = attributes.get("video_resolution") else {
        return Ok(1.0);
    };
    let resolution = resolution.trim();
    if resolution.eq_ignore_ascii_case("n/a") || resolution.is_empty() {
        return Ok(1.0);
    }
    let rows: u32 = resolution
        .trim_end_matches(['p', 'P'])
        .parse()
        .ok()
        .filter(|&rows| rows > 0)
        .ok_or_else(|| {
            CalibError::invalid(
                file,
                format!("{label}.video_resolution"),
                format!("'{resolution}' is not like '1080p'"),
            )
        })?;
    Ok(f64::from(rows) / REFERENCE_VIDEO_ROWS)
}

#[cfg(test)]
mod tests {
    use super::*;

    const ONE_CAMERA: &str = r#"<?xml version='1.0' encoding='ASCII'?>
<calibration><cameras>
  <camera serial="c1" model="Miqus Video" video_resolution="720p">
    <fov_video left="0" top="0" right="1919" bottom="1079"/>
    <transform x="1000" y="0" z="0" r11="1" r12="0" r13="0" r21="0" r22="1" r23="0" r31="0" r32="0" r33="1"/>
    <intrinsic focalLengthU="64000" focalLengthV="64000" centerPointU="61440" centerPointV="34560"
               radialDistortion1="0.064" radialDistortion2="0" radialDistortion3="0"
               tangentalDistortion1="0" tangentalDistortion2="0" skew="0"/>
  </camera>
  <camera serial="m1" model="Miqus M3"/>
</cameras></calibration>"#;

    #[test]
    fn converts_subpixels_resolution_and_pose() {
        let cameras = import("c.qca.txt", ONE_CAMERA).unwrap();
        assert_eq!(cameras.len(), 1, "the marker camera is skipped");
        let c = &cameras[0];
        assert_eq!((c.width, c.height), (1280, 720));
        assert!((c.intrinsics[0][0] - 1000.0 * 720.0 / 1080.0).abs() < 1e-9);
        assert!((c.intrinsics[0][2] - 960.0 * 720.0 / 1080.0).abs() < 1e-9);
        assert_eq!(c.distortion.coefficients[0], 0.001);
        assert_eq!(c.rotation.unwrap()[1][1], -1.0);
        // t = -R C with C = (1000, 0, 0), R = diag(1, -1, -1).
        assert_eq!(c.translation, [-1000.0, 0.0, 0.0]);
        assert_eq!(c.units.as_deref(), Some("mm"));
    }

    #[test]
    fn hostile_documents_are_errors() {
        assert!(import(
            "c.qca.txt",
            "<calibration><cameras><camera serial='x' model='none'>"
        )
        .is_err());
        assert!(import("c.qca.txt", "<calibration></calibration>").is_err());
        assert!(import("c.qca.txt", "not xml <<<").is_err());
        let no_transform = ONE_CAMERA.replace("<transform", "<other");
        let err = import("c.qca.txt", &no_transform).unwrap_err();
        assert!(err.to_string().contains("(c1).transform"), "{err}");
        let bad_number = ONE_CAMERA.replace("r22=\"1\"", "r22=\"one\"");
        assert!(import("c.qca.txt", &bad_number).is_err());
        let skew = ONE_CAMERA.replace("skew=\"0\"", "skew=\"3\"");
        assert!(import("c.qca.txt", &skew).is_err());
    }
}
