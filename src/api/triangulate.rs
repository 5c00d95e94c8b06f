//! `POST /v1/triangulate`: validates a request of 2D keypoints against its rig,
//! turns it into per-view observations and runs the requested method off the
//! async threads.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;

use axum::extract::State;
use axum::Json;

use super::error::{ApiError, ApiJson, ErrorBody};
use super::types::{
    Density, FrameOutput, Method, Solver, TriangulateOptions, TriangulateRequest,
    TriangulateResponse, ViewInput,
};
use super::AppState;
use crate::camera::{cameras_from_specs, Camera, CameraSpec};
use crate::compiler::RefinedClip;
use crate::density::{ResidualModel, DEFAULT_STUDENT_DOF, RLE_LAPLACE_SCALE};
use crate::triangulate::mle::{
    mle_clip, refine_trajectories, sigma_from_score, CompilerBranch, MleEstimate, MleParams,
    Solver3d, TemporalParams, ViewKeypoints, DEFAULT_SIGMA_PX,
};
use crate::triangulate::{
    self, weight_from_sigma, JointEstimate, RansacParams, TriangulationParams, ViewObservations,
};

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

/// The solver a method runs.
enum Solve {
    Native(triangulate::Method),
    Mle(ResidualModel),
    /// Image branch (Student-t) plus the compiler branch.
    Upose3d {
        max_sigma_3d: Option<f64>,
    },
}

/// Default `max_sigma_3d` for `upose3d`, in millimetres (scaled to the rig's units).
pub const DEFAULT_MAX_SIGMA_3D_MM: f64 = 150.0;

/// Millimetres in one unit of `units` (`mm` when unstated).
fn mm_per_unit(units: &str) -> f64 {
    match units {
        "m" => 1000.0,
        "cm" => 10.0,
        _ => 1.0,
    }
}

/// Triangulate 2D keypoints of calibrated views into 3D.
#[utoipa::path(post, path = "/v1/triangulate", tag = "pose", request_body = TriangulateRequest, responses(
    (status = 200, body = TriangulateResponse),
    (status = 400, description = "malformed JSON", body = ErrorBody),
    (status = 413, description = "too large", body = ErrorBody),
    (status = 422, description = "semantically invalid; `field` names the JSON path", body = ErrorBody),
    (status = 429, description = "overloaded", body = ErrorBody)))]
pub async fn triangulate(
    State(state): State<Arc<AppState>>,
    ApiJson(request): ApiJson<TriangulateRequest>,
) -> Result<Json<TriangulateResponse>, ApiError> {
    let started = Instant::now();
    let specs = resolve_cameras(&state, request.cameras.as_ref(), request.rig.as_ref())?;
    let method = request.options.method;
    let clip = validate(specs, &request)?;
    let (clip, solved) = solve_clip(&state, clip, &request.options).await?;
    let mut timing_ms = solved.timing_ms;
    timing_ms.insert("total".to_string(), started.elapsed().as_secs_f64() * 1e3);
    Ok(Json(TriangulateResponse {
        joints: clip.joints,
        units: clip.units,
        method,
        frames: solved.frames,
        warnings: Vec::new(),
        timing_ms,
    }))
}

/// The 3D result of a clip, with what the compiler refined (for `upose3d`).
pub struct Solved {
    pub frames: Vec<FrameOutput>,
    /// `upose3d`: the compiler's `mu′`, `sigma′` per frame, view and joint.
    pub refined: Option<RefinedClip>,
    /// Milliseconds per stage (`compiler`, and the solver's name or `mle`).
    pub timing_ms: BTreeMap<String, f64>,
}

/// Runs the requested method over a validated clip, off the async threads;
/// records the stages in the telemetry. Gives the clip back with the result.
pub async fn solve_clip(
    state: &AppState,
    clip: Clip,
    options: &TriangulateOptions,
) -> Result<(Clip, Solved), ApiError> {
    let method = options.method;
    let solve = solver_for(options)?;
    let min_views = options.min_views.unwrap_or(triangulate::MIN_VIEWS);
    let temporal = temporal_for(options, &clip.units, clip.frames.len())?;
    let mut timing_ms = BTreeMap::new();

    let refined = match solve {
        Solve::Upose3d { .. } => {
            let compiler = match state.compiler() {
                None => return Err(ApiError::not_ready("models are still loading")),
                Some(None) => {
                    return Err(ApiError::invalid(
                        "options.method",
                        "method `upose3d` needs a compiler model; none is loaded",
                    ))
                }
                Some(Some(compiler)) => Arc::clone(compiler),
            };
            let compile_started = Instant::now();
            let refined = compiler
                .refine(&clip.cameras, &clip.frames, &clip.joints)
                .await
                .map_err(|e| ApiError::internal(format!("pose compiler: {e}")))?;
            let elapsed = compile_started.elapsed();
            state.telemetry.record_stage("compiler", elapsed);
            timing_ms.insert("compiler".to_string(), elapsed.as_secs_f64() * 1e3);
            Some((compiler, refined))
        }
        _ => None,
    };

    let solve_started = Instant::now();
    let (clip, refined, frames) = tokio::task::spawn_blocking(move || {
        let compiler = refined.as_ref().map(|(c, r)| CompilerBranch {
            keypoints: r,
            model: &c.density,
        });
        let frames = run_solver(
            &clip,
            &solve,
            min_views,
            compiler.as_ref(),
            temporal.as_ref(),
        );
        (clip, refined.map(|(_, r)| r), frames)
    })
    .await
    .map_err(|e| ApiError::internal(format!("triangulation task failed: {e}")))?;
    let frames = frames?;
    let solve_elapsed = solve_started.elapsed();
    let solver_stage = if method == Method::Upose3d {
        "mle"
    } else {
        method.name()
    };
    state.telemetry.record_stage(solver_stage, solve_elapsed);
    timing_ms.insert(solver_stage.to_string(), solve_elapsed.as_secs_f64() * 1e3);
    Ok((
        clip,
        Solved {
            frames,
            refined,
            timing_ms,
        },
    ))
}

/// `dlt`, `ransac` or `mle` on a validated clip, on the calling thread (no
/// compiler, no telemetry): the offline and fuzzing entry to the solvers.
pub fn solve_without_compiler(
    clip: &Clip,
    options: &TriangulateOptions,
) -> Result<Vec<FrameOutput>, ApiError> {
    let solve = solver_for(options)?;
    if matches!(solve, Solve::Upose3d { .. }) {
        return Err(ApiError::invalid(
            "options.method",
            "`upose3d` needs the compiler: use solve_clip",
        ));
    }
    let min_views = options.min_views.unwrap_or(triangulate::MIN_VIEWS);
    let temporal = temporal_for(options, &clip.units, clip.frames.len())?;
    run_solver(clip, &solve, min_views, None, temporal.as_ref())
}

/// Most Newton iterations of a trajectory refinement.
const TEMPORAL_MAX_ITERATIONS: usize = 30;
/// Most frames one request may refine as trajectories: the refinement solves a
/// dense system of 3 × frames unknowns per joint (cubic in the frames), so longer
/// takes go in consecutive requests.
pub const MAX_TEMPORAL_FRAMES: usize = 64;

/// The trajectory refinement `options.acceleration_sd` asks for (`mle`, `upose3d`).
fn temporal_for(
    options: &TriangulateOptions,
    units: &str,
    frames: usize,
) -> Result<Option<TemporalParams>, ApiError> {
    let Some(sd) = options.acceleration_sd else {
        return Ok(None);
    };
    if !(sd.is_finite() && sd > 0.0) {
        return Err(ApiError::invalid(
            "options.acceleration_sd",
            "must be a positive number (rig units per frame²)",
        ));
    }
    if !matches!(options.method, Method::Mle | Method::Upose3d) {
        return Err(ApiError::invalid(
            "options.acceleration_sd",
            "applies to methods `mle` and `upose3d`",
        ));
    }
    if frames > MAX_TEMPORAL_FRAMES {
        return Err(ApiError::invalid(
            "options.acceleration_sd",
            format!("{frames} frames; trajectories are refined over at most {MAX_TEMPORAL_FRAMES} frames per request"),
        ));
    }
    Ok(Some(TemporalParams {
        acceleration_sd: sd,
        max_iterations: TEMPORAL_MAX_ITERATIONS,
        tolerance: MleParams::for_units(units).tolerance,
    }))
}

/// Runs the solver over the clip and formats every frame.
fn run_solver(
    clip: &Clip,
    solve: &Solve,
    min_views: usize,
    compiler: Option<&CompilerBranch<'_>>,
    temporal: Option<&TemporalParams>,
) -> Result<Vec<FrameOutput>, ApiError> {
    match solve {
        Solve::Native(method) => {
            let params = TriangulationParams {
                min_views,
                ..Default::default()
            };
            let estimates = triangulate::triangulate_clip(
                &clip.cameras,
                &clip.weighted_observations(),
                method,
                &params,
            )
            .map_err(|e| ApiError::invalid("frames", e.to_string()))?;
            Ok(estimates
                .iter()
                .map(|frame| frame_output(&clip.cameras, frame, &[]))
                .collect())
        }
        Solve::Mle(model) => {
            let params = MleParams {
                solver: clip.solver,
                ..MleParams::for_units(&clip.units)
            };
            let model = clip.image_density.as_ref().unwrap_or(model);
            let mut estimates =
                mle_clip(&clip.cameras, &clip.frames, model, None, min_views, &params);
            if let Some(temporal) = temporal {
                refine_trajectories(
                    &clip.cameras,
                    &clip.frames,
                    model,
                    None,
                    &mut estimates,
                    temporal,
                );
            }
            Ok(estimates
                .iter()
                .map(|frame| mle_frame_output(&clip.cameras, frame))
                .collect())
        }
        Solve::Upose3d { max_sigma_3d } => {
            let params = MleParams {
                solver: clip.solver,
                ..MleParams::for_units(&clip.units)
            };
            let image = clip
                .image_density
                .clone()
                .unwrap_or(ResidualModel::StudentT {
                    dof: DEFAULT_STUDENT_DOF,
                });
            let limit = max_sigma_3d.unwrap_or(DEFAULT_MAX_SIGMA_3D_MM / mm_per_unit(&clip.units));
            let mut estimates = mle_clip(
                &clip.cameras,
                &clip.frames,
                &image,
                compiler,
                min_views,
                &params,
            );
            if let Some(temporal) = temporal {
                refine_trajectories(
                    &clip.cameras,
                    &clip.frames,
                    &image,
                    compiler,
                    &mut estimates,
                    temporal,
                );
            }
            let confident: Vec<Vec<Option<MleEstimate>>> = estimates
                .into_iter()
                .map(|frame| {
                    frame
                        .into_iter()
                        .map(|e| e.filter(|e| within_sigma(e, limit)))
                        .collect()
                })
                .collect();
            Ok(confident
                .iter()
                .map(|frame| mle_frame_output(&clip.cameras, frame))
                .collect())
        }
    }
}

/// The cameras of a request: inline, or the registered rig it names.
pub fn resolve_cameras(
    state: &AppState,
    cameras: Option<&Vec<CameraSpec>>,
    rig: Option<&String>,
) -> Result<Vec<CameraSpec>, ApiError> {
    match (cameras, rig) {
        (Some(_), Some(_)) => Err(ApiError::invalid(
            "rig",
            "give either `cameras` or `rig`, not both",
        )),
        (Some(cameras), None) => Ok(cameras.clone()),
        (None, Some(id)) => state.rigs.get(id).map_err(|e| e.into_api_error("rig")),
        (None, None) => Err(ApiError::invalid(
            "cameras",
            "give `cameras` or the id of a registered `rig`",
        )),
    }
}

/// The solver for a method, or 422 for a method this build cannot serve.
fn solver_for(options: &TriangulateOptions) -> Result<Solve, ApiError> {
    match options.method {
        Method::Dlt => Ok(Solve::Native(triangulate::Method::Dlt)),
        Method::Ransac => {
            let mut params = RansacParams::default();
            if let Some(threshold) = options.ransac_threshold_px {
                if !(threshold.is_finite() && threshold > 0.0) {
                    return Err(ApiError::invalid(
                        "options.ransac_threshold_px",
                        "must be a positive number of pixels",
                    ));
                }
                params.inlier_threshold_px = threshold;
            }
            Ok(Solve::Native(triangulate::Method::Ransac(params)))
        }
        Method::Mle => Ok(Solve::Mle(match options.density.unwrap_or_default() {
            Density::Student => ResidualModel::StudentT {
                dof: DEFAULT_STUDENT_DOF,
            },
            Density::Laplace => ResidualModel::Laplace {
                scale: RLE_LAPLACE_SCALE,
            },
            Density::Gaussian => ResidualModel::Gaussian,
        })),
        Method::Upose3d => match options.max_sigma_3d {
            Some(limit) if !(limit.is_finite() && limit > 0.0) => Err(ApiError::invalid(
                "options.max_sigma_3d",
                "must be a positive length in the rig's units",
            )),
            max_sigma_3d => Ok(Solve::Upose3d { max_sigma_3d }),
        },
    }
}

pub fn rig_units(specs: &[CameraSpec]) -> Result<String, ApiError> {
    let first = specs.first().and_then(|s| s.units.clone());
    if let Some((index, spec)) = specs.iter().enumerate().find(|(_, s)| s.units != first) {
        return Err(ApiError::invalid(
            format!("cameras[{index}].units"),
            format!(
                "units {:?} differ from cameras[0].units {:?}: one rig has one unit",
                spec.units, first
            ),
        ));
    }
    Ok(first.unwrap_or_else(|| UNKNOWN_UNITS.to_string()))
}

pub fn validate_joints(joints: &[String]) -> Result<(), ApiError> {
    if joints.is_empty() {
        return Err(ApiError::invalid("joints", "must name at least one joint"));
    }
    if joints.len() > MAX_JOINTS {
        return Err(ApiError::payload_too_large(format!(
            "{} joints; at most {MAX_JOINTS}",
            joints.len()
        ))
        .with_field("joints"));
    }
    for (index, joint) in joints.iter().enumerate() {
        if joint.trim().is_empty() {
            return Err(ApiError::invalid(
                format!("joints[{index}]"),
                "empty joint name",
            ));
        }
        if joints[..index].contains(joint) {
            return Err(ApiError::invalid(
                format!("joints[{index}]"),
                format!("joint `{joint}` is named twice"),
            ));
        }
    }
    Ok(())
}

fn validate_sizes(request: &TriangulateRequest, cameras: usize) -> Result<(), ApiError> {
    if request.frames.is_empty() {
        return Err(ApiError::invalid("frames", "must hold at least one frame"));
    }
    if request.frames.len() > MAX_FRAMES {
        return Err(ApiError::payload_too_large(format!(
            "{} frames; at most {MAX_FRAMES}",
            request.frames.len()
        ))
        .with_field("frames"));
    }
    let keypoints = request.frames.len() * cameras * request.joints.len();
    if keypoints > MAX_KEYPOINTS {
        return Err(ApiError::payload_too_large(format!(
            "{keypoints} keypoints (frames × cameras × joints); at most {MAX_KEYPOINTS} per request"
        )));
    }
    Ok(())
}

/// Checks everything about the request and returns the clip in camera order.
pub fn validate(specs: Vec<CameraSpec>, request: &TriangulateRequest) -> Result<Clip, ApiError> {
    if specs.len() < triangulate::MIN_VIEWS {
        return Err(ApiError::invalid(
            "cameras",
            format!("{} camera(s); triangulation needs at least 2", specs.len()),
        ));
    }
    if specs.len() > MAX_CAMERAS {
        return Err(ApiError::payload_too_large(format!(
            "{} cameras; at most {MAX_CAMERAS}",
            specs.len()
        ))
        .with_field("cameras"));
    }
    let cameras = cameras_from_specs(&specs).map_err(|e| {
        let field = e.field().unwrap_or("cameras").to_string();
        ApiError::invalid(field, e.to_string())
    })?;
    let units = rig_units(&specs)?;
    validate_joints(&request.joints)?;
    validate_sizes(request, cameras.len())?;
    if let Some(min_views) = request.options.min_views {
        if min_views < triangulate::MIN_VIEWS {
            return Err(ApiError::invalid("options.min_views", "must be at least 2"));
        }
    }
    let threshold = score_threshold(&request.options)?;
    let frames = request
        .frames
        .iter()
        .enumerate()
        .map(|(f, frame)| frame_observations(&cameras, &request.joints, &frame.views, f, threshold))
        .collect::<Result<Vec<_>, _>>()?;
    let solver = match request.options.solver.unwrap_or_default() {
        Solver::Newton => Solver3d::Newton,
        Solver::Lbfgs => Solver3d::Lbfgs,
    };
    Ok(Clip {
        cameras,
        units,
        joints: request.joints.clone(),
        frames,
        solver,
        image_density: None,
    })
}

fn score_threshold(options: &TriangulateOptions) -> Result<f64, ApiError> {
    match options.score_threshold {
        None => Ok(0.0),
        Some(t) if t.is_finite() && (0.0..=1.0).contains(&t) => Ok(t),
        Some(_) => Err(ApiError::invalid(
            "options.score_threshold",
            "must be in [0, 1]",
        )),
    }
}

fn frame_observations(
    cameras: &[Camera],
    joints: &[String],
    views: &[ViewInput],
    frame: usize,
    score_threshold: f64,
) -> Result<Vec<ViewKeypoints>, ApiError> {
    if views.len() < triangulate::MIN_VIEWS {
        return Err(ApiError::invalid(
            format!("frames[{frame}].views"),
            format!("{} view(s); at least 2 are needed", views.len()),
        ));
    }
    let mut by_camera: Vec<Option<ViewKeypoints>> = vec![None; cameras.len()];
    for (v, view) in views.iter().enumerate() {
        let path = format!("frames[{frame}].views[{v}]");
        let index = cameras
            .iter()
            .position(|c| c.name() == view.camera)
            .ok_or_else(|| {
                ApiError::invalid(
                    format!("{path}.camera"),
                    format!("unknown camera '{}'", view.camera),
                )
            })?;
        if by_camera[index].is_some() {
            return Err(ApiError::invalid(
                format!("{path}.camera"),
                format!("camera '{}' appears twice in this frame", view.camera),
            ));
        }
        by_camera[index] = Some(view_observations(
            view,
            joints.len(),
            &path,
            score_threshold,
        )?);
    }
    Ok(by_camera
        .into_iter()
        .map(|v| {
            v.unwrap_or_else(|| ViewKeypoints {
                keypoints: vec![None; joints.len()],
                sigma: vec![[DEFAULT_SIGMA_PX; 2]; joints.len()],
            })
        })
        .collect())
}

fn check_len(len: usize, joints: usize, field: &str) -> Result<(), ApiError> {
    if len == joints {
        Ok(())
    } else {
        Err(ApiError::invalid(
            field,
            format!("{len} entries for {joints} joints"),
        ))
    }
}

/// Keypoints and sigma of one view. Sigma comes from `sigma` when given, else from
/// `scores` (`sigma_from_score`), else `DEFAULT_SIGMA_PX`; a keypoint whose score is
/// zero or below the threshold is missing.
fn view_observations(
    view: &ViewInput,
    joints: usize,
    path: &str,
    score_threshold: f64,
) -> Result<ViewKeypoints, ApiError> {
    check_len(view.keypoints.len(), joints, &format!("{path}.keypoints"))?;
    let mut keypoints = view.keypoints.clone();
    for (k, point) in keypoints.iter().enumerate() {
        if point.is_some_and(|p| !p.iter().all(|x| x.is_finite())) {
            return Err(ApiError::invalid(
                format!("{path}.keypoints[{k}]"),
                "coordinates must be finite",
            ));
        }
    }
    let mut sigma = vec![[DEFAULT_SIGMA_PX; 2]; joints];
    if let Some(scores) = &view.scores {
        check_len(scores.len(), joints, &format!("{path}.scores"))?;
        for (k, score) in scores.iter().enumerate() {
            let Some(score) = *score else { continue };
            if !(score.is_finite() && (0.0..=1.0).contains(&score)) {
                return Err(ApiError::invalid(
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
    if let Some(given) = &view.sigma {
        check_len(given.len(), joints, &format!("{path}.sigma"))?;
        for (k, s) in given.iter().enumerate() {
            let Some(s) = *s else { continue };
            if weight_from_sigma(s).is_none() {
                return Err(ApiError::invalid(
                    format!("{path}.sigma[{k}]"),
                    "sigma must be finite and > 0",
                ));
            }
            sigma[k] = s;
        }
    }
    Ok(ViewKeypoints { keypoints, sigma })
}

fn camera_names(cameras: &[Camera], views: &[usize]) -> Vec<String> {
    views
        .iter()
        .filter_map(|&v| cameras.get(v))
        .map(|c| c.name().to_string())
        .collect()
}

fn frame_output(
    cameras: &[Camera],
    frame: &[Option<JointEstimate>],
    covariance: &[Option<[f64; 6]>],
) -> FrameOutput {
    FrameOutput {
        keypoints3d: frame
            .iter()
            .map(|e| e.as_ref().map(|e| e.point_in_world.into()))
            .collect(),
        covariance: (0..frame.len())
            .map(|k| covariance.get(k).copied().flatten())
            .collect(),
        reprojection_error_px: frame
            .iter()
            .map(|e| {
                e.as_ref()
                    .map(|e| e.mean_reprojection_error_px)
                    .filter(|x| x.is_finite())
            })
            .collect(),
        views_used: frame
            .iter()
            .map(|e| {
                e.as_ref()
                    .map(|e| camera_names(cameras, &e.views_used))
                    .unwrap_or_default()
            })
            .collect(),
        views_discounted: Vec::new(),
    }
}

/// Whether an estimate has a positive-definite covariance whose largest standard
/// deviation is within `limit`.
fn within_sigma(estimate: &MleEstimate, limit: f64) -> bool {
    estimate
        .covariance
        .as_ref()
        .is_some_and(|c| c.symmetric_eigen().eigenvalues.max().sqrt() <= limit)
}

/// Upper triangle `[cxx, cxy, cxz, cyy, cyz, czz]`.
fn upper_triangle(c: &nalgebra::Matrix3<f64>) -> [f64; 6] {
    [
        c[(0, 0)],
        c[(0, 1)],
        c[(0, 2)],
        c[(1, 1)],
        c[(1, 2)],
        c[(2, 2)],
    ]
}

fn mle_frame_output(cameras: &[Camera], frame: &[Option<MleEstimate>]) -> FrameOutput {
    let estimates: Vec<Option<JointEstimate>> = frame
        .iter()
        .map(|e| e.as_ref().map(|e| e.estimate.clone()))
        .collect();
    let covariance: Vec<Option<[f64; 6]>> = frame
        .iter()
        .map(|e| {
            e.as_ref()
                .and_then(|e| e.covariance.as_ref())
                .map(upper_triangle)
        })
        .collect();
    let mut output = frame_output(cameras, &estimates, &covariance);
    output.views_discounted = frame
        .iter()
        .map(|e| {
            e.as_ref()
                .map(|e| camera_names(cameras, &e.views_discounted))
                .unwrap_or_default()
        })
        .collect();
    output
}
