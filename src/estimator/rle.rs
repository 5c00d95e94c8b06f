//! The `rle` family (DESIGN.md "RLE 2D estimator ONNX"; HRNet/CPN with an RLE
//! head, trained by `training/upose3d_train/train2d.py`): a person box → an
//! upright affine crop with the model's aspect ratio, normalized by the model's
//! mean and std, one inference for a batch of crops, `mu` and `sigma` (input-crop
//! pixels) carried back to image pixels. The flow file beside the model gives
//! the density the MLE's image branch uses for its keypoints.

use std::sync::Arc;

use image::RgbImage;
use nalgebra::{Matrix2, Vector2};

use super::image::{input_batch, Affine, Border};
use super::roi::BOX_ROI_SCALE;
use super::{blocking, output_slice, EstimatorError, Keypoint2d};
use crate::density::ResidualModel;
use crate::models::{KindDetails, LoadedModel, ModelKind, ModelRegistry, Preprocessing};

/// The family name in the model's metadata.
pub const FAMILY: &str = "rle";
const MU: &str = "mu";
const SIGMA: &str = "sigma";
/// Values per keypoint in `mu` and `sigma`.
const AXES: usize = 2;

/// A loaded RLE estimator.
pub struct RleEstimator {
    pub model: Arc<LoadedModel>,
    input: Preprocessing,
    pub joints: Vec<String>,
    /// The density of `(x − mu) / sigma`: RLE with the model's flow, or its
    /// Laplace base for a model without a flow file.
    pub density: ResidualModel,
}

/// `image_from_crop` of the toolkit's top-down crop (`train2d.crop_to_image_affine`):
/// the box centre sits at the crop's centre pixel `((W − 1) / 2, (H − 1) / 2)`; the box,
/// grown to the input's aspect ratio and by [`BOX_ROI_SCALE`], spans the crop.
pub fn box_crop(bbox: [f64; 4], input_size: [usize; 2]) -> Affine {
    let [x, y, w, h] = bbox;
    let [height, width] = input_size.map(|v| v as f64);
    let aspect = width / height;
    let (mut bw, mut bh) = (w, h);
    if bw > aspect * bh {
        bh = bw / aspect;
    } else {
        bw = bh * aspect;
    }
    let linear = Matrix2::new(
        bw * BOX_ROI_SCALE / width,
        0.0,
        0.0,
        bh * BOX_ROI_SCALE / height,
    );
    let centre = Vector2::new(x + w / 2.0, y + h / 2.0);
    let crop_centre = Vector2::new((width - 1.0) / 2.0, (height - 1.0) / 2.0);
    Affine {
        linear,
        offset: centre - linear * crop_centre,
    }
}

/// Whether a model is a 2D estimator of the `rle` family.
fn is_rle(model: &LoadedModel) -> bool {
    model.metadata.kind == ModelKind::Estimator2d
        && matches!(&model.metadata.details, KindDetails::Estimator2d { family, .. } if family == FAMILY)
}

impl RleEstimator {
    /// The registry's first `rle` estimator, or the one named `name`.
    pub fn from_registry(
        registry: &ModelRegistry,
        name: Option<&str>,
    ) -> Result<Option<Self>, EstimatorError> {
        let found = match name {
            Some(name) => registry.get(name).filter(|m| is_rle(m)),
            None => registry.models().find(|m| is_rle(m)),
        };
        found.map(|m| Self::new(Arc::clone(m))).transpose()
    }

    /// Every `rle` estimator of the registry, in name order.
    pub fn all_from_registry(registry: &ModelRegistry) -> Result<Vec<Self>, EstimatorError> {
        registry
            .models()
            .filter(|m| is_rle(m))
            .map(|m| Self::new(Arc::clone(m)))
            .collect()
    }

    pub fn new(model: Arc<LoadedModel>) -> Result<Self, EstimatorError> {
        let fail = |message: String| EstimatorError::Model {
            model: model.name.clone(),
            message,
        };
        let KindDetails::Estimator2d { preprocessing, .. } = &model.metadata.details else {
            return Err(fail("not a 2D estimator".into()));
        };
        let density = crate::density::rle_density(model.flow_path().as_deref())
            .map_err(|e| fail(format!("flow: {e}")))?;
        Ok(Self {
            input: preprocessing.clone(),
            joints: model.metadata.joint_names.clone(),
            density,
            model,
        })
    }

    /// One pose per `(image, person box)`; boxes in image pixels `[x, y, w, h]`.
    pub async fn estimate(
        &self,
        jobs: &[(Arc<RgbImage>, [f64; 4])],
    ) -> Result<Vec<Vec<Keypoint2d>>, EstimatorError> {
        if jobs.is_empty() {
            return Ok(Vec::new());
        }
        let crops: Vec<(Arc<RgbImage>, Affine)> = jobs
            .iter()
            .map(|(image, bbox)| (Arc::clone(image), box_crop(*bbox, self.input.input_size)))
            .collect();
        let affines: Vec<Affine> = crops.iter().map(|c| c.1).collect();
        let pre = self.input.clone();
        let input = blocking(move || input_batch(&crops, &pre, Border::Zero))
            .await?
            .map_err(|e| EstimatorError::Input {
                message: e.to_string(),
            })?;
        let name = self
            .model
            .inputs
            .first()
            .map_or_else(|| "image".to_string(), |i| i.name.clone());
        let outputs = self.model.pool.run(vec![(name, input)]).await?;
        let mu = output_slice(&self.model.name, &outputs, MU)?;
        let sigma = output_slice(&self.model.name, &outputs, SIGMA)?;
        let per_crop = self.joints.len() * AXES;
        if mu.len() != jobs.len() * per_crop || sigma.len() != mu.len() {
            return Err(EstimatorError::Output {
                model: self.model.name.clone(),
                output: MU,
                message: format!(
                    "{} mu and {} sigma values for {} crops of {} joints",
                    mu.len(),
                    sigma.len(),
                    jobs.len(),
                    self.joints.len()
                ),
            });
        }
        Ok(affines
            .iter()
            .enumerate()
            .map(|(n, affine)| {
                let range = n * per_crop..(n + 1) * per_crop;
                decode(&mu[range.clone()], &sigma[range], affine)
            })
            .collect())
    }
}

/// `mu`, `sigma` of one crop (input pixels, `[J × 2]`) → image pixels.
pub fn decode(mu: &[f32], sigma: &[f32], image_from_crop: &Affine) -> Vec<Keypoint2d> {
    mu.chunks_exact(AXES)
        .zip(sigma.chunks_exact(AXES))
        .map(|(m, s)| {
            let in_crop = Vector2::new(f64::from(m[0]), f64::from(m[1]));
            let sigma_in_crop = Vector2::new(f64::from(s[0]), f64::from(s[1]));
            let scale = Vector2::new(
                image_from_crop.linear[(0, 0)].abs(),
                image_from_crop.linear[(1, 1)].abs(),
            );
            Keypoint2d {
                xy: image_from_crop.apply(&in_crop),
                sigma: sigma_in_crop.component_mul(&scale),
                score: None,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_box_centre_lands_on_the_crop_centre_pixel() {
        let affine = box_crop([100.0, 50.0, 60.0, 120.0], [256, 192]);
        let centre = affine.apply(&Vector2::new(95.5, 127.5));
        assert!(
            (centre - Vector2::new(130.0, 110.0)).norm() < 1e-9,
            "{centre}"
        );
        // The tall box sets the scale: 120 px × 1.25 over 256 rows, both axes.
        assert!((affine.linear[(1, 1)] - 150.0 / 256.0).abs() < 1e-12);
        assert!((affine.linear[(0, 0)] - affine.linear[(1, 1)]).abs() < 1e-12);
    }

    #[test]
    fn decoding_maps_mu_and_scales_sigma() {
        let affine = Affine {
            linear: Matrix2::new(2.0, 0.0, 0.0, 2.0),
            offset: Vector2::new(10.0, 20.0),
        };
        let points = decode(&[1.0, 2.0, 3.0, 4.0], &[0.5, 1.0, 2.0, 3.0], &affine);
        assert_eq!(points.len(), 2);
        assert_eq!(points[0].xy, Vector2::new(12.0, 24.0));
        assert_eq!(points[1].sigma, Vector2::new(4.0, 6.0));
    }
}
