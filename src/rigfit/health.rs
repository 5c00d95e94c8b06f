//! Per-camera health: each camera's keypoints against the 3D points triangulated
//! from the other cameras (leave-one-out), summarized as robust residual statistics
//! and as the camera-pose error that best explains them, with a verdict whose
//! thresholds are multiples of the keypoints' own sigma.
//!
//! A camera that is off biases the points the others are tested against, so the
//! worst camera judged `off` is left out of the triangulations and the rest are
//! judged again (while at least three cameras remain to test each other).

use nalgebra::{
    Matrix2, Matrix2x3, Matrix2x6, Matrix3, Matrix4, Matrix6, Vector2, Vector3, Vector4, Vector6,
};
use serde::Serialize;
use utoipa::ToSchema;

use super::{
    projection, robust_scale, robust_weight, solve_point, tracks_of, Track, MIN_OBSERVATIONS,
};
use crate::camera::Camera;
use crate::triangulate::mle::ViewKeypoints;

/// `off` when the camera-pose error moves its keypoints by at least this many
/// sigma (RMS over its observations). Real 2D detectors carry view-dependent
/// biases of a fraction of their sigma (on h36m-dev about 0.6–1.0 sigma for a
/// well-calibrated rig), which no camera pose should be blamed for.
pub const OFF_RATIO: f64 = 2.0;
/// `suspect` from this many sigma.
pub const SUSPECT_RATIO: f64 = 1.0;
/// χ² (6 degrees of freedom) a pose error must exceed to count at all: p = 10⁻⁶.
pub const CHI2_SIGNIFICANT: f64 = 35.89;
/// A track is left out of a camera's test when another camera's keypoint misses
/// the point triangulated without the tested camera by more than this (|z|² in
/// sigma: 5 sigma), so gross 2D errors of the others do not show as a pose error
/// of the tested camera. A camera that is off fails it everywhere: the others
/// are judged again once it is left out.
pub const GATE_CHI2: f64 = 25.0;
/// A track seen by more judged cameras than this gets its leave-one-out points
/// from the point of all of them (`Pooled`: an IRLS on the other cameras' terms
/// linearized there), so a camera's test costs no projection per track and the
/// health of a rig grows with its cameras, not their square. With this many or
/// fewer, one camera weighs too much in the pooled point for the linearization
/// to hold, and each leave-one-out point is solved anew.
pub const EXACT_LEAVE_ONE_OUT_MAX_VIEWS: usize = 4;
/// IRLS passes of a leave-one-out point on the pooled terms.
const LEFT_OUT_IRLS_PASSES: usize = 5;
/// Its passes end when an update moves the point by less than this squared
/// Mahalanobis length (in the point's own sd: 10⁻³ sd).
const LEFT_OUT_CONVERGED: f64 = 1e-6;
/// IRLS passes of the pose-error fit.
const FIT_ITERATIONS: usize = 10;
/// Ridge on the pose-error normal equations, relative to their diagonal.
const RIDGE: f64 = 1e-9;
/// Lowest robust noise scale used to normalize χ² (sigma stated 2× too large).
const MIN_NOISE_SCALE: f64 = 0.5;

/// The verdict on one camera's calibration.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    /// Its keypoints agree with the other cameras within their sigma.
    Ok,
    /// A systematic error of at least one sigma.
    Suspect,
    /// A systematic error of at least two sigma: recalibrate or refine.
    Off,
    /// Too few keypoints seen by two other cameras to judge.
    Unknown,
}

/// A 2D pattern of the residuals about the principal point.
#[derive(Clone, Copy, Debug, Default, Serialize, ToSchema)]
pub struct Pattern {
    /// Rotation of the image about the principal point, degrees.
    pub rotation_deg: f64,
    /// Scale about the principal point, percent.
    pub scale_percent: f64,
}

/// The camera-pose change that best explains the residuals.
#[derive(Clone, Copy, Debug, Default, Serialize, ToSchema)]
pub struct PoseError {
    /// Angle of the rotation, degrees.
    pub rotation_deg: f64,
    /// Distance the camera centre moves, rig units.
    pub translation: f64,
}

/// Residual statistics and verdict of one camera.
#[derive(Clone, Debug, Serialize, ToSchema)]
pub struct CameraHealth {
    pub camera: String,
    /// Keypoints of this camera also seen by two other cameras.
    pub observations: usize,
    pub verdict: Verdict,
    /// Robust (Student-t weighted) mean residual, observed − predicted, px.
    pub mean_offset_px: [f64; 2],
    /// Robust spread of the residuals about that mean, px.
    pub spread_px: f64,
    pub pattern: Pattern,
    pub pose_error: PoseError,
    /// RMS displacement of the keypoints by that pose error, px.
    pub systematic_px: f64,
    /// The keypoints' sigma, px: the median expected residual sd (the keypoint's
    /// sigma and the uncertainty of the point from the other cameras), times the
    /// noise scale when the residuals are wider than stated.
    pub sigma_px: f64,
    /// `systematic_px / sigma_px`, the verdict's measure.
    pub ratio: f64,
    /// χ² of the pose error (6 degrees of freedom) on the robust noise scale.
    pub chi2: f64,
    /// Robust scale of the sigma-normalized residuals (1 when sigma is honest).
    pub noise_scale: f64,
}

impl CameraHealth {
    pub fn is_flagged(&self) -> bool {
        matches!(self.verdict, Verdict::Off | Verdict::Suspect)
    }
}

/// The health of every camera of a take (`[frame][camera]` keypoints with sigma).
pub fn camera_health(cameras: &[Camera], frames: &[Vec<ViewKeypoints>]) -> Vec<CameraHealth> {
    health_of_tracks(cameras, &tracks_of(frames))
}

pub(crate) fn health_of_tracks(cameras: &[Camera], tracks: &[Track]) -> Vec<CameraHealth> {
    health_pooled_by(cameras, tracks, |track, excluded| {
        Pooled::of(cameras, track, excluded)
    })
}

/// The health loop with each track's pooled point (if any) from `pooled_of`.
fn health_pooled_by(
    cameras: &[Camera],
    tracks: &[Track],
    pooled_of: impl Fn(&Track, &[bool]) -> Option<Pooled>,
) -> Vec<CameraHealth> {
    let mut excluded = vec![false; cameras.len()];
    let mut health: Vec<Option<CameraHealth>> = vec![None; cameras.len()];
    loop {
        let pooled: Vec<Option<Pooled>> = tracks
            .iter()
            .map(|track| pooled_of(track, &excluded))
            .collect();
        for camera in 0..cameras.len() {
            if !excluded[camera] {
                health[camera] = Some(one_camera(cameras, tracks, &pooled, camera, &excluded));
            }
        }
        let active = excluded.iter().filter(|e| !**e).count();
        let worst = (0..cameras.len())
            .filter(|&c| !excluded[c])
            .filter_map(|c| health[c].as_ref().map(|h| (c, h)))
            .filter(|(_, h)| h.verdict == Verdict::Off)
            .max_by(|a, b| a.1.ratio.total_cmp(&b.1.ratio))
            .map(|(c, _)| c);
        match worst {
            Some(camera) if active >= 4 => excluded[camera] = true,
            _ => break,
        }
    }
    health
        .into_iter()
        .zip(cameras)
        .map(|(h, camera)| h.unwrap_or_else(|| unknown(camera.name(), 0)))
        .collect()
}

/// One residual of the tested camera.
struct Residual {
    /// Observed − predicted, px.
    residual: Vector2<f64>,
    /// Whitened by the residual's expected covariance.
    whitened: Vector2<f64>,
    /// `d predicted / d (rotation, translation)` of the camera, px.
    pose_jacobian: Matrix2x6<f64>,
    /// The same, whitened.
    whitened_jacobian: Matrix2x6<f64>,
    /// The observed keypoint relative to the principal point, px.
    from_centre: Vector2<f64>,
    /// Expected residual sd, px.
    sd_px: f64,
}

fn one_camera(
    cameras: &[Camera],
    tracks: &[Track],
    pooled: &[Option<Pooled>],
    tested: usize,
    excluded: &[bool],
) -> CameraHealth {
    let camera = &cameras[tested];
    let residuals: Vec<Residual> = tracks
        .iter()
        .zip(pooled)
        .filter_map(|(track, pooled)| {
            residual_of(cameras, track, pooled.as_ref(), tested, excluded)
        })
        .collect();
    if residuals.len() < MIN_OBSERVATIONS {
        return unknown(camera.name(), residuals.len());
    }
    let (delta, weights, information) = fit_pose_error(&residuals);
    let mut squared: Vec<f64> = residuals
        .iter()
        .map(|r| (r.whitened - r.whitened_jacobian * delta).norm_squared())
        .collect();
    let noise_scale = robust_scale(&mut squared);
    let systematic_px = (residuals
        .iter()
        .map(|r| (r.pose_jacobian * delta).norm_squared())
        .sum::<f64>()
        / residuals.len() as f64)
        .sqrt();
    let mut sds: Vec<f64> = residuals.iter().map(|r| r.sd_px).collect();
    sds.sort_by(f64::total_cmp);
    let sigma_px = sds[sds.len() / 2] * noise_scale.max(1.0);
    let ratio = systematic_px / sigma_px;
    let chi2 = delta.dot(&(information * delta)) / noise_scale.max(MIN_NOISE_SCALE).powi(2);
    let significant = chi2 >= CHI2_SIGNIFICANT;
    let verdict = if significant && ratio >= OFF_RATIO {
        Verdict::Off
    } else if significant && ratio >= SUSPECT_RATIO {
        Verdict::Suspect
    } else {
        Verdict::Ok
    };
    let (mean_offset, spread_px, pattern) = residual_pattern(&residuals, &weights);
    CameraHealth {
        camera: camera.name().to_string(),
        observations: residuals.len(),
        verdict,
        mean_offset_px: mean_offset.into(),
        spread_px,
        pattern,
        pose_error: PoseError {
            rotation_deg: Vector3::new(delta[0], delta[1], delta[2])
                .norm()
                .to_degrees(),
            translation: Vector3::new(delta[3], delta[4], delta[5]).norm(),
        },
        systematic_px,
        sigma_px,
        ratio,
        chi2,
        noise_scale,
    }
}

fn unknown(camera: &str, observations: usize) -> CameraHealth {
    CameraHealth {
        camera: camera.to_string(),
        observations,
        verdict: Verdict::Unknown,
        mean_offset_px: [0.0; 2],
        spread_px: 0.0,
        pattern: Pattern::default(),
        pose_error: PoseError::default(),
        systematic_px: 0.0,
        sigma_px: 0.0,
        ratio: 0.0,
        chi2: 0.0,
        noise_scale: 1.0,
    }
}

/// The tested camera's residual of one track against the point from the others.
fn residual_of(
    cameras: &[Camera],
    track: &Track,
    pooled: Option<&Pooled>,
    tested: usize,
    excluded: &[bool],
) -> Option<Residual> {
    let sighting = track.sightings.iter().find(|s| s.camera == tested)?;
    let (point, information) = match pooled.and_then(|p| p.without(tested)) {
        Some(left_out) => left_out
            .consistent
            .then_some((left_out.point, left_out.information))?,
        None => {
            let others = |c: usize| c != tested && !excluded[c];
            let (point, information) = solve_point(cameras, track, others, None, None)?;
            consistent_elsewhere(cameras, track, &point, others).then_some((point, information))?
        }
    };
    let point_covariance = information.try_inverse()?;
    let camera = &cameras[tested];
    let (predicted, d_world, d_camera) = projection(camera, &point)?;
    let covariance = Matrix2::from_diagonal(&sighting.sigma.component_mul(&sighting.sigma))
        + d_world * point_covariance * d_world.transpose();
    let whitening = covariance.cholesky()?.l().try_inverse()?;
    let point_in_camera = camera.point_in_camera(&point);
    let pose_jacobian = pose_jacobian(&d_camera, &point_in_camera);
    let residual = sighting.pixel - predicted;
    let intrinsics = camera.intrinsics();
    Some(Residual {
        residual,
        whitened: whitening * residual,
        pose_jacobian,
        whitened_jacobian: whitening * pose_jacobian,
        from_centre: sighting.pixel - Vector2::new(intrinsics.cx, intrinsics.cy),
        sd_px: (0.5 * covariance.trace()).sqrt(),
    })
}

/// One camera's whitened term of a track at its pooled point.
struct Term {
    camera: usize,
    /// `d z / d point_in_world` with `z` the sigma-whitened pixel.
    jacobian: Matrix2x3<f64>,
    /// Observed − predicted, in sigma.
    whitened: Vector2<f64>,
}

/// A track's robust point from every judged camera, with each camera's term there.
struct Pooled {
    point: Vector3<f64>,
    terms: Vec<Term>,
}

/// The point of a track without the tested camera.
struct LeftOut {
    point: Vector3<f64>,
    information: Matrix3<f64>,
    /// Every other camera's keypoint within `GATE_CHI2` of it.
    consistent: bool,
}

impl Pooled {
    /// `None` where the track has `EXACT_LEAVE_ONE_OUT_MAX_VIEWS` judged cameras
    /// or fewer, or its point or a projection fails: then every leave-one-out
    /// point is solved anew.
    fn of(cameras: &[Camera], track: &Track, excluded: &[bool]) -> Option<Self> {
        let judged = |c: usize| !excluded[c];
        let active = track.sightings.iter().filter(|s| judged(s.camera)).count();
        if active <= EXACT_LEAVE_ONE_OUT_MAX_VIEWS {
            return None;
        }
        let (point, _) = solve_point(cameras, track, judged, None, None)?;
        let terms = track
            .sightings
            .iter()
            .filter(|s| judged(s.camera))
            .map(|s| {
                let (pixel, d_world, _) = projection(&cameras[s.camera], &point)?;
                let whitening = Matrix2::from_diagonal(&s.sigma.map(|v| 1.0 / v));
                Some(Term {
                    camera: s.camera,
                    jacobian: whitening * d_world,
                    whitened: whitening * (s.pixel - pixel),
                })
            })
            .collect::<Option<Vec<_>>>()?;
        Some(Self { point, terms })
    }

    /// The Student-t IRLS point of the other cameras on their terms linearized
    /// at the pooled point (`None` where `tested` is not among the terms or the
    /// rest do not fix a point): no projection, so O(1) per camera and track.
    fn without(&self, tested: usize) -> Option<LeftOut> {
        if !self.terms.iter().any(|t| t.camera == tested) {
            return None;
        }
        let others = || self.terms.iter().filter(|t| t.camera != tested);
        let mut step = Vector3::zeros();
        let mut information = Matrix3::zeros();
        for _ in 0..LEFT_OUT_IRLS_PASSES {
            information = Matrix3::zeros();
            let mut gradient = Vector3::zeros();
            for term in others() {
                let z = term.whitened - term.jacobian * step;
                let weight = robust_weight(z.norm_squared());
                information += weight * term.jacobian.transpose() * term.jacobian;
                gradient += weight * term.jacobian.transpose() * z;
            }
            let update = information.cholesky()?.solve(&gradient);
            step += update;
            if update.dot(&(information * update)) <= LEFT_OUT_CONVERGED {
                break;
            }
        }
        let point = self.point + step;
        if !point.iter().all(|v| v.is_finite()) {
            return None;
        }
        let consistent =
            others().all(|t| (t.whitened - t.jacobian * step).norm_squared() <= GATE_CHI2);
        Some(LeftOut {
            point,
            information,
            consistent,
        })
    }
}

/// Whether every keypoint of the cameras `used` lies within `GATE_CHI2` of the
/// point they triangulate: a track with a gross 2D error in another camera (a
/// swap, an occlusion guess, a wrong person) says nothing about the tested one.
fn consistent_elsewhere(
    cameras: &[Camera],
    track: &Track,
    point: &Vector3<f64>,
    used: impl Fn(usize) -> bool,
) -> bool {
    track.sightings.iter().filter(|s| used(s.camera)).all(|s| {
        projection(&cameras[s.camera], point).is_some_and(|(pixel, _, _)| {
            (s.pixel - pixel).component_div(&s.sigma).norm_squared() <= GATE_CHI2
        })
    })
}

/// `d pixel / d (ω, τ)` of the perturbation `point_in_camera ↦ exp([ω]×) point_in_camera + τ`
/// at zero: `d pixel / d point_in_camera · [−[x]× | I]`.
pub(crate) fn pose_jacobian(
    d_camera: &nalgebra::Matrix2x3<f64>,
    point_in_camera: &Vector3<f64>,
) -> Matrix2x6<f64> {
    let mut jacobian = Matrix2x6::zeros();
    jacobian
        .fixed_view_mut::<2, 3>(0, 0)
        .copy_from(&(-(d_camera * point_in_camera.cross_matrix())));
    jacobian.fixed_view_mut::<2, 3>(0, 3).copy_from(d_camera);
    jacobian
}

/// Student-t IRLS fit of the whitened residuals by a pose error: the error, the
/// final weights and the information matrix `Σ w Aᵀ A`.
fn fit_pose_error(residuals: &[Residual]) -> (Vector6<f64>, Vec<f64>, Matrix6<f64>) {
    let mut delta = Vector6::zeros();
    let mut weights = vec![1.0; residuals.len()];
    let mut information = Matrix6::zeros();
    for _ in 0..FIT_ITERATIONS {
        information = Matrix6::zeros();
        let mut gradient = Vector6::zeros();
        for (r, w) in residuals.iter().zip(weights.iter_mut()) {
            *w = robust_weight((r.whitened - r.whitened_jacobian * delta).norm_squared());
            information += *w * r.whitened_jacobian.transpose() * r.whitened_jacobian;
            gradient += *w * r.whitened_jacobian.transpose() * r.whitened;
        }
        let ridged = information + Matrix6::from_diagonal(&(information.diagonal() * RIDGE));
        match ridged.cholesky() {
            Some(factor) => delta = factor.solve(&gradient),
            None => break,
        }
    }
    (delta, weights, information)
}

/// Weighted mean residual, robust spread about it, and the rotation / scale about
/// the principal point that best explain what remains.
fn residual_pattern(residuals: &[Residual], weights: &[f64]) -> (Vector2<f64>, f64, Pattern) {
    let total: f64 = weights.iter().sum::<f64>().max(f64::MIN_POSITIVE);
    let mean = residuals
        .iter()
        .zip(weights)
        .fold(Vector2::zeros(), |s, (r, w)| s + *w * r.residual)
        / total;
    let mut squared: Vec<f64> = residuals
        .iter()
        .map(|r| (r.residual - mean).norm_squared())
        .collect();
    let spread = robust_scale(&mut squared);
    // r ≈ o + θ·perp(u) + κ·u with u the keypoint from the principal point.
    let mut normal = Matrix4::zeros();
    let mut rhs = Vector4::zeros();
    for (r, w) in residuals.iter().zip(weights) {
        let u = r.from_centre;
        for (row, value) in [
            (Vector4::new(1.0, 0.0, -u.y, u.x), r.residual.x),
            (Vector4::new(0.0, 1.0, u.x, u.y), r.residual.y),
        ] {
            normal += *w * row * row.transpose();
            rhs += *w * row * value;
        }
    }
    let pattern = normal
        .cholesky()
        .map(|f| f.solve(&rhs))
        .map(|p| Pattern {
            rotation_deg: p[2].to_degrees(),
            scale_percent: 100.0 * p[3],
        })
        .unwrap_or_default();
    (mean, spread, pattern)
}

#[cfg(test)]
mod tests {
    use super::super::testing::*;
    use super::super::Sighting;
    use super::*;

    fn verdicts(health: &[CameraHealth]) -> Vec<Verdict> {
        health.iter().map(|h| h.verdict).collect()
    }

    #[test]
    fn an_untouched_rig_is_ok_everywhere() {
        let cameras = ring(4);
        let frames = observe(&cameras, &motion(60, 17), 3.0, 0.02, &mut Rng(7));
        let health = camera_health(&cameras, &frames);
        assert_eq!(verdicts(&health), vec![Verdict::Ok; 4], "{health:#?}");
        for h in &health {
            assert!(h.ratio < 0.2, "{h:?}");
            assert!((h.noise_scale - 1.0).abs() < 0.2, "{h:?}");
        }
    }

    #[test]
    fn a_track_another_camera_misses_by_over_5_sigma_is_left_out() {
        let cameras = ring(4);
        let point = Vector3::new(100.0, -200.0, 900.0);
        let sigma = Vector2::new(3.0, 3.0);
        let sightings = |miss_px: f64| Track {
            frame: 0,
            sightings: (0..4)
                .map(|camera| {
                    let pixel = cameras[camera].project(&point).expect("in front");
                    let shift = if camera == 2 { miss_px } else { 0.0 };
                    Sighting {
                        camera,
                        pixel: pixel + Vector2::new(shift, 0.0),
                        sigma,
                    }
                })
                .collect(),
        };
        let others = |c: usize| c != 0;
        // 4.9 sigma off in cam02: kept; 5.1 sigma: left out of cam00's test.
        assert!(consistent_elsewhere(
            &cameras,
            &sightings(14.7),
            &point,
            others
        ));
        assert!(!consistent_elsewhere(
            &cameras,
            &sightings(15.3),
            &point,
            others
        ));
        // The tested camera's own miss is its evidence, not a reason to drop the track.
        assert!(consistent_elsewhere(
            &cameras,
            &sightings(15.3),
            &point,
            |c| c != 2
        ));
    }

    #[test]
    fn a_bumped_camera_is_off_and_only_it() {
        let truth = ring(4);
        let frames = observe(&truth, &motion(60, 17), 3.0, 0.02, &mut Rng(11));
        let mut believed = truth.clone();
        believed[2] = bumped(
            &truth[2],
            Vector3::new(0.3, 1.0, 0.2),
            1.0,
            Vector3::new(30.0, 0.0, 0.0),
        );
        let health = camera_health(&believed, &frames);
        assert_eq!(
            verdicts(&health),
            vec![Verdict::Ok, Verdict::Ok, Verdict::Off, Verdict::Ok],
            "{health:#?}"
        );
        let off = &health[2];
        assert!((off.pose_error.rotation_deg - 1.0).abs() < 0.3, "{off:?}");
    }

    #[test]
    fn a_rotation_about_the_axis_shows_in_the_pattern() {
        let truth = ring(5);
        let frames = observe(&truth, &motion(40, 17), 1.0, 0.0, &mut Rng(3));
        let mut believed = truth.clone();
        // The believed camera is rolled by +2°: its predictions turn, so the
        // observed keypoints look turned by −2° about the principal point.
        believed[0] = bumped(&truth[0], Vector3::z(), 2.0, Vector3::zeros());
        let health = camera_health(&believed, &frames);
        assert_eq!(health[0].verdict, Verdict::Off);
        assert!(
            (health[0].pattern.rotation_deg.abs() - 2.0).abs() < 0.2,
            "{:?}",
            health[0]
        );
    }

    /// The health of every camera with each leave-one-out point solved anew.
    fn exact_health(cameras: &[Camera], tracks: &[Track]) -> Vec<CameraHealth> {
        health_pooled_by(cameras, tracks, |_, _| None)
    }

    #[test]
    fn the_linearized_irls_off_the_pooled_point_is_the_leave_one_out_point() {
        let truth = ring(8);
        let frames = observe(&truth, &motion(30, 17), 3.0, 0.0, &mut Rng(21));
        let mut believed = truth.clone();
        believed[5] = bumped(&truth[5], Vector3::x(), 1.5, Vector3::new(0.0, 40.0, 0.0));
        let tracks = tracks_of(&frames);
        let excluded = vec![false; 8];
        let mut in_sd = Vec::new();
        for track in &tracks {
            let pooled = Pooled::of(&believed, track, &excluded).expect("8 cameras: pooled");
            for tested in [0, 5] {
                let others = |c: usize| c != tested;
                let (start, _) =
                    solve_point(&believed, track, others, None, None).expect("solvable");
                // Run on to convergence (the solve stops after a few iterations).
                let (exact, information) =
                    solve_point(&believed, track, others, Some(start), None).expect("solvable");
                let left_out = pooled.without(tested).expect("7 cameras fix the point");
                // Apart by a small fraction of the point's own sd along its worst
                // axis: the exact IRLS renews the weights at its own point.
                let sd = information
                    .try_inverse()
                    .expect("invertible")
                    .symmetric_eigenvalues()
                    .max()
                    .sqrt();
                in_sd.push((left_out.point - exact).norm() / sd);
            }
        }
        assert_eq!(in_sd.len(), 2 * tracks.len());
        in_sd.sort_by(f64::total_cmp);
        let median = in_sd[in_sd.len() / 2];
        let p95 = in_sd[in_sd.len() * 95 / 100];
        // A few tracks (about 1 %) have two optima of the Student-t likelihood, and
        // the two starts may reach different ones.
        assert!(median < 0.05 && p95 < 0.5, "median {median}, p95 {p95} sd");
    }

    #[test]
    fn the_pooled_health_of_a_large_rig_is_the_exact_one() {
        let truth = ring(8);
        let frames = observe(&truth, &motion(40, 17), 3.0, 0.03, &mut Rng(9));
        let mut believed = truth.clone();
        believed[3] = bumped(
            &truth[3],
            Vector3::new(0.2, 1.0, 0.0),
            1.0,
            Vector3::new(30.0, 0.0, 0.0),
        );
        let tracks = tracks_of(&frames);
        let pooled = health_of_tracks(&believed, &tracks);
        let exact = exact_health(&believed, &tracks);
        let mut expected = vec![Verdict::Ok; 8];
        expected[3] = Verdict::Off;
        assert_eq!(verdicts(&pooled), expected, "{pooled:#?}");
        assert_eq!(verdicts(&exact), expected, "{exact:#?}");
        for (p, e) in pooled.iter().zip(&exact) {
            // A healthy camera's ratio is noise (about 0.1 here): alike within
            // 0.03 sigma; the bumped one's within 5 %.
            let close = (p.ratio - e.ratio).abs() <= 0.03 + 0.05 * e.ratio;
            assert!(
                close,
                "{} pooled {:.3} exact {:.3}",
                p.camera, p.ratio, e.ratio
            );
            let kept_apart = p.observations.abs_diff(e.observations);
            assert!(kept_apart * 100 <= e.observations, "{p:?} vs {e:?}");
        }
    }

    #[test]
    fn a_rig_of_four_solves_every_leave_one_out_point_anew() {
        let cameras = ring(4);
        let frames = observe(&cameras, &motion(3, 17), 3.0, 0.0, &mut Rng(2));
        let excluded = vec![false; 4];
        assert!(tracks_of(&frames)
            .iter()
            .all(|t| Pooled::of(&cameras, t, &excluded).is_none()));
    }

    #[test]
    fn too_few_keypoints_is_unknown() {
        let cameras = ring(3);
        let frames = observe(&cameras, &motion(2, 17), 2.0, 0.0, &mut Rng(5));
        let health = camera_health(&cameras, &frames);
        assert_eq!(verdicts(&health), vec![Verdict::Unknown; 3]);
        assert_eq!(health[0].observations, 34);
    }
}
