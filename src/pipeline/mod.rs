//! The pipeline: everything between a request and its 3D answer that does not
//! depend on how the request arrived. Two entries, one solve:
//!
//! - 2D in (`/v1/triangulate`, `upose3d eval`): [`validate`] → [`Clip`] →
//!   [`Pipeline::solve_clip`];
//! - images in (`/v1/poses`, `upose3d run`): [`PosesInput`] →
//!   [`Pipeline::estimate_poses`] (plan → image checks → 2D stage → mirror check →
//!   clip) → the same [`Pipeline::solve_clip`].
//!
//! The stages it drives live in their own modules (`estimator`, `compiler`,
//! `triangulate`); the HTTP layer (`api`) and the CLI translate their inputs into
//! these types, call in, and map [`PipelineError`] and [`StageTimes`] to their
//! own outputs (status codes, metrics, files).

mod bones;
mod clip;
mod error;
mod images;
mod live;
mod output;
mod persons;
mod poses;
mod poses_persons;
mod rig;
mod solve;
mod stage2d;
mod viewer;
mod windows;

use std::collections::BTreeMap;
use std::sync::{Arc, OnceLock};
use std::time::Duration;

pub use clip::{
    missing_view, noise_unstated, rig_cameras, rig_units, solver_3d, validate, validate_joints,
    Clip, MAX_CAMERAS, MAX_FRAMES, MAX_JOINTS, MAX_KEYPOINTS, UNKNOWN_UNITS,
};
pub use error::PipelineError;
pub use images::{
    decode_rgb, encoded_dimensions, ImageSource, PosesInput, ViewImageInput, MAX_IMAGE_PIXELS,
    MAX_REQUEST_PIXELS, MAX_VIEW_IMAGES, SIZE_TOLERANCE,
};
pub use live::{Live2d, Live2dPersons};
pub use output::null_frames;
pub use persons::{
    map_persons, validate_persons, PersonsClip, SolvedPersons, MAX_ASSOCIATION_PAIRS,
    MAX_PERSONS_PER_VIEW,
};
pub use poses::DEFAULT_KEYPOINT_SCORE;
pub use rig::{clip_health, health_warnings, refine_clip, refine_clip_now, MAX_HEALTH_POINTS};
pub use solve::{
    solve_without_compiler, RigCheck, Solved, DEFAULT_MAX_SIGMA_3D_MM, MAX_TEMPORAL_FRAMES,
};
pub use stage2d::{relabel_mirrored, Stack2d, PERSON_BOX_GROWTH};
pub use viewer::{result_page, Images};
pub use windows::{take_windows, TakeWindow, TAKE_WINDOW_FRAMES, TAKE_WINDOW_OVERLAP};

use crate::compiler::{Compiler, CompilerError};
use crate::estimator::{BlazePose, EstimatorError, RleEstimator};
use crate::models::ModelRegistry;

/// Why the stages could not be built from a loaded registry.
#[derive(Debug, thiserror::Error)]
pub enum StageLoadError {
    #[error("pose compiler: {0}")]
    Compiler(#[from] CompilerError),
    #[error("2D estimator: {0}")]
    Estimator(#[from] EstimatorError),
}

/// The models the stages run, handed over once they are loaded and warmed up.
#[derive(Default)]
pub struct Models {
    pub compiler: Option<Compiler>,
    pub blazepose: Option<BlazePose>,
    /// Every `rle` 2D estimator, chosen per request by `options.estimator`.
    pub rle: Vec<RleEstimator>,
}

impl Models {
    /// The stages of every model the registry holds: its first compiler, the
    /// BlazePose pair, every `rle` estimator.
    pub fn from_registry(registry: &ModelRegistry) -> Result<Self, StageLoadError> {
        Ok(Self {
            compiler: Compiler::from_registry(registry)?,
            blazepose: BlazePose::from_registry(registry)?,
            rle: RleEstimator::all_from_registry(registry)?,
        })
    }
}

struct LoadedStages {
    compiler: Option<Arc<Compiler>>,
    blazepose: Option<Arc<BlazePose>>,
    rle: Vec<Arc<RleEstimator>>,
}

/// The pipeline and the models of its stages. Methods without a model (`dlt`,
/// `ransac`, `mle`) run while the models are still loading.
#[derive(Default)]
pub struct Pipeline {
    stages: OnceLock<LoadedStages>,
}

impl Pipeline {
    /// A pipeline whose models are still loading ([`Pipeline::set_models`]).
    pub fn loading() -> Self {
        Self::default()
    }

    /// A pipeline with its models loaded (offline tools).
    pub fn with_models(models: Models) -> Self {
        let pipeline = Self::loading();
        pipeline.set_models(models);
        pipeline
    }

    /// Hands over the loaded models (once; later calls are ignored).
    pub fn set_models(&self, models: Models) {
        let _ = self.stages.set(LoadedStages {
            compiler: models.compiler.map(Arc::new),
            blazepose: models.blazepose.map(Arc::new),
            rle: models.rle.into_iter().map(Arc::new).collect(),
        });
    }

    /// The pose compiler: `None` while loading, `Some(None)` when none is loaded.
    pub fn compiler(&self) -> Option<Option<&Arc<Compiler>>> {
        self.stages.get().map(|s| s.compiler.as_ref())
    }

    /// The BlazePose 2D stack: `None` while loading, `Some(None)` when not loaded.
    pub fn blazepose(&self) -> Option<Option<&Arc<BlazePose>>> {
        self.stages.get().map(|s| s.blazepose.as_ref())
    }

    /// The `rle` 2D estimators (none while loading).
    pub fn rle_estimators(&self) -> &[Arc<RleEstimator>] {
        self.stages.get().map_or(&[], |s| s.rle.as_slice())
    }
}

/// How long each stage of one request took, in the order they ran.
#[derive(Debug, Clone, Default)]
pub struct StageTimes(Vec<(&'static str, Duration)>);

impl StageTimes {
    pub fn push(&mut self, stage: &'static str, elapsed: Duration) {
        self.0.push((stage, elapsed));
    }

    pub fn extend(&mut self, other: StageTimes) {
        self.0.extend(other.0);
    }

    pub fn iter(&self) -> impl Iterator<Item = (&'static str, Duration)> + '_ {
        self.0.iter().copied()
    }

    /// Adds `other`'s times to the stages of the same name (appending new ones).
    pub fn add(&mut self, other: &StageTimes) {
        for (stage, elapsed) in other.iter() {
            match self.0.iter_mut().find(|(s, _)| *s == stage) {
                Some((_, total)) => *total += elapsed,
                None => self.0.push((stage, elapsed)),
            }
        }
    }

    /// Milliseconds per stage, as the responses' `timing_ms` (a stage that ran
    /// twice keeps its last time).
    pub fn to_ms(&self) -> BTreeMap<String, f64> {
        self.iter()
            .map(|(stage, elapsed)| (stage.to_string(), elapsed.as_secs_f64() * 1e3))
            .collect()
    }
}
