//! The 3D stage of every method on a validated clip: DLT / RANSAC, the MLE, and
//! `upose3d` (the compiler's refinement fused into the MLE), with the optional
//! trajectory refinement. The compiler and the solver run off the async threads.

use std::sync::Arc;
use std::time::Instant;

use super::clip::Clip;
use super::error::PipelineError;
use super::output::{frame_output, mle_frame_output, within_sigma};
use super::{Pipeline, StageTimes};
use crate::compiler::RefinedClip;
use crate::density::{ResidualModel, DEFAULT_STUDENT_DOF, RLE_LAPLACE_SCALE};
use crate::schema::{
    AccelerationSd, Density, FrameOutput, Method, TemporalPriorOutput, TriangulateOptions,
};
use crate::triangulate::mle::{
    mle_clip, refine_trajectories, AccelerationPrior, CompilerBranch, MleEstimate, MleParams,
    TemporalParams,
};
use crate::triangulate::{self, RansacParams, TriangulationParams};

/// Default `max_sigma_3d` for `upose3d`, in millimetres (scaled to the rig's units),
/// on the MLE's own covariance: the test runs on the calibrated covariance against
/// this times the square root of the compiler's `covariance_scale`, so a default
/// request keeps the same joints whatever the calibration.
pub const DEFAULT_MAX_SIGMA_3D_MM: f64 = 150.0;
/// Most Newton iterations of a trajectory refinement.
const TEMPORAL_MAX_ITERATIONS: usize = 30;
/// Most frames one request may refine as trajectories: the refinement solves a
/// dense system of 3 × frames unknowns per joint (cubic in the frames), so longer
/// takes go in consecutive requests.
pub const MAX_TEMPORAL_FRAMES: usize = 64;

/// The solver a method runs.
enum Solve {
    Native(triangulate::Method),
    Mle(ResidualModel),
    /// Image branch (Student-t) plus the compiler branch.
    Upose3d {
        max_sigma_3d: Option<f64>,
    },
}

/// Millimetres in one unit of `units` (`mm` when unstated).
fn mm_per_unit(units: &str) -> f64 {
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
}

/// The solver's frames, and the clip's own prior when it was asked for.
struct SolverOutput {
    frames: Vec<FrameOutput>,
    temporal_prior: Option<TemporalPriorOutput>,
}

impl From<Vec<FrameOutput>> for SolverOutput {
    fn from(frames: Vec<FrameOutput>) -> Self {
        SolverOutput {
            frames,
            temporal_prior: None,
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

impl Pipeline {
    /// Runs the requested method over a validated clip, off the async threads.
    /// Gives the clip back with the result.
    pub async fn solve_clip(
        &self,
        clip: Clip,
        options: &TriangulateOptions,
    ) -> Result<(Clip, Solved), PipelineError> {
        let solve = solver_for(options)?;
        let min_views = options.min_views.unwrap_or(triangulate::MIN_VIEWS);
        let temporal = temporal_for(options, &clip.units, clip.frames.len())?;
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
        let (clip, refined, frames) = tokio::task::spawn_blocking(move || {
            let compiler = refined.as_ref().map(|(c, r)| CompilerBranch {
                keypoints: r,
                model: &c.density,
                sigma_scale: c.fusion.sigma_scale,
            });
            let covariance_scale = refined
                .as_ref()
                .map_or(1.0, |(c, _)| c.fusion.covariance_scale);
            let frames = run_solver(
                &clip,
                &solve,
                min_views,
                compiler.as_ref(),
                covariance_scale,
                temporal.as_ref(),
            );
            (clip, refined.map(|(_, r)| r), frames)
        })
        .await
        .map_err(|e| PipelineError::internal(format!("triangulation task failed: {e}")))?;
        let SolverOutput {
            frames,
            temporal_prior,
        } = frames?;
        stages.push(solver_stage(options.method), started.elapsed());
        Ok((
            clip,
            Solved {
                frames,
                refined,
                stages,
                temporal_prior,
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
    let min_views = options.min_views.unwrap_or(triangulate::MIN_VIEWS);
    let temporal = temporal_for(options, &clip.units, clip.frames.len())?;
    run_solver(clip, &solve, min_views, None, 1.0, temporal.as_ref()).map(|out| out.frames)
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
        (Some(AccelerationSd::Auto), None) => Ok(Some(AccelerationPrior::FromClip)),
        (Some(AccelerationSd::PerFrameSquared(sd)), None) if positive(sd) => {
            Ok(Some(AccelerationPrior::Fixed(sd)))
        }
        (Some(AccelerationSd::PerFrameSquared(_)), None) => Err(PipelineError::invalid(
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

/// The MLE over the clip (with the compiler branch when given), then the
/// trajectory refinement when asked for.
fn mle_estimates(
    clip: &Clip,
    image: &ResidualModel,
    compiler: Option<&CompilerBranch<'_>>,
    min_views: usize,
    temporal: Option<&TemporalParams>,
) -> (Vec<Vec<Option<MleEstimate>>>, Option<TemporalPriorOutput>) {
    let params = MleParams {
        solver: clip.solver,
        ..MleParams::for_units(&clip.units)
    };
    let mut estimates = mle_clip(
        &clip.cameras,
        &clip.frames,
        image,
        compiler,
        min_views,
        &params,
    );
    let fit = temporal.and_then(|temporal| {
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
    min_views: usize,
    compiler: Option<&CompilerBranch<'_>>,
    covariance_scale: f64,
    temporal: Option<&TemporalParams>,
) -> Result<SolverOutput, PipelineError> {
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
        Solve::Mle(model) => {
            let model = clip.image_density.as_ref().unwrap_or(model);
            let (estimates, temporal_prior) = mle_estimates(clip, model, None, min_views, temporal);
            Ok(SolverOutput {
                frames: estimates
                    .iter()
                    .map(|frame| mle_frame_output(&clip.cameras, frame))
                    .collect(),
                temporal_prior,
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
            let (estimates, temporal_prior) =
                mle_estimates(clip, &image, compiler, min_views, temporal);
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
            })
        }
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
            Some(limit) if !(limit.is_finite() && limit > 0.0) => Err(PipelineError::invalid(
                "options.max_sigma_3d",
                "must be a positive length in the rig's units",
            )),
            max_sigma_3d => Ok(Solve::Upose3d { max_sigma_3d }),
        },
    }
}
