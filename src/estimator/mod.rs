//! 2D estimation (DESIGN.md steps 1–2): the person crop of each view and its 2D
//! keypoints with per-axis uncertainty, in raw image pixels. Two families:
//! `blazepose` (detector + landmark model, sigma from the heatmap, tracking over
//! consecutive frames; the shipped default; `persons` for several people per
//! view) and `rle` (HRNet/CPN with an RLE head,
//! from a person box). `image` owns the crop sampler shared by both, `roi` the
//! crop geometry.

pub mod blazepose;
pub mod detector;
pub mod image;
pub mod landmarks;
pub mod mirror;
pub mod persons;
pub mod rle;
pub mod roi;
pub mod sigma;

use std::borrow::Cow;

use nalgebra::Vector2;
use thiserror::Error;

pub use blazepose::{BlazePose, CropRequest, PersonPose, RoiSource, Tracker, ViewPose};
pub use mirror::MirrorCheck;
pub use persons::PersonsTracker;
pub use rle::RleEstimator;
pub use roi::Roi;
pub use sigma::{SigmaCalibration, SigmaError};

use crate::models::{ModelError, TensorMap};

#[derive(Debug, Error)]
pub enum EstimatorError {
    #[error("2D model {model}: {message}")]
    Model { model: String, message: String },
    #[error("2D model {model}: output `{output}`: {message}")]
    Output {
        model: String,
        output: &'static str,
        message: String,
    },
    #[error("2D model input: {message}")]
    Input { message: String },
    #[error(transparent)]
    Sigma(#[from] SigmaError),
    #[error(transparent)]
    Inference(#[from] ModelError),
    #[error("2D preprocessing task failed: {message}")]
    Task { message: String },
}

/// One 2D keypoint in raw image pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct Keypoint2d {
    pub xy: Vector2<f64>,
    /// Per-axis standard deviation, pixels.
    pub sigma: Vector2<f64>,
    /// The model's confidence in the point (BlazePose: visibility), when it has one.
    pub score: Option<f64>,
}

/// Runs CPU-heavy preprocessing off the async workers.
async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> T + Send + 'static,
) -> Result<T, EstimatorError> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| EstimatorError::Task {
            message: e.to_string(),
        })
}

/// An output's values in row-major order (borrowed when already contiguous).
fn output_slice<'a>(
    model: &str,
    outputs: &'a TensorMap,
    name: &'static str,
) -> Result<Cow<'a, [f32]>, EstimatorError> {
    let array = outputs.get(name).ok_or_else(|| EstimatorError::Output {
        model: model.to_string(),
        output: name,
        message: "missing".into(),
    })?;
    Ok(array.as_slice().map_or_else(
        || Cow::Owned(array.iter().copied().collect()),
        Cow::Borrowed,
    ))
}
