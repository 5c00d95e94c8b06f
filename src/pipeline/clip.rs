//! The validated clip: cameras in rig order, joints, and per frame and camera the
//! keypoints with their per-axis sigma. `validate` turns a `/v1/triangulate`
//! request (2D in) into one, checking every field against the rig and the limits;
//! the images-in path builds one from the 2D stage (`poses`).

use super::error::PipelineError;
use crate::camera::{cameras_from_specs, Camera, CameraSpec};
use crate::density::ResidualModel;
use crate::schema::{PersonInput, Solver, TriangulateOptions, TriangulateRequest, ViewInput};
use crate::triangulate::mle::{sigma_from_score, Solver3d, ViewKeypoints, DEFAULT_SIGMA_PX};
use crate::triangulate::{self, weight_from_sigma, ViewObservations};

/// Most cameras one rig may have.
pub const MAX_CAMERAS: usize = 64;
/// Most joints one request may name.
pub const MAX_JOINTS: usize = 256;
/// Most frames one request may carry.
pub const MAX_FRAMES: usize = 10_000;
/// Most keypoints (frames × views × joints) one request may carry.
pub const MAX_KEYPOINTS: usize = 4_000_000;
/// Units reported when the calibration does not state them.
pub const UNKNOWN_UNITS: &str = "unknown";

/// The validated request: cameras in rig order and observations per frame in that order.
#[derive(Clone)]
pub struct Clip {
    pub cameras: Vec<Camera>,
    pub units: String,
    pub joints: Vec<String>,
    /// `[frame][view in camera order]`: keypoints and sigma per joint.
    pub frames: Vec<Vec<ViewKeypoints>>,
    /// The 3D refinement of `mle` and `upose3d`.
    pub solver: Solver3d,
    /// The image branch's density when the 2D estimator brings its own (an `rle`
    /// model's flow); `None`: the method's default.
    pub image_density: Option<ResidualModel>,
    /// The request said nothing of its keypoints' noise (no `sigma`, no `scores`):
    /// every sigma is the 5 px guess, and `placement_sd` has its default.
    pub noise_unstated: bool,
}

impl Clip {
    /// The DLT / RANSAC view of the clip: weights `1 / sigma`.
    pub fn weighted_observations(&self) -> Vec<Vec<ViewObservations>> {
        self.frames
            .iter()
            .map(|frame| {
                frame
                    .iter()
                    .map(|view| {
                        let weights = view
                            .sigma
                            .iter()
                            .map(|s| weight_from_sigma(*s).unwrap_or(0.0))
                            .collect();
                        ViewObservations::new(view.keypoints.clone(), weights)
                    })
                    .collect()
            })
            .collect()
    }
}

/// The 3D refinement a request's `options.solver` names.
pub fn solver_3d(solver: Option<Solver>) -> Solver3d {
    match solver.unwrap_or_default() {
        Solver::Newton => Solver3d::Newton,
        Solver::Lbfgs => Solver3d::Lbfgs,
    }
}

/// The cameras of a rig of at most [`MAX_CAMERAS`], each checked (the error names
/// the offending `cameras[i]` field).
pub fn rig_cameras(specs: &[CameraSpec]) -> Result<Vec<Camera>, PipelineError> {
    if specs.len() > MAX_CAMERAS {
        return Err(PipelineError::too_large_at(
            "cameras",
            format!("{} cameras; at most {MAX_CAMERAS}", specs.len()),
        ));
    }
    cameras_from_specs(specs).map_err(|e| {
        let field = e.field().unwrap_or("cameras").to_string();
        PipelineError::invalid(field, e.to_string())
    })
}

/// The one unit of a rig (every camera must state the same, or none).
pub fn rig_units(specs: &[CameraSpec]) -> Result<String, PipelineError> {
    let first = specs.first().and_then(|s| s.units.clone());
    if let Some((index, spec)) = specs.iter().enumerate().find(|(_, s)| s.units != first) {
        return Err(PipelineError::invalid(
            format!("cameras[{index}].units"),
            format!(
                "units {:?} differ from cameras[0].units {:?}: one rig has one unit",
                spec.units, first
            ),
        ));
    }
    Ok(first.unwrap_or_else(|| UNKNOWN_UNITS.to_string()))
}

/// Joint names: at least one, at most [`MAX_JOINTS`], none empty or repeated.
pub fn validate_joints(joints: &[String]) -> Result<(), PipelineError> {
    if joints.is_empty() {
        return Err(PipelineError::invalid(
            "joints",
            "must name at least one joint",
        ));
    }
    if joints.len() > MAX_JOINTS {
        return Err(PipelineError::too_large_at(
            "joints",
            format!("{} joints; at most {MAX_JOINTS}", joints.len()),
        ));
    }
    for (index, joint) in joints.iter().enumerate() {
        if joint.trim().is_empty() {
            return Err(PipelineError::invalid(
                format!("joints[{index}]"),
                "empty joint name",
            ));
        }
        if joints[..index].contains(joint) {
            return Err(PipelineError::invalid(
                format!("joints[{index}]"),
                format!("joint `{joint}` is named twice"),
            ));
        }
    }
    Ok(())
}

/// `options.min_views`, when given, is at least 2.
pub fn validate_min_views(min_views: Option<usize>) -> Result<(), PipelineError> {
    match min_views {
        Some(min_views) if min_views < triangulate::MIN_VIEWS => Err(PipelineError::invalid(
            "options.min_views",
            "must be at least 2",
        )),
        _ => Ok(()),
    }
}

/// A request holds at least one frame and at most [`MAX_FRAMES`].
pub(super) fn validate_frame_count(request: &TriangulateRequest) -> Result<(), PipelineError> {
    if request.frames.is_empty() {
        return Err(PipelineError::invalid(
            "frames",
            "must hold at least one frame",
        ));
    }
    if request.frames.len() > MAX_FRAMES {
        return Err(PipelineError::too_large_at(
            "frames",
            format!("{} frames; at most {MAX_FRAMES}", request.frames.len()),
        ));
    }
    Ok(())
}

fn validate_sizes(request: &TriangulateRequest, cameras: usize) -> Result<(), PipelineError> {
    validate_frame_count(request)?;
    let keypoints = request.frames.len() * cameras * request.joints.len();
    if keypoints > MAX_KEYPOINTS {
        return Err(PipelineError::too_large(format!(
            "{keypoints} keypoints (frames × cameras × joints); at most {MAX_KEYPOINTS} per request"
        )));
    }
    Ok(())
}

/// A request's cameras (at least 2) and their unit, after checking its joints
/// and `min_views`.
pub(super) fn request_rig(
    specs: &[CameraSpec],
    request: &TriangulateRequest,
) -> Result<(Vec<Camera>, String), PipelineError> {
    if specs.len() < triangulate::MIN_VIEWS {
        return Err(PipelineError::invalid(
            "cameras",
            format!("{} camera(s); triangulation needs at least 2", specs.len()),
        ));
    }
    let cameras = rig_cameras(specs)?;
    let units = rig_units(specs)?;
    validate_joints(&request.joints)?;
    validate_min_views(request.options.min_views)?;
    Ok((cameras, units))
}

/// Checks everything about a 2D request and returns the clip in camera order.
pub fn validate(
    specs: Vec<CameraSpec>,
    request: &TriangulateRequest,
) -> Result<Clip, PipelineError> {
    let (cameras, units) = request_rig(&specs, request)?;
    validate_sizes(request, cameras.len())?;
    let threshold = score_threshold(&request.options)?;
    let frames = request
        .frames
        .iter()
        .enumerate()
        .map(|(f, frame)| frame_observations(&cameras, &request.joints, &frame.views, f, threshold))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Clip {
        cameras,
        units,
        joints: request.joints.clone(),
        frames,
        solver: solver_3d(request.options.solver),
        image_density: None,
        noise_unstated: noise_unstated(request),
    })
}

/// Whether no view and no person of the request gives `sigma` or `scores`.
pub fn noise_unstated(request: &TriangulateRequest) -> bool {
    let person_unstated = |p: &PersonInput| p.sigma.is_none() && p.scores.is_none();
    request.frames.iter().flat_map(|f| &f.views).all(|v| {
        v.sigma.is_none() && v.scores.is_none() && v.persons.iter().flatten().all(person_unstated)
    })
}

pub(super) fn score_threshold(options: &TriangulateOptions) -> Result<f64, PipelineError> {
    match options.score_threshold {
        None => Ok(0.0),
        Some(t) if t.is_finite() && (0.0..=1.0).contains(&t) => Ok(t),
        Some(_) => Err(PipelineError::invalid(
            "options.score_threshold",
            "must be in [0, 1]",
        )),
    }
}

/// The index of the camera a view names, which must not have a view yet in this
/// frame; errors name `field` (the view's `camera` JSON path).
pub fn camera_slot<T>(
    cameras: &[Camera],
    by_camera: &[Option<T>],
    name: &str,
    field: &str,
) -> Result<usize, PipelineError> {
    let index = cameras
        .iter()
        .position(|c| c.name() == name)
        .ok_or_else(|| PipelineError::invalid(field, format!("unknown camera '{name}'")))?;
    if by_camera[index].is_some() {
        return Err(PipelineError::invalid(
            field,
            format!("camera '{name}' appears twice in this frame"),
        ));
    }
    Ok(index)
}

fn frame_observations(
    cameras: &[Camera],
    joints: &[String],
    views: &[ViewInput],
    frame: usize,
    score_threshold: f64,
) -> Result<Vec<ViewKeypoints>, PipelineError> {
    if views.len() < triangulate::MIN_VIEWS {
        return Err(PipelineError::invalid(
            format!("frames[{frame}].views"),
            format!("{} view(s); at least 2 are needed", views.len()),
        ));
    }
    let mut by_camera: Vec<Option<ViewKeypoints>> = vec![None; cameras.len()];
    for (v, view) in views.iter().enumerate() {
        let path = format!("frames[{frame}].views[{v}]");
        let index = camera_slot(cameras, &by_camera, &view.camera, &format!("{path}.camera"))?;
        by_camera[index] = Some(view_observations(
            view,
            joints.len(),
            &path,
            score_threshold,
        )?);
    }
    Ok(by_camera
        .into_iter()
        .map(|v| v.unwrap_or_else(|| missing_view(joints.len())))
        .collect())
}

/// A camera without keypoints in a frame.
pub fn missing_view(joints: usize) -> ViewKeypoints {
    ViewKeypoints {
        keypoints: vec![None; joints],
        sigma: vec![[DEFAULT_SIGMA_PX; 2]; joints],
    }
}

fn check_len(len: usize, joints: usize, field: &str) -> Result<(), PipelineError> {
    if len == joints {
        Ok(())
    } else {
        Err(PipelineError::invalid(
            field,
            format!("{len} entries for {joints} joints"),
        ))
    }
}

/// Keypoints and sigma of a single-person view (`keypoints`, `sigma`, `scores`).
fn view_observations(
    view: &ViewInput,
    joints: usize,
    path: &str,
    score_threshold: f64,
) -> Result<ViewKeypoints, PipelineError> {
    if view.persons.is_some() {
        return Err(PipelineError::invalid(
            format!("{path}.persons"),
            "this request takes one person per view: give `keypoints`",
        ));
    }
    let keypoints = view.keypoints.as_deref().ok_or_else(|| {
        PipelineError::invalid(
            format!("{path}.keypoints"),
            "missing: give `keypoints` (or `persons`)",
        )
    })?;
    let person = PersonParts {
        keypoints,
        sigma: view.sigma.as_deref(),
        scores: view.scores.as_deref(),
    };
    person_observations(&person, joints, path, score_threshold)
}

/// The keypoints of one 2D person and their sigma or scores, as the wire gives them.
pub struct PersonParts<'a> {
    pub keypoints: &'a [Option<[f64; 2]>],
    pub sigma: Option<&'a [Option<[f64; 2]>]>,
    pub scores: Option<&'a [Option<f64>]>,
}

/// Keypoints and sigma of one 2D person. Sigma comes from `sigma` when given, else
/// from `scores` (`sigma_from_score`), else `DEFAULT_SIGMA_PX`; a keypoint whose
/// score is zero or below the threshold is missing. Errors name fields under `path`.
pub fn person_observations(
    person: &PersonParts,
    joints: usize,
    path: &str,
    score_threshold: f64,
) -> Result<ViewKeypoints, PipelineError> {
    check_len(person.keypoints.len(), joints, &format!("{path}.keypoints"))?;
    let mut keypoints = person.keypoints.to_vec();
    for (k, point) in keypoints.iter().enumerate() {
        if point.is_some_and(|p| !p.iter().all(|x| x.is_finite())) {
            return Err(PipelineError::invalid(
                format!("{path}.keypoints[{k}]"),
                "coordinates must be finite",
            ));
        }
    }
    let mut sigma = vec![[DEFAULT_SIGMA_PX; 2]; joints];
    if let Some(scores) = person.scores {
        check_len(scores.len(), joints, &format!("{path}.scores"))?;
        for (k, score) in scores.iter().enumerate() {
            let Some(score) = *score else { continue };
            if !(score.is_finite() && (0.0..=1.0).contains(&score)) {
                return Err(PipelineError::invalid(
                    format!("{path}.scores[{k}]"),
                    "a score must be in [0, 1]",
                ));
            }
            if score < score_threshold || score == 0.0 {
                keypoints[k] = None;
            }
            sigma[k] = [sigma_from_score(score); 2];
        }
    }
    if let Some(given) = person.sigma {
        check_len(given.len(), joints, &format!("{path}.sigma"))?;
        for (k, s) in given.iter().enumerate() {
            let Some(s) = *s else { continue };
            if weight_from_sigma(s).is_none() {
                return Err(PipelineError::invalid(
                    format!("{path}.sigma[{k}]"),
                    "sigma must be finite and > 0",
                ));
            }
            sigma[k] = s;
        }
    }
    Ok(ViewKeypoints { keypoints, sigma })
}
