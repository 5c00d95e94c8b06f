//! Synchronization of a take's cameras from its 2D keypoints: the frame offset
//! of every camera that makes the views agree geometrically, with a confidence,
//! and the shift that applies offsets to per-camera sequences.
//!
//! The cost of a pair of cameras at a lag is the median, over the frames both
//! have, of the best-matching pair of 2D persons' median symmetric epipolar
//! distance (undistorted pixels): at the right lag every view shows the same
//! instant and the keypoints lie on each other's epipolar lines; off by a few
//! frames, motion across the lines shows. The offsets minimize the sum of the
//! pair costs over all pairs (coordinate descent from each camera's best lag
//! against the reference), so the answer is one consistent set, not pairwise
//! guesses. Knows cameras and keypoints only.

use nalgebra::{Matrix3, Vector2};
use serde::Serialize;
use thiserror::Error;

use crate::camera::fundamental_matrix;
use crate::camera::Camera;
use crate::stats::median;

/// Default largest offset searched, frames either way.
pub const DEFAULT_MAX_OFFSET: usize = 30;
/// Fewest keypoints two 2D persons must share for their distance to count.
pub const MIN_SHARED_JOINTS: usize = 6;
/// Fewest frames two cameras must share at a lag for its cost to count.
pub const MIN_FRAMES: usize = 10;

#[derive(Debug, Error, PartialEq)]
pub enum SyncError {
    #[error("offsets: {given} given for {cameras} cameras")]
    CameraCount { given: usize, cameras: usize },
}

/// One camera's offset: its frame `f + offset` shows the take's frame `f`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CameraOffset {
    pub camera: String,
    pub offset: i64,
    /// The median epipolar distance, px, of this camera's pairs at the offsets
    /// found; `None` when it shares too few keypoints with the other cameras at
    /// any offset (its offset then stays 0).
    pub cost_px: Option<f64>,
    /// `1 − cost / typical cost`, the typical cost being the median over every
    /// offset searched (the others fixed): near 0 when any offset fits about as
    /// well (a still scene), near 1 when the views agree only at this one. `None`
    /// for the reference camera and offsets set by hand.
    pub confidence: Option<f64>,
}

/// What synchronization found or was told.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SyncReport {
    /// `auto` or `manual`.
    pub mode: &'static str,
    pub offsets: Vec<CameraOffset>,
}

impl SyncReport {
    /// The offsets in camera order.
    pub fn frame_offsets(&self) -> Vec<i64> {
        self.offsets.iter().map(|o| o.offset).collect()
    }

    /// Offsets given by hand, one per camera.
    pub fn manual(cameras: &[Camera], offsets: &[i64]) -> Result<Self, SyncError> {
        if offsets.len() != cameras.len() {
            return Err(SyncError::CameraCount {
                given: offsets.len(),
                cameras: cameras.len(),
            });
        }
        Ok(Self {
            mode: "manual",
            offsets: cameras
                .iter()
                .zip(offsets)
                .map(|(camera, &offset)| CameraOffset {
                    camera: camera.name().to_string(),
                    offset,
                    cost_px: None,
                    confidence: None,
                })
                .collect(),
        })
    }
}

/// Per frame and camera the sequence shifted by `offsets`: output frame `f` of
/// camera `c` is input frame `f + offsets[c]`, `empty` where that is outside the
/// take. The number of frames stays. All-zero offsets return the input unchanged.
pub fn apply_offsets<T: Clone>(frames: Vec<Vec<T>>, offsets: &[i64], empty: &T) -> Vec<Vec<T>> {
    if offsets.iter().all(|&o| o == 0) {
        return frames;
    }
    let n = frames.len() as i64;
    (0..n)
        .map(|f| {
            offsets
                .iter()
                .enumerate()
                .map(|(c, &offset)| {
                    let source = f + offset;
                    match (0..n).contains(&source) {
                        true => frames[source as usize].get(c).unwrap_or(empty).clone(),
                        false => empty.clone(),
                    }
                })
                .collect()
        })
        .collect()
}

/// One camera's 2D persons of one frame, undistorted, `None` per missing joint.
type Persons = Vec<Vec<Option<Vector2<f64>>>>;

/// The lag costs of one pair of cameras `(a, b)`: `costs[d + max]` for camera
/// b's frame `f + d` against camera a's frame `f`.
struct PairCosts {
    a: usize,
    b: usize,
    costs: Vec<Option<f64>>,
}

/// The search: cameras, undistorted persons and the lag costs of every pair.
pub struct Synchronizer<'a> {
    cameras: &'a [Camera],
    max_offset: usize,
    pairs: Vec<PairCosts>,
}

impl<'a> Synchronizer<'a> {
    /// `frames[f][c][p][j]`: raw pixels of joint `j` of 2D person `p` of camera
    /// `c` at frame `f` (each camera's own frame numbering).
    pub fn new<P: AsRef<[Option<[f64; 2]>]>>(
        cameras: &'a [Camera],
        frames: &[Vec<Vec<P>>],
        max_offset: usize,
    ) -> Self {
        let undistorted: Vec<Vec<Persons>> = frames
            .iter()
            .map(|frame| {
                cameras
                    .iter()
                    .enumerate()
                    .map(|(c, camera)| {
                        frame.get(c).map_or_else(Vec::new, |persons| {
                            persons
                                .iter()
                                .map(|p| undistorted_points(camera, p.as_ref()))
                                .collect()
                        })
                    })
                    .collect()
            })
            .collect();
        let mut pairs = Vec::new();
        for a in 0..cameras.len() {
            for b in a + 1..cameras.len() {
                let fundamental = fundamental_matrix(&cameras[a], &cameras[b]);
                let costs = (-(max_offset as i64)..=max_offset as i64)
                    .map(|lag| lag_cost(&undistorted, (a, b), &fundamental, lag))
                    .collect();
                pairs.push(PairCosts { a, b, costs });
            }
        }
        Self {
            cameras,
            max_offset,
            pairs,
        }
    }

    /// The cost of camera pair `(a, b)` at offsets `(oa, ob)`.
    fn pair_cost(&self, pair: &PairCosts, offsets: &[i64]) -> Option<f64> {
        let lag = offsets[pair.b] - offsets[pair.a];
        let index = lag + self.max_offset as i64;
        usize::try_from(index)
            .ok()
            .and_then(|i| pair.costs.get(i).copied().flatten())
    }

    /// The sum of the pair costs that involve `camera` (every pair when `None`),
    /// and how many counted.
    fn total(&self, offsets: &[i64], camera: Option<usize>) -> (f64, usize) {
        self.pairs
            .iter()
            .filter(|p| camera.is_none_or(|c| p.a == c || p.b == c))
            .filter_map(|p| self.pair_cost(p, offsets))
            .fold((0.0, 0), |(sum, n), c| (sum + c, n + 1))
    }

    /// A camera's mean pair cost at `offsets`, `None` when no pair counts.
    fn camera_cost(&self, offsets: &[i64], camera: usize) -> Option<f64> {
        let (sum, n) = self.total(offsets, Some(camera));
        (n > 0).then(|| sum / n as f64)
    }

    /// The offsets of every camera, camera 0 the reference (offset 0).
    pub fn offsets(&self) -> SyncReport {
        let cameras = self.cameras.len();
        let max = self.max_offset as i64;
        let mut offsets = vec![0i64; cameras];
        // Start: each camera's best lag against the reference.
        for pair in self.pairs.iter().filter(|p| p.a == 0) {
            offsets[pair.b] = best_lag(&pair.costs, max).unwrap_or(0);
        }
        // Coordinate descent on the sum over all pairs.
        for _ in 0..cameras * 4 {
            let mut changed = false;
            for c in 1..cameras {
                let mut best = (self.camera_cost(&offsets, c), offsets[c]);
                for candidate in -max..=max {
                    let mut trial = offsets.clone();
                    trial[c] = candidate;
                    let cost = self.camera_cost(&trial, c);
                    if lower(cost, best.0) {
                        best = (cost, candidate);
                    }
                }
                if best.1 != offsets[c] {
                    offsets[c] = best.1;
                    changed = true;
                }
            }
            if !changed {
                break;
            }
        }
        let mut report = Vec::with_capacity(cameras);
        for (c, camera) in self.cameras.iter().enumerate() {
            let cost = self.camera_cost(&offsets, c);
            let confidence = (c > 0)
                .then(|| self.typical_cost(&offsets, c))
                .flatten()
                .zip(cost)
                .map(|(typical, cost)| match typical > 0.0 {
                    true => (1.0 - cost / typical).clamp(0.0, 1.0),
                    false => 0.0,
                });
            report.push(CameraOffset {
                camera: camera.name().to_string(),
                offset: offsets[c],
                cost_px: cost,
                confidence,
            });
        }
        SyncReport {
            mode: "auto",
            offsets: report,
        }
    }

    /// The median cost of `camera` over every offset searched, the others fixed.
    fn typical_cost(&self, offsets: &[i64], camera: usize) -> Option<f64> {
        let max = self.max_offset as i64;
        let mut costs: Vec<f64> = (-max..=max)
            .filter_map(|o| {
                let mut trial = offsets.to_vec();
                trial[camera] = o;
                self.camera_cost(&trial, camera)
            })
            .collect();
        median(&mut costs)
    }
}

/// Whether `a` is a lower cost than `b` (a cost beats none).
fn lower(a: Option<f64>, b: Option<f64>) -> bool {
    match (a, b) {
        (Some(a), Some(b)) => a < b,
        (Some(_), None) => true,
        _ => false,
    }
}

/// The lag of the least cost, `None` when no lag has one.
fn best_lag(costs: &[Option<f64>], max: i64) -> Option<i64> {
    costs
        .iter()
        .enumerate()
        .filter_map(|(i, c)| c.map(|c| (i as i64 - max, c)))
        .min_by(|x, y| x.1.total_cmp(&y.1))
        .map(|(lag, _)| lag)
}

fn undistorted_points(camera: &Camera, points: &[Option<[f64; 2]>]) -> Vec<Option<Vector2<f64>>> {
    points
        .iter()
        .map(|p| p.and_then(|[x, y]| camera.undistorted_from_raw_pixel(&Vector2::new(x, y)).ok()))
        .collect()
}

/// The median over shared frames of the best person pair's distance.
fn lag_cost(
    frames: &[Vec<Persons>],
    (a, b): (usize, usize),
    fundamental_a_from_b: &Matrix3<f64>,
    lag: i64,
) -> Option<f64> {
    let n = frames.len() as i64;
    let mut per_frame: Vec<f64> = (0..n)
        .filter(|f| (0..n).contains(&(f + lag)))
        .filter_map(|f| {
            let in_a = &frames[f as usize][a];
            let in_b = &frames[(f + lag) as usize][b];
            in_a.iter()
                .flat_map(|p| in_b.iter().map(move |q| (p, q)))
                .filter_map(|(p, q)| person_distance(fundamental_a_from_b, p, q))
                .min_by(f64::total_cmp)
        })
        .collect();
    if per_frame.len() < MIN_FRAMES {
        return None;
    }
    median(&mut per_frame)
}

/// The median symmetric epipolar distance of the joints two persons share, px.
fn person_distance(
    fundamental_a_from_b: &Matrix3<f64>,
    in_a: &[Option<Vector2<f64>>],
    in_b: &[Option<Vector2<f64>>],
) -> Option<f64> {
    let mut distances: Vec<f64> = in_a
        .iter()
        .zip(in_b)
        .filter_map(|(p, q)| {
            Some(symmetric_epipolar_distance(
                fundamental_a_from_b,
                &(*p)?,
                &(*q)?,
            ))
        })
        .filter(|d| d.is_finite())
        .collect();
    if distances.len() < MIN_SHARED_JOINTS {
        return None;
    }
    median(&mut distances)
}

/// The mean of the distance of `in_a` to the epipolar line of `in_b` and the
/// other way round, px.
fn symmetric_epipolar_distance(
    fundamental_a_from_b: &Matrix3<f64>,
    in_a: &Vector2<f64>,
    in_b: &Vector2<f64>,
) -> f64 {
    let (xa, xb) = (in_a.push(1.0), in_b.push(1.0));
    let line_in_a = fundamental_a_from_b * xb;
    let line_in_b = fundamental_a_from_b.transpose() * xa;
    let residual = xa.dot(&line_in_a).abs();
    let to_a = residual / line_in_a.xy().norm();
    let to_b = residual / line_in_b.xy().norm();
    (to_a + to_b) / 2.0
}

#[cfg(test)]
mod tests {
    use nalgebra::Vector3;

    use super::*;
    use crate::rigfit::testing::ring;

    /// A 12-joint body at time `t` (frames), mm: walks and swings its arms.
    fn body(t: f64, start_x: f64) -> Vec<Vector3<f64>> {
        let x = start_x + 20.0 * t;
        let swing = 300.0 * (0.4 * t).sin();
        (0..12)
            .map(|j| {
                let j = j as f64;
                Vector3::new(
                    x + 50.0 * (j * 1.3).sin() + swing * (j % 3.0 - 1.0),
                    100.0 * (j * 0.7).cos() + 100.0 * (0.3 * t + j).sin(),
                    500.0 + 100.0 * j + 200.0 * (0.5 * t + j).cos(),
                )
            })
            .collect()
    }

    fn observe(camera: &Camera, points: &[Vector3<f64>]) -> Vec<Option<[f64; 2]>> {
        points
            .iter()
            .map(|p| camera.project(p).ok().map(|px| [px.x, px.y]))
            .collect()
    }

    /// Per frame, camera and person, each joint's pixel.
    type Take = Vec<Vec<Vec<Vec<Option<[f64; 2]>>>>>;

    /// `frames` frames of two people, camera `c` recorded `shift[c]` frames late.
    fn take(cameras: &[Camera], shifts: &[i64], frames: usize) -> Take {
        (0..frames)
            .map(|f| {
                cameras
                    .iter()
                    .zip(shifts)
                    .map(|(camera, &shift)| {
                        let t = f as f64 - shift as f64;
                        vec![
                            observe(camera, &body(t, -500.0)),
                            observe(camera, &body(t * 1.1, 600.0)),
                        ]
                    })
                    .collect()
            })
            .collect()
    }

    #[test]
    fn offsets_of_shifted_cameras_are_found_with_confidence() {
        let cameras = ring(4);
        // Camera c's frame f shows the instant f - shift: offset = shift.
        let shifts = [0, 3, -2, 5];
        let frames = take(&cameras, &shifts, 80);
        let report = Synchronizer::new(&cameras, &frames, 10).offsets();
        assert_eq!(report.frame_offsets(), vec![0, 3, -2, 5]);
        for offset in &report.offsets[1..] {
            assert!(offset.confidence.is_some_and(|c| c > 0.5), "{offset:?}");
            assert!(offset.cost_px.is_some_and(|c| c < 1e-6), "{offset:?}");
        }
    }

    #[test]
    fn a_synchronized_take_gets_zero_offsets() {
        let cameras = ring(4);
        let frames = take(&cameras, &[0, 0, 0, 0], 60);
        let report = Synchronizer::new(&cameras, &frames, 10).offsets();
        assert_eq!(report.frame_offsets(), vec![0; 4]);
    }

    #[test]
    fn a_camera_that_sees_nobody_keeps_offset_zero_without_a_cost() {
        let cameras = ring(4);
        let mut frames = take(&cameras, &[0, 3, 0, 0], 40);
        for frame in &mut frames {
            frame[2].clear();
        }
        let report = Synchronizer::new(&cameras, &frames, 10).offsets();
        assert_eq!(report.frame_offsets(), vec![0, 3, 0, 0]);
        assert_eq!(report.offsets[2].cost_px, None);
        assert_eq!(report.offsets[2].confidence, None);
    }

    #[test]
    fn applied_offsets_realign_the_take() {
        let cameras = ring(4);
        let shifts = [0, 3, -2, 5];
        let shifted = take(&cameras, &shifts, 40);
        let aligned = apply_offsets(shifted, &shifts, &Vec::new());
        let truth = take(&cameras, &[0; 4], 40);
        // Frame 10: every camera has its own frame 10 + offset, inside the take.
        assert_eq!(aligned[10], truth[10]);
        // Camera 3 at frame 36 would need its frame 41: outside, empty.
        assert!(aligned[36][3].is_empty());
        assert_eq!(aligned.len(), 40);
    }

    #[test]
    fn zero_offsets_leave_the_take_unchanged() {
        let frames = vec![vec![1, 2], vec![3, 4]];
        assert_eq!(apply_offsets(frames.clone(), &[0, 0], &0), frames);
    }

    #[test]
    fn offsets_by_hand_must_name_every_camera() {
        let cameras = ring(4);
        assert_eq!(
            SyncReport::manual(&cameras, &[0, 1]),
            Err(SyncError::CameraCount {
                given: 2,
                cameras: 4
            })
        );
    }
}
