//! The viewer page of a posted result (`POST /v1/viewer`): the result checked
//! against its joints, the skeleton fitted where it can be, the page built.

use crate::camera::{cameras_from_specs, CameraSpec};
use crate::export::viewer::{viewer_page, ViewerData};
use crate::export::{Track, TrcAxes};
use crate::schema::{ViewerResult, ViewerSkeleton};
use crate::skeleton::fit_skeleton;

use super::PipelineError;

/// Per camera name, per frame, a `data:` image URL.
pub type Images = std::collections::BTreeMap<String, Vec<Option<String>>>;

/// The image URLs the page may draw (its policy loads `data:` images only).
const IMAGE_PREFIXES: [&str; 2] = ["data:image/jpeg;base64,", "data:image/png;base64,"];

/// Every image names a camera of the request, fits the frames and is a `data:` JPEG or PNG.
fn check_images(
    images: &Images,
    cameras: &[crate::camera::Camera],
    frames: usize,
) -> Result<(), PipelineError> {
    for (name, list) in images {
        if !cameras.iter().any(|c| c.name() == name) {
            return Err(PipelineError::invalid(
                format!("images.{name}"),
                "not a camera of the request",
            ));
        }
        if list.len() > frames {
            return Err(PipelineError::invalid(
                format!("images.{name}"),
                format!("{} images for {frames} frames", list.len()),
            ));
        }
        if let Some(t) = list.iter().position(|i| {
            i.as_ref()
                .is_some_and(|u| !IMAGE_PREFIXES.iter().any(|p| u.starts_with(p)))
        }) {
            return Err(PipelineError::invalid(
                format!("images.{name}[{t}]"),
                "must be a data:image/jpeg;base64 or data:image/png;base64 URL",
            ));
        }
    }
    Ok(())
}

/// The page showing `result` with its cameras (none: no frusta, no camera views).
pub fn result_page(
    name: &str,
    result: &ViewerResult,
    cameras: &[CameraSpec],
    frame_rate: f64,
    skeleton: ViewerSkeleton,
    images: Option<&Images>,
) -> Result<String, PipelineError> {
    if !(frame_rate.is_finite() && frame_rate > 0.0) {
        return Err(PipelineError::invalid(
            "frame_rate",
            "must be a positive number",
        ));
    }
    let joints = result.joints.len();
    for (t, frame) in result.frames.iter().enumerate() {
        for (field, len) in [
            ("keypoints3d", frame.keypoints3d.len()),
            ("covariance", frame.covariance.len()),
        ] {
            if len != joints {
                return Err(PipelineError::invalid(
                    format!("result.frames[{t}].{field}"),
                    format!("{len} entries for {joints} joints"),
                ));
            }
        }
    }
    let cameras = cameras_from_specs(cameras)
        .map_err(|e| PipelineError::invalid("cameras", e.to_string()))?;
    let track = Track::new(&result.joints, &result.units, frame_rate, &result.frames);
    let fit = match skeleton {
        ViewerSkeleton::None => None,
        ViewerSkeleton::Auto => fit_skeleton(&track, TrcAxes::World).ok(),
        ViewerSkeleton::Fit => Some(
            fit_skeleton(&track, TrcAxes::World)
                .map_err(|e| PipelineError::invalid("skeleton", e.to_string()))?,
        ),
    };
    if let Some(images) = images {
        check_images(images, &cameras, result.frames.len())?;
    }
    let mut data = ViewerData::single_person(
        name,
        &track,
        &cameras,
        fit.as_ref().map(|f| f.keypoints3d.as_slice()),
    );
    data.images = images.cloned();
    viewer_page(Some(&data)).map_err(|e| PipelineError::internal(e.to_string()))
}
