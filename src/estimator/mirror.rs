//! Left/right mirror check across views. A 2D estimator can label a whole body
//! mirrored in one view (BlazePose does so on the Pose2Sim S00 trial, with full
//! confidence); no per-keypoint sigma can tell. With calibrated cameras the other
//! views can: a view whose keypoints agree with the other views' epipolar lines
//! much better after swapping every `left_*` with its `right_*` is relabelled.

use nalgebra::{Matrix3, Vector2};

use super::Keypoint2d;
use crate::camera::{epipolar_line, fundamental_matrix, Camera};

/// A view is mirrored when the swapped labels cut its median epipolar distance to
/// the other views below this fraction of the distance as labelled…
pub const MIRROR_RATIO: f64 = 0.5;
/// …and the distance as labelled is at least this (pixels): small disagreements
/// are noise, not a mirror.
pub const MIN_DISAGREEMENT_PX: f64 = 8.0;
/// Fewest left/right pairs that must be seen in the view and another view.
const MIN_PAIRS: usize = 4;
/// Keypoints below this score take no part in the check.
const MIN_SCORE: f64 = 0.5;

/// For each joint, the index of its mirror twin (`left_x` ↔ `right_x`), else itself.
pub fn mirror_permutation(joints: &[String]) -> Vec<usize> {
    joints
        .iter()
        .enumerate()
        .map(|(k, name)| {
            let twin = if let Some(rest) = name.strip_prefix("left_") {
                format!("right_{rest}")
            } else if let Some(rest) = name.strip_prefix("right_") {
                format!("left_{rest}")
            } else {
                return k;
            };
            joints.iter().position(|j| *j == twin).unwrap_or(k)
        })
        .collect()
}

/// The mirror check for one rig: fundamental matrices and the joint permutation.
pub struct MirrorCheck {
    fundamentals: Vec<Vec<Matrix3<f64>>>,
    permutation: Vec<usize>,
    cameras: Vec<Camera>,
}

impl MirrorCheck {
    pub fn new(cameras: &[Camera], joints: &[String]) -> Self {
        let fundamentals = cameras
            .iter()
            .map(|ci| {
                cameras
                    .iter()
                    .map(|cj| fundamental_matrix(ci, cj))
                    .collect()
            })
            .collect();
        Self {
            fundamentals,
            permutation: mirror_permutation(joints),
            cameras: cameras.to_vec(),
        }
    }

    fn undistorted(&self, view: usize, keypoints: &[Keypoint2d]) -> Vec<Option<Vector2<f64>>> {
        keypoints
            .iter()
            .map(|k| {
                (k.score.is_none_or(|s| s >= MIN_SCORE))
                    .then(|| self.cameras[view].undistorted_from_raw_pixel(&k.xy).ok())
                    .flatten()
            })
            .collect()
    }

    /// Median distance (px) of view i's paired keypoints, read through `perm`,
    /// to the epipolar lines of the other views' keypoints; `None` with too few pairs.
    fn disagreement(
        &self,
        i: usize,
        points: &[Vec<Option<Vector2<f64>>>],
        swapped: bool,
    ) -> Option<f64> {
        let mut distances = Vec::new();
        let mut pairs = 0;
        for (j, other) in points.iter().enumerate() {
            if j == i || other.is_empty() {
                continue;
            }
            let mut seen = 0;
            for (k, &twin) in self.permutation.iter().enumerate() {
                if twin == k {
                    continue;
                }
                let source = if swapped { twin } else { k };
                let (Some(xi), Some(xj)) = (points[i].get(source).copied().flatten(), other[k])
                else {
                    continue;
                };
                let line = epipolar_line(&self.fundamentals[i][j], &xj);
                let norm = (line.x * line.x + line.y * line.y).sqrt();
                if norm > 0.0 {
                    distances.push((line.x * xi.x + line.y * xi.y + line.z).abs() / norm);
                    seen += 1;
                }
            }
            pairs = pairs.max(seen / 2);
        }
        if pairs < MIN_PAIRS || distances.is_empty() {
            return None;
        }
        distances.sort_by(f64::total_cmp);
        Some(distances[distances.len() / 2])
    }

    /// The views of one frame (camera order; `None` without a pose) whose labels
    /// are mirrored. Greedy: the clearest mirror is relabelled first and the rest
    /// are checked again against it; at least two other views must agree.
    pub fn mirrored(&self, views: &[Option<Vec<Keypoint2d>>]) -> Vec<usize> {
        let mut points: Vec<Vec<Option<Vector2<f64>>>> = views
            .iter()
            .enumerate()
            .map(|(i, v)| v.as_ref().map_or_else(Vec::new, |k| self.undistorted(i, k)))
            .collect();
        let present = points.iter().filter(|p| !p.is_empty()).count();
        let mut flipped = Vec::new();
        while present >= 3 && flipped.len() + 2 < present {
            let best = (0..points.len())
                .filter(|i| !points[*i].is_empty() && !flipped.contains(i))
                .filter_map(|i| {
                    let as_is = self.disagreement(i, &points, false)?;
                    let swapped = self.disagreement(i, &points, true)?;
                    (as_is >= MIN_DISAGREEMENT_PX && swapped < MIRROR_RATIO * as_is)
                        .then_some((i, swapped / as_is))
                })
                .min_by(|a, b| a.1.total_cmp(&b.1));
            let Some((i, _)) = best else { break };
            points[i] = self.permutation.iter().map(|&t| points[i][t]).collect();
            flipped.push(i);
        }
        flipped.sort_unstable();
        flipped
    }

    /// Swaps every left/right pair of a view's keypoints (or of anything kept per joint).
    pub fn relabel<T: Clone>(&self, keypoints: &mut [T]) {
        let original = keypoints.to_vec();
        for (k, &twin) in self.permutation.iter().enumerate() {
            if let (Some(slot), Some(source)) = (keypoints.get_mut(k), original.get(twin)) {
                *slot = source.clone();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::CameraSpec;
    use nalgebra::Vector3;

    fn ring(count: usize) -> Vec<Camera> {
        (0..count)
            .map(|i| {
                let yaw = i as f64 * std::f64::consts::TAU / count as f64;
                let spec: CameraSpec = serde_json::from_value(serde_json::json!({
                    "name": format!("cam{i}"), "width": 1920, "height": 1080,
                    "K": [[1100.0, 0.0, 960.0], [0.0, 1100.0, 540.0], [0.0, 0.0, 1.0]],
                    "distortion": {"model": "none", "coefficients": []},
                    "rvec": [0.0, yaw, 0.0], "t": [0.0, 0.0, 4000.0], "units": "mm"
                }))
                .expect("spec");
                Camera::from_spec(&spec).expect("camera")
            })
            .collect()
    }

    fn body() -> (Vec<String>, Vec<Vector3<f64>>) {
        let joints = [
            ("nose", [0.0, -700.0, 60.0]),
            ("left_shoulder", [180.0, -450.0, 0.0]),
            ("right_shoulder", [-180.0, -450.0, 0.0]),
            ("left_elbow", [260.0, -150.0, 40.0]),
            ("right_elbow", [-260.0, -150.0, -40.0]),
            ("left_wrist", [300.0, 100.0, 120.0]),
            ("right_wrist", [-300.0, 100.0, -60.0]),
            ("left_hip", [110.0, 50.0, 0.0]),
            ("right_hip", [-110.0, 50.0, 0.0]),
            ("left_knee", [120.0, 450.0, 60.0]),
            ("right_knee", [-120.0, 450.0, -30.0]),
        ];
        (
            joints.iter().map(|(n, _)| n.to_string()).collect(),
            joints.iter().map(|(_, p)| Vector3::from(*p)).collect(),
        )
    }

    fn observe(cameras: &[Camera], points: &[Vector3<f64>]) -> Vec<Option<Vec<Keypoint2d>>> {
        cameras
            .iter()
            .map(|c| {
                Some(
                    points
                        .iter()
                        .map(|p| Keypoint2d {
                            xy: c.project(p).expect("in front"),
                            sigma: Vector2::new(3.0, 3.0),
                            score: Some(0.99),
                        })
                        .collect(),
                )
            })
            .collect()
    }

    #[test]
    fn the_permutation_pairs_left_and_right_names() {
        let (joints, _) = body();
        let perm = mirror_permutation(&joints);
        assert_eq!(perm[0], 0, "nose has no twin");
        assert_eq!(perm[1], 2);
        assert_eq!(perm[2], 1);
        assert_eq!(perm[10], 9);
    }

    #[test]
    fn a_mirrored_view_is_found_and_relabelled() {
        let cameras = ring(4);
        let (joints, points) = body();
        let check = MirrorCheck::new(&cameras, &joints);
        let mut views = observe(&cameras, &points);
        assert!(check.mirrored(&views).is_empty(), "consistent labels stay");
        if let Some(v) = views[2].as_mut() {
            check.relabel(v);
        }
        assert_eq!(check.mirrored(&views), vec![2]);
        let mut fixed = views[2].clone().expect("view");
        check.relabel(&mut fixed);
        assert_eq!(Some(fixed), observe(&cameras, &points)[2]);
    }

    #[test]
    fn two_views_cannot_outvote_each_other() {
        let cameras = ring(2);
        let (joints, points) = body();
        let check = MirrorCheck::new(&cameras, &joints);
        let mut views = observe(&cameras, &points);
        if let Some(v) = views[1].as_mut() {
            check.relabel(v);
        }
        assert!(check.mirrored(&views).is_empty());
    }
}
