//! The compiler's input point clouds, built exactly as docs/pointcloud.md specifies
//! (the contract with `training/`, checked against its golden vectors to 1e-5).
//!
//! For reference view i, frame t and joint k the cloud has V points: point 0 is view
//! i's own undistorted keypoint, points 1..V-1 the closest points to it on the epipolar
//! lines of the other views' keypoints, in ascending camera order. Coordinates are
//! normalized by view i's box at the window's centre frame; sigmas by the scale of the
//! view they were measured in.

use nalgebra::{Matrix3, Vector2};
use ndarray::{Array4, Array5};

use super::TriangulateError;
use crate::camera::{closest_point_on_line, epipolar_line, fundamental_matrix, Camera};

/// The compiler's per-point features, in order (metadata `point_features`).
pub const POINT_FEATURES: [&str; FEATURE_COUNT] = ["x", "y", "sigma_x", "sigma_y", "is_reference"];
/// Number of features per point.
pub const FEATURE_COUNT: usize = 5;
/// Floor of a normalization box's scale, pixels (docs/pointcloud.md step 3).
pub const MIN_BOX_SCALE_PX: f64 = 1.0;
/// Largest accepted `points` array (`V · T · J · V · F` values), a guard against
/// requests that would allocate without bound.
pub const MAX_POINT_CLOUD_VALUES: usize = 1 << 24;
/// Fewest valid keypoints that define a box.
const MIN_BOX_KEYPOINTS: usize = 2;

const FEATURE_X: usize = 0;
const FEATURE_Y: usize = 1;
const FEATURE_SIGMA_X: usize = 2;
const FEATURE_SIGMA_Y: usize = 3;
const FEATURE_IS_REFERENCE: usize = 4;

/// The point clouds of one window, one batch item per reference view.
#[derive(Clone, Debug, PartialEq)]
pub struct PointClouds {
    /// `[V (reference view), T, J, V (point), F]`, features [`POINT_FEATURES`].
    pub points: Array5<f32>,
    /// `[V (reference view), T, J, V (point)]`, 1 = valid.
    pub mask: Array4<f32>,
    /// Box centre `[cx, cy]` per reference view, undistorted pixels.
    pub centre: Vec<[f64; 2]>,
    /// Box scale per reference view, pixels.
    pub scale: Vec<f64>,
}

impl PointClouds {
    /// Undistorted pixel of a normalized point of reference view `view`:
    /// `mu · s + c` (`None` for an unknown view).
    pub fn pixel_from_normalized(&self, view: usize, normalized: [f64; 2]) -> Option<[f64; 2]> {
        let (c, s) = (self.centre.get(view)?, self.scale.get(view)?);
        Some([normalized[0] * s + c[0], normalized[1] * s + c[1]])
    }

    /// Pixel standard deviation of a normalized sigma of reference view `view`.
    pub fn pixel_sigma_from_normalized(&self, view: usize, sigma: [f64; 2]) -> Option<[f64; 2]> {
        let s = self.scale.get(view)?;
        Some([sigma[0] * s, sigma[1] * s])
    }
}

/// A valid keypoint: its undistorted pixel and its sigma (raw pixels).
#[derive(Clone, Copy, Debug)]
struct ValidKeypoint {
    undistorted: Vector2<f64>,
    sigma: [f64; 2],
}

/// A view's normalization box: `p_norm = (p - centre) / scale`.
#[derive(Clone, Copy, Debug)]
struct NormalizationBox {
    centre: Vector2<f64>,
    scale: f64,
}

/// Builds the point clouds of a window, every other view a source of every cloud.
///
/// `keypoints[t][v][k]` is view v's raw-pixel keypoint of joint k at frame t (or
/// `None`), `sigma[t][v][k]` its raw-pixel standard deviation; views in camera order.
pub fn build_point_clouds(
    cameras: &[Camera],
    keypoints: &[Vec<Vec<Option<[f64; 2]>>>],
    sigma: &[Vec<Vec<Option<[f64; 2]>>>],
) -> Result<PointClouds, TriangulateError> {
    build_point_clouds_from(cameras, keypoints, sigma, usize::MAX)
}

/// The source views of reference view `i`'s clouds, at most `max_sources`, in
/// camera order: all others when they are that few, else the ones whose optical
/// axes make the largest angle (by its sine) with `i`'s, whose epipolar lines cross
/// `i`'s viewing ray most steeply and so place the joint best (ties: camera order).
pub fn cloud_sources(cameras: &[Camera], i: usize, max_sources: usize) -> Vec<usize> {
    let axis = |c: &Camera| c.rotation_camera_from_world().row(2).transpose();
    let reference = axis(&cameras[i]);
    let mut others: Vec<(usize, f64)> = (0..cameras.len())
        .filter(|&j| j != i)
        .map(|j| (j, reference.cross(&axis(&cameras[j])).norm()))
        .collect();
    if others.len() > max_sources {
        others.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        others.truncate(max_sources);
        others.sort_by_key(|&(j, _)| j);
    }
    others.into_iter().map(|(j, _)| j).collect()
}

/// Builds the point clouds of a window with at most `max_sources` source views per
/// reference view ([`cloud_sources`]): clouds of `min(V, max_sources + 1)` points,
/// so the compiler's work grows linearly with the views, not as `V · (V − 1)`.
pub fn build_point_clouds_from(
    cameras: &[Camera],
    keypoints: &[Vec<Vec<Option<[f64; 2]>>>],
    sigma: &[Vec<Vec<Option<[f64; 2]>>>],
    max_sources: usize,
) -> Result<PointClouds, TriangulateError> {
    let (frames, views, joints) = window_shape(cameras, keypoints, sigma)?;
    let valid = valid_keypoints(cameras, keypoints, sigma);
    let boxes: Vec<NormalizationBox> = (0..views)
        .map(|v| normalization_box(&cameras[v], &valid, v))
        .collect();
    let fundamentals: Vec<Vec<Matrix3<f64>>> = (0..views)
        .map(|i| {
            (0..views)
                .map(|j| fundamental_matrix(&cameras[i], &cameras[j]))
                .collect()
        })
        .collect();

    let cloud_size = views.min(max_sources.saturating_add(1));
    let mut points = Array5::<f32>::zeros((views, frames, joints, cloud_size, FEATURE_COUNT));
    let mut mask = Array4::<f32>::zeros((views, frames, joints, cloud_size));
    for i in 0..views {
        let sources: Vec<usize> = std::iter::once(i)
            .chain(cloud_sources(cameras, i, cloud_size - 1))
            .collect();
        for t in 0..frames {
            for k in 0..joints {
                let Some(reference) = valid[t][i][k] else {
                    continue;
                };
                for (n, &j) in sources.iter().enumerate() {
                    let Some(point) = cloud_point(&valid[t][j][k], &reference, i, j, &fundamentals)
                    else {
                        continue;
                    };
                    let features = point_features(&point, n == 0, &boxes[i], &boxes[j]);
                    for (f, value) in features.iter().enumerate() {
                        points[[i, t, k, n, f]] = *value as f32;
                    }
                    mask[[i, t, k, n]] = 1.0;
                }
            }
        }
    }
    Ok(PointClouds {
        points,
        mask,
        centre: boxes.iter().map(|b| [b.centre.x, b.centre.y]).collect(),
        scale: boxes.iter().map(|b| b.scale).collect(),
    })
}

/// `(T, V, J)` of a well-formed window.
fn window_shape(
    cameras: &[Camera],
    keypoints: &[Vec<Vec<Option<[f64; 2]>>>],
    sigma: &[Vec<Vec<Option<[f64; 2]>>>],
) -> Result<(usize, usize, usize), TriangulateError> {
    let frames = keypoints.len();
    let views = cameras.len();
    if frames == 0 {
        return Err(TriangulateError::shape(
            "keypoints",
            "the window has no frames",
        ));
    }
    if views == 0 {
        return Err(TriangulateError::shape("cameras", "no cameras"));
    }
    if sigma.len() != frames {
        return Err(TriangulateError::shape(
            "sigma",
            format!("has {} frames, keypoints has {frames}", sigma.len()),
        ));
    }
    let joints = keypoints[0].first().map_or(0, Vec::len);
    for (name, array) in [("keypoints", keypoints), ("sigma", sigma)] {
        for (t, frame) in array.iter().enumerate() {
            if frame.len() != views {
                return Err(TriangulateError::shape(
                    format!("{name}[{t}]"),
                    format!(
                        "has {} views, expected one per camera ({views})",
                        frame.len()
                    ),
                ));
            }
            if let Some(v) = frame.iter().position(|view| view.len() != joints) {
                return Err(TriangulateError::shape(
                    format!("{name}[{t}][{v}]"),
                    format!("has {} joints, expected {joints}", frame[v].len()),
                ));
            }
        }
    }
    let values = [views, frames, joints, views, FEATURE_COUNT]
        .iter()
        .try_fold(1usize, |acc, &n| acc.checked_mul(n));
    if values.is_none_or(|n| n > MAX_POINT_CLOUD_VALUES) {
        return Err(TriangulateError::shape(
            "keypoints",
            format!(
                "{views} views x {frames} frames x {joints} joints exceed the point-cloud limit of {MAX_POINT_CLOUD_VALUES} values"
            ),
        ));
    }
    Ok((frames, views, joints))
}

/// `[t][v][k]`: the valid keypoints (step 1) with their undistorted pixels (step 2).
fn valid_keypoints(
    cameras: &[Camera],
    keypoints: &[Vec<Vec<Option<[f64; 2]>>>],
    sigma: &[Vec<Vec<Option<[f64; 2]>>>],
) -> Vec<Vec<Vec<Option<ValidKeypoint>>>> {
    keypoints
        .iter()
        .zip(sigma)
        .map(|(frame_keypoints, frame_sigma)| {
            cameras
                .iter()
                .zip(frame_keypoints.iter().zip(frame_sigma))
                .map(|(camera, (view_keypoints, view_sigma))| {
                    view_keypoints
                        .iter()
                        .zip(view_sigma)
                        .map(|(keypoint, sigma)| valid_keypoint(camera, *keypoint, *sigma))
                        .collect()
                })
                .collect()
        })
        .collect()
}

/// Step 1 and 2: non-null, finite, finite positive sigma, inside the image, and the
/// undistortion converged.
fn valid_keypoint(
    camera: &Camera,
    keypoint: Option<[f64; 2]>,
    sigma: Option<[f64; 2]>,
) -> Option<ValidKeypoint> {
    let raw = Vector2::from(keypoint?);
    let sigma = sigma?;
    if !sigma.iter().all(|s| s.is_finite() && *s > 0.0) || !camera.contains_pixel(&raw) {
        return None;
    }
    let undistorted = camera.undistorted_from_raw_pixel(&raw).ok()?;
    Some(ValidKeypoint { undistorted, sigma })
}

/// Step 3: the box of view v's valid keypoints at the centre frame `T // 2`, else over
/// the whole window, else the whole undistorted image.
fn normalization_box(
    camera: &Camera,
    valid: &[Vec<Vec<Option<ValidKeypoint>>>],
    view: usize,
) -> NormalizationBox {
    let centre_frame = valid.len() / 2;
    let at_centre: Vec<Vector2<f64>> = valid[centre_frame][view]
        .iter()
        .flatten()
        .map(|k| k.undistorted)
        .collect();
    let chosen = if at_centre.len() >= MIN_BOX_KEYPOINTS {
        at_centre
    } else {
        valid
            .iter()
            .flat_map(|frame| frame[view].iter().flatten().map(|k| k.undistorted))
            .collect()
    };
    if chosen.len() < MIN_BOX_KEYPOINTS {
        let intrinsics = camera.intrinsics();
        return NormalizationBox {
            centre: Vector2::new(intrinsics.cx, intrinsics.cy),
            scale: f64::from(camera.width().max(camera.height())) / 2.0,
        };
    }
    let (mut low, mut high) = (chosen[0], chosen[0]);
    for p in &chosen {
        low = low.inf(p);
        high = high.sup(p);
    }
    let size = high - low;
    NormalizationBox {
        centre: (low + high) / 2.0,
        scale: (size.x.max(size.y) / 2.0).max(MIN_BOX_SCALE_PX),
    }
}

/// Steps 5–6: the reference keypoint itself (`i == j`), or the point of the epipolar
/// line of view j's keypoint closest to it; `None` when masked.
fn cloud_point(
    source: &Option<ValidKeypoint>,
    reference: &ValidKeypoint,
    i: usize,
    j: usize,
    fundamentals: &[Vec<Matrix3<f64>>],
) -> Option<(Vector2<f64>, [f64; 2])> {
    let source = source.as_ref()?;
    if i == j {
        return Some((source.undistorted, source.sigma));
    }
    let line = epipolar_line(&fundamentals[i][j], &source.undistorted);
    let point = closest_point_on_line(&line, &reference.undistorted)?;
    Some((point, source.sigma))
}

/// Step 7: `[x, y, sigma_x, sigma_y, is_reference]` of a point that came from a view
/// with box `source_box`, in the reference view's box.
fn point_features(
    point: &(Vector2<f64>, [f64; 2]),
    is_reference: bool,
    reference_box: &NormalizationBox,
    source_box: &NormalizationBox,
) -> [f64; FEATURE_COUNT] {
    let (pixel, sigma) = point;
    let normalized = (pixel - reference_box.centre) / reference_box.scale;
    let mut features = [0.0; FEATURE_COUNT];
    features[FEATURE_X] = normalized.x;
    features[FEATURE_Y] = normalized.y;
    features[FEATURE_SIGMA_X] = sigma[0] / source_box.scale;
    features[FEATURE_SIGMA_Y] = sigma[1] / source_box.scale;
    features[FEATURE_IS_REFERENCE] = if is_reference { 1.0 } else { 0.0 };
    features
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::triangulate::tests::test_rig;
    use nalgebra::Vector3;

    #[test]
    fn projections_of_exact_keypoints_coincide_with_the_reference() {
        let cameras = test_rig(4);
        let joints = [
            Vector3::new(0.0, 0.0, 0.5),
            Vector3::new(0.2, 0.1, 0.0),
            Vector3::new(-0.1, 0.3, 0.2),
        ];
        let (keypoints, sigma) = exact_window(&cameras, &joints, [2.0, 3.0], 2);
        let clouds = build_point_clouds(&cameras, &keypoints, &sigma).unwrap();
        assert_eq!(clouds.points.shape(), &[4, 2, 3, 4, FEATURE_COUNT]);
        assert!(clouds.mask.iter().all(|&m| m == 1.0));
        for i in 0..4 {
            for n in 1..4 {
                for f in 0..2 {
                    let d = clouds.points[[i, 1, 2, n, f]] - clouds.points[[i, 1, 2, 0, f]];
                    assert!(d.abs() < 1e-5);
                }
                assert_eq!(clouds.points[[i, 1, 2, n, FEATURE_IS_REFERENCE]], 0.0);
            }
            assert_eq!(clouds.points[[i, 0, 0, 0, FEATURE_IS_REFERENCE]], 1.0);
            // The box spans the 3 joints: every normalized coordinate lies in [-1, 1].
            assert!(clouds
                .points
                .index_axis(ndarray::Axis(0), i)
                .iter()
                .all(|v| v.abs() <= 1.0 + 1e-6));
            let px = clouds.pixel_from_normalized(i, [0.0, 0.0]).unwrap();
            assert_eq!(px, clouds.centre[i]);
        }
    }

    /// `frames` identical frames of every camera's exact projection of `joints`,
    /// every keypoint with this sigma.
    #[allow(clippy::type_complexity)]
    fn exact_window(
        cameras: &[Camera],
        joints: &[Vector3<f64>],
        sigma: [f64; 2],
        frames: usize,
    ) -> (
        Vec<Vec<Vec<Option<[f64; 2]>>>>,
        Vec<Vec<Vec<Option<[f64; 2]>>>>,
    ) {
        let frame: Vec<Vec<Option<[f64; 2]>>> = cameras
            .iter()
            .map(|c| {
                joints
                    .iter()
                    .map(|p| Some(c.project(p).unwrap().into()))
                    .collect()
            })
            .collect();
        let sigma = vec![vec![Some(sigma); joints.len()]; cameras.len()];
        (vec![frame; frames], vec![sigma; frames])
    }

    #[test]
    fn a_capped_cloud_keeps_the_steepest_views_and_their_exact_points() {
        let cameras = test_rig(9);
        let joints = [Vector3::new(0.1, 0.0, 0.3), Vector3::new(-0.2, 0.1, 0.1)];
        let (keypoints, sigma) = exact_window(&cameras, &joints, [2.0, 2.0], 1);
        let all = build_point_clouds(&cameras, &keypoints, &sigma).unwrap();
        let capped = build_point_clouds_from(&cameras, &keypoints, &sigma, 3).unwrap();
        assert_eq!(capped.points.shape(), &[9, 1, 2, 4, FEATURE_COUNT]);
        assert_eq!(capped.centre, all.centre);
        for i in 0..cameras.len() {
            let sources = cloud_sources(&cameras, i, 3);
            assert_eq!(sources.len(), 3);
            assert!(!sources.contains(&i) && sources.windows(2).all(|w| w[0] < w[1]));
            // No left-out view makes a steeper angle with the reference than a kept one.
            let axis = |c: &Camera| c.rotation_camera_from_world().row(2).transpose();
            let sine = |j: usize| axis(&cameras[i]).cross(&axis(&cameras[j])).norm();
            let weakest_kept = sources
                .iter()
                .map(|&j| sine(j))
                .fold(f64::INFINITY, f64::min);
            for j in (0..cameras.len()).filter(|j| *j != i && !sources.contains(j)) {
                assert!(sine(j) <= weakest_kept + 1e-12, "view {i}: {j} left out");
            }
            // Each kept point is the uncapped cloud's point from the same view.
            let position = |j: usize| if j < i { j + 1 } else { j };
            for (n, &j) in std::iter::once(&i).chain(&sources).enumerate() {
                let from = if n == 0 { 0 } else { position(j) };
                for f in 0..FEATURE_COUNT {
                    assert_eq!(
                        capped.points[[i, 0, 1, n, f]],
                        all.points[[i, 0, 1, from, f]]
                    );
                }
            }
        }
        // A cap at or above the other views changes nothing.
        let same = build_point_clouds_from(&cameras, &keypoints, &sigma, 8).unwrap();
        assert_eq!(same, all);
    }

    #[test]
    fn a_missing_reference_masks_the_whole_cloud() {
        let cameras = test_rig(3);
        let p = Vector3::new(0.0, 0.0, 0.2);
        let mut frame: Vec<Vec<Option<[f64; 2]>>> = cameras
            .iter()
            .map(|c| vec![Some(c.project(&p).unwrap().into())])
            .collect();
        frame[1][0] = None;
        let sigma = vec![vec![Some([1.0, 1.0])]; 3];
        let clouds = build_point_clouds(&cameras, &[frame], &[sigma]).unwrap();
        assert!(clouds
            .mask
            .index_axis(ndarray::Axis(0), 1)
            .iter()
            .all(|&m| m == 0.0));
        assert!(clouds
            .points
            .index_axis(ndarray::Axis(0), 1)
            .iter()
            .all(|&v| v == 0.0));
        // In view 0's cloud, point 1 came from view 1 (missing): masked; point 2 valid.
        assert_eq!(clouds.mask[[0, 0, 0, 1]], 0.0);
        assert_eq!(clouds.mask[[0, 0, 0, 2]], 1.0);
        // A single valid keypoint per view: the box is the whole image.
        assert_eq!(clouds.scale[0], 500.0);
        assert_eq!(clouds.centre[0], [500.0, 500.0]);
    }

    #[test]
    fn shape_errors_are_reported() {
        let cameras = test_rig(2);
        let frame = vec![vec![None], vec![None, None]];
        let sigma = vec![vec![None], vec![None]];
        assert!(matches!(
            build_point_clouds(&cameras, &[frame], &[sigma]),
            Err(TriangulateError::Shape { .. })
        ));
        assert!(build_point_clouds(&cameras, &[], &[]).is_err());
    }
}
