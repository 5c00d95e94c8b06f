//! The 3D stage of every method on a validated clip: DLT / RANSAC, the MLE, and
//! `upose3d` (the compiler's refinement fused into the MLE), with the optional
//! trajectory refinement. The compiler and the solver run off the async threads.

use std::sync::Arc;
use std::time::Instant;

use super::bones::{apply_bone_prior, bone_setting_for, BoneSetting};
use super::clip::Clip;
use super::error::PipelineError;
use super::output::{frame_output, mle_frame_output, within_sigma};
use super::rig::{clip_health, health_warnings};
use super::{Pipeline, StageTimes};
use crate::compiler::RefinedClip;
use crate::density::{ResidualModel, DEFAULT_STUDENT_DOF, RLE_LAPLACE_SCALE};
use crate::rigfit::CameraHealth;
use crate::schema::{
    Density, FrameOutput, Method, NumberOrAuto, TemporalPriorOutput, TriangulateOptions,
};
use crate::triangulate::mle::{
    mle_clip, refine_trajectories, AccelerationPrior, CompilerBranch, MleEstimate, MleParams,
    TemporalParams,
};
use crate::triangulate::{self, noise, RansacParams, TriangulationParams};

/// Default `max_sigma_3d` in millimetres (scaled to the rig's units): an `mle` or
/// `upose3d` joint whose largest standard deviation exceeds it is null (a point
/// metres off with a metre-wide covariance is no answer). `upose3d` tests its
/// calibrated covariance against this times the square root of the compiler's
/// `covariance_scale`, so a default request keeps the same joints whatever the
/// calibration; the placement sd is added after the test.
pub const DEFAULT_MAX_SIGMA_3D_MM: f64 = 150.0;
/// Default `placement_sd` in millimetres (scaled to the rig's units) for requests
/// that say nothing of their keypoints' noise: the 3D error that the views of a
/// joint share, on real detections. Fitted on h36m-dev S1, S5, S6 (Stacked
/// Hourglass, 4 views) so that `mle`'s 95 % ellipsoids hold 95 % of the true
/// joints (`training/scripts/fit_placement_h36m.py`); checked on S7, S8 and the
/// other methods (README).
pub const DEFAULT_PLACEMENT_SD_MM: f64 = 30.0;
/// Most Newton iterations of a trajectory refinement.
const TEMPORAL_MAX_ITERATIONS: usize = 30;
/// Most frames one request may refine as trajectories: the refinement solves a
/// dense system of 3 × frames unknowns per joint (cubic in the frames), so longer
/// takes go in consecutive requests.
pub const MAX_TEMPORAL_FRAMES: usize = 64;

/// The solver a method runs.
enum Solve {
    Native(triangulate::Method),
    Mle {
        model: ResidualModel,
        max_sigma_3d: Option<f64>,
    },
    /// Image branch (Student-t) plus the compiler branch.
    Upose3d {
        max_sigma_3d: Option<f64>,
    },
}

/// Millimetres in one unit of `units` (`mm` when unstated).
pub(super) fn mm_per_unit(units: &str) -> f64 {
    match units {
        "m" => 1000.0,
        "cm" => 10.0,
        _ => 1.0,
    }
}

/// The 3D result of a clip, with what the compiler refined (for `upose3d`).
pub struct Solved {
    pub frames: Vec<FrameOutput>,
    /// `upose3d`: the compiler's `mu′`, `sigma′` per frame, view and joint.
    pub refined: Option<RefinedClip>,
    /// Time per stage (`compiler`, and the solver's name or `mle`).
    pub stages: StageTimes,
    /// `acceleration_sd: "auto"`: the prior the clip supported.
    pub temporal_prior: Option<TemporalPriorOutput>,
    /// `sigma_scale: "auto"`: the per-joint factor on the image sigmas.
    pub sigma_scale: Option<Vec<f64>>,
    /// The placement sd added to every covariance, when one was (rig units).
    pub placement_sd: Option<f64>,
    /// Every camera's health from the clip's keypoints (`rigfit`).
    pub health: Vec<CameraHealth>,
    /// One line per camera judged `off` or `suspect`.
    pub warnings: Vec<String>,
}

impl Solved {
    /// The answer of a clip that could not be solved (its frames all null):
    /// nothing refined, timed, estimated or noticed.
    pub fn without_3d(frames: Vec<FrameOutput>) -> Self {
        Solved {
            frames,
            refined: None,
            stages: StageTimes::default(),
            temporal_prior: None,
            sigma_scale: None,
            placement_sd: None,
            health: Vec::new(),
            warnings: Vec::new(),
        }
    }
}

/// The solver's frames, and what the clip itself said when it was asked.
struct SolverOutput {
    frames: Vec<FrameOutput>,
    temporal_prior: Option<TemporalPriorOutput>,
    sigma_scale: Option<Vec<f64>>,
}

impl From<Vec<FrameOutput>> for SolverOutput {
    fn from(frames: Vec<FrameOutput>) -> Self {
        SolverOutput {
            frames,
            temporal_prior: None,
            sigma_scale: None,
        }
    }
}

/// The telemetry name of a method's solve stage (`upose3d` reports its MLE as `mle`).
fn solver_stage(method: Method) -> &'static str {
    match method {
        Method::Upose3d => "mle",
        other => other.name(),
    }
}

/// Whether a solve judges the rig from its clip's keypoints (`Solved::health`
/// and its warnings).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RigCheck {
    #[default]
    Judge,
    /// The caller judges the rig elsewhere (a take's windows, a session's appends).
    Skip,
}

impl Pipeline {
    /// Runs the requested method over a validated clip, off the async threads.
    /// Gives the clip back with the result.
    pub async fn solve_clip(
        &self,
        clip: Clip,
        options: &TriangulateOptions,
    ) -> Result<(Clip, Solved), PipelineError> {
        self.solve_clip_checked(clip, options, RigCheck::Judge)
            .await
    }

    /// [`Pipeline::solve_clip`], judging the rig or not.
    pub async fn solve_clip_checked(
        &self,
        clip: Clip,
        options: &TriangulateOptions,
        rig_check: RigCheck,
    ) -> Result<(Clip, Solved), PipelineError> {
        let solve = solver_for(options)?;
        let settings = settings_for(options, &clip)?;
        let placement_sd = (settings.placement_sd > 0.0).then_some(settings.placement_sd);
        let mut stages = StageTimes::default();

        let refined = match solve {
            Solve::Upose3d { .. } => {
                let compiler = match self.compiler() {
                    None => return Err(PipelineError::NotReady),
                    Some(None) => {
                        return Err(PipelineError::invalid(
                            "options.method",
                            "method `upose3d` needs a compiler model; none is loaded",
                        ))
                    }
                    Some(Some(compiler)) => Arc::clone(compiler),
                };
                let started = Instant::now();
                let refined = compiler
                    .refine(&clip.cameras, &clip.frames, &clip.joints)
                    .await
                    .map_err(|e| PipelineError::internal(format!("pose compiler: {e}")))?;
                stages.push("compiler", started.elapsed());
                Some((compiler, refined))
            }
            _ => None,
        };

        let started = Instant::now();
        let (clip, refined, frames, health, health_time) = tokio::task::spawn_blocking(move || {
            let compiler = refined.as_ref().map(|(c, r)| CompilerBranch {
                keypoints: r,
                model: &c.density,
                sigma_scale: c.fusion.sigma_scale,
            });
            let covariance_scale = refined.as_ref().map_or(1.0, |(c, _)| {
                if settings.temporal.is_some() {
                    c.fusion.temporal_covariance_scale
                } else {
                    c.fusion.covariance_scale
                }
            });
            let frames = run_solver(
                &clip,
                &solve,
                &settings,
                compiler.as_ref(),
                covariance_scale,
            )
            .map(|mut out| {
                if let Some(bones) = &settings.bones {
                    apply_bone_prior(&clip, bones, &mut out.frames);
                }
                add_placement(&mut out.frames, settings.placement_sd);
                out
            });
            let health_started = Instant::now();
            let health = match rig_check {
                RigCheck::Judge => clip_health(&clip),
                RigCheck::Skip => Vec::new(),
            };
            (
                clip,
                refined.map(|(_, r)| r),
                frames,
                health,
                health_started.elapsed(),
            )
        })
        .await
        .map_err(|e| PipelineError::internal(format!("triangulation task failed: {e}")))?;
        let SolverOutput {
            frames,
            temporal_prior,
            sigma_scale,
        } = frames?;
        stages.push(
            solver_stage(options.method),
            started.elapsed().saturating_sub(health_time),
        );
        stages.push("rig_health", health_time);
        Ok((
            clip,
            Solved {
                frames,
                refined,
                stages,
                temporal_prior,
                sigma_scale,
                placement_sd,
                warnings: health_warnings(&health),
                health,
            },
        ))
    }
}

/// `dlt`, `ransac` or `mle` on a validated clip, on the calling thread (no
/// compiler, no models): the offline and fuzzing entry to the solvers.
pub fn solve_without_compiler(
    clip: &Clip,
    options: &TriangulateOptions,
) -> Result<Vec<FrameOutput>, PipelineError> {
    let solve = solver_for(options)?;
    if matches!(solve, Solve::Upose3d { .. }) {
        return Err(PipelineError::invalid(
            "options.method",
            "`upose3d` needs the compiler: use solve_clip",
        ));
    }
    let settings = settings_for(options, clip)?;
    run_solver(clip, &solve, &settings, None, 1.0).map(|out| out.frames)
}

/// What a request asks of the solver besides its method.
struct SolveSettings {
    bones: Option<BoneSetting>,
    min_views: usize,
    temporal: Option<TemporalParams>,
    sigma_scale: SigmaScale,
    /// Added to every covariance as `placement_sd² · I` (rig units; 0: nothing).
    placement_sd: f64,
}

/// The factor on the image branch's sigmas.
#[derive(Clone, Copy, Debug, PartialEq)]
enum SigmaScale {
    Fixed(f64),
    /// Per joint from the clip's residuals (`triangulate::noise`).
    FromClip,
}

fn settings_for(options: &TriangulateOptions, clip: &Clip) -> Result<SolveSettings, PipelineError> {
    Ok(SolveSettings {
        bones: bone_setting_for(options, &clip.joints)?,
        min_views: options.min_views.unwrap_or(triangulate::MIN_VIEWS),
        temporal: temporal_for(options, &clip.units, clip.frames.len())?,
        sigma_scale: sigma_scale_for(options)?,
        placement_sd: placement_sd_for(options, clip)?,
    })
}

/// `options.placement_sd`, or its default: [`DEFAULT_PLACEMENT_SD_MM`] for a clip
/// whose request said nothing of its noise, else 0 (`mle`, `upose3d`; the other
/// methods give no covariance).
fn placement_sd_for(options: &TriangulateOptions, clip: &Clip) -> Result<f64, PipelineError> {
    let with_covariance = matches!(options.method, Method::Mle | Method::Upose3d);
    match options.placement_sd {
        Some(_) if !with_covariance => Err(PipelineError::invalid(
            "options.placement_sd",
            "applies to methods `mle` and `upose3d`",
        )),
        Some(sd) if sd.is_finite() && sd >= 0.0 => Ok(sd),
        Some(_) => Err(PipelineError::invalid(
            "options.placement_sd",
            "must be a length >= 0 in the rig's units",
        )),
        None if with_covariance && clip.noise_unstated => {
            Ok(DEFAULT_PLACEMENT_SD_MM / mm_per_unit(&clip.units))
        }
        None => Ok(0.0),
    }
}

/// Adds `sd² · I` to every covariance of the frames (the shared 3D error of
/// `options.placement_sd`); points, nulls and everything else are unchanged.
fn add_placement(frames: &mut [FrameOutput], sd: f64) {
    if sd <= 0.0 {
        return;
    }
    let variance = sd * sd;
    for covariance in frames
        .iter_mut()
        .flat_map(|f| f.covariance.iter_mut())
        .flatten()
    {
        for diagonal in COVARIANCE_DIAGONAL {
            covariance[diagonal] += variance;
        }
    }
}

/// The diagonal's places in a covariance's upper triangle `[xx, xy, xz, yy, yz, zz]`.
const COVARIANCE_DIAGONAL: [usize; 3] = [0, 3, 5];

/// `options.sigma_scale`, or its default 1. (`"auto"` is not the default: on
/// h36m-dev it moves `mle` 1 % closer to the truth but shrinks the sigmas, as the
/// detector's errors there are mostly consistent across views, a 3D offset that
/// no reprojection residual shows, so its coverage falls; `upose3d` gets worse.)
fn sigma_scale_for(options: &TriangulateOptions) -> Result<SigmaScale, PipelineError> {
    let solver_with_sigma = matches!(options.method, Method::Mle | Method::Upose3d);
    match options.sigma_scale {
        Some(_) if !solver_with_sigma => Err(PipelineError::invalid(
            "options.sigma_scale",
            "applies to methods `mle` and `upose3d`",
        )),
        Some(NumberOrAuto::Auto) => Ok(SigmaScale::FromClip),
        Some(NumberOrAuto::Number(v)) if v.is_finite() && v > 0.0 => Ok(SigmaScale::Fixed(v)),
        Some(NumberOrAuto::Number(_)) => Err(PipelineError::invalid(
            "options.sigma_scale",
            "must be a positive number or \"auto\"",
        )),
        None => Ok(SigmaScale::Fixed(1.0)),
    }
}

/// Per joint, the factor on the clip's sigmas its residuals support, from a
/// Gaussian solve (`triangulate::noise`).
fn noise_scales(clip: &Clip, min_views: usize) -> Vec<f64> {
    let params = mle_params(clip);
    let gaussian = mle_clip(
        &clip.cameras,
        &clip.frames,
        &ResidualModel::Gaussian,
        None,
        min_views,
        &params,
    );
    noise::sigma_scales(&clip.frames, &gaussian)
}

/// The clip with its image sigmas scaled as asked (`None`: unchanged), and the
/// per-joint factors when they came from the clip.
fn scaled_clip(clip: &Clip, settings: &SolveSettings) -> (Option<Clip>, Option<Vec<f64>>) {
    let joints = clip.joints.len();
    let scales = match settings.sigma_scale {
        SigmaScale::Fixed(1.0) => return (None, None),
        SigmaScale::Fixed(scale) => vec![scale; joints],
        SigmaScale::FromClip => noise_scales(clip, settings.min_views),
    };
    let mut scaled = clip.clone();
    noise::scale_sigmas(&mut scaled.frames, &scales);
    let reported = (settings.sigma_scale == SigmaScale::FromClip).then_some(scales);
    (Some(scaled), reported)
}

/// The trajectory refinement `options.acceleration_sd` (or
/// `acceleration_sd_per_s2` with `frame_rate`) asks for (`mle`, `upose3d`).
fn temporal_for(
    options: &TriangulateOptions,
    units: &str,
    frames: usize,
) -> Result<Option<TemporalParams>, PipelineError> {
    let Some(prior) = acceleration_prior(options)? else {
        return Ok(None);
    };
    let field = if options.acceleration_sd.is_some() {
        "options.acceleration_sd"
    } else {
        "options.acceleration_sd_per_s2"
    };
    if !matches!(options.method, Method::Mle | Method::Upose3d) {
        return Err(PipelineError::invalid(
            field,
            "applies to methods `mle` and `upose3d`",
        ));
    }
    if frames > MAX_TEMPORAL_FRAMES {
        return Err(PipelineError::invalid(
            field,
            format!("{frames} frames; trajectories are refined over at most {MAX_TEMPORAL_FRAMES} frames per request"),
        ));
    }
    Ok(Some(TemporalParams {
        prior,
        max_iterations: TEMPORAL_MAX_ITERATIONS,
        tolerance: MleParams::for_units(units).tolerance,
    }))
}

/// The prior the options ask for, in rig units per frame², or none.
fn acceleration_prior(
    options: &TriangulateOptions,
) -> Result<Option<AccelerationPrior>, PipelineError> {
    let positive = |v: f64| v.is_finite() && v > 0.0;
    if let Some(rate) = options.frame_rate {
        if !positive(rate) {
            return Err(PipelineError::invalid(
                "options.frame_rate",
                "must be a positive number of frames per second",
            ));
        }
    }
    match (options.acceleration_sd, options.acceleration_sd_per_s2) {
        (None, None) => Ok(None),
        (Some(_), Some(_)) => Err(PipelineError::invalid(
            "options.acceleration_sd_per_s2",
            "give `acceleration_sd` (per frame²) or `acceleration_sd_per_s2`, not both",
        )),
        (Some(NumberOrAuto::Auto), None) => Ok(Some(AccelerationPrior::FromClip)),
        (Some(NumberOrAuto::Number(sd)), None) if positive(sd) => {
            Ok(Some(AccelerationPrior::Fixed(sd)))
        }
        (Some(NumberOrAuto::Number(_)), None) => Err(PipelineError::invalid(
            "options.acceleration_sd",
            "must be a positive number (rig units per frame²) or \"auto\"",
        )),
        (None, Some(sd)) if !positive(sd) => Err(PipelineError::invalid(
            "options.acceleration_sd_per_s2",
            "must be a positive number (rig units per second²)",
        )),
        (None, Some(sd)) => match options.frame_rate {
            Some(rate) => Ok(Some(AccelerationPrior::Fixed(sd / (rate * rate)))),
            None => Err(PipelineError::invalid(
                "options.frame_rate",
                "`acceleration_sd_per_s2` needs the clip's frame rate",
            )),
        },
    }
}

/// The MLE's settings for the clip: its 3D solver and its units' tolerance.
fn mle_params(clip: &Clip) -> MleParams {
    MleParams {
        solver: clip.solver,
        ..MleParams::for_units(&clip.units)
    }
}

/// The MLE over the clip (with the compiler branch when given), then the
/// trajectory refinement when asked for.
fn mle_estimates(
    clip: &Clip,
    image: &ResidualModel,
    compiler: Option<&CompilerBranch<'_>>,
    settings: &SolveSettings,
) -> (Vec<Vec<Option<MleEstimate>>>, Option<TemporalPriorOutput>) {
    let min_views = settings.min_views;
    let params = mle_params(clip);
    let mut estimates = mle_clip(
        &clip.cameras,
        &clip.frames,
        image,
        compiler,
        min_views,
        &params,
    );
    let fit = settings.temporal.as_ref().and_then(|temporal| {
        refine_trajectories(
            &clip.cameras,
            &clip.frames,
            image,
            compiler,
            &mut estimates,
            temporal,
        )
    });
    let prior = fit.map(|fit| TemporalPriorOutput {
        noise_scale: fit.noise_scale,
        acceleration_sd: fit.acceleration_sd,
    });
    (estimates, prior)
}

/// Runs the solver over the clip and formats every frame; `upose3d`'s fused
/// covariances are multiplied by `covariance_scale` (the compiler's calibration)
/// before its `max_sigma_3d` test.
fn run_solver(
    clip: &Clip,
    solve: &Solve,
    settings: &SolveSettings,
    compiler: Option<&CompilerBranch<'_>>,
    covariance_scale: f64,
) -> Result<SolverOutput, PipelineError> {
    let min_views = settings.min_views;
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
            .map_err(|e| PipelineError::invalid("frames", e.to_string()))?;
            Ok(estimates
                .iter()
                .map(|frame| frame_output(&clip.cameras, frame, &[]))
                .collect::<Vec<_>>()
                .into())
        }
        Solve::Mle {
            model,
            max_sigma_3d,
        } => {
            let model = clip.image_density.as_ref().unwrap_or(model);
            let limit = max_sigma_3d.unwrap_or(DEFAULT_MAX_SIGMA_3D_MM / mm_per_unit(&clip.units));
            let (scaled, sigma_scale) = scaled_clip(clip, settings);
            let clip = scaled.as_ref().unwrap_or(clip);
            let (estimates, temporal_prior) = mle_estimates(clip, model, None, settings);
            Ok(SolverOutput {
                frames: estimates
                    .into_iter()
                    .map(|frame| {
                        let credible: Vec<Option<MleEstimate>> = frame
                            .into_iter()
                            .map(|e| e.filter(|e| e.covariance.is_none() || within_sigma(e, limit)))
                            .collect();
                        mle_frame_output(&clip.cameras, &credible)
                    })
                    .collect(),
                temporal_prior,
                sigma_scale,
            })
        }
        Solve::Upose3d { max_sigma_3d } => {
            let image = clip
                .image_density
                .clone()
                .unwrap_or(ResidualModel::StudentT {
                    dof: DEFAULT_STUDENT_DOF,
                });
            let limit = max_sigma_3d.unwrap_or(
                DEFAULT_MAX_SIGMA_3D_MM * covariance_scale.sqrt() / mm_per_unit(&clip.units),
            );
            let (scaled, sigma_scale) = scaled_clip(clip, settings);
            let clip = scaled.as_ref().unwrap_or(clip);
            let (estimates, temporal_prior) = mle_estimates(clip, &image, compiler, settings);
            let frames = estimates
                .into_iter()
                .map(|frame| {
                    let confident: Vec<Option<MleEstimate>> = frame
                        .into_iter()
                        .map(|e| {
                            e.map(|mut e| {
                                e.covariance = e.covariance.map(|c| c * covariance_scale);
                                e
                            })
                            .filter(|e| within_sigma(e, limit))
                        })
                        .collect();
                    mle_frame_output(&clip.cameras, &confident)
                })
                .collect();
            Ok(SolverOutput {
                frames,
                temporal_prior,
                sigma_scale,
            })
        }
    }
}

/// `options.max_sigma_3d` (`mle`, `upose3d`), checked; `None`: the default.
fn max_sigma_3d_for(options: &TriangulateOptions) -> Result<Option<f64>, PipelineError> {
    match options.max_sigma_3d {
        Some(limit) if !(limit.is_finite() && limit > 0.0) => Err(PipelineError::invalid(
            "options.max_sigma_3d",
            "must be a positive length in the rig's units",
        )),
        limit => Ok(limit),
    }
}

/// The solver for a method, or an error naming the option it cannot serve.
fn solver_for(options: &TriangulateOptions) -> Result<Solve, PipelineError> {
    match options.method {
        Method::Dlt => Ok(Solve::Native(triangulate::Method::Dlt)),
        Method::Ransac => {
            let mut params = RansacParams::default();
            if let Some(threshold) = options.ransac_threshold_px {
                if !(threshold.is_finite() && threshold > 0.0) {
                    return Err(PipelineError::invalid(
                        "options.ransac_threshold_px",
                        "must be a positive number of pixels",
                    ));
                }
                params.inlier_threshold_px = threshold;
            }
            Ok(Solve::Native(triangulate::Method::Ransac(params)))
        }
        Method::Mle => Ok(Solve::Mle {
            model: match options.density.unwrap_or_default() {
                Density::Student => ResidualModel::StudentT {
                    dof: DEFAULT_STUDENT_DOF,
                },
                Density::Laplace => ResidualModel::Laplace {
                    scale: RLE_LAPLACE_SCALE,
                },
                Density::Gaussian => ResidualModel::Gaussian,
            },
            max_sigma_3d: max_sigma_3d_for(options)?,
        }),
        Method::Upose3d => Ok(Solve::Upose3d {
            max_sigma_3d: max_sigma_3d_for(options)?,
        }),
    }
}
