//! The `blazepose` family: detector → ROI → rotated crop → landmark model →
//! heatmap refinement → calibrated sigma, for a batch of views at once (one
//! inference per model per batch), with tracking: a view whose previous frame
//! gave landmarks is cropped from them and skips the detector while its pose
//! score stays high (`docs/blazepose.md`).

use std::sync::Arc;

use image::RgbImage;
use nalgebra::Vector2;
use ndarray::ArrayD;
use serde::Serialize;

use super::detector::{self, Detection, DETECTOR_INPUT, REGRESSOR_VALUES};
use super::image::{input_batch, Affine, Border};
use super::landmarks::{self, Landmark, BODY_LANDMARKS, LANDMARK_INPUT, MIN_POSE_SCORE};
use super::roi::Roi;
use super::sigma::{calibration_path, SigmaCalibration};
use super::{blocking, output_slice, EstimatorError, Keypoint2d};
use crate::models::{KindDetails, LoadedModel, ModelKind, ModelRegistry, Preprocessing};

/// The family name in both models' metadata.
pub const FAMILY: &str = "blazepose";
/// Detector outputs.
const REGRESSORS: &str = "regressors";
const SCORES: &str = "scores";
/// Landmark model outputs.
const LANDMARKS: &str = "landmarks";
const HEATMAP: &str = "heatmap";
const POSE_FLAG: &str = "pose_flag";
/// Heatmap values per crop: 64 × 64 cells × 39 channels.
const HEATMAP_VALUES: usize =
    landmarks::HEATMAP_SIDE * landmarks::HEATMAP_SIDE * landmarks::LANDMARK_ROWS;
/// Landmark values per crop.
const LANDMARK_VALUES: usize = landmarks::LANDMARK_ROWS * landmarks::VALUES_PER_LANDMARK;

/// How one view's person crop is found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CropRequest {
    /// Run the detector on the whole image.
    Detect,
    /// Crop from the previous frame's landmarks; fall back to the detector when
    /// the pose score drops below [`MIN_POSE_SCORE`].
    Track(Roi),
    /// A caller's person box `[x, y, w, h]` in image pixels.
    Box([f64; 4]),
}

/// One crop for the landmark model: the view (index into the frame's images)
/// and where its ROI came from.
#[derive(Debug, Clone, Copy)]
pub(super) struct CropJob {
    pub view: usize,
    pub roi: Roi,
    pub source: RoiSource,
    pub detection_score: Option<f64>,
}

/// Where a crop came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum RoiSource {
    Detector,
    Tracking,
    Box,
}

/// One person's 2D pose in one view.
#[derive(Debug, Clone)]
pub struct PersonPose {
    pub roi: Roi,
    pub source: RoiSource,
    /// The detector's score, when it ran.
    pub detection_score: Option<f64>,
    /// The landmark model's `pose_flag` (≥ [`MIN_POSE_SCORE`] here).
    pub pose_score: f64,
    /// The 33 body landmarks with calibrated sigma; `score` is the visibility.
    pub keypoints: Vec<Keypoint2d>,
    /// All 39 decoded rows (body, auxiliary, unused), for diagnostics.
    pub landmarks: Vec<Landmark>,
    /// The ROI the next frame of this view should use (tracking).
    pub next_roi: Option<Roi>,
    /// The axis-aligned person box `[x, y, w, h]` a box-cropped model (`rle`) ran on.
    pub person_box: Option<[f64; 4]>,
}

impl PersonPose {
    /// The pose of a model that ran on a caller's box alone (the `rle` family): no
    /// detector, no landmark rows, no tracking; its pose score is 1, as the RLE head
    /// has no presence score of its own.
    pub fn from_box(bbox: [f64; 4], keypoints: Vec<Keypoint2d>) -> Self {
        PersonPose {
            roi: Roi::from_box(bbox, 1.0),
            source: RoiSource::Box,
            detection_score: None,
            pose_score: 1.0,
            keypoints,
            landmarks: Vec::new(),
            next_roi: None,
            person_box: Some(bbox),
        }
    }
}

/// What one view gave.
#[derive(Debug, Clone)]
pub enum ViewPose {
    Person(Box<PersonPose>),
    /// Nothing usable: no detection, or the landmark model's pose score was too low.
    NoPerson {
        reason: &'static str,
        pose_score: Option<f64>,
    },
}

impl ViewPose {
    pub fn person(&self) -> Option<&PersonPose> {
        match self {
            Self::Person(p) => Some(p),
            Self::NoPerson { .. } => None,
        }
    }
}

/// Per-view tracking state over consecutive frames of one camera each.
#[derive(Debug, Clone, Default)]
pub struct Tracker {
    rois: Vec<Option<Roi>>,
}

impl Tracker {
    pub fn new(views: usize) -> Self {
        Self {
            rois: vec![None; views],
        }
    }

    /// A tracker continuing these crops (one per view; `None`: detect afresh).
    pub fn from_rois(rois: Vec<Option<Roi>>) -> Self {
        Self { rois }
    }

    /// The crops the next frame will track from, one per view.
    pub fn rois(&self) -> &[Option<Roi>] {
        &self.rois
    }

    /// This frame's crop requests: tracked where the last frame gave a pose.
    pub fn crops(&self) -> Vec<CropRequest> {
        self.rois
            .iter()
            .map(|roi| roi.map_or(CropRequest::Detect, CropRequest::Track))
            .collect()
    }

    /// Takes this frame's results, one per view (`None`: no image); a view
    /// without a pose is detected afresh next frame.
    pub fn update<'a>(&mut self, poses: impl IntoIterator<Item = Option<&'a ViewPose>>) {
        self.rois = poses
            .into_iter()
            .map(|p| p.and_then(ViewPose::person).and_then(|p| p.next_roi))
            .collect();
    }
}

/// The loaded BlazePose pair.
pub struct BlazePose {
    pub detector: Arc<LoadedModel>,
    pub landmark: Arc<LoadedModel>,
    detector_input: Preprocessing,
    landmark_input: Preprocessing,
    anchors: Vec<Vector2<f64>>,
    pub sigma: SigmaCalibration,
    /// Whether `sigma` came from a calibration file.
    pub sigma_calibrated: bool,
    /// The 33 canonical names.
    pub joints: Vec<String>,
}

fn preprocessing(model: &LoadedModel) -> Option<(&Preprocessing, Option<&str>)> {
    match &model.metadata.details {
        KindDetails::Detector {
            preprocessing,
            family,
        } => Some((preprocessing, family.as_deref())),
        KindDetails::Estimator2d {
            preprocessing,
            family,
        } => Some((preprocessing, Some(family.as_str()))),
        KindDetails::Compiler { .. } => None,
    }
}

fn is_blazepose(model: &LoadedModel, kind: ModelKind) -> bool {
    model.metadata.kind == kind
        && preprocessing(model).is_some_and(|(_, family)| family == Some(FAMILY))
}

impl BlazePose {
    /// The registry's BlazePose detector and landmark model, if it has both.
    pub fn from_registry(registry: &ModelRegistry) -> Result<Option<Self>, EstimatorError> {
        let find = |kind| {
            registry
                .models()
                .find(|m| is_blazepose(m, kind))
                .map(Arc::clone)
        };
        match (find(ModelKind::Detector), find(ModelKind::Estimator2d)) {
            (Some(detector), Some(landmark)) => Self::new(detector, landmark).map(Some),
            _ => Ok(None),
        }
    }

    pub fn new(
        detector: Arc<LoadedModel>,
        landmark: Arc<LoadedModel>,
    ) -> Result<Self, EstimatorError> {
        let input_of = |model: &LoadedModel, side: usize| {
            let fail = |message: String| EstimatorError::Model {
                model: model.name.clone(),
                message,
            };
            let (pre, _) = preprocessing(model).ok_or_else(|| fail("no preprocessing".into()))?;
            if pre.input_size != [side, side] || pre.layout != "NHWC" {
                return Err(fail(format!(
                    "input {:?} {}, the blazepose family needs [{side}, {side}] NHWC",
                    pre.input_size, pre.layout
                )));
            }
            Ok(pre.clone())
        };
        let detector_input = input_of(&detector, DETECTOR_INPUT)?;
        let landmark_input = input_of(&landmark, LANDMARK_INPUT)?;
        let joints: Vec<String> = landmark
            .metadata
            .joint_names
            .iter()
            .take(BODY_LANDMARKS)
            .cloned()
            .collect();
        if joints.len() != BODY_LANDMARKS {
            return Err(EstimatorError::Model {
                model: landmark.name.clone(),
                message: format!("{} joint names, expected {BODY_LANDMARKS}", joints.len()),
            });
        }
        let path = calibration_path(&landmark.path);
        let (sigma, sigma_calibrated) = if path.exists() {
            (SigmaCalibration::from_file(&path)?, true)
        } else {
            tracing::warn!(
                model = %landmark.name,
                "no sigma calibration ({}): using the raw heatmap spread",
                path.display()
            );
            (SigmaCalibration::uncalibrated(), false)
        };
        Ok(Self {
            detector,
            landmark,
            detector_input,
            landmark_input,
            anchors: detector::ssd_anchors(),
            sigma,
            sigma_calibrated,
            joints,
        })
    }

    /// Estimates one pose per view; `crops[i]` says how view `i` is cropped.
    pub async fn estimate(
        &self,
        images: &[Arc<RgbImage>],
        crops: &[CropRequest],
    ) -> Result<Vec<ViewPose>, EstimatorError> {
        let mut rois: Vec<Option<(Roi, RoiSource, Option<f64>)>> = vec![None; images.len()];
        let to_detect: Vec<usize> = crops
            .iter()
            .enumerate()
            .filter(|(_, c)| **c == CropRequest::Detect)
            .map(|(i, _)| i)
            .collect();
        for (i, crop) in crops.iter().enumerate() {
            rois[i] = match *crop {
                CropRequest::Detect => None,
                CropRequest::Track(roi) => Some((roi, RoiSource::Tracking, None)),
                CropRequest::Box(bbox) => Some((Roi::from_box(bbox, 1.0), RoiSource::Box, None)),
            };
        }
        self.detect_into(images, &to_detect, &mut rois).await?;
        let mut poses = self.landmarks_for(images, &rois).await?;
        // Tracking lost: detect afresh, as MediaPipe does in video mode.
        let lost: Vec<usize> = (0..images.len())
            .filter(|&i| {
                matches!(crops.get(i), Some(CropRequest::Track(_))) && poses[i].person().is_none()
            })
            .collect();
        if !lost.is_empty() {
            let mut retry: Vec<Option<(Roi, RoiSource, Option<f64>)>> = vec![None; images.len()];
            self.detect_into(images, &lost, &mut retry).await?;
            let again = self.landmarks_for(images, &retry).await?;
            for i in lost {
                if retry[i].is_some() {
                    poses[i] = again[i].clone();
                }
            }
        }
        Ok(poses)
    }

    /// Runs the detector on `views` and writes their ROIs (none without a detection).
    async fn detect_into(
        &self,
        images: &[Arc<RgbImage>],
        views: &[usize],
        rois: &mut [Option<(Roi, RoiSource, Option<f64>)>],
    ) -> Result<(), EstimatorError> {
        let detected = self.detections(images, views).await?;
        for (&view, found) in views.iter().zip(detected) {
            rois[view] = found
                .into_iter()
                .next()
                .map(|(roi, score)| (roi, RoiSource::Detector, Some(score)));
        }
        Ok(())
    }

    /// Every usable detection of each of `views` after weighted NMS, best first:
    /// its landmark ROI and score.
    pub(super) async fn detections(
        &self,
        images: &[Arc<RgbImage>],
        views: &[usize],
    ) -> Result<Vec<Vec<(Roi, f64)>>, EstimatorError> {
        if views.is_empty() {
            return Ok(Vec::new());
        }
        let batch: Vec<Arc<RgbImage>> = views.iter().map(|&i| Arc::clone(&images[i])).collect();
        let pre = self.detector_input.clone();
        let input = blocking(move || letterboxed_batch(&batch, &pre)).await??;
        let name = input_name(&self.detector);
        let outputs = self.detector.pool.run(vec![(name, input)]).await?;
        let regressors = output_slice(&self.detector.name, &outputs, REGRESSORS)?;
        let scores = output_slice(&self.detector.name, &outputs, SCORES)?;
        let per_view = self.anchors.len();
        if regressors.len() != views.len() * per_view * REGRESSOR_VALUES
            || scores.len() != views.len() * per_view
        {
            return Err(EstimatorError::Output {
                model: self.detector.name.clone(),
                output: REGRESSORS,
                message: format!(
                    "{} regressor and {} score values for {} images of {per_view} anchors",
                    regressors.len(),
                    scores.len(),
                    views.len()
                ),
            });
        }
        Ok(views
            .iter()
            .enumerate()
            .map(|(n, &view)| {
                let image = &images[view];
                let found = detector::weighted_nms(detector::decode(
                    &regressors
                        [n * per_view * REGRESSOR_VALUES..(n + 1) * per_view * REGRESSOR_VALUES],
                    &scores[n * per_view..(n + 1) * per_view],
                    &self.anchors,
                ));
                found
                    .iter()
                    .map(|d| (detection_roi(d, image.width(), image.height()), d.score))
                    .filter(|(roi, _)| roi.is_usable())
                    .collect()
            })
            .collect())
    }

    /// Runs the landmark model on every view that has a ROI, in one batch.
    async fn landmarks_for(
        &self,
        images: &[Arc<RgbImage>],
        rois: &[Option<(Roi, RoiSource, Option<f64>)>],
    ) -> Result<Vec<ViewPose>, EstimatorError> {
        let jobs: Vec<CropJob> = rois
            .iter()
            .enumerate()
            .filter_map(|(view, r)| {
                r.map(|(roi, source, detection_score)| CropJob {
                    view,
                    roi,
                    source,
                    detection_score,
                })
            })
            .collect();
        let mut poses = vec![
            ViewPose::NoPerson {
                reason: "no person detected",
                pose_score: None,
            };
            images.len()
        ];
        for (job, pose) in jobs.iter().zip(self.landmarks_batch(images, &jobs).await?) {
            poses[job.view] = pose;
        }
        Ok(poses)
    }

    /// The landmark model on every crop of `jobs`, in one batch: one pose each.
    pub(super) async fn landmarks_batch(
        &self,
        images: &[Arc<RgbImage>],
        jobs: &[CropJob],
    ) -> Result<Vec<ViewPose>, EstimatorError> {
        if jobs.is_empty() {
            return Ok(Vec::new());
        }
        let crops: Vec<(Arc<RgbImage>, Roi)> = jobs
            .iter()
            .map(|job| (Arc::clone(&images[job.view]), job.roi))
            .collect();
        let pre = self.landmark_input.clone();
        let input = blocking(move || cropped_batch(&crops, &pre)).await??;
        let name = input_name(&self.landmark);
        let outputs = self.landmark.pool.run(vec![(name, input)]).await?;
        let model = &self.landmark.name;
        let raw = output_slice(model, &outputs, LANDMARKS)?;
        let heatmap = output_slice(model, &outputs, HEATMAP)?;
        let flags = output_slice(model, &outputs, POSE_FLAG)?;
        let n = jobs.len();
        if raw.len() != n * LANDMARK_VALUES
            || heatmap.len() != n * HEATMAP_VALUES
            || flags.len() != n
        {
            return Err(EstimatorError::Output {
                model: model.clone(),
                output: LANDMARKS,
                message: format!("unexpected output sizes for a batch of {n}"),
            });
        }
        Ok(jobs
            .iter()
            .enumerate()
            .map(|(b, job)| {
                let pose_score = f64::from(flags[b]);
                if !(pose_score >= MIN_POSE_SCORE) {
                    return ViewPose::NoPerson {
                        reason: "pose score below threshold",
                        pose_score: Some(pose_score),
                    };
                }
                let decoded = landmarks::decode(
                    &raw[b * LANDMARK_VALUES..(b + 1) * LANDMARK_VALUES],
                    &heatmap[b * HEATMAP_VALUES..(b + 1) * HEATMAP_VALUES],
                    &job.roi,
                );
                ViewPose::Person(Box::new(self.person(
                    job.roi,
                    job.source,
                    job.detection_score,
                    pose_score,
                    decoded,
                )))
            })
            .collect())
    }

    fn person(
        &self,
        roi: Roi,
        source: RoiSource,
        detection_score: Option<f64>,
        pose_score: f64,
        decoded: Vec<Landmark>,
    ) -> PersonPose {
        let keypoints = decoded
            .iter()
            .take(BODY_LANDMARKS)
            .map(|lm| Keypoint2d {
                xy: lm.xy,
                sigma: self.sigma.sigma_in_image(lm, &roi),
                score: Some(lm.visibility),
            })
            .collect();
        PersonPose {
            next_roi: landmarks::tracking_roi(&decoded),
            person_box: None,
            roi,
            source,
            detection_score,
            pose_score,
            keypoints,
            landmarks: decoded,
        }
    }
}

fn input_name(model: &LoadedModel) -> String {
    model
        .inputs
        .first()
        .map_or_else(|| "image".to_string(), |i| i.name.clone())
}

/// The landmark ROI of a detection (`docs/blazepose.md` §2): keypoints 0 and 1,
/// letterbox removed, scaled by the image size (MediaPipe's pixel frame).
pub fn detection_roi(detection: &Detection, width: u32, height: u32) -> Roi {
    let pixels = |k: usize| {
        let n = detector::image_normalized_from_input(&detection.keypoints[k], width, height);
        Vector2::new(n.x * f64::from(width), n.y * f64::from(height))
    };
    Roi::from_alignment(pixels(0), pixels(1))
}

/// The ROI that letterboxes a whole `width × height` image into the detector input.
pub fn letterbox_roi(width: u32, height: u32) -> Roi {
    let side = f64::from(width.max(height));
    Roi {
        centre: [f64::from(width) / 2.0, f64::from(height) / 2.0],
        width: side,
        height: side,
        rotation: 0.0,
    }
}

fn batch(
    crops: Vec<(Arc<RgbImage>, Affine)>,
    pre: &Preprocessing,
    border: Border,
) -> Result<ArrayD<f32>, EstimatorError> {
    input_batch(&crops, pre, border).map_err(|e| EstimatorError::Input {
        message: e.to_string(),
    })
}

/// The detector input for a batch of whole images.
pub fn letterboxed_batch(
    images: &[Arc<RgbImage>],
    pre: &Preprocessing,
) -> Result<ArrayD<f32>, EstimatorError> {
    let crops = images
        .iter()
        .map(|image| {
            let roi = letterbox_roi(image.width(), image.height());
            (
                Arc::clone(image),
                roi.image_from_crop(DETECTOR_INPUT, DETECTOR_INPUT),
            )
        })
        .collect();
    batch(crops, pre, Border::Zero)
}

/// The landmark input for a batch of (image, ROI) crops.
pub fn cropped_batch(
    jobs: &[(Arc<RgbImage>, Roi)],
    pre: &Preprocessing,
) -> Result<ArrayD<f32>, EstimatorError> {
    let crops = jobs
        .iter()
        .map(|(image, roi)| {
            (
                Arc::clone(image),
                roi.image_from_crop(LANDMARK_INPUT, LANDMARK_INPUT),
            )
        })
        .collect();
    batch(crops, pre, Border::Replicate)
}
