//! Decoding of the BlazePose person detector (`models/blazepose-detector.onnx`,
//! `docs/blazepose.md` §1): SSD anchors, box and keypoint decoding, weighted
//! non-maximum suppression, and removal of the letterbox padding.

use nalgebra::Vector2;

/// Side of the detector's square input, pixels.
pub const DETECTOR_INPUT: usize = 224;
/// Strides of the five anchor layers.
pub const ANCHOR_STRIDES: [usize; 5] = [8, 16, 32, 32, 32];
/// Anchors per grid cell and layer (one aspect ratio plus one interpolated anchor).
const ANCHORS_PER_LAYER_CELL: usize = 2;
/// Every anchor's centre offset within its cell.
const ANCHOR_OFFSET: f64 = 0.5;
/// Values per anchor in `regressors`: box (4) and 4 keypoints × (x, y).
pub const REGRESSOR_VALUES: usize = 12;
/// Keypoints per detection: hip centre, full-body size, shoulder centre, upper-body size.
pub const DETECTOR_KEYPOINTS: usize = 4;
/// Logits are clamped to this magnitude before the sigmoid.
const SCORE_CLIP: f64 = 100.0;
/// Detections below this score are dropped.
pub const MIN_SCORE: f64 = 0.5;
/// Boxes overlapping the best one by more than this IoU are merged into it.
pub const NMS_IOU: f64 = 0.3;

/// Anchor centres, normalized to the input, in the model's output order.
pub fn ssd_anchors() -> Vec<Vector2<f64>> {
    let mut anchors = Vec::new();
    let mut layer = 0;
    while layer < ANCHOR_STRIDES.len() {
        let stride = ANCHOR_STRIDES[layer];
        // Consecutive layers with the same stride share one grid.
        let same = ANCHOR_STRIDES[layer..]
            .iter()
            .take_while(|&&s| s == stride)
            .count();
        let grid = DETECTOR_INPUT.div_ceil(stride);
        for row in 0..grid {
            for col in 0..grid {
                let centre = Vector2::new(
                    (col as f64 + ANCHOR_OFFSET) / grid as f64,
                    (row as f64 + ANCHOR_OFFSET) / grid as f64,
                );
                anchors.extend(std::iter::repeat_n(centre, same * ANCHORS_PER_LAYER_CELL));
            }
        }
        layer += same;
    }
    anchors
}

/// One decoded detection, normalized to the detector input (before letterbox removal).
#[derive(Debug, Clone, PartialEq)]
pub struct Detection {
    pub score: f64,
    /// `[x_min, y_min, width, height]` of the (face) box.
    pub bbox: [f64; 4],
    pub keypoints: [Vector2<f64>; DETECTOR_KEYPOINTS],
}

fn sigmoid(logit: f64) -> f64 {
    1.0 / (1.0 + (-logit.clamp(-SCORE_CLIP, SCORE_CLIP)).exp())
}

/// Decodes the rows whose score passes [`MIN_SCORE`]. `regressors` is
/// `[anchors × REGRESSOR_VALUES]`, `logits` `[anchors]`, both in anchor order.
pub fn decode(regressors: &[f32], logits: &[f32], anchors: &[Vector2<f64>]) -> Vec<Detection> {
    let scale = DETECTOR_INPUT as f64;
    anchors
        .iter()
        .zip(logits)
        .zip(regressors.chunks_exact(REGRESSOR_VALUES))
        .filter_map(|((anchor, &logit), r)| {
            let score = sigmoid(f64::from(logit));
            if !(score >= MIN_SCORE) {
                return None;
            }
            let value = |i: usize| f64::from(r[i]) / scale;
            let (cx, cy, w, h) = (value(0) + anchor.x, value(1) + anchor.y, value(2), value(3));
            let keypoints = std::array::from_fn(|k| {
                Vector2::new(value(4 + 2 * k) + anchor.x, value(5 + 2 * k) + anchor.y)
            });
            let finite = [cx, cy, w, h].iter().all(|v| v.is_finite())
                && keypoints.iter().all(|k| k.iter().all(|v| v.is_finite()));
            finite.then_some(Detection {
                score,
                bbox: [cx - w / 2.0, cy - h / 2.0, w, h],
                keypoints,
            })
        })
        .collect()
}

/// Intersection over union of two `[x, y, w, h]` boxes (0 for empty ones).
pub fn iou(a: &[f64; 4], b: &[f64; 4]) -> f64 {
    let overlap = |a0: f64, a1: f64, b0: f64, b1: f64| (a1.min(b1) - a0.max(b0)).max(0.0);
    let inter = overlap(a[0], a[0] + a[2], b[0], b[0] + b[2])
        * overlap(a[1], a[1] + a[3], b[1], b[1] + b[3]);
    let union = a[2] * a[3] + b[2] * b[3] - inter;
    if union > 0.0 {
        inter / union
    } else {
        0.0
    }
}

/// Weighted NMS: the best remaining detection absorbs every detection overlapping it
/// by more than [`NMS_IOU`] (itself included); box and keypoints become their
/// score-weighted mean, the score stays the best one's. Best first.
pub fn weighted_nms(mut detections: Vec<Detection>) -> Vec<Detection> {
    detections.sort_by(|a, b| b.score.total_cmp(&a.score));
    let mut merged = Vec::new();
    while let Some(best) = detections.first().cloned() {
        let (group, rest): (Vec<Detection>, Vec<Detection>) = detections
            .into_iter()
            .partition(|d| iou(&best.bbox, &d.bbox) > NMS_IOU || *d == best);
        let total: f64 = group.iter().map(|d| d.score).sum();
        let mean = |f: &dyn Fn(&Detection) -> f64| {
            group.iter().map(|d| f(d) * d.score).sum::<f64>() / total
        };
        let bbox = std::array::from_fn(|i| mean(&|d| d.bbox[i]));
        let keypoints = std::array::from_fn(|k| {
            Vector2::new(mean(&|d| d.keypoints[k].x), mean(&|d| d.keypoints[k].y))
        });
        merged.push(Detection {
            score: best.score,
            bbox,
            keypoints,
        });
        detections = rest;
    }
    merged
}

/// The letterbox that fits a `width × height` image into the square input, as
/// normalized padding `[left, top]` (right and bottom are equal to them).
pub fn letterbox_padding(width: u32, height: u32) -> [f64; 2] {
    let side = f64::from(width.max(height));
    [
        (side - f64::from(width)) / (2.0 * side),
        (side - f64::from(height)) / (2.0 * side),
    ]
}

/// A point normalized to the letterboxed input → normalized to the image (letterbox removed).
pub fn image_normalized_from_input(point: &Vector2<f64>, width: u32, height: u32) -> Vector2<f64> {
    let [left, top] = letterbox_padding(width, height);
    Vector2::new(
        (point.x - left) / (1.0 - 2.0 * left),
        (point.y - top) / (1.0 - 2.0 * top),
    )
}

/// A point normalized to the letterboxed input → image pixels (pixel centres at
/// integers, DESIGN.md).
pub fn image_pixel_from_input(point: &Vector2<f64>, width: u32, height: u32) -> Vector2<f64> {
    let n = image_normalized_from_input(point, width, height);
    Vector2::new(n.x * f64::from(width) - 0.5, n.y * f64::from(height) - 0.5)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn there_are_2254_anchors_in_grid_order() {
        let anchors = ssd_anchors();
        assert_eq!(anchors.len(), 2254);
        assert_eq!(anchors[0], Vector2::new(0.5 / 28.0, 0.5 / 28.0));
        assert_eq!(anchors[1], anchors[0], "two anchors per stride-8 cell");
        assert_eq!(
            anchors[2],
            Vector2::new(1.5 / 28.0, 0.5 / 28.0),
            "columns inside rows"
        );
        assert_eq!(anchors[1568], Vector2::new(0.5 / 14.0, 0.5 / 14.0));
        assert_eq!(anchors[1960], Vector2::new(0.5 / 7.0, 0.5 / 7.0));
        assert_eq!(
            anchors[1965], anchors[1960],
            "six anchors per shared stride-32 cell"
        );
        assert_eq!(anchors[1966], Vector2::new(1.5 / 7.0, 0.5 / 7.0));
    }

    #[test]
    fn decoding_offsets_by_the_anchor_and_drops_low_scores() {
        let anchors = vec![Vector2::new(0.25, 0.5), Vector2::new(0.75, 0.5)];
        let mut regressors = vec![0.0f32; 2 * REGRESSOR_VALUES];
        regressors[..REGRESSOR_VALUES].copy_from_slice(&[
            22.4, -11.2, 44.8, 67.2, 0.0, 22.4, 11.2, 0.0, 0.0, 0.0, 0.0, 0.0,
        ]);
        let detections = decode(&regressors, &[3.0, -3.0], &anchors);
        assert_eq!(detections.len(), 1);
        let d = &detections[0];
        assert!((d.score - sigmoid(3.0)).abs() < 1e-12);
        let expected = [0.35 - 0.1, 0.45 - 0.15, 0.2, 0.3];
        for (got, want) in d.bbox.iter().zip(expected) {
            assert!((got - want).abs() < 1e-6, "{:?}", d.bbox);
        }
        assert!((d.keypoints[0] - Vector2::new(0.25, 0.6)).norm() < 1e-6);
        assert!((d.keypoints[1] - Vector2::new(0.3, 0.5)).norm() < 1e-6);
    }

    #[test]
    fn weighted_nms_merges_overlaps_and_keeps_the_best_score() {
        let detection = |score: f64, x: f64| Detection {
            score,
            bbox: [x, 0.0, 0.2, 0.2],
            keypoints: [Vector2::new(x, 0.0); 4],
        };
        let merged = weighted_nms(vec![
            detection(0.6, 0.02),
            detection(0.9, 0.0),
            detection(0.8, 0.7),
        ]);
        assert_eq!(merged.len(), 2);
        assert_eq!(merged[0].score, 0.9);
        let weighted_x = (0.9 * 0.0 + 0.6 * 0.02) / 1.5;
        assert!((merged[0].bbox[0] - weighted_x).abs() < 1e-12);
        assert!((merged[0].keypoints[2].x - weighted_x).abs() < 1e-12);
        assert_eq!(merged[1].score, 0.8);
    }

    #[test]
    fn letterbox_maps_the_input_square_back_to_image_pixels() {
        // The Pose2Sim frames: 1080 × 1920 portrait, padding 0.21875 left and right.
        assert_eq!(letterbox_padding(1080, 1920), [0.21875, 0.0]);
        let centre = image_pixel_from_input(&Vector2::new(0.5, 0.5), 1080, 1920);
        assert!((centre - Vector2::new(539.5, 959.5)).norm() < 1e-9);
        let corner = image_pixel_from_input(&Vector2::new(0.21875, 0.0), 1080, 1920);
        assert!(
            (corner - Vector2::new(-0.5, -0.5)).norm() < 1e-9,
            "{corner}"
        );
    }

    #[test]
    fn iou_of_identical_disjoint_and_empty_boxes() {
        let a = [0.0, 0.0, 1.0, 1.0];
        assert!((iou(&a, &a) - 1.0).abs() < 1e-12);
        assert_eq!(iou(&a, &[2.0, 2.0, 1.0, 1.0]), 0.0);
        assert_eq!(iou(&[0.0, 0.0, 0.0, 0.0], &[0.0, 0.0, 0.0, 0.0]), 0.0);
    }
}
