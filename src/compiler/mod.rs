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
use crate::triangulate::{build_point_clouds_from, TriangulateError, POINT_FEATURES};

/// Most windows (× reference views) sent to the model in one inference.
pub const MAX_BATCH: usize = 256;
/// Default most source views per point cloud ([`cloud_sources`](crate::triangulate::cloud_sources)):
/// clouds of at most 6 points, the rig sizes the compiler is trained on (2 to 6
/// views), so the work grows about linearly with the views instead of as
/// `V · (V − 1)`. Measured with the shipped T = 9 model on the 100-sample scaling
/// sets (`upose3d eval --compiler-max-sources M`; MPJPE mm at 8 / 16 views, ms per
/// frame at 4 → 16): 3: 6.2 / 3.5, 6.1 → 23.6; 5: 5.6 / 3.5, 6.3 → 32.7; 7: 5.7 / 3.7,
/// 6.3 → 40.0 (mle: 9.8 / 5.5).
pub const DEFAULT_MAX_SOURCES: usize = 5;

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
    /// Frames between the starts of consecutive windows ([`window_plan`]); the
    /// window's length by default: every frame refined once.
    pub stride: usize,
    /// Most source views per point cloud ([`DEFAULT_MAX_SOURCES`]).
    pub max_sources: usize,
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
            stride: (*window).max(1),
            max_sources: DEFAULT_MAX_SOURCES,
            joints: model.metadata.joint_names.clone(),
            density,
            fusion,
            model,
        })
    }

    /// Overrides the window stride and the most source views per cloud (the
    /// server's and the CLI's `--compiler-stride`, `--compiler-max-sources`).
    pub fn set_layout(&mut self, stride: Option<u64>, max_sources: Option<u64>) {
        let size = |v: u64| usize::try_from(v).unwrap_or(usize::MAX).max(1);
        self.stride = stride.map_or(self.stride, size);
        self.max_sources = max_sources.map_or(self.max_sources, size);
    }

    /// For each compiler joint, the index of the request joint of the same name.
    fn joint_map(&self, request_joints: &[String]) -> Vec<Option<usize>> {
        self.joints
            .iter()
            .map(|name| request_joints.iter().position(|j| j == name))
            .collect()
    }

    /// Refines every frame of the clip. The model answers every frame of its window
    /// (it is trained on all of them), so the clip is covered by windows
    /// [`window_plan`] lays out, `stride` frames apart (1: a window centred on every
    /// frame; the window's length: each frame refined once), and each frame takes
    /// the answer of the window where it sits most centrally. Clips shorter than the
    /// window are padded by repeating their first and last frames.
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
        if frames.is_empty() {
            return Ok(refined);
        }
        let plan = window_plan(frames.len(), self.window, self.stride);
        let windows_per_batch = (MAX_BATCH / views.max(1)).max(1);
        for (batch, starts) in plan.starts.chunks(windows_per_batch).enumerate() {
            let first_window = batch * windows_per_batch;
            let clouds = starts
                .iter()
                .map(|&start| {
                    build_point_clouds_from(
                        cameras,
                        &self.window_keypoints(frames, start, &map, false),
                        &self.window_keypoints(frames, start, &map, true),
                        self.max_sources,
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
            let expected = [starts.len() * views, self.window, self.joints.len(), 2];
            let mu = output(&outputs, "mu", &self.model.name, expected)?;
            let sigma = output(&outputs, "sigma", &self.model.name, expected)?;
            for (t, &(window, position)) in plan.source.iter().enumerate() {
                let Some(b) = window
                    .checked_sub(first_window)
                    .filter(|b| *b < starts.len())
                else {
                    continue;
                };
                for (view, answers) in refined[t].iter_mut().enumerate() {
                    let row = b * views + view;
                    for (c, request) in map.iter().enumerate() {
                        let Some(k) = request else { continue };
                        let normalized_mu = [
                            mu[[row, position, c, 0]] as f64,
                            mu[[row, position, c, 1]] as f64,
                        ];
                        let normalized_sigma = [
                            sigma[[row, position, c, 0]] as f64,
                            sigma[[row, position, c, 1]] as f64,
                        ];
                        answers[*k] =
                            pixel_answer(&clouds[b], view, normalized_mu, normalized_sigma);
                    }
                }
            }
        }
        Ok(refined)
    }

    /// The window starting at frame `start` (negative or past the end: the edge frame
    /// repeated) in compiler joint order: keypoints, or their sigma when `sigma` is
    /// set. `[T][V][J]`.
    fn window_keypoints(
        &self,
        frames: &[Vec<ViewKeypoints>],
        start: isize,
        map: &[Option<usize>],
        sigma: bool,
    ) -> Vec<Vec<Vec<Option<[f64; 2]>>>> {
        let last = frames.len().saturating_sub(1) as isize;
        (0..self.window)
            .map(|i| {
                let frame = &frames[(start + i as isize).clamp(0, last) as usize];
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

/// The model's normalized answer in undistorted pixels of the view, if it is a
/// usable one (finite, positive sigma, inside the cloud's frame).
fn pixel_answer(
    cloud: &crate::triangulate::PointClouds,
    view: usize,
    normalized_mu: [f64; 2],
    normalized_sigma: [f64; 2],
) -> CompilerKeypoint {
    let valid = normalized_mu
        .iter()
        .chain(&normalized_sigma)
        .all(|v| v.is_finite())
        && normalized_sigma.iter().all(|s| *s > 0.0);
    if !valid {
        return None;
    }
    Some((
        cloud.pixel_from_normalized(view, normalized_mu)?,
        cloud.pixel_sigma_from_normalized(view, normalized_sigma)?,
    ))
}

/// How a clip is covered by model windows.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WindowPlan {
    /// First frame of each window (negative: the clip is shorter than the window,
    /// or a window centred on an edge frame; those positions repeat the edge frame).
    pub starts: Vec<isize>,
    /// Per frame of the clip: the window it is answered from and its position there.
    pub source: Vec<(usize, usize)>,
}

/// Windows of `window` frames every `stride` frames over a clip of `frames`: with
/// stride 1, one centred on every frame (edges padded); otherwise from the first
/// frame on, the last one ending at the clip's end, each frame answered where it is
/// nearest its window's centre (ties: the earlier window).
pub fn window_plan(frames: usize, window: usize, stride: usize) -> WindowPlan {
    let window = window.max(1);
    let half = (window / 2) as isize;
    let n = frames as isize;
    let starts: Vec<isize> = if stride <= 1 || frames <= window {
        if frames <= window && stride > 1 {
            // One window, the clip in its middle.
            vec![-(((window - frames) / 2) as isize)]
        } else {
            (0..n).map(|t| t - half).collect()
        }
    } else {
        let last = n - window as isize;
        let mut starts: Vec<isize> = (0..=last).step_by(stride).collect();
        if starts.last() != Some(&last) {
            starts.push(last);
        }
        starts
    };
    let source = (0..n)
        .map(|t| {
            let (w, start) = starts
                .iter()
                .enumerate()
                .filter(|(_, &s)| s <= t && t < s + window as isize)
                .min_by_key(|(_, &s)| (t - s - half).abs())
                .map(|(w, &s)| (w, s))
                .unwrap_or((0, starts[0]));
            (w, (t - start) as usize)
        })
        .collect();
    WindowPlan { starts, source }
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Every frame answered once, from a window that holds it.
    fn check_cover(frames: usize, window: usize, stride: usize) -> WindowPlan {
        let plan = window_plan(frames, window, stride);
        assert_eq!(plan.source.len(), frames);
        for (t, &(w, position)) in plan.source.iter().enumerate() {
            assert!(position < window, "frame {t}");
            assert_eq!(plan.starts[w] + position as isize, t as isize, "frame {t}");
        }
        plan
    }

    #[test]
    fn stride_one_centres_a_window_on_every_frame() {
        let plan = check_cover(5, 3, 1);
        assert_eq!(plan.starts, vec![-1, 0, 1, 2, 3]);
        assert!(plan.source.iter().all(|&(_, position)| position == 1));
    }

    #[test]
    fn a_window_long_stride_refines_every_frame_once_and_ends_at_the_clip_end() {
        let plan = check_cover(27, 9, 9);
        assert_eq!(plan.starts, vec![0, 9, 18]);
        let plan = check_cover(30, 9, 9);
        assert_eq!(plan.starts, vec![0, 9, 18, 21]);
        // Frames 21..27 sit in both of the last windows: the more central one answers.
        assert_eq!(plan.source[22], (2, 4));
        assert_eq!(plan.source[26], (3, 5));
    }

    #[test]
    fn a_short_clip_sits_in_the_middle_of_one_window() {
        let plan = check_cover(3, 9, 9);
        assert_eq!(plan.starts, vec![-3]);
        assert_eq!(plan.source, vec![(0, 3), (0, 4), (0, 5)]);
        let plan = check_cover(1, 9, 9);
        assert_eq!(plan.source, vec![(0, 4)]);
    }

    #[test]
    fn a_single_frame_model_runs_once_per_frame() {
        let plan = check_cover(4, 1, 1);
        assert_eq!(plan.starts, vec![0, 1, 2, 3]);
    }
}
