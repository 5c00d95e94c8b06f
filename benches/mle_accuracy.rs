//! Accuracy benchmark of the MLE against the weighted DLT (prints a table; run with
//! `cargo bench --bench mle_accuracy`). 4 views around the subject; each view of each
//! joint is a gross outlier (50–150 px off) with probability 0.2, otherwise it has
//! Gaussian noise of 2–5 px. Two sigma regimes:
//! - `honest`: every keypoint reports its true error scale (the outlier's sigma is
//!   its offset);
//! - `blind`: outliers report an inlier-like sigma (2–5 px), as a confidently wrong
//!   2D estimator does.
//!
//! DLT is weighted by 1 / sigma; MLE uses the same sigma with a Laplace (default) or
//! a Gaussian density.

#[path = "support/rig.rs"]
mod rig;

use std::time::Instant;

use nalgebra::{Vector2, Vector3};
use upose3d::camera::Camera;
use upose3d::density::{KeypointDensity, ResidualModel, RLE_LAPLACE_SCALE};
use upose3d::triangulate::mle::{solve_joint, Branch, MleObservation, MleParams, Solver3d};
use upose3d::triangulate::{triangulate_dlt, DltParams, Observation};

const VIEWS: usize = 4;
const TRIALS: usize = 4000;
const OUTLIER_PROBABILITY: f64 = 0.2;
const OUTLIER_PX: (f64, f64) = (50.0, 150.0);
const NOISE_PX: (f64, f64) = (2.0, 5.0);
const STUDENT_DOF: f64 = upose3d::density::DEFAULT_STUDENT_DOF;

#[derive(Clone, Copy, PartialEq)]
enum Regime {
    Honest,
    Blind,
}

struct Sample {
    truth: Vector3<f64>,
    pixels: Vec<Vector2<f64>>,
    sigma: Vec<f64>,
}

fn outlier_flags(random: &mut rig::SplitMix) -> [bool; VIEWS] {
    loop {
        let flags: [bool; VIEWS] = std::array::from_fn(|_| random.uniform() < OUTLIER_PROBABILITY);
        if flags.iter().filter(|f| !**f).count() >= 2 {
            return flags;
        }
    }
}

fn sample(cameras: &[Camera], random: &mut rig::SplitMix, regime: Regime) -> Sample {
    let truth = Vector3::new(
        random.range(-400.0, 400.0),
        random.range(-900.0, 900.0),
        random.range(-400.0, 400.0),
    );
    let flags = outlier_flags(random);
    let mut pixels = Vec::with_capacity(VIEWS);
    let mut sigma = Vec::with_capacity(VIEWS);
    for (camera, outlier) in cameras.iter().zip(flags) {
        let reported = random.range(NOISE_PX.0, NOISE_PX.1);
        let clean = camera.project(&truth).expect("visible");
        if outlier {
            let angle = random.range(0.0, std::f64::consts::TAU);
            let offset = random.range(OUTLIER_PX.0, OUTLIER_PX.1);
            pixels.push(clean + Vector2::new(angle.cos(), angle.sin()) * offset);
            sigma.push(if regime == Regime::Honest {
                offset / std::f64::consts::SQRT_2
            } else {
                reported
            });
        } else {
            pixels.push(clean + random.normal2(reported));
            sigma.push(reported);
        }
    }
    Sample {
        truth,
        pixels,
        sigma,
    }
}

/// Weighted (`1 / sigma`) or plain (unit weights) DLT.
fn dlt(cameras: &[Camera], s: &Sample, weighted: bool) -> Option<Vector3<f64>> {
    let observations: Vec<Observation> = s
        .pixels
        .iter()
        .zip(&s.sigma)
        .enumerate()
        .filter_map(|(v, (p, sigma))| {
            Observation::from_raw_pixel(
                &cameras[v],
                v,
                *p,
                if weighted { 1.0 / sigma } else { 1.0 },
            )
            .ok()
        })
        .collect();
    triangulate_dlt(cameras, &observations, &DltParams::default()).ok()
}

fn mle(
    cameras: &[Camera],
    s: &Sample,
    init: Vector3<f64>,
    model: &ResidualModel,
) -> Option<Vector3<f64>> {
    mle_with(cameras, s, init, model, Solver3d::default()).map(|(point, _)| point)
}

fn mle_with(
    cameras: &[Camera],
    s: &Sample,
    init: Vector3<f64>,
    model: &ResidualModel,
    solver: Solver3d,
) -> Option<(Vector3<f64>, u64)> {
    let terms: Vec<MleObservation> = s
        .pixels
        .iter()
        .zip(&s.sigma)
        .enumerate()
        .filter_map(|(view, (p, sigma))| {
            let density = KeypointDensity::new(*p, Vector2::new(*sigma, *sigma), model.clone())?;
            Some(MleObservation {
                view,
                branch: Branch::Image,
                density,
            })
        })
        .collect();
    let params = MleParams {
        solver,
        ..MleParams::for_units("mm")
    };
    solve_joint(cameras, &terms, init, &params)
        .ok()
        .map(|e| (e.estimate.point_in_world, e.iterations))
}

fn main() {
    // `cargo test --all-targets` runs bench binaries without `--bench`: stay quick there.
    if !std::env::args().any(|a| a == "--bench") {
        println!("mle_accuracy: run with `cargo bench --bench mle_accuracy`");
        return;
    }
    let cameras = rig::ring(VIEWS);
    let laplace = ResidualModel::Laplace {
        scale: RLE_LAPLACE_SCALE,
    };
    println!("MLE vs weighted DLT: {VIEWS} views, {TRIALS} joints per regime, outlier probability {OUTLIER_PROBABILITY} per view ({}-{} px), noise {}-{} px", OUTLIER_PX.0, OUTLIER_PX.1, NOISE_PX.0, NOISE_PX.1);
    let student = ResidualModel::StudentT { dof: STUDENT_DOF };
    println!(
        "{:<8} {:>12} {:>14} {:>14} {:>14} {:>14} {:>14} {:>14}",
        "regime",
        "DLT-1/σ mm",
        "DLT-plain mm",
        "MLE-gauss mm",
        "MLE-laplace mm",
        "MLE-student mm",
        "student/DLT",
        "student µs"
    );
    for (regime, name) in [(Regime::Honest, "honest"), (Regime::Blind, "blind")] {
        let mut random = rig::SplitMix(2024);
        let mut sums = [0.0f64; 5];
        let (mut count, mut student_seconds) = (0usize, 0.0);
        let (mut iteration_sums, mut solver_errors) = ([0.0f64; 2], [0.0f64; 2]);
        for _ in 0..TRIALS {
            let s = sample(&cameras, &mut random, regime);
            let (Some(init), Some(plain)) = (dlt(&cameras, &s, true), dlt(&cameras, &s, false))
            else {
                continue;
            };
            let started = Instant::now();
            let Some(heavy) = mle(&cameras, &s, init, &student) else {
                continue;
            };
            student_seconds += started.elapsed().as_secs_f64();
            for (slot, solver) in [Solver3d::Lbfgs, Solver3d::Newton].into_iter().enumerate() {
                if let Some((point, iterations)) = mle_with(&cameras, &s, init, &student, solver) {
                    iteration_sums[slot] += iterations as f64;
                    solver_errors[slot] += (point - s.truth).norm();
                }
            }
            let (Some(gauss), Some(robust)) = (
                mle(&cameras, &s, init, &ResidualModel::Gaussian),
                mle(&cameras, &s, init, &laplace),
            ) else {
                continue;
            };
            for (sum, estimate) in sums.iter_mut().zip([init, plain, gauss, robust, heavy]) {
                *sum += (estimate - s.truth).norm();
            }
            count += 1;
        }
        let n = count as f64;
        println!(
            "{name:<8} {:>12.2} {:>14.2} {:>14.2} {:>14.2} {:>14.2} {:>14.3} {:>14.1}",
            sums[0] / n,
            sums[1] / n,
            sums[2] / n,
            sums[3] / n,
            sums[4] / n,
            sums[4] / sums[0],
            student_seconds / n * 1e6
        );
        println!(
            "         student: L-BFGS {:.1} iterations ({:.2} mm), Newton {:.1} iterations ({:.2} mm)",
            iteration_sums[0] / n,
            solver_errors[0] / n,
            iteration_sums[1] / n,
            solver_errors[1] / n
        );
    }
}
