//! `POST /v1/poses`: synchronized images of calibrated views in, 3D out. Reads
//! the JSON (base64 images) or multipart form (a `metadata` part plus one binary
//! part per view image), checks sizes against the limits and the cameras,
//! decodes the images in parallel, runs the 2D estimator frame by frame (with
//! tracking per camera), and hands the keypoints to the same 3D stage as
//! `/v1/triangulate`. A view that cannot be used is left out with a warning;
//! it never fails the request. `upose3d run` drives the same core offline.

use std::collections::{BTreeMap, HashMap};
use std::io::Cursor;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::body::Bytes;
use axum::extract::{FromRequest, Multipart, Request, State};
use axum::http::header::CONTENT_TYPE;
use axum::Json;
use base64::Engine;
use image::RgbImage;
use nalgebra::Vector2;
use rayon::prelude::*;

use super::error::{ApiError, ApiJson, ErrorBody};
use super::triangulate::{
    resolve_cameras, rig_units, solve_clip, validate_joints, Clip, Solved, MAX_CAMERAS,
};
use super::types::{FrameOutput, PosesOptions, PosesRequest, PosesResponse, Solver, View2dOutput};
use super::AppState;
use crate::camera::{cameras_from_specs, Camera, CameraSpec};
use crate::density::ResidualModel;
use crate::estimator::{
    BlazePose, CropRequest, Keypoint2d, MirrorCheck, PersonPose, RleEstimator, RoiSource, Tracker,
    ViewPose,
};
use crate::triangulate::mle::{Solver3d, ViewKeypoints, DEFAULT_SIGMA_PX};
use crate::triangulate::MIN_VIEWS;

/// Most view images (frames × views) one request may carry.
pub const MAX_VIEW_IMAGES: usize = 256;
/// Most pixels one image may have.
pub const MAX_IMAGE_PIXELS: u64 = 40_000_000;
/// Most pixels one request may carry in all its images (decoding happens one
/// frame at a time, so this bounds work, not memory: 48 frames of four 1088 × 1920 views).
pub const MAX_REQUEST_PIXELS: u64 = 400_000_000;
/// An image may differ from its camera's size by this fraction per axis (with a warning).
pub const SIZE_TOLERANCE: f64 = 0.01;
/// Default `keypoint_score_threshold`.
pub const DEFAULT_KEYPOINT_SCORE: f64 = 0.3;
/// Multipart part holding the request's JSON.
pub const METADATA_PART: &str = "metadata";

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
struct ViewImage {
    image: Arc<RgbImage>,
    bbox: Option<[f64; 4]>,
}

/// Estimate 3D poses from synchronized images of calibrated cameras.
#[utoipa::path(post, path = "/v1/poses", tag = "pose", request_body(content = PosesRequest,
    description = "JSON with base64 images, or multipart/form-data: a `metadata` part with this JSON (views name their image `part`) and one binary JPEG/PNG part per view image"),
    responses(
    (status = 200, body = PosesResponse),
    (status = 400, description = "malformed JSON or multipart body", body = ErrorBody),
    (status = 413, description = "too large: body, pixels, or frames × views", body = ErrorBody),
    (status = 422, description = "semantically invalid; `field` names the JSON path", body = ErrorBody),
    (status = 429, description = "overloaded", body = ErrorBody),
    (status = 503, description = "models still loading", body = ErrorBody)))]
pub async fn poses(
    State(state): State<Arc<AppState>>,
    request: Request,
) -> Result<Json<PosesResponse>, ApiError> {
    let multipart = request
        .headers()
        .get(CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("multipart/form-data"));
    let (request, parts) = if multipart {
        let form = Multipart::from_request(request, &state)
            .await
            .map_err(|e| ApiError::new(e.status(), "malformed_request", e.body_text()))?;
        read_multipart(form).await?
    } else {
        let ApiJson(request) = ApiJson::<PosesRequest>::from_request(request, &state).await?;
        (request, None)
    };
    let cameras = resolve_cameras(&state, request.cameras.as_ref(), request.rig.as_ref())?;
    let input = gather_images(request, cameras, parts)?;
    estimate_poses(&state, input).await.map(Json)
}

/// Reads every part of a multipart body: the `metadata` JSON and the image parts by name.
pub async fn read_multipart(
    mut form: Multipart,
) -> Result<(PosesRequest, Option<HashMap<String, Bytes>>), ApiError> {
    let mut metadata = None;
    let mut parts = HashMap::new();
    while let Some(field) = form
        .next_field()
        .await
        .map_err(|e| ApiError::new(e.status(), "malformed_request", e.body_text()))?
    {
        let Some(name) = field.name().map(str::to_string) else {
            return Err(ApiError::bad_request(
                "a multipart part without a name (Content-Disposition: form-data; name=...)",
            ));
        };
        let bytes = field
            .bytes()
            .await
            .map_err(|e| ApiError::new(e.status(), "malformed_request", e.body_text()))?;
        if name == METADATA_PART {
            metadata = Some(serde_json::from_slice::<PosesRequest>(&bytes).map_err(|e| {
                ApiError::new(
                    axum::http::StatusCode::UNPROCESSABLE_ENTITY,
                    "invalid_request",
                    format!("the `metadata` part does not match the schema: {e}"),
                )
                .with_field(METADATA_PART)
            })?);
        } else if parts.insert(name.clone(), bytes).is_some() {
            return Err(ApiError::invalid(name, "a part name appears twice"));
        }
    }
    let metadata = metadata.ok_or_else(|| {
        ApiError::invalid(
            METADATA_PART,
            "a multipart request needs a `metadata` part (JSON)",
        )
    })?;
    Ok((metadata, Some(parts)))
}

/// The images of every view: inline base64 (JSON) or the named part (multipart).
pub fn gather_images(
    request: PosesRequest,
    cameras: Vec<CameraSpec>,
    mut parts: Option<HashMap<String, Bytes>>,
) -> Result<PosesInput, ApiError> {
    let views: usize = request.frames.iter().map(|f| f.views.len()).sum();
    if views > MAX_VIEW_IMAGES {
        return Err(ApiError::payload_too_large(format!(
            "{views} view images (frames × views); at most {MAX_VIEW_IMAGES} per request"
        ))
        .with_field("frames"));
    }
    let mut frames = Vec::with_capacity(request.frames.len());
    for (f, frame) in request.frames.into_iter().enumerate() {
        let mut views = Vec::with_capacity(frame.views.len());
        for (v, view) in frame.views.into_iter().enumerate() {
            let path = format!("frames[{f}].views[{v}]");
            let source = match (&mut parts, view.image) {
                (None, Some(text)) => ImageSource::Encoded(decode_base64(&text, &path)?),
                (None, None) => {
                    return Err(ApiError::invalid(
                        format!("{path}.image"),
                        "each view needs its `image` (base64 JPEG or PNG)",
                    ))
                }
                (Some(_), Some(_)) => {
                    return Err(ApiError::invalid(
                        format!("{path}.image"),
                        "multipart requests carry images as parts; name them with `part`",
                    ))
                }
                (Some(parts), None) => {
                    let name = view
                        .part
                        .clone()
                        .unwrap_or_else(|| default_part_name(f, &view.camera));
                    let bytes = parts.remove(&name).ok_or_else(|| {
                        ApiError::invalid(
                            format!("{path}.part"),
                            format!("no part named `{name}` in the multipart body"),
                        )
                    })?;
                    ImageSource::Encoded(bytes)
                }
            };
            if let Some(bbox) = view.bbox {
                if !(bbox.iter().all(|v| v.is_finite()) && bbox[2] > 0.0 && bbox[3] > 0.0) {
                    return Err(ApiError::invalid(
                        format!("{path}.bbox"),
                        "a box is [x, y, w, h] with finite values and w, h > 0",
                    ));
                }
            }
            views.push(ViewImageInput {
                camera: view.camera,
                source,
                bbox: view.bbox,
            });
        }
        frames.push(views);
    }
    Ok(PosesInput {
        cameras,
        joints: request.joints,
        frames,
        options: request.options,
    })
}

/// The part a view's image is in when the view does not name one: `"<frame>:<camera>"`.
pub fn default_part_name(frame: usize, camera: &str) -> String {
    format!("{frame}:{camera}")
}

fn decode_base64(text: &str, path: &str) -> Result<Bytes, ApiError> {
    let payload = match text.strip_prefix("data:") {
        Some(url) => url.split_once(',').map_or(url, |(_, data)| data),
        None => text,
    };
    base64::engine::general_purpose::STANDARD
        .decode(payload.trim())
        .map(Bytes::from)
        .map_err(|e| ApiError::invalid(format!("{path}.image"), format!("not base64: {e}")))
}

/// The validated shape of a request: cameras, joints and the estimator's joint
/// index of each, views in camera order per frame.
struct PosePlan {
    cameras: Vec<Camera>,
    units: String,
    joints: Vec<String>,
    estimator_index: Vec<usize>,
    frames: Vec<Vec<Option<ViewImageInput>>>,
}

impl PosePlan {
    /// Drops the rig's cameras that have no usable image in any frame: the 3D
    /// stage (and the compiler's cross-view evidence) only covers cameras the
    /// request saw.
    fn keep_cameras_with_images(&mut self) {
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

fn plan(input: PosesInput, estimator_joints: &[String]) -> Result<PosePlan, ApiError> {
    if input.cameras.is_empty() {
        return Err(ApiError::invalid("cameras", "the rig has no camera"));
    }
    if input.cameras.len() > MAX_CAMERAS {
        return Err(ApiError::payload_too_large(format!(
            "{} cameras; at most {MAX_CAMERAS}",
            input.cameras.len()
        ))
        .with_field("cameras"));
    }
    let cameras = cameras_from_specs(&input.cameras).map_err(|e| {
        let field = e.field().unwrap_or("cameras").to_string();
        ApiError::invalid(field, e.to_string())
    })?;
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
                    ApiError::invalid(
                        format!("joints[{j}]"),
                        format!("the 2D estimator has no joint `{name}`"),
                    )
                })
        })
        .collect::<Result<Vec<_>, _>>()?;
    if input.frames.is_empty() {
        return Err(ApiError::invalid("frames", "must hold at least one frame"));
    }
    let mut frames = Vec::with_capacity(input.frames.len());
    for (f, views) in input.frames.into_iter().enumerate() {
        if views.is_empty() {
            return Err(ApiError::invalid(format!("frames[{f}].views"), "no view"));
        }
        let mut by_camera: Vec<Option<ViewImageInput>> = vec![None; cameras.len()];
        for (v, view) in views.into_iter().enumerate() {
            let field = format!("frames[{f}].views[{v}].camera");
            let index = cameras
                .iter()
                .position(|c| c.name() == view.camera)
                .ok_or_else(|| {
                    ApiError::invalid(&field, format!("unknown camera '{}'", view.camera))
                })?;
            if by_camera[index].is_some() {
                return Err(ApiError::invalid(
                    &field,
                    format!("camera '{}' appears twice in this frame", view.camera),
                ));
            }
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
fn check_images(plan: &mut PosePlan, warnings: &mut Vec<String>) -> Result<(), ApiError> {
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
                        return Err(ApiError::payload_too_large(format!(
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
        return Err(ApiError::payload_too_large(format!(
            "{total_pixels} pixels in all images; at most {MAX_REQUEST_PIXELS} per request"
        )));
    }
    Ok(())
}

/// Decodes one frame's views in parallel (camera order); a view that fails is
/// dropped with a warning.
async fn decode_frame(
    plan: &PosePlan,
    f: usize,
    warnings: &mut Vec<String>,
) -> Result<Vec<Option<ViewImage>>, ApiError> {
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
    .map_err(|e| ApiError::internal(format!("image decoding task failed: {e}")))?;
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

/// Seconds the 2D stage spent decoding and estimating.
#[derive(Default)]
struct Stage2dTimes {
    decode: Duration,
    estimate: Duration,
}

/// The 2D stack a request runs: BlazePose alone, or an `rle` estimator (the paper's
/// HRNet/CPN + RLE family) on the person box of each view: the view's `bbox`, else
/// the box of the BlazePose pose (with tracking), as the toolkit's boxes are made.
pub enum Stack2d {
    BlazePose(Arc<BlazePose>),
    Rle {
        estimator: Arc<RleEstimator>,
        boxes: Option<Arc<BlazePose>>,
    },
}

/// The person box of an `rle` view is the box of the BlazePose keypoints that the
/// estimator also has, grown about its centre by this factor (the toolkit's
/// pseudo-label boxes, `make_pseudolabel_coco.py` `BOX_GROWTH`).
pub const PERSON_BOX_GROWTH: f64 = 1.15;

impl Stack2d {
    /// The joints of the keypoints the stack returns.
    pub fn joints(&self) -> &[String] {
        match self {
            Stack2d::BlazePose(bp) => &bp.joints,
            Stack2d::Rle { estimator, .. } => &estimator.joints,
        }
    }

    /// The image branch's density: the `rle` estimator's own flow density (RLE),
    /// else the solver's default.
    pub fn image_density(&self) -> Option<ResidualModel> {
        match self {
            Stack2d::BlazePose(_) => None,
            Stack2d::Rle { estimator, .. } => Some(estimator.density.clone()),
        }
    }

    fn blazepose(&self) -> Option<&Arc<BlazePose>> {
        match self {
            Stack2d::BlazePose(bp) => Some(bp),
            Stack2d::Rle { boxes, .. } => boxes.as_ref(),
        }
    }
}

/// The box `[x, y, w, h]` of the keypoints of `pose` named in `joints`, grown by
/// [`PERSON_BOX_GROWTH`]; `None` without two finite keypoints.
fn person_box(pose: &PersonPose, pose_joints: &[String], joints: &[String]) -> Option<[f64; 4]> {
    let points: Vec<Vector2<f64>> = pose_joints
        .iter()
        .zip(&pose.keypoints)
        .filter(|(name, kp)| joints.contains(name) && kp.xy.iter().all(|v| v.is_finite()))
        .map(|(_, kp)| kp.xy)
        .collect();
    let first = *points.first()?;
    let (lo, hi) = points[1..]
        .iter()
        .fold((first, first), |(lo, hi), p| (lo.inf(p), hi.sup(p)));
    let size = (hi - lo) * PERSON_BOX_GROWTH;
    (points.len() >= MIN_VIEWS && size.x > 0.0 && size.y > 0.0).then(|| {
        let centre = (lo + hi) / 2.0;
        [
            centre.x - size.x / 2.0,
            centre.y - size.y / 2.0,
            size.x,
            size.y,
        ]
    })
}

/// The BlazePose poses of one frame's present views (tracking for the others).
async fn blazepose_frame(
    blazepose: &BlazePose,
    frame: &[Option<ViewImage>],
    tracked: &[CropRequest],
    present: &[usize],
) -> Result<Vec<ViewPose>, ApiError> {
    let batch: Vec<Arc<RgbImage>> = present
        .iter()
        .filter_map(|&c| frame[c].as_ref().map(|v| Arc::clone(&v.image)))
        .collect();
    let crops: Vec<CropRequest> = present
        .iter()
        .map(|&c| match frame[c].as_ref().and_then(|v| v.bbox) {
            Some(bbox) => CropRequest::Box(bbox),
            None => tracked[c],
        })
        .collect();
    blazepose
        .estimate(&batch, &crops)
        .await
        .map_err(|e| ApiError::internal(format!("2D estimator: {e}")))
}

/// Replaces each view's keypoints by the `rle` estimator's on its person box (the
/// view's `bbox`, else the BlazePose pose's); a view without a box has no person.
async fn rle_frame(
    estimator: &RleEstimator,
    box_joints: &[String],
    frame: &[Option<ViewImage>],
    poses: &mut [Option<ViewPose>],
) -> Result<(), ApiError> {
    let mut jobs = Vec::new();
    let mut cameras = Vec::new();
    for (c, view) in frame.iter().enumerate() {
        let Some(view) = view else { continue };
        let from_pose = poses[c]
            .as_ref()
            .and_then(ViewPose::person)
            .and_then(|p| person_box(p, box_joints, &estimator.joints));
        match view.bbox.or(from_pose) {
            Some(bbox) => {
                jobs.push((Arc::clone(&view.image), bbox));
                cameras.push((c, bbox));
            }
            None => {
                poses[c] = Some(ViewPose::NoPerson {
                    reason: "no person box (no bbox given, no BlazePose pose)",
                    pose_score: None,
                })
            }
        }
    }
    let keypoints = estimator
        .estimate(&jobs)
        .await
        .map_err(|e| ApiError::internal(format!("2D estimator {}: {e}", estimator.model.name)))?;
    for ((c, bbox), keypoints) in cameras.into_iter().zip(keypoints) {
        let given = frame[c].as_ref().and_then(|v| v.bbox).is_some();
        poses[c] = Some(match poses[c].take() {
            Some(ViewPose::Person(mut person)) if !given => {
                person.keypoints = keypoints;
                person.person_box = Some(bbox);
                ViewPose::Person(person)
            }
            _ => ViewPose::Person(Box::new(PersonPose::from_box(bbox, keypoints))),
        });
    }
    Ok(())
}

/// The 2D pose of every view of every frame (camera order), frame by frame so
/// each camera's crop can follow the previous frame's landmarks. Images are
/// decoded one frame at a time, so memory holds one frame of pixels.
async fn estimate_2d(
    stack: &Stack2d,
    plan: &PosePlan,
    warnings: &mut Vec<String>,
) -> Result<(Vec<Vec<Option<ViewPose>>>, Stage2dTimes), ApiError> {
    let cameras = plan.cameras.len();
    let mut times = Stage2dTimes::default();
    let mut tracker = Tracker::new(cameras);
    let mirror = MirrorCheck::new(&plan.cameras, stack.joints());
    let mut out = Vec::with_capacity(plan.frames.len());
    for f in 0..plan.frames.len() {
        let started = Instant::now();
        let frame = decode_frame(plan, f, warnings).await?;
        times.decode += started.elapsed();
        let started = Instant::now();
        let present: Vec<usize> = (0..cameras).filter(|&c| frame[c].is_some()).collect();
        let mut by_camera: Vec<Option<ViewPose>> = vec![None; cameras];
        if let Some(blazepose) = stack.blazepose() {
            let poses = blazepose_frame(blazepose, &frame, &tracker.crops(), &present).await?;
            for (&c, pose) in present.iter().zip(poses) {
                by_camera[c] = Some(pose);
            }
            tracker.update(by_camera.iter().map(Option::as_ref));
        }
        if let Stack2d::Rle { estimator, boxes } = stack {
            let box_joints = boxes.as_ref().map_or(&[][..], |bp| bp.joints.as_slice());
            rle_frame(estimator, box_joints, &frame, &mut by_camera).await?;
        }
        for c in relabel_mirrored(&mirror, &mut by_camera) {
            warnings.push(format!(
                "frame {f}, camera {}: left/right labels mirrored against the other views; relabelled",
                plan.cameras[c].name()
            ));
        }
        out.push(by_camera);
        times.estimate += started.elapsed();
    }
    Ok((out, times))
}

/// Relabels the views whose 2D pose is mirrored against the other views; returns them.
pub fn relabel_mirrored(mirror: &MirrorCheck, poses: &mut [Option<ViewPose>]) -> Vec<usize> {
    let keypoints: Vec<Option<Vec<Keypoint2d>>> = poses
        .iter()
        .map(|p| {
            p.as_ref()
                .and_then(ViewPose::person)
                .map(|p| p.keypoints.clone())
        })
        .collect();
    let mirrored = mirror.mirrored(&keypoints);
    for &c in &mirrored {
        if let Some(ViewPose::Person(person)) = poses[c].as_mut() {
            mirror.relabel(&mut person.keypoints);
        }
    }
    mirrored
}

/// Whether a 2D keypoint goes into the 3D solve.
fn usable(keypoint: &Keypoint2d, threshold: f64) -> bool {
    keypoint.xy.iter().all(|v| v.is_finite())
        && keypoint.sigma.iter().all(|v| v.is_finite() && *v > 0.0)
        && keypoint.score.is_none_or(|s| s >= threshold)
}

fn accepted_person<'a>(
    pose: Option<&'a ViewPose>,
    pose_threshold: f64,
) -> Option<&'a crate::estimator::PersonPose> {
    pose.and_then(ViewPose::person)
        .filter(|p| p.pose_score >= pose_threshold)
}

/// The 3D stage's input: keypoints and sigma per frame and camera, request joints.
fn clip_keypoints(
    plan: &PosePlan,
    poses: &[Vec<Option<ViewPose>>],
    keypoint_threshold: f64,
    pose_threshold: f64,
) -> Vec<Vec<ViewKeypoints>> {
    poses
        .iter()
        .map(|frame| {
            frame
                .iter()
                .map(|pose| {
                    let person = accepted_person(pose.as_ref(), pose_threshold);
                    let (keypoints, sigma) = plan
                        .estimator_index
                        .iter()
                        .map(|&k| match person.and_then(|p| p.keypoints.get(k)) {
                            Some(kp) if usable(kp, keypoint_threshold) => {
                                (Some([kp.xy.x, kp.xy.y]), [kp.sigma.x, kp.sigma.y])
                            }
                            _ => (None, [DEFAULT_SIGMA_PX; 2]),
                        })
                        .unzip();
                    ViewKeypoints { keypoints, sigma }
                })
                .collect()
        })
        .collect()
}

fn threshold(value: Option<f64>, default: f64, field: &str) -> Result<f64, ApiError> {
    match value {
        None => Ok(default),
        Some(t) if t.is_finite() && (0.0..=1.0).contains(&t) => Ok(t),
        Some(_) => Err(ApiError::invalid(field, "must be in [0, 1]")),
    }
}

/// The 2D stack the request asks for: `options.estimator` names the BlazePose
/// landmark model (the default) or a loaded `rle` estimator.
fn stack_for(state: &AppState, options: &PosesOptions) -> Result<Stack2d, ApiError> {
    let blazepose = match state.blazepose() {
        None => return Err(ApiError::not_ready("models are still loading")),
        Some(bp) => bp.cloned(),
    };
    let rle = state.rle_estimators();
    let available = || {
        blazepose
            .iter()
            .map(|bp| bp.landmark.name.as_str())
            .chain(rle.iter().map(|r| r.model.name.as_str()))
            .map(|n| format!("`{n}`"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    match (&options.estimator, &blazepose) {
        (None, Some(bp)) => Ok(Stack2d::BlazePose(Arc::clone(bp))),
        (Some(name), Some(bp)) if *name == bp.landmark.name => {
            Ok(Stack2d::BlazePose(Arc::clone(bp)))
        }
        (Some(name), _) => match rle.iter().find(|r| r.model.name == *name) {
            Some(estimator) => Ok(Stack2d::Rle {
                estimator: Arc::clone(estimator),
                boxes: blazepose,
            }),
            None => Err(ApiError::invalid(
                "options.estimator",
                format!("no 2D estimator `{name}` is served; available: {}", available()),
            )),
        },
        (None, None) => Err(ApiError::invalid(
            "options.estimator",
            match rle.is_empty() {
                true => "no 2D estimator is loaded (models/ needs the BlazePose detector and landmark model)".to_string(),
                false => format!("name a 2D estimator; available: {}", available()),
            },
        )),
    }
}

fn check_window(state: &AppState, options: &PosesOptions) -> Result<(), ApiError> {
    let Some(window) = options.window else {
        return Ok(());
    };
    let loaded = state.compiler().flatten().map(|c| c.window);
    match loaded {
        Some(w) if w == window => Ok(()),
        Some(w) => Err(ApiError::invalid(
            "options.window",
            format!("the loaded compiler's window is {w} frames, not {window}"),
        )),
        None => Err(ApiError::invalid("options.window", "no compiler is loaded")),
    }
}

/// The whole `/v1/poses` pipeline on gathered images.
pub async fn estimate_poses(
    state: &AppState,
    input: PosesInput,
) -> Result<PosesResponse, ApiError> {
    let started = Instant::now();
    let options = input.options.clone();
    let keypoint_threshold = threshold(
        options.keypoint_score_threshold,
        DEFAULT_KEYPOINT_SCORE,
        "options.keypoint_score_threshold",
    )?;
    let pose_threshold = threshold(
        options.pose_score_threshold,
        crate::estimator::landmarks::MIN_POSE_SCORE,
        "options.pose_score_threshold",
    )?;
    if let Some(min_views) = options.min_views {
        if min_views < MIN_VIEWS {
            return Err(ApiError::invalid("options.min_views", "must be at least 2"));
        }
    }
    check_window(state, &options)?;
    let stack = stack_for(state, &options)?;
    let mut plan = plan(input, stack.joints())?;
    let mut warnings = Vec::new();
    let mut timing_ms = BTreeMap::new();

    check_images(&mut plan, &mut warnings)?;
    plan.keep_cameras_with_images();
    let (poses, times) = estimate_2d(&stack, &plan, &mut warnings).await?;
    record(state, &mut timing_ms, "decode", times.decode);
    record(state, &mut timing_ms, "estimator2d", times.estimate);

    let frames = clip_keypoints(&plan, &poses, keypoint_threshold, pose_threshold);
    warn_thin_frames(&plan, &poses, pose_threshold, &mut warnings);
    let (frames_out, refined) = if plan.cameras.len() < MIN_VIEWS {
        warnings
            .push("fewer than 2 cameras with a usable image: 2D results only, 3D is null".into());
        (null_frames(frames.len(), plan.joints.len()), None)
    } else {
        let clip = Clip {
            cameras: plan.cameras.clone(),
            units: plan.units.clone(),
            joints: plan.joints.clone(),
            frames,
            solver: match options.solver.unwrap_or_default() {
                Solver::Newton => Solver3d::Newton,
                Solver::Lbfgs => Solver3d::Lbfgs,
            },
            image_density: stack.image_density(),
        };
        let (
            _,
            Solved {
                frames,
                refined,
                timing_ms: solve_ms,
            },
        ) = solve_clip(state, clip, &options.triangulation()).await?;
        timing_ms.extend(solve_ms);
        (frames, refined)
    };
    let views_2d = options
        .return_2d
        .then(|| views_2d(&plan, &poses, refined.as_ref(), pose_threshold));
    timing_ms.insert("total".into(), started.elapsed().as_secs_f64() * 1e3);
    Ok(PosesResponse {
        joints: plan.joints,
        units: plan.units,
        method: options.method,
        frames: frames_out,
        views_2d,
        warnings,
        timing_ms,
    })
}

fn record(state: &AppState, timing_ms: &mut BTreeMap<String, f64>, stage: &str, elapsed: Duration) {
    state.telemetry.record_stage(stage, elapsed);
    timing_ms.insert(stage.to_string(), elapsed.as_secs_f64() * 1e3);
}

/// A warning for every frame with fewer than two views that gave a pose.
fn warn_thin_frames(
    plan: &PosePlan,
    poses: &[Vec<Option<ViewPose>>],
    pose_threshold: f64,
    warnings: &mut Vec<String>,
) {
    for (f, frame) in poses.iter().enumerate() {
        let with_pose: Vec<&str> = frame
            .iter()
            .enumerate()
            .filter(|(_, p)| accepted_person(p.as_ref(), pose_threshold).is_some())
            .map(|(c, _)| plan.cameras[c].name())
            .collect();
        if with_pose.len() < MIN_VIEWS && plan.cameras.len() >= MIN_VIEWS {
            warnings.push(format!(
                "frame {f}: {} view(s) with a pose ({}): fewer than 2, its 3D is null",
                with_pose.len(),
                with_pose.join(", ")
            ));
        }
    }
}

fn null_frames(frames: usize, joints: usize) -> Vec<FrameOutput> {
    (0..frames)
        .map(|_| FrameOutput {
            keypoints3d: vec![None; joints],
            covariance: vec![None; joints],
            reprojection_error_px: vec![None; joints],
            views_used: vec![Vec::new(); joints],
            views_discounted: Vec::new(),
        })
        .collect()
}

/// Axis-aligned bounds of a (rotated) ROI.
fn roi_bounds(roi: &crate::estimator::Roi) -> [f64; 4] {
    let corners = [(-0.5, -0.5), (0.5, -0.5), (-0.5, 0.5), (0.5, 0.5)]
        .map(|(x, y)| roi.image_from_normalized(Vector2::new(x + 0.5, y + 0.5)));
    let (mut lo, mut hi) = (corners[0], corners[0]);
    for c in &corners[1..] {
        lo = lo.inf(c);
        hi = hi.sup(c);
    }
    [lo.x, lo.y, hi.x - lo.x, hi.y - lo.y]
}

fn views_2d(
    plan: &PosePlan,
    poses: &[Vec<Option<ViewPose>>],
    refined: Option<&crate::compiler::RefinedClip>,
    pose_threshold: f64,
) -> Vec<Vec<View2dOutput>> {
    poses
        .iter()
        .enumerate()
        .map(|(f, frame)| {
            frame
                .iter()
                .enumerate()
                .filter_map(|(c, pose)| {
                    let pose = pose.as_ref()?;
                    let camera = &plan.cameras[c];
                    let person = accepted_person(Some(pose), pose_threshold);
                    let pick = |k: usize| person.and_then(|p| p.keypoints.get(k));
                    let compiler = refined.and_then(|r| r.get(f)).and_then(|r| r.get(c));
                    let compiler_points = compiler.map(|joints| {
                        joints
                            .iter()
                            .map(|j| {
                                j.and_then(|(mu, sigma)| {
                                    camera
                                        .raw_from_undistorted_pixel(&Vector2::from(mu))
                                        .ok()
                                        .map(|p| ([p.x, p.y], sigma))
                                })
                            })
                            .collect::<Vec<_>>()
                    });
                    Some(View2dOutput {
                        camera: camera.name().to_string(),
                        keypoints: plan
                            .estimator_index
                            .iter()
                            .map(|&k| pick(k).map(|kp| [kp.xy.x, kp.xy.y]))
                            .collect(),
                        sigma: plan
                            .estimator_index
                            .iter()
                            .map(|&k| pick(k).map(|kp| [kp.sigma.x, kp.sigma.y]))
                            .collect(),
                        scores: plan
                            .estimator_index
                            .iter()
                            .map(|&k| pick(k).and_then(|kp| kp.score))
                            .collect(),
                        compiler_keypoints: compiler_points
                            .as_ref()
                            .map(|v| v.iter().map(|p| p.map(|p| p.0)).collect()),
                        compiler_sigma: compiler_points
                            .as_ref()
                            .map(|v| v.iter().map(|p| p.map(|p| p.1)).collect()),
                        bbox: pose
                            .person()
                            .map(|p| p.person_box.unwrap_or_else(|| roi_bounds(&p.roi))),
                        score: match pose {
                            ViewPose::Person(p) => Some(p.pose_score),
                            ViewPose::NoPerson { pose_score, .. } => *pose_score,
                        },
                        crop: pose.person().map(|p| {
                            match p.source {
                                RoiSource::Detector => "detector",
                                RoiSource::Tracking => "tracking",
                                RoiSource::Box => "box",
                            }
                            .to_string()
                        }),
                    })
                })
                .collect()
        })
        .collect()
}
