//! Decoding of the BlazePose landmark model (`models/blazepose-landmark-full.onnx`,
//! `docs/blazepose.md` §3): the 39 landmark rows, heatmap refinement, the
//! heatmap's local covariance (the source of each keypoint's sigma) and the
//! projection back to the image.

use nalgebra::{Matrix2, Vector2};

use super::roi::Roi;

/// Side of the landmark model's square input, pixels.
pub const LANDMARK_INPUT: usize = 256;
/// Landmark rows the model outputs: 33 body landmarks, 2 auxiliary ROI points, 4 unused.
pub const LANDMARK_ROWS: usize = 39;
/// The body landmarks (rows 0..33), in `joint_names` order.
pub const BODY_LANDMARKS: usize = 33;
/// Values per landmark row: x, y, z, visibility, presence.
pub const VALUES_PER_LANDMARK: usize = 5;
/// Auxiliary row: the hip centre (start of the next frame's ROI).
pub const AUX_HIP_CENTRE: usize = 33;
/// Auxiliary row: the body circle's point towards the head.
pub const AUX_BODY_SIZE: usize = 34;
/// Side of the square heatmap, cells; one cell is 4 crop pixels.
pub const HEATMAP_SIDE: usize = 64;
/// Crop pixels per heatmap cell.
const CROP_PX_PER_CELL: f64 = (LANDMARK_INPUT / HEATMAP_SIDE) as f64;
/// Heatmap refinement window (the graph's `kernel_size`; see `docs/blazepose.md` §3.3).
pub const HEATMAP_KERNEL: usize = 7;
/// The window's peak confidence must reach this for refinement.
const MIN_CONFIDENCE_TO_REFINE: f64 = 0.5;
/// Below this pose score the landmarks are rejected (ThresholdingCalculator).
pub const MIN_POSE_SCORE: f64 = 0.5;
/// The variance of a uniform distribution over one cell.
const CELL_VARIANCE: f64 = 1.0 / 12.0;

/// One decoded landmark.
#[derive(Debug, Clone, PartialEq)]
pub struct Landmark {
    /// Image pixels.
    pub xy: Vector2<f64>,
    /// Depth relative to the hips, image pixels (smaller is closer).
    pub z: f64,
    pub visibility: f64,
    pub presence: f64,
    /// Whether the heatmap refined the point (and gave its covariance).
    pub refined: bool,
    /// The heatmap's covariance around the point, crop pixels²; for an
    /// unrefined point, the window's size.
    pub covariance_in_crop: Matrix2<f64>,
}

fn sigmoid(logit: f64) -> f64 {
    1.0 / (1.0 + (-logit).exp())
}

/// Confidence-weighted mean and covariance of the heatmap window around a point.
struct WindowMoments {
    mean_cells: Vector2<f64>,
    covariance_cells: Matrix2<f64>,
}

/// The moments of channel `k` in the kernel window around `normalized` (the
/// model's own estimate, crop coordinates in [0, 1]); `None` when the point is
/// off the heatmap or the window's peak is below [`MIN_CONFIDENCE_TO_REFINE`].
fn window_moments(heatmap: &[f32], k: usize, normalized: Vector2<f64>) -> Option<WindowMoments> {
    let side = HEATMAP_SIDE as f64;
    // Truncation toward zero, as MediaPipe's C++ cast.
    let (col, row) = ((normalized.x * side).trunc(), (normalized.y * side).trunc());
    if !(0.0..side).contains(&col) || !(0.0..side).contains(&row) {
        return None;
    }
    let (col, row) = (col as usize, row as usize);
    let off = (HEATMAP_KERNEL - 1) / 2;
    let rows = row.saturating_sub(off)..(row + off + 1).min(HEATMAP_SIDE);
    let cols = col.saturating_sub(off)..(col + off + 1).min(HEATMAP_SIDE);
    let cells = || {
        rows.clone().flat_map(|r| {
            cols.clone().map(move |c| {
                let logit = heatmap[(r * HEATMAP_SIDE + c) * LANDMARK_ROWS + k];
                (Vector2::new(c as f64, r as f64), sigmoid(f64::from(logit)))
            })
        })
    };
    let (total, peak, weighted) = cells().fold(
        (0.0, 0.0_f64, Vector2::zeros()),
        |(total, peak, weighted), (cell, w)| (total + w, peak.max(w), weighted + cell * w),
    );
    if !(peak >= MIN_CONFIDENCE_TO_REFINE && total > 0.0) {
        return None;
    }
    let mean = weighted / total;
    let covariance = cells().fold(Matrix2::zeros(), |s, (cell, w)| {
        let d = cell - mean;
        s + d * d.transpose() * w
    }) / total;
    Some(WindowMoments {
        mean_cells: mean,
        covariance_cells: covariance,
    })
}

/// Covariance of an unrefined point: the window's size, crop pixels².
pub fn unrefined_covariance_in_crop() -> Matrix2<f64> {
    let side = HEATMAP_KERNEL as f64 * CROP_PX_PER_CELL;
    Matrix2::identity() * side * side
}

/// Decodes one crop's outputs: `raw` the 195 landmark values, `heatmap` its
/// `64 × 64 × 39` logits (HWC), `roi` the crop's ROI. Returns all 39 rows.
pub fn decode(raw: &[f32], heatmap: &[f32], roi: &Roi) -> Vec<Landmark> {
    let input = LANDMARK_INPUT as f64;
    raw.chunks_exact(VALUES_PER_LANDMARK)
        .take(LANDMARK_ROWS)
        .enumerate()
        .map(|(k, v)| {
            let value = |i: usize| f64::from(v[i]);
            let model = Vector2::new(value(0), value(1)) / input;
            let moments = window_moments(heatmap, k, model);
            let (normalized, covariance_in_crop) = match &moments {
                Some(m) => (
                    m.mean_cells / HEATMAP_SIDE as f64,
                    (m.covariance_cells + Matrix2::identity() * CELL_VARIANCE)
                        * CROP_PX_PER_CELL.powi(2),
                ),
                None => (model, unrefined_covariance_in_crop()),
            };
            Landmark {
                xy: roi.image_from_normalized(normalized),
                z: value(2) / input * roi.width,
                visibility: sigmoid(value(3)),
                presence: sigmoid(value(4)),
                refined: moments.is_some(),
                covariance_in_crop,
            }
        })
        .collect()
}

/// The next frame's ROI from this frame's auxiliary landmarks (tracking).
pub fn tracking_roi(landmarks: &[Landmark]) -> Option<Roi> {
    let start = landmarks.get(AUX_HIP_CENTRE)?.xy;
    let end = landmarks.get(AUX_BODY_SIZE)?.xy;
    let roi = Roi::from_alignment(start, end);
    roi.is_usable().then_some(roi)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn upright_roi() -> Roi {
        Roi {
            centre: [128.0, 128.0],
            width: 256.0,
            height: 256.0,
            rotation: 0.0,
        }
    }

    /// A heatmap whose channel 0 is a peak of `value` at cell (row, col); every
    /// other logit is very negative.
    fn peaked(row: usize, col: usize, spread: &[(isize, isize, f32)]) -> Vec<f32> {
        let mut heatmap = vec![-30.0f32; HEATMAP_SIDE * HEATMAP_SIDE * LANDMARK_ROWS];
        for &(dr, dc, logit) in spread {
            let (r, c) = ((row as isize + dr) as usize, (col as isize + dc) as usize);
            heatmap[(r * HEATMAP_SIDE + c) * LANDMARK_ROWS] = logit;
        }
        heatmap
    }

    fn raw_at(x: f32, y: f32) -> Vec<f32> {
        let mut raw = vec![0.0f32; LANDMARK_ROWS * VALUES_PER_LANDMARK];
        raw[0] = x;
        raw[1] = y;
        raw
    }

    #[test]
    fn a_single_confident_cell_moves_the_point_onto_it() {
        // Model says crop pixel (101, 99) → cell (24, 25); the peak is at cell (26, 23).
        let heatmap = peaked(26, 23, &[(0, 0, 10.0)]);
        let landmarks = decode(&raw_at(101.0, 99.0), &heatmap, &upright_roi());
        let lm = &landmarks[0];
        assert!(lm.refined);
        // Cell (row 26, col 23) sits at crop pixel (92, 104): the upright ROI maps
        // crop pixels onto image pixels one to one.
        assert!(
            (lm.xy - Vector2::new(92.0, 104.0)).norm() < 1e-3,
            "{}",
            lm.xy
        );
        // One cell: the floor variance only, (1/12)·16 px².
        assert!((lm.covariance_in_crop[(0, 0)] - 16.0 / 12.0).abs() < 1e-3);
        assert!(lm.covariance_in_crop[(0, 1)].abs() < 1e-6);
    }

    #[test]
    fn a_spread_peak_gives_its_weighted_spread() {
        // Two equally confident cells side by side along the columns.
        let heatmap = peaked(30, 30, &[(0, 0, 20.0), (0, 1, 20.0)]);
        let lm = &decode(&raw_at(121.0, 121.0), &heatmap, &upright_roi())[0];
        assert!((lm.xy.x - 30.5 * 4.0).abs() < 1e-6);
        // Column variance 0.25 cell², plus 1/12; row variance 1/12.
        assert!((lm.covariance_in_crop[(0, 0)] - (0.25 + 1.0 / 12.0) * 16.0).abs() < 1e-6);
        assert!((lm.covariance_in_crop[(1, 1)] - 16.0 / 12.0).abs() < 1e-6);
    }

    #[test]
    fn a_weak_heatmap_leaves_the_point_and_gives_the_window_size() {
        let heatmap = peaked(30, 30, &[(0, 0, -1.0)]);
        let lm = &decode(&raw_at(121.0, 122.0), &heatmap, &upright_roi())[0];
        assert!(!lm.refined);
        assert!((lm.xy - Vector2::new(121.0, 122.0)).norm() < 1e-9);
        assert_eq!(lm.covariance_in_crop, unrefined_covariance_in_crop());
        // Off the heatmap entirely.
        let off = &decode(&raw_at(-40.0, 10.0), &heatmap, &upright_roi())[0];
        assert!(!off.refined);
    }

    #[test]
    fn tracking_follows_the_auxiliary_points() {
        let mut raw = vec![0.0f32; LANDMARK_ROWS * VALUES_PER_LANDMARK];
        let at = |row: usize| row * VALUES_PER_LANDMARK;
        raw[at(AUX_HIP_CENTRE)..at(AUX_HIP_CENTRE) + 2].copy_from_slice(&[128.0, 160.0]);
        raw[at(AUX_BODY_SIZE)..at(AUX_BODY_SIZE) + 2].copy_from_slice(&[128.0, 60.0]);
        let heatmap = vec![-30.0f32; HEATMAP_SIDE * HEATMAP_SIDE * LANDMARK_ROWS];
        let landmarks = decode(&raw, &heatmap, &upright_roi());
        let roi = tracking_roi(&landmarks).expect("usable");
        assert_eq!(roi.centre, [128.0, 160.0]);
        assert!((roi.width - 2.0 * 100.0 * 1.25).abs() < 1e-9);
        assert!(roi.rotation.abs() < 1e-12);
    }
}
