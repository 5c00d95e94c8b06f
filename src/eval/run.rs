//! Runs a method over every sample of a benchmark set through the server's own solve
//! path (`pipeline::validate` + `Pipeline::solve_clip`), in process: the scored frame's
//! 3D points and covariances, and the solve time per frame.

use std::time::Instant;

use serde::Serialize;

use super::set::BenchSet;
use super::EvalError;
use crate::pipeline::{validate, Clip, Pipeline};
use crate::schema::{BoneLengths, FitWord, Method, NumberOrAuto, TriangulateOptions};
use crate::triangulate::{self, ExclusionParams, TriangulationParams};

/// A method of the benchmark: the four `/v1/triangulate` methods and Pose2Sim's
/// combinatorial view exclusion (a baseline the server does not serve).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum EvalMethod {
    Dlt,
    Ransac,
    /// Pose2Sim-style: drop ever more views until the reprojection error is ≤ 15 px.
    Exclusion,
    Mle,
    Upose3d,
    /// `mle` over the whole stored clip with the acceleration prior.
    #[serde(rename = "mle+temporal")]
    MleTemporal,
    /// `upose3d` over the whole stored clip with the acceleration prior.
    #[serde(rename = "upose3d+temporal")]
    Upose3dTemporal,
    /// `mle` over the whole stored clip with `bone_lengths: "fit"`.
    #[serde(rename = "mle+bones")]
    MleBones,
    /// `upose3d` over the whole stored clip with `bone_lengths: "fit"`.
    #[serde(rename = "upose3d+bones")]
    Upose3dBones,
    /// `mle+temporal` with `bone_lengths: "fit"`.
    #[serde(rename = "mle+temporal+bones")]
    MleTemporalBones,
}

impl EvalMethod {
    pub const ALL: [EvalMethod; 10] = [
        EvalMethod::Dlt,
        EvalMethod::Ransac,
        EvalMethod::Exclusion,
        EvalMethod::Mle,
        EvalMethod::Upose3d,
        EvalMethod::MleTemporal,
        EvalMethod::Upose3dTemporal,
        EvalMethod::MleBones,
        EvalMethod::Upose3dBones,
        EvalMethod::MleTemporalBones,
    ];

    pub fn name(self) -> &'static str {
        match self {
            EvalMethod::Dlt => "dlt",
            EvalMethod::Ransac => "ransac",
            EvalMethod::Exclusion => "exclusion",
            EvalMethod::Mle => "mle",
            EvalMethod::Upose3d => "upose3d",
            EvalMethod::MleTemporal => "mle+temporal",
            EvalMethod::Upose3dTemporal => "upose3d+temporal",
            EvalMethod::MleBones => "mle+bones",
            EvalMethod::Upose3dBones => "upose3d+bones",
            EvalMethod::MleTemporalBones => "mle+temporal+bones",
        }
    }

    /// Whether the method solves the whole stored clip with the acceleration prior.
    pub fn temporal(self) -> bool {
        matches!(
            self,
            EvalMethod::MleTemporal | EvalMethod::Upose3dTemporal | EvalMethod::MleTemporalBones
        )
    }

    /// Whether the method adds the bone-length prior fitted over the whole stored clip.
    pub fn bones(self) -> bool {
        matches!(
            self,
            EvalMethod::MleBones | EvalMethod::Upose3dBones | EvalMethod::MleTemporalBones
        )
    }

    /// Sets the options the method adds to its served method: the acceleration
    /// prior (temporal methods), the fitted bone lengths (`+bones`).
    pub fn set_options(self, options: &mut TriangulateOptions, acceleration_sd: NumberOrAuto) {
        options.method = self.served().unwrap_or_default();
        if self.temporal() {
            options.acceleration_sd = Some(acceleration_sd);
        }
        if self.bones() {
            options.bone_lengths = Some(BoneLengths::Fit(FitWord::Fit));
        }
    }

    /// Parses a method name.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.name() == name)
    }

    /// The `/v1/triangulate` method; `None` for the baseline the server does not serve.
    pub fn served(self) -> Option<Method> {
        match self {
            EvalMethod::Dlt => Some(Method::Dlt),
            EvalMethod::Ransac => Some(Method::Ransac),
            EvalMethod::Mle
            | EvalMethod::MleTemporal
            | EvalMethod::MleBones
            | EvalMethod::MleTemporalBones => Some(Method::Mle),
            EvalMethod::Upose3d | EvalMethod::Upose3dTemporal | EvalMethod::Upose3dBones => {
                Some(Method::Upose3d)
            }
            EvalMethod::Exclusion => None,
        }
    }
}

/// A method's answers on a set: `[sample][joint]` at the scored frame.
#[derive(Clone, Debug)]
pub struct Predictions {
    pub method: EvalMethod,
    pub points: Vec<Vec<Option<[f64; 3]>>>,
    pub covariance: Vec<Vec<Option<[f64; 6]>>>,
    /// Wall time of the solve (compiler included for `upose3d`) per frame, per sample.
    pub ms_per_frame: Vec<f64>,
    /// Frames per solve.
    pub window: usize,
}

/// Runs `method` over every sample of `set`, `window` frames per solve centred on the
/// scored frame (the temporal methods: the whole stored clip, with
/// `acceleration_sd`: from the clip, or in the set's units per frame²).
pub async fn predict(
    pipeline: &Pipeline,
    set: &BenchSet,
    method: EvalMethod,
    window: usize,
    acceleration_sd: NumberOrAuto,
) -> Result<Predictions, EvalError> {
    let window = if method.temporal() || method.bones() {
        set.clip_frames()
    } else {
        window
    };
    let (frames, scored) = set.window_around_centre(window)?;
    let mut out = Predictions {
        method,
        points: Vec::with_capacity(set.samples.len()),
        covariance: Vec::with_capacity(set.samples.len()),
        ms_per_frame: Vec::with_capacity(set.samples.len()),
        window,
    };
    for sample in &set.samples {
        let mut request = set.request(sample, frames.clone(), method.served().unwrap_or_default());
        method.set_options(&mut request.options, acceleration_sd);
        let failed = |message: String| EvalError::Sample {
            method: method.name(),
            sample: sample.id,
            message,
        };
        let specs = request.cameras.clone().unwrap_or_default();
        let clip = validate(specs, &request).map_err(|e| failed(e.to_string()))?;
        let started = Instant::now();
        let (points, covariance) = match method.served() {
            Some(_) => {
                let (_, solved) = pipeline
                    .solve_clip(clip, &request.options)
                    .await
                    .map_err(|e| failed(e.to_string()))?;
                let frame = solved
                    .frames
                    .into_iter()
                    .nth(scored)
                    .ok_or_else(|| failed("the solve returned too few frames".into()))?;
                (frame.keypoints3d, frame.covariance)
            }
            None => {
                let points = exclusion_points(&clip, scored).map_err(|e| failed(e.to_string()))?;
                let none = vec![None; points.len()];
                (points, none)
            }
        };
        out.ms_per_frame
            .push(started.elapsed().as_secs_f64() * 1e3 / window as f64);
        out.points.push(points);
        out.covariance.push(covariance);
    }
    Ok(out)
}

/// The Pose2Sim-style baseline on a validated clip: every frame is solved (so the
/// timing is per frame like the others), the scored one returned.
fn exclusion_points(
    clip: &Clip,
    scored: usize,
) -> Result<Vec<Option<[f64; 3]>>, triangulate::TriangulateError> {
    let estimates = triangulate::triangulate_clip(
        &clip.cameras,
        &clip.weighted_observations(),
        &triangulate::Method::Exclusion(ExclusionParams::default()),
        &TriangulationParams::default(),
    )?;
    Ok(estimates
        .get(scored)
        .map(|frame| {
            frame
                .iter()
                .map(|e| e.as_ref().map(|e| e.point_in_world.into()))
                .collect()
        })
        .unwrap_or_default())
}
