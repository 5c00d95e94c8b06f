//! The pose compiler stage (DESIGN.md step 4): builds the point clouds of every
//! frame's window (`triangulate::build_point_clouds`), runs the compiler ONNX model
//! through its session pool, and maps the refined keypoints `mu′` and uncertainties
//! `sigma′` back to undistorted pixels of each reference view. It also owns the
//! compiler's RLE flow (tabulated once at load) that the MLE's compiler branch uses,
//! and the model's fusion calibration (`fusion`).

mod fusion;

use std::sync::Arc;

pub use fusion::{fusion_path, Fusion, FusionCalibration, FUSION_FORMAT, FUSION_SUFFIX};

use ndarray::{Array4, Array5, ArrayD, Axis};
use thiserror::Error;

use crate::camera::Camera;
use crate::density::{DensityError, ResidualModel};
use crate::models::{KindDetails, LoadedModel, ModelError, ModelKind, ModelRegistry};
use crate::triangulate::mle::{CompilerKeypoint, ViewKeypoints};
use crate::triangulate::{build_point_clouds, TriangulateError, POINT_FEATURES};

/// Most windows (× reference views) sent to the model in one inference.
pub const MAX_BATCH: usize = 256;

#[derive(Debug, Error)]
pub enum CompilerError {
    #[error("compiler model {model}: {message}")]
    Model { model: String, message: String },
    #[error("compiler model {model}: flow: {source}")]
    Flow { model: String, source: DensityError },
    #[error("point clouds: {0}")]
    PointClouds(#[from] TriangulateError),
    #[error(transparent)]
    Inference(#[from] ModelError),
}

/// A loaded compiler, ready to refine clips.
pub struct Compiler {
    pub model: Arc<LoadedModel>,
    pub window: usize,
    pub joints: Vec<String>,
    /// The compiler branch's density: RLE with the model's flow, or its Laplace base
    /// alone for a model without a flow.
    pub density: ResidualModel,
    /// The fusion calibration (`<model>.fusion.json`, else none): the temperature of
    /// its sigmas in the MLE and the factor on the fused covariance.
    pub fusion: Fusion,
}

/// `[frame][view][request joint]`: `(mu′, sigma′)` in undistorted pixels of the view.
pub type RefinedClip = Vec<Vec<Vec<CompilerKeypoint>>>;

impl Compiler {
    /// The first compiler of the registry, if any.
    pub fn from_registry(registry: &ModelRegistry) -> Result<Option<Self>, CompilerError> {
        registry
            .first_of_kind(ModelKind::Compiler)
            .map(|m| Self::new(Arc::clone(m)))
            .transpose()
    }

    pub fn new(model: Arc<LoadedModel>) -> Result<Self, CompilerError> {
        let fail = |message: String| CompilerError::Model {
            model: model.name.clone(),
            message,
        };
        let KindDetails::Compiler {
            window,
            point_features,
            ..
        } = &model.metadata.details
        else {
            return Err(fail("not a compiler".into()));
        };
        if point_features
            .iter()
            .map(String::as_str)
            .ne(POINT_FEATURES.iter().copied())
        {
            return Err(fail(format!(
                "point_features {point_features:?}, this server builds {POINT_FEATURES:?}"
            )));
        }
        let density =
            crate::density::rle_density(model.flow_path().as_deref()).map_err(|source| {
                CompilerError::Flow {
                    model: model.name.clone(),
                    source,
                }
            })?;
        let fusion = fusion::calibration(&model.path).map_err(fail)?;
        Ok(Self {
            window: *window,
            joints: model.metadata.joint_names.clone(),
            density,
            fusion,
            model,
        })
    }

    /// For each compiler joint, the index of the request joint of the same name.
    fn joint_map(&self, request_joints: &[String]) -> Vec<Option<usize>> {
        self.joints
            .iter()
            .map(|name| request_joints.iter().position(|j| j == name))
            .collect()
    }

    /// Refines every frame of the clip: one window per frame, centred on it, edges
    /// padded by repeating the first and last frames.
    pub async fn refine(
        &self,
        cameras: &[Camera],
        frames: &[Vec<ViewKeypoints>],
        request_joints: &[String],
    ) -> Result<RefinedClip, CompilerError> {
        let map = self.joint_map(request_joints);
        let views = cameras.len();
        let mut refined: RefinedClip =
            vec![vec![vec![None; request_joints.len()]; views]; frames.len()];
        let frames_per_batch = (MAX_BATCH / views.max(1)).max(1);
        for first in (0..frames.len()).step_by(frames_per_batch) {
            let centres: Vec<usize> =
                (first..(first + frames_per_batch).min(frames.len())).collect();
            let clouds = centres
                .iter()
                .map(|&t| {
                    build_point_clouds(
                        cameras,
                        &self.window_keypoints(frames, t, &map, false),
                        &self.window_keypoints(frames, t, &map, true),
                    )
                })
                .collect::<Result<Vec<_>, _>>()?;
            let (points, mask) = stack(&clouds, &self.model.name)?;
            let outputs = self
                .model
                .pool
                .run(vec![
                    ("points".into(), points.into_dyn()),
                    ("mask".into(), mask.into_dyn()),
                ])
                .await?;
            let rows = centres.len() * views;
            let expected = [rows, self.window, self.joints.len(), 2];
            let mu = output(&outputs, "mu", &self.model.name, expected)?;
            let sigma = output(&outputs, "sigma", &self.model.name, expected)?;
            let centre_index = self.window / 2;
            for (b, (&t, cloud)) in centres.iter().zip(&clouds).enumerate() {
                for view in 0..views {
                    let row = b * views + view;
                    for (c, request) in map.iter().enumerate() {
                        let Some(k) = request else { continue };
                        let normalized_mu = [
                            mu[[row, centre_index, c, 0]] as f64,
                            mu[[row, centre_index, c, 1]] as f64,
                        ];
                        let normalized_sigma = [
                            sigma[[row, centre_index, c, 0]] as f64,
                            sigma[[row, centre_index, c, 1]] as f64,
                        ];
                        let valid = normalized_mu
                            .iter()
                            .chain(&normalized_sigma)
                            .all(|v| v.is_finite())
                            && normalized_sigma.iter().all(|s| *s > 0.0);
                        if let (true, Some(mu), Some(sigma)) = (
                            valid,
                            cloud.pixel_from_normalized(view, normalized_mu),
                            cloud.pixel_sigma_from_normalized(view, normalized_sigma),
                        ) {
                            refined[t][view][*k] = Some((mu, sigma));
                        }
                    }
                }
            }
        }
        Ok(refined)
    }

    /// The window centred on frame `t` in compiler joint order: keypoints, or their
    /// sigma when `sigma` is set. `[T][V][J]`.
    fn window_keypoints(
        &self,
        frames: &[Vec<ViewKeypoints>],
        t: usize,
        map: &[Option<usize>],
        sigma: bool,
    ) -> Vec<Vec<Vec<Option<[f64; 2]>>>> {
        let half = self.window / 2;
        let last = frames.len().saturating_sub(1);
        (0..self.window)
            .map(|i| {
                let frame = &frames[(t + i).saturating_sub(half).min(last)];
                frame
                    .iter()
                    .map(|view| {
                        map.iter()
                            .map(|k| {
                                let k = (*k)?;
                                let point = view.keypoints.get(k).copied().flatten()?;
                                Some(if sigma { *view.sigma.get(k)? } else { point })
                            })
                            .collect()
                    })
                    .collect()
            })
            .collect()
    }
}

/// Stacks per-window clouds `[V, T, J, V, F]` into one batch `[B·V, T, J, V, F]`.
fn stack(
    clouds: &[crate::triangulate::PointClouds],
    model: &str,
) -> Result<(Array5<f32>, Array4<f32>), CompilerError> {
    let fail = |e: ndarray::ShapeError| CompilerError::Model {
        model: model.to_string(),
        message: format!("stacking windows: {e}"),
    };
    let points: Vec<_> = clouds.iter().map(|c| c.points.view()).collect();
    let masks: Vec<_> = clouds.iter().map(|c| c.mask.view()).collect();
    Ok((
        ndarray::concatenate(Axis(0), &points).map_err(fail)?,
        ndarray::concatenate(Axis(0), &masks).map_err(fail)?,
    ))
}

/// The named output as `[B, T, J, 2]`, checked against the shape the inputs imply.
fn output<'a>(
    outputs: &'a crate::models::TensorMap,
    name: &str,
    model: &str,
    expected: [usize; 4],
) -> Result<ndarray::ArrayView4<'a, f32>, CompilerError> {
    let fail = |message: String| CompilerError::Model {
        model: model.to_string(),
        message,
    };
    let array: &ArrayD<f32> = outputs
        .get(name)
        .ok_or_else(|| fail(format!("no output `{name}`")))?;
    if array.shape() != expected {
        return Err(fail(format!(
            "output `{name}` has shape {:?}, expected {expected:?}",
            array.shape()
        )));
    }
    array
        .view()
        .into_dimensionality()
        .map_err(|e| fail(format!("output `{name}`: {e}")))
}
