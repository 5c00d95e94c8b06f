//! The images-in front of the pipeline: the request's shape checked against the
//! rig and the 2D estimator (`PosePlan`), image sizes checked from their headers
//! against the cameras and the pixel budget, and decoding one frame at a time.
//! A view that cannot be used is left out with a warning; it never fails the request.

use std::io::Cursor;
use std::sync::Arc;

use axum::body::Bytes;
use image::RgbImage;
use rayon::prelude::*;

use super::clip::{camera_slot, rig_cameras, rig_units, validate_joints};
use super::error::PipelineError;
use crate::camera::{Camera, CameraSpec};
use crate::schema::PosesOptions;

/// Most view images (frames × views) one request may carry.
pub const MAX_VIEW_IMAGES: usize = 256;
/// Most pixels one image may have.
pub const MAX_IMAGE_PIXELS: u64 = 40_000_000;
/// Most pixels one request may carry in all its images (decoding happens one
/// frame at a time, so this bounds work, not memory: 48 frames of four 1088 × 1920 views).
pub const MAX_REQUEST_PIXELS: u64 = 400_000_000;
/// An image may differ from its camera's size by this fraction per axis (with a warning).
pub const SIZE_TOLERANCE: f64 = 0.01;

/// Where a view's image comes from.
#[derive(Clone)]
pub enum ImageSource {
    /// JPEG or PNG bytes.
    Encoded(Bytes),
    /// Already decoded RGB (offline runs).
    Decoded(Arc<RgbImage>),
}

/// One view of one frame, before decoding.
#[derive(Clone)]
pub struct ViewImageInput {
    pub camera: String,
    pub source: ImageSource,
    pub bbox: Option<[f64; 4]>,
}

/// A `/v1/poses` request with its images gathered, JSON or multipart alike.
pub struct PosesInput {
    pub cameras: Vec<CameraSpec>,
    pub joints: Option<Vec<String>>,
    pub frames: Vec<Vec<ViewImageInput>>,
    pub options: PosesOptions,
}

/// One usable view image of one frame, in camera order.
pub struct ViewImage {
    pub image: Arc<RgbImage>,
    pub bbox: Option<[f64; 4]>,
}

/// The validated shape of a request: cameras, joints and the estimator's joint
/// index of each, views in camera order per frame.
pub struct PosePlan {
    pub cameras: Vec<Camera>,
    pub units: String,
    pub joints: Vec<String>,
    /// The 2D estimator's index of each request joint.
    pub estimator_index: Vec<usize>,
    pub frames: Vec<Vec<Option<ViewImageInput>>>,
}

impl PosePlan {
    /// Drops the rig's cameras that have no usable image in any frame: the 3D
    /// stage (and the compiler's cross-view evidence) only covers cameras the
    /// request saw.
    pub fn keep_cameras_with_images(&mut self) {
        let keep: Vec<bool> = (0..self.cameras.len())
            .map(|c| self.frames.iter().any(|f| f[c].is_some()))
            .collect();
        let mut index = 0;
        self.cameras.retain(|_| {
            index += 1;
            keep[index - 1]
        });
        for frame in &mut self.frames {
            let mut index = 0;
            frame.retain(|_| {
                index += 1;
                keep[index - 1]
            });
        }
    }
}

/// The request's shape against the rig and the 2D estimator's joints.
pub fn plan(input: PosesInput, estimator_joints: &[String]) -> Result<PosePlan, PipelineError> {
    if input.cameras.is_empty() {
        return Err(PipelineError::invalid("cameras", "the rig has no camera"));
    }
    let cameras = rig_cameras(&input.cameras)?;
    let units = rig_units(&input.cameras)?;
    let joints = input
        .joints
        .clone()
        .unwrap_or_else(|| estimator_joints.to_vec());
    validate_joints(&joints)?;
    let estimator_index = joints
        .iter()
        .enumerate()
        .map(|(j, name)| {
            estimator_joints
                .iter()
                .position(|e| e == name)
                .ok_or_else(|| {
                    PipelineError::invalid(
                        format!("joints[{j}]"),
                        format!("the 2D estimator has no joint `{name}`"),
                    )
                })
        })
        .collect::<Result<Vec<_>, _>>()?;
    if input.frames.is_empty() {
        return Err(PipelineError::invalid(
            "frames",
            "must hold at least one frame",
        ));
    }
    let mut frames = Vec::with_capacity(input.frames.len());
    for (f, views) in input.frames.into_iter().enumerate() {
        if views.is_empty() {
            return Err(PipelineError::invalid(
                format!("frames[{f}].views"),
                "no view",
            ));
        }
        let mut by_camera: Vec<Option<ViewImageInput>> = vec![None; cameras.len()];
        for (v, view) in views.into_iter().enumerate() {
            let field = format!("frames[{f}].views[{v}].camera");
            let index = camera_slot(&cameras, &by_camera, &view.camera, &field)?;
            by_camera[index] = Some(view);
        }
        frames.push(by_camera);
    }
    Ok(PosePlan {
        cameras,
        units,
        joints,
        estimator_index,
        frames,
    })
}

/// The image's size from its header, without decoding it.
pub fn encoded_dimensions(bytes: &[u8]) -> Result<(u32, u32), String> {
    image::ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| e.to_string())?
        .into_dimensions()
        .map_err(|e| e.to_string())
}

/// Why an image of `size` cannot stand for `camera`, or a warning when it differs slightly.
fn size_check(camera: &Camera, (width, height): (u32, u32)) -> Result<Option<String>, String> {
    let (cw, ch) = (camera.width(), camera.height());
    if (width, height) == (cw, ch) {
        return Ok(None);
    }
    let off =
        |got: u32, want: u32| (f64::from(got) - f64::from(want)).abs() / f64::from(want.max(1));
    let message = format!("image {width}×{height}, camera {cw}×{ch}");
    if off(width, cw) <= SIZE_TOLERANCE && off(height, ch) <= SIZE_TOLERANCE {
        Ok(Some(format!(
            "{message}: within 1 %, used with the origin kept"
        )))
    } else {
        Err(format!("{message}: more than 1 % apart"))
    }
}

/// Checks every image's size against its camera and the pixel budget from the
/// headers alone; a view that cannot be used is dropped with a warning.
pub fn check_images(plan: &mut PosePlan, warnings: &mut Vec<String>) -> Result<(), PipelineError> {
    let mut total_pixels = 0u64;
    for (f, frame) in plan.frames.iter_mut().enumerate() {
        for (c, slot) in frame.iter_mut().enumerate() {
            let Some(view) = slot.as_ref() else { continue };
            let camera = &plan.cameras[c];
            let size = match &view.source {
                ImageSource::Encoded(bytes) => {
                    encoded_dimensions(bytes).map_err(|e| format!("the image does not decode: {e}"))
                }
                ImageSource::Decoded(image) => Ok((image.width(), image.height())),
            };
            let checked = size.and_then(|size| {
                let pixels = u64::from(size.0) * u64::from(size.1);
                size_check(camera, size).map(|warning| (pixels, warning))
            });
            match checked {
                Ok((pixels, warning)) => {
                    if pixels > MAX_IMAGE_PIXELS {
                        return Err(PipelineError::too_large(format!(
                            "frame {f}, camera {}: {pixels} pixels; at most {MAX_IMAGE_PIXELS} per image",
                            camera.name()
                        )));
                    }
                    total_pixels += pixels;
                    if let Some(w) = warning {
                        warnings.push(format!("frame {f}, camera {}: {w}", camera.name()));
                    }
                }
                Err(reason) => {
                    warnings.push(format!(
                        "frame {f}, camera {}: view left out: {reason}",
                        camera.name()
                    ));
                    *slot = None;
                }
            }
        }
    }
    if total_pixels > MAX_REQUEST_PIXELS {
        return Err(PipelineError::too_large(format!(
            "{total_pixels} pixels in all images; at most {MAX_REQUEST_PIXELS} per request"
        )));
    }
    Ok(())
}

/// Decodes one frame's views in parallel (camera order); a view that fails is
/// dropped with a warning.
pub async fn decode_frame(
    plan: &PosePlan,
    f: usize,
    warnings: &mut Vec<String>,
) -> Result<Vec<Option<ViewImage>>, PipelineError> {
    let jobs: Vec<(usize, ImageSource, Option<[f64; 4]>)> = plan.frames[f]
        .iter()
        .enumerate()
        .filter_map(|(c, v)| v.as_ref().map(|v| (c, v.source.clone(), v.bbox)))
        .collect();
    let decoded = tokio::task::spawn_blocking(move || {
        jobs.into_par_iter()
            .map(|(c, source, bbox)| {
                let image = match source {
                    ImageSource::Decoded(image) => Ok(image),
                    ImageSource::Encoded(bytes) => decode_rgb(&bytes).map(Arc::new),
                };
                (c, image, bbox)
            })
            .collect::<Vec<_>>()
    })
    .await
    .map_err(|e| PipelineError::internal(format!("image decoding task failed: {e}")))?;
    let mut images: Vec<Option<ViewImage>> = (0..plan.cameras.len()).map(|_| None).collect();
    for (c, image, bbox) in decoded {
        match image {
            Ok(image) => images[c] = Some(ViewImage { image, bbox }),
            Err(reason) => warnings.push(format!(
                "frame {f}, camera {}: view left out: the image does not decode: {reason}",
                plan.cameras[c].name()
            )),
        }
    }
    Ok(images)
}

/// Decodes JPEG or PNG bytes to RGB, with allocation limits.
pub fn decode_rgb(bytes: &[u8]) -> Result<RgbImage, String> {
    let mut reader = image::ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| e.to_string())?;
    let mut limits = image::Limits::default();
    limits.max_alloc = Some(MAX_IMAGE_PIXELS * 4);
    reader.limits(limits);
    reader
        .decode()
        .map(|image| image.to_rgb8())
        .map_err(|e| e.to_string())
}
