//! `upose3d eval`: the held-out synthetic benchmark run through the server's own solve
//! path in process, per method (dlt, ransac, Pose2Sim-style exclusion, mle, upose3d)
//! and per corruption type; the camera-count scaling (2 → 16 views, error and solve
//! time); the aniposelib side by side and the load test read from their JSON; one
//! JSON report, a Markdown headline and PNG charts in `docs/benchmarks/`.
//!
//! - [`set`]: the toolkit's benchmark files.
//! - [`run`]: a method over a set → scored-frame 3D and time per frame.
//! - [`score`] / [`metrics`]: MPJPE, PA-MPJPE, PCK@50 on the common set.
//! - [`report`]: the report, its headline tables and charts.
//! - [`plot`]: the PNG charts.

pub mod metrics;
pub mod persons;
pub mod plot;
pub mod report;
pub mod run;
pub mod score;
pub mod set;

use std::path::{Path, PathBuf};

pub use report::{EvalReport, SetReport};
pub use run::{predict, EvalMethod, Predictions};
pub use set::{BenchSample, BenchSet};

use crate::pipeline::Pipeline;
use crate::schema::NumberOrAuto;

/// Errors of the benchmark harness.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("reading {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("writing {path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {reason}")]
    Invalid { path: PathBuf, reason: String },
    #[error("method {method}, sample {sample}: {message}")]
    Sample {
        method: &'static str,
        sample: usize,
        message: String,
    },
    #[error("method `upose3d` needs a compiler model in the models folder")]
    NoCompiler,
    #[error("chart: {0}")]
    Plot(String),
}

impl EvalError {
    fn invalid(path: &Path, reason: impl Into<String>) -> Self {
        EvalError::Invalid {
            path: path.to_path_buf(),
            reason: reason.into(),
        }
    }
}

/// What one `upose3d eval` run measures.
pub struct EvalConfig {
    /// The main held-out set (4 views, the corruption mix).
    pub main_set: PathBuf,
    pub methods: Vec<EvalMethod>,
    /// The camera-count sets, any order.
    pub scaling_sets: Vec<PathBuf>,
    pub scaling_methods: Vec<EvalMethod>,
    /// Score only the first N samples of every set.
    pub limit: Option<usize>,
    /// The temporal methods' acceleration prior: from each clip (`auto`), or a
    /// fixed sd in the set's units (mm) per frame² per axis.
    pub acceleration_sd: NumberOrAuto,
}

/// The fixed acceleration prior the benchmark used before the prior came from the
/// clip: the per-axis RMS acceleration of the validation motions (3.2 mm/frame² on
/// `scaling_v1_views4.json`, a draw apart from the scored set), rounded.
pub const FIXED_ACCELERATION_SD_MM: f64 = 3.0;

/// Frames per solve: the loaded compiler's window (1 without one).
fn window_of(pipeline: &Pipeline, methods: &[EvalMethod]) -> Result<usize, EvalError> {
    match pipeline.compiler().flatten() {
        Some(compiler) => Ok(compiler.window.max(1)),
        None if methods.iter().any(|m| {
            matches!(
                m,
                EvalMethod::Upose3d | EvalMethod::Upose3dTemporal | EvalMethod::Upose3dBones
            )
        }) =>
        {
            Err(EvalError::NoCompiler)
        }
        None => Ok(1),
    }
}

/// Reads a set, keeping the first `limit` samples.
fn read_set(path: &Path, limit: Option<usize>) -> Result<BenchSet, EvalError> {
    let mut set = BenchSet::read(path)?;
    if let Some(limit) = limit {
        set.samples.truncate(limit.max(1));
    }
    Ok(set)
}

/// Runs and scores `methods` on one set; `progress` hears each finished method.
pub async fn evaluate_set(
    pipeline: &Pipeline,
    set: &BenchSet,
    methods: &[EvalMethod],
    acceleration_sd: NumberOrAuto,
    progress: &mut dyn FnMut(&BenchSet, EvalMethod, &Predictions),
) -> Result<SetReport, EvalError> {
    let window = window_of(pipeline, methods)?;
    let mut predictions = Vec::with_capacity(methods.len());
    for &method in methods {
        let p = predict(pipeline, set, method, window, acceleration_sd).await?;
        progress(set, method, &p);
        predictions.push(p);
    }
    Ok(SetReport::new(set, score::score(set, &predictions)))
}

/// The whole benchmark: the main set, then every scaling set (ascending view count).
pub async fn run_eval(
    pipeline: &Pipeline,
    config: &EvalConfig,
    progress: &mut dyn FnMut(&BenchSet, EvalMethod, &Predictions),
) -> Result<(SetReport, Vec<SetReport>), EvalError> {
    let main = read_set(&config.main_set, config.limit)?;
    let main_report = evaluate_set(
        pipeline,
        &main,
        &config.methods,
        config.acceleration_sd,
        progress,
    )
    .await?;
    drop(main);
    let mut scaling = Vec::with_capacity(config.scaling_sets.len());
    for path in &config.scaling_sets {
        let set = read_set(path, config.limit)?;
        scaling.push(
            evaluate_set(
                pipeline,
                &set,
                &config.scaling_methods,
                config.acceleration_sd,
                progress,
            )
            .await?,
        );
    }
    scaling.sort_by_key(|r| r.views);
    Ok((main_report, scaling))
}
