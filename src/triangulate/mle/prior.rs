//! The temporal prior's strength from the clip itself (`acceleration_sd: "auto"`).
//!
//! Each joint's per-frame estimates `y(t)`, with their covariances `C(t)`, are
//! modelled as a trajectory `x` seen with Gaussian noise `N(0, s · C(t))`, and the
//! trajectory's accelerations `x(t−1) − 2 x(t) + x(t+1)` as `N(0, σ² I)`. The
//! evidence of the clip (the trajectory integrated out; exact for this Gaussian
//! model, with the prior improper only on straight-line motion) is maximized over
//! one noise scale `s` for the whole clip (how far the solver's covariances are
//! from the clip's real scatter) and one `σ` shared by its joints. (A `σ` per joint
//! was tried: on the 9-frame synthetic clips its estimates are too noisy, mle with
//! it 12.3 mm against 9.8 shared; on h36m-dev's 27 frames the two tie, 51.2 and
//! 51.4.) The refinement then minimizes its unscaled objective plus the prior, which
//! is the scaled model's objective times `s`: it runs with `σ / √s`.
//!
//! The evidence needs one banded Cholesky factorization of the `3 × frames` system
//! per evaluation (half-bandwidth 8: an acceleration couples three frames of three
//! axes), so estimating costs far less than the refinement it steers.

use nalgebra::{Matrix3, Vector3};

use super::MleEstimate;

/// Noise scales tried for the clip: `2^k` for these `k`.
const NOISE_SCALE_LOG2: std::ops::RangeInclusive<i32> = -2..=4;
/// The search for `σ` spans this many factors of 2 below the median over joints of
/// the RMS of their observed second differences ...
const SIGMA_SEARCH_BELOW_LOG2: f64 = 8.0;
/// ... and this many above.
const SIGMA_SEARCH_ABOVE_LOG2: f64 = 2.0;
/// Golden-section steps of that search (its bracket shrinks by 0.618 a step).
const SIGMA_SEARCH_STEPS: usize = 18;
/// Fewest per-frame estimates a joint needs to say anything about its motion.
const MIN_OBSERVED_FRAMES: usize = 4;
/// Half-bandwidth of the trajectory system: three frames of three axes.
const BAND: usize = 8;

/// What the clip says about its own motion.
#[derive(Debug, Clone, PartialEq)]
pub struct ClipPrior {
    /// How much larger the clip's real scatter is than the solver's covariances.
    pub noise_scale: f64,
    /// Per joint: the acceleration sd the refinement should use (rig units per
    /// frame², already divided by `√noise_scale`); `None` where the joint has too few
    /// frames to tell.
    pub acceleration_sd: Vec<Option<f64>>,
}

/// One joint's per-frame estimates over its span, centred.
struct Track {
    /// Per frame of the span: the point (centred) and its precision, if observed.
    frames: Vec<Option<(Vector3<f64>, Matrix3<f64>)>>,
    observed: usize,
    /// RMS of the second differences of consecutive observed frames (rig units).
    roughness: f64,
}

impl Track {
    fn from_column(column: &[Option<&MleEstimate>]) -> Option<Track> {
        let first = column.iter().position(|e| usable(*e).is_some())?;
        let last = column.iter().rposition(|e| usable(*e).is_some())?;
        let observations: Vec<Option<(Vector3<f64>, Matrix3<f64>)>> =
            column[first..=last].iter().map(|e| usable(*e)).collect();
        let observed = observations.iter().flatten().count();
        if observed < MIN_OBSERVED_FRAMES {
            return None;
        }
        let mean = observations
            .iter()
            .flatten()
            .map(|(p, _)| p)
            .sum::<Vector3<f64>>()
            / observed as f64;
        let frames: Vec<_> = observations
            .into_iter()
            .map(|o| o.map(|(p, precision)| (p - mean, precision)))
            .collect();
        let roughness = second_difference_rms(&frames)?;
        Some(Track {
            frames,
            observed,
            roughness,
        })
    }

    /// `−2 log evidence` (up to terms that depend on neither parameter) at noise
    /// scale `s` and acceleration sd `σ`; `+inf` where the system is singular.
    fn deviance(&self, noise_scale: f64, sigma: f64) -> f64 {
        let n = self.frames.len();
        let prior = sigma.powi(-2);
        let mut system = SymmetricBand::acceleration_prior(n, prior);
        let mut rhs = vec![0.0; 3 * n];
        for (t, frame) in self.frames.iter().enumerate() {
            let Some((y, precision)) = frame else {
                continue;
            };
            let weighted = precision / noise_scale;
            let b = weighted * y;
            for r in 0..3 {
                rhs[3 * t + r] = b[r];
                for c in 0..=r {
                    system.add(3 * t + r, 3 * t + c, weighted[(r, c)]);
                }
            }
        }
        let Some(log_det) = system.factor() else {
            return f64::INFINITY;
        };
        let x = system.solve(rhs);
        let point = |t: usize| Vector3::new(x[3 * t], x[3 * t + 1], x[3 * t + 2]);
        let mut quadratic = 0.0;
        for (t, frame) in self.frames.iter().enumerate() {
            if let Some((y, precision)) = frame {
                let r = y - point(t);
                quadratic += (r.transpose() * precision * r)[0] / noise_scale;
            }
        }
        for t in 1..n.saturating_sub(1) {
            quadratic += prior * (point(t - 1) - 2.0 * point(t) + point(t + 1)).norm_squared();
        }
        let accelerations = 3.0 * (n - 2) as f64;
        quadratic + 3.0 * self.observed as f64 * noise_scale.ln() + log_det
            - accelerations * prior.ln()
    }
}

/// A per-frame estimate the evidence can use: its point and precision.
fn usable(estimate: Option<&MleEstimate>) -> Option<(Vector3<f64>, Matrix3<f64>)> {
    let e = estimate?;
    let precision = e.covariance?.try_inverse()?;
    let finite = precision.iter().all(|v| v.is_finite());
    (finite && precision.cholesky().is_some()).then_some((e.estimate.point_in_world, precision))
}

/// RMS of `y(t−1) − 2 y(t) + y(t+1)` over runs of three observed frames; a floor
/// of the first frame's scale when the track is exactly straight.
fn second_difference_rms(frames: &[Option<(Vector3<f64>, Matrix3<f64>)>]) -> Option<f64> {
    let mut sum = 0.0;
    let mut count = 0usize;
    for window in frames.windows(3) {
        if let [Some((a, _)), Some((b, _)), Some((c, _))] = window {
            sum += (a - 2.0 * b + c).norm_squared() / 3.0;
            count += 1;
        }
    }
    let rms = if count > 0 {
        (sum / count as f64).sqrt()
    } else {
        0.0
    };
    if rms > 0.0 && rms.is_finite() {
        return Some(rms);
    }
    // A straight track: the noise level (from the covariance) sets the search scale.
    let (_, precision) = frames.iter().flatten().next()?;
    let variance = precision.try_inverse()?.trace() / 3.0;
    (variance > 0.0 && variance.is_finite()).then(|| variance.sqrt())
}

/// The minimum of `f` on `[lo, hi]` by golden-section search: `(argument, value)`.
fn golden_minimum(lo: f64, hi: f64, steps: usize, f: impl Fn(f64) -> f64) -> (f64, f64) {
    let ratio = (5f64.sqrt() - 1.0) / 2.0;
    let (mut a, mut b) = (lo, hi);
    let mut c = b - ratio * (b - a);
    let mut d = a + ratio * (b - a);
    let (mut fc, mut fd) = (f(c), f(d));
    for _ in 0..steps {
        if fc <= fd {
            b = d;
            d = c;
            fd = fc;
            c = b - ratio * (b - a);
            fc = f(c);
        } else {
            a = c;
            c = d;
            fc = fd;
            d = a + ratio * (b - a);
            fd = f(d);
        }
    }
    if fc <= fd {
        (c, fc)
    } else {
        (d, fd)
    }
}

/// The clip's noise scale and each joint's acceleration sd, from the per-frame
/// estimates (frames × joints, as `mle_clip` returns them); `None` when no joint
/// has enough frames.
pub fn clip_prior(estimates: &[Vec<Option<MleEstimate>>]) -> Option<ClipPrior> {
    use rayon::prelude::*;
    let joints = estimates.first().map_or(0, Vec::len);
    let tracks: Vec<Option<Track>> = (0..joints)
        .map(|joint| {
            let column: Vec<Option<&MleEstimate>> =
                estimates.iter().map(|f| f[joint].as_ref()).collect();
            Track::from_column(&column)
        })
        .collect();
    if tracks.iter().all(Option::is_none) {
        return None;
    }
    let scales: Vec<f64> = NOISE_SCALE_LOG2.map(|k| 2f64.powi(k)).collect();
    let bracket = sigma_bracket(&tracks);
    // Per noise scale: the best shared σ and the total deviance there.
    let fits: Vec<(f64, f64)> = scales
        .par_iter()
        .map(|&s| shared_sigma(&tracks, s, bracket))
        .collect();
    let (best, &(sigma, _)) = fits
        .iter()
        .enumerate()
        .filter(|(_, (_, total))| total.is_finite())
        .min_by(|a, b| a.1 .1.total_cmp(&b.1 .1))?;
    let noise_scale = scales[best];
    Some(ClipPrior {
        noise_scale,
        acceleration_sd: tracks
            .iter()
            .map(|track| track.as_ref().map(|_| sigma / noise_scale.sqrt()))
            .collect(),
    })
}

/// The range of `ln σ` searched: around the median over joints of their
/// second-difference RMS.
fn sigma_bracket(tracks: &[Option<Track>]) -> (f64, f64) {
    let mut roughness: Vec<f64> = tracks.iter().flatten().map(|t| t.roughness).collect();
    roughness.sort_by(f64::total_cmp);
    let centre = roughness[roughness.len() / 2].ln();
    let ln2 = std::f64::consts::LN_2;
    (
        centre - SIGMA_SEARCH_BELOW_LOG2 * ln2,
        centre + SIGMA_SEARCH_ABOVE_LOG2 * ln2,
    )
}

/// One σ for every joint at noise scale `s`: the least total deviance, and that
/// total.
fn shared_sigma(tracks: &[Option<Track>], noise_scale: f64, (lo, hi): (f64, f64)) -> (f64, f64) {
    let total = |u: f64| -> f64 {
        tracks
            .iter()
            .flatten()
            .map(|t| t.deviance(noise_scale, u.exp()))
            .sum()
    };
    let (u, deviance) = golden_minimum(lo, hi, SIGMA_SEARCH_STEPS, total);
    (u.exp(), deviance)
}

/// A symmetric matrix stored by its lower band: `rows[i][k]` is `A(i, i − k)`.
struct SymmetricBand {
    rows: Vec<[f64; BAND + 1]>,
}

impl SymmetricBand {
    /// `w · DᵀD` for the second differences of `frames` frames of three axes.
    fn acceleration_prior(frames: usize, w: f64) -> Self {
        let mut band = SymmetricBand {
            rows: vec![[0.0; BAND + 1]; 3 * frames],
        };
        for t in 1..frames.saturating_sub(1) {
            let taps = [(t - 1, 1.0), (t, -2.0), (t + 1, 1.0)];
            for &(i, ci) in &taps {
                for &(k, ck) in &taps {
                    if k <= i {
                        for axis in 0..3 {
                            band.add(3 * i + axis, 3 * k + axis, w * ci * ck);
                        }
                    }
                }
            }
        }
        band
    }

    /// Adds `v` at `(row, col)`, `col ≤ row` within the band.
    fn add(&mut self, row: usize, col: usize, v: f64) {
        self.rows[row][row - col] += v;
    }

    fn lower(&self, row: usize, col: usize) -> f64 {
        self.rows[row][row - col]
    }

    /// Cholesky factorization in place (`L` in the band); the log determinant, or
    /// `None` when the matrix is not positive definite.
    fn factor(&mut self) -> Option<f64> {
        let n = self.rows.len();
        let mut log_det = 0.0;
        for j in 0..n {
            let lo = j.saturating_sub(BAND);
            let mut d = self.lower(j, j);
            for k in lo..j {
                d -= self.lower(j, k).powi(2);
            }
            if !(d > 0.0 && d.is_finite()) {
                return None;
            }
            let d = d.sqrt();
            self.rows[j][0] = d;
            log_det += 2.0 * d.ln();
            for i in j + 1..(j + BAND + 1).min(n) {
                let mut v = self.lower(i, j);
                for k in i.saturating_sub(BAND)..j {
                    v -= self.lower(i, k) * self.lower(j, k);
                }
                self.rows[i][i - j] = v / d;
            }
        }
        Some(log_det)
    }

    /// Solves `L Lᵀ x = b` after [`Self::factor`] (triangular solves, by index).
    #[allow(clippy::needless_range_loop)]
    fn solve(&self, mut b: Vec<f64>) -> Vec<f64> {
        let n = self.rows.len();
        for i in 0..n {
            let mut v = b[i];
            for k in i.saturating_sub(BAND)..i {
                v -= self.lower(i, k) * b[k];
            }
            b[i] = v / self.lower(i, i);
        }
        for i in (0..n).rev() {
            let mut v = b[i];
            for k in i + 1..(i + BAND + 1).min(n) {
                v -= self.lower(k, i) * b[k];
            }
            b[i] = v / self.lower(i, i);
        }
        b
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::triangulate::tests::Normals;
    use crate::triangulate::JointEstimate;
    use nalgebra::DMatrix;

    fn estimate(point: Vector3<f64>, variance: f64) -> MleEstimate {
        MleEstimate {
            estimate: JointEstimate {
                point_in_world: point,
                reprojection_error_px: Vec::new(),
                views_used: vec![0, 1],
                mean_reprojection_error_px: 0.0,
            },
            covariance: Some(Matrix3::identity() * variance),
            views_discounted: Vec::new(),
            iterations: 1,
            converged: true,
            negative_log_likelihood: 0.0,
        }
    }

    /// `joints` tracks of `frames` frames whose accelerations have sd `accel_sd`,
    /// observed with noise of sd `noise_sd` while the covariances claim `claimed_sd`.
    fn clip(
        frames: usize,
        joints: usize,
        accel_sd: f64,
        noise_sd: f64,
        claimed_sd: f64,
        seed: u64,
    ) -> Vec<Vec<Option<MleEstimate>>> {
        let mut rng = Normals(seed);
        let mut out = vec![Vec::new(); frames];
        for _ in 0..joints {
            let mut x = rng.vector() * 100.0;
            let mut v = rng.vector();
            for frame in out.iter_mut() {
                let observed = x + rng.vector() * noise_sd;
                frame.push(Some(estimate(observed, claimed_sd * claimed_sd)));
                v += rng.vector() * accel_sd;
                x += v;
            }
        }
        out
    }

    #[test]
    fn the_band_factorization_matches_a_dense_one() {
        let frames = 6;
        let mut band = SymmetricBand::acceleration_prior(frames, 0.7);
        let mut dense = DMatrix::<f64>::zeros(3 * frames, 3 * frames);
        for i in 0..3 * frames {
            for k in i.saturating_sub(BAND)..=i {
                dense[(i, k)] = band.lower(i, k);
                dense[(k, i)] = band.lower(i, k);
            }
        }
        for i in 0..3 * frames {
            let diagonal = 1.0 + 0.1 * i as f64;
            band.add(i, i, diagonal);
            dense[(i, i)] += diagonal;
        }
        let b: Vec<f64> = (0..3 * frames).map(|i| (i as f64).sin()).collect();
        let log_det = band.factor().unwrap();
        let x = band.solve(b.clone());
        let cholesky = dense.clone().cholesky().unwrap();
        let dense_log_det: f64 = cholesky.l().diagonal().iter().map(|d| 2.0 * d.ln()).sum();
        let dense_x = cholesky.solve(&nalgebra::DVector::from_vec(b));
        assert!((log_det - dense_log_det).abs() < 1e-10);
        for (a, d) in x.iter().zip(dense_x.iter()) {
            assert!((a - d).abs() < 1e-10);
        }
    }

    #[test]
    fn the_noise_scale_and_the_acceleration_are_recovered() {
        // Real noise 4 units, covariances claim 2: a scale of 4 in variance.
        let estimates = clip(40, 12, 1.0, 4.0, 2.0, 7);
        let prior = clip_prior(&estimates).unwrap();
        assert_eq!(prior.noise_scale, 4.0, "{prior:?}");
        let sds: Vec<f64> = prior.acceleration_sd.iter().map(|s| s.unwrap()).collect();
        let median = {
            let mut s = sds.clone();
            s.sort_by(f64::total_cmp);
            s[s.len() / 2]
        };
        // The refinement's sd is σ / √s: 1 / 2.
        assert!((0.3..0.8).contains(&median), "{sds:?}");
    }

    #[test]
    fn a_smooth_track_gets_a_stronger_prior_than_a_jerky_one() {
        let smooth = clip_prior(&clip(30, 4, 0.1, 1.0, 1.0, 3)).unwrap();
        let jerky = clip_prior(&clip(30, 4, 5.0, 1.0, 1.0, 3)).unwrap();
        let max_smooth = smooth
            .acceleration_sd
            .iter()
            .flatten()
            .fold(0.0, |a: f64, b| a.max(*b));
        let min_jerky = jerky
            .acceleration_sd
            .iter()
            .flatten()
            .fold(f64::INFINITY, |a: f64, b| a.min(*b));
        assert!(max_smooth < min_jerky, "{smooth:?} vs {jerky:?}");
    }

    #[test]
    fn joints_with_too_few_frames_have_no_prior() {
        let mut estimates = clip(10, 2, 1.0, 1.0, 1.0, 5);
        for frame in estimates.iter_mut().skip(MIN_OBSERVED_FRAMES - 1) {
            frame[1] = None;
        }
        let prior = clip_prior(&estimates).unwrap();
        assert!(prior.acceleration_sd[0].is_some());
        assert!(prior.acceleration_sd[1].is_none());
        assert!(clip_prior(&clip(MIN_OBSERVED_FRAMES - 1, 2, 1.0, 1.0, 1.0, 5)).is_none());
    }
}
