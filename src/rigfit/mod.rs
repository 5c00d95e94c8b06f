//! Rig health and refinement from the person in view: which camera's calibration
//! disagrees with the others (`health`), and a bundle adjustment of the extrinsics
//! (optionally the focal lengths) jointly with the 3D keypoints of many frames
//! (`refine`), with the gauge fixed by the original rig.
//!
//! Both read a take as `[frame][camera]` keypoints with per-axis sigma (the
//! `ViewKeypoints` of a clip) and score residuals with the image density the MLE
//! uses for 2D keypoints: a bivariate Student-t on sigma-normalized pixels, so gross
//! 2D errors (swaps, a wrong person) stop pulling. Thresholds come from the
//! keypoints' own sigma, never from a fixed pixel count.

// NaN-aware guards: `!(x < bound)` is true for NaN on purpose.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use nalgebra::{Matrix2, Matrix2x3, Matrix3, Vector2, Vector3};
use thiserror::Error;

use crate::camera::{Camera, CameraError};
use crate::triangulate::mle::ViewKeypoints;
use crate::triangulate::{triangulate_dlt, DltParams, Observation};

mod health;
mod refine;

pub use health::{camera_health, CameraHealth, Pattern, PoseError, Verdict, OFF_RATIO};
pub use refine::{refine_rig, CameraChange, FreeCameras, RefineOptions, Refinement};

/// Fewest frames with a keypoint seen by two cameras that health or refinement reads.
pub const MIN_FRAMES: usize = 10;
/// Fewest observations of a camera (keypoints also seen by two other cameras) that
/// its health or refinement needs.
pub const MIN_OBSERVATIONS: usize = 50;
/// The keypoints of a take span a line (not a volume) when the second-largest
/// spread of their 3D positions is below this fraction of the largest.
pub const LINE_SPREAD_FRACTION: f64 = 0.05;
/// Degrees of freedom of the Student-t density on sigma-normalized residuals.
pub const STUDENT_DOF: f64 = 1.0;
/// Gauss-Newton iterations of one 3D point (warm started, so few are needed).
const POINT_ITERATIONS: usize = 6;
/// Step below which a point's Gauss-Newton stops, relative to its distance to the cameras.
const POINT_STEP_TOLERANCE: f64 = 1e-9;
/// Median of the χ² distribution with 2 degrees of freedom (`2 ln 2`).
const CHI2_2_MEDIAN: f64 = std::f64::consts::LN_2 * 2.0;

#[derive(Debug, Error)]
pub enum RigFitError {
    #[error(
        "{frames} frame(s) have a keypoint seen by two cameras; at least {required} are needed"
    )]
    TooFewFrames { frames: usize, required: usize },
    #[error("camera {camera} has {observations} keypoint(s) also seen by two other cameras; at least {required} are needed")]
    TooFewObservations {
        camera: String,
        observations: usize,
        required: usize,
    },
    #[error("the motion is degenerate: {reason}")]
    Degenerate { reason: String },
    #[error("{field}: {message}")]
    Invalid { field: String, message: String },
    #[error("camera {camera}: {source}")]
    Camera {
        camera: String,
        #[source]
        source: CameraError,
    },
}

/// One camera's sighting of one 3D point.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Sighting {
    pub camera: usize,
    pub pixel: Vector2<f64>,
    pub sigma: Vector2<f64>,
}

/// One 3D point of the take (a joint in a frame) and every camera that saw it.
#[derive(Clone, Debug)]
pub(crate) struct Track {
    pub frame: usize,
    pub sightings: Vec<Sighting>,
}

/// The tracks of a take: every (frame, joint) seen by at least two cameras with a
/// finite pixel and a positive finite sigma.
pub(crate) fn tracks_of(frames: &[Vec<ViewKeypoints>]) -> Vec<Track> {
    let mut tracks = Vec::new();
    for (frame, views) in frames.iter().enumerate() {
        let joints = views.iter().map(|v| v.keypoints.len()).max().unwrap_or(0);
        for joint in 0..joints {
            let sightings: Vec<Sighting> = views
                .iter()
                .enumerate()
                .filter_map(|(camera, view)| sighting(camera, view, joint))
                .collect();
            if sightings.len() >= 2 {
                tracks.push(Track { frame, sightings });
            }
        }
    }
    tracks
}

fn sighting(camera: usize, view: &ViewKeypoints, joint: usize) -> Option<Sighting> {
    let pixel = (*view.keypoints.get(joint)?)?;
    let sigma = *view.sigma.get(joint)?;
    let valid =
        pixel.iter().all(|p| p.is_finite()) && sigma.iter().all(|s| s.is_finite() && *s > 0.0);
    valid.then(|| Sighting {
        camera,
        pixel: Vector2::from(pixel),
        sigma: Vector2::from(sigma),
    })
}

/// `camera` turned by `degrees` about `axis_in_camera` (about its own centre) and
/// its centre moved by `shift_in_world`: a bumped camera, for trials and tests.
pub fn moved_camera(
    camera: &Camera,
    axis_in_camera: Vector3<f64>,
    degrees: f64,
    shift_in_world: Vector3<f64>,
) -> Result<Camera, RigFitError> {
    let turn = nalgebra::Rotation3::from_axis_angle(
        &nalgebra::Unit::new_normalize(axis_in_camera),
        degrees.to_radians(),
    );
    let rotation = turn.into_inner() * camera.rotation_camera_from_world();
    let centre = camera.centre_in_world() + shift_in_world;
    let mut spec = camera.to_spec();
    spec.rotation = Some(std::array::from_fn(|i| {
        std::array::from_fn(|j| rotation[(i, j)])
    }));
    spec.translation = (-(rotation * centre)).into();
    Camera::from_spec(&spec).map_err(|source| RigFitError::Camera {
        camera: camera.name().to_string(),
        source,
    })
}

/// Frames with at least one track.
pub(crate) fn frames_with_tracks(tracks: &[Track]) -> usize {
    let mut frames: Vec<usize> = tracks.iter().map(|t| t.frame).collect();
    frames.dedup();
    frames.len()
}

/// `ρ(|z|²)` of the bivariate Student-t image density, up to a constant.
pub(crate) fn robust_cost(squared_norm: f64) -> f64 {
    0.5 * (STUDENT_DOF + 2.0) * (squared_norm / STUDENT_DOF).ln_1p()
}

/// The IRLS weight `2 ρ'(|z|²)` of the Student-t density.
pub(crate) fn robust_weight(squared_norm: f64) -> f64 {
    (STUDENT_DOF + 2.0) / (STUDENT_DOF + squared_norm)
}

/// Raw pixel of a world point with `d pixel / d point_in_world` and
/// `d pixel / d point_in_camera`.
pub(crate) fn projection(
    camera: &Camera,
    point_in_world: &Vector3<f64>,
) -> Option<(Vector2<f64>, Matrix2x3<f64>, Matrix2x3<f64>)> {
    let (pixel, d_world) = camera.project_with_jacobian(point_in_world).ok()?;
    let d_camera = d_world * camera.rotation_camera_from_world().transpose();
    Some((pixel, d_world, d_camera))
}

/// The robust 3D point of one track from the cameras `use_camera` admits: a DLT start
/// (or `start`), then Student-t IRLS Gauss-Newton; with its information matrix
/// (`Σ w Jᵀ Σ⁻¹ J`). `weights`, when given, are fixed per sighting instead.
pub(crate) fn solve_point(
    cameras: &[Camera],
    track: &Track,
    use_camera: impl Fn(usize) -> bool,
    start: Option<Vector3<f64>>,
    weights: Option<&[f64]>,
) -> Option<(Vector3<f64>, Matrix3<f64>)> {
    let used: Vec<(usize, &Sighting)> = track
        .sightings
        .iter()
        .enumerate()
        .filter(|(_, s)| use_camera(s.camera))
        .collect();
    if used.len() < 2 {
        return None;
    }
    let mut point = match start {
        Some(point) => point,
        None => dlt_start(cameras, &used)?,
    };
    let scale = used
        .iter()
        .map(|(_, s)| (cameras[s.camera].centre_in_world() - point).norm())
        .fold(0.0, f64::max)
        .max(f64::MIN_POSITIVE);
    let mut information = Matrix3::zeros();
    for _ in 0..POINT_ITERATIONS {
        let mut gradient = Vector3::zeros();
        information = Matrix3::zeros();
        for (index, s) in &used {
            let Some((pixel, d_world, _)) = projection(&cameras[s.camera], &point) else {
                continue;
            };
            let whitening = Matrix2::from_diagonal(&s.sigma.map(|v| 1.0 / v));
            let z = whitening * (s.pixel - pixel);
            let a = whitening * d_world;
            let w = weights.map_or_else(|| robust_weight(z.norm_squared()), |w| w[*index]);
            information += w * a.transpose() * a;
            gradient += w * a.transpose() * z;
        }
        let step = information.cholesky()?.solve(&gradient);
        point += step;
        if !point.iter().all(|v| v.is_finite()) {
            return None;
        }
        if step.norm() <= POINT_STEP_TOLERANCE * scale {
            break;
        }
    }
    Some((point, information))
}

fn dlt_start(cameras: &[Camera], used: &[(usize, &Sighting)]) -> Option<Vector3<f64>> {
    let observations: Vec<Observation> = used
        .iter()
        .filter_map(|(_, s)| {
            let weight = 2.0 / (s.sigma.x + s.sigma.y);
            Observation::from_raw_pixel(&cameras[s.camera], s.camera, s.pixel, weight).ok()
        })
        .collect();
    triangulate_dlt(cameras, &observations, &DltParams::default()).ok()
}

/// Whether the points span a line rather than a volume: the second-largest
/// standard deviation of their positions under `LINE_SPREAD_FRACTION` of the largest.
pub(crate) fn spans_a_line(points: &[Vector3<f64>]) -> bool {
    if points.len() < 3 {
        return true;
    }
    let count = points.len() as f64;
    let mean = points.iter().fold(Vector3::zeros(), |s, p| s + p) / count;
    let scatter = points.iter().fold(Matrix3::zeros(), |s, p| {
        let d = p - mean;
        s + d * d.transpose()
    }) / count;
    let mut spreads: Vec<f64> = scatter
        .symmetric_eigenvalues()
        .iter()
        .map(|v| v.max(0.0).sqrt())
        .collect();
    spreads.sort_by(|a, b| b.total_cmp(a));
    !(spreads[1] >= LINE_SPREAD_FRACTION * spreads[0])
}

/// Robust scale of whitened 2D residuals: `sqrt(median |z|² / median χ²₂)`.
pub(crate) fn robust_scale(squared_norms: &mut [f64]) -> f64 {
    if squared_norms.is_empty() {
        return 1.0;
    }
    squared_norms.sort_by(f64::total_cmp);
    (squared_norms[squared_norms.len() / 2] / CHI2_2_MEDIAN).sqrt()
}

#[cfg(test)]
pub(crate) mod testing {
    //! A synthetic rig and take with exact projections, for the tests of this module.

    use super::*;
    use crate::camera::{CameraSpec, DistortionModel, DistortionSpec};

    /// Cameras on a circle of radius 4000 mm at height 1500 looking at (0, 0, 1000).
    pub fn ring(count: usize) -> Vec<Camera> {
        (0..count)
            .map(|i| {
                let angle = std::f64::consts::TAU * i as f64 / count as f64;
                let centre = Vector3::new(4000.0 * angle.cos(), 4000.0 * angle.sin(), 1500.0);
                look_at(
                    &format!("cam{i:02}"),
                    centre,
                    Vector3::new(0.0, 0.0, 1000.0),
                )
            })
            .collect()
    }

    pub fn look_at(name: &str, centre: Vector3<f64>, target: Vector3<f64>) -> Camera {
        let forward = (target - centre).normalize();
        let right = forward.cross(&Vector3::z()).normalize();
        let down = forward.cross(&right);
        let rotation =
            Matrix3::from_rows(&[right.transpose(), down.transpose(), forward.transpose()]);
        let translation = -(rotation * centre);
        let spec = CameraSpec {
            name: name.into(),
            width: 1920,
            height: 1080,
            intrinsics: [[1200.0, 0.0, 959.5], [0.0, 1200.0, 539.5], [0.0, 0.0, 1.0]],
            distortion: DistortionSpec {
                model: DistortionModel::Opencv,
                coefficients: vec![0.02, -0.01, 0.0, 0.0, 0.0],
            },
            rotation: Some(std::array::from_fn(|i| {
                std::array::from_fn(|j| rotation[(i, j)])
            })),
            rvec: None,
            translation: translation.into(),
            units: Some("mm".into()),
        };
        Camera::from_spec(&spec).expect("valid camera")
    }

    /// `frames` frames of `joints` points moving through the volume (a body-sized
    /// cloud walking a circle), deterministic.
    pub fn motion(frames: usize, joints: usize) -> Vec<Vec<Vector3<f64>>> {
        (0..frames)
            .map(|f| {
                let phase = f as f64 * 0.05;
                let root = Vector3::new(800.0 * phase.cos(), 800.0 * phase.sin(), 0.0);
                (0..joints)
                    .map(|j| {
                        let k = j as f64;
                        root + Vector3::new(
                            250.0 * (1.3 * k + phase).sin(),
                            200.0 * (0.7 * k - phase).cos(),
                            100.0 * k + 60.0 * (phase + k).sin(),
                        )
                    })
                    .collect()
            })
            .collect()
    }

    /// Splitmix-style uniform numbers in [0, 1).
    pub struct Rng(pub u64);

    impl Rng {
        pub fn uniform(&mut self) -> f64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        }

        pub fn normal(&mut self) -> f64 {
            let (u, v) = (self.uniform().max(1e-300), self.uniform());
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        }
    }

    /// The keypoints the `cameras` see of `points`, with Gaussian noise of
    /// `noise_px` and that sigma stated; `gross` of the sightings replaced by a
    /// uniform pixel in the image.
    pub fn observe(
        cameras: &[Camera],
        points: &[Vec<Vector3<f64>>],
        noise_px: f64,
        gross: f64,
        rng: &mut Rng,
    ) -> Vec<Vec<ViewKeypoints>> {
        points
            .iter()
            .map(|frame| {
                cameras
                    .iter()
                    .map(|camera| {
                        let keypoints = frame
                            .iter()
                            .map(|p| {
                                let pixel = camera.project(p).ok()?;
                                if rng.uniform() < gross {
                                    return Some([
                                        rng.uniform() * f64::from(camera.width()),
                                        rng.uniform() * f64::from(camera.height()),
                                    ]);
                                }
                                Some([
                                    pixel.x + noise_px * rng.normal(),
                                    pixel.y + noise_px * rng.normal(),
                                ])
                            })
                            .collect();
                        ViewKeypoints {
                            keypoints,
                            sigma: vec![[noise_px.max(0.5); 2]; frame.len()],
                        }
                    })
                    .collect()
            })
            .collect()
    }

    pub fn bumped(
        camera: &Camera,
        axis: Vector3<f64>,
        degrees: f64,
        shift: Vector3<f64>,
    ) -> Camera {
        moved_camera(camera, axis, degrees, shift).expect("valid camera")
    }
}

#[cfg(test)]
mod tests {
    use super::testing::*;
    use super::*;

    #[test]
    fn points_are_recovered_exactly_from_exact_sightings() {
        let cameras = ring(4);
        let points = motion(3, 5);
        let frames = observe(&cameras, &points, 0.0, 0.0, &mut Rng(1));
        let tracks = tracks_of(&frames);
        assert_eq!(tracks.len(), 15);
        for (track, truth) in tracks.iter().zip(points.iter().flatten()) {
            let (point, _) = solve_point(&cameras, track, |_| true, None, None).expect("solved");
            assert!((point - truth).norm() < 1e-6, "{point} vs {truth}");
        }
    }

    #[test]
    fn a_line_of_points_is_told_from_a_volume() {
        let line: Vec<_> = (0..20)
            .map(|i| Vector3::new(i as f64, 2.0 * i as f64, 0.0))
            .collect();
        assert!(spans_a_line(&line));
        let volume: Vec<_> = motion(4, 6).into_iter().flatten().collect();
        assert!(!spans_a_line(&volume));
    }
}
