//! Rig health and refinement trials (prints a table; run with
//! `cargo bench --bench rig_trials`). Reads the toolkit's rig trial sets
//! (`training/scripts/make_rig_trials.py`, `training/.cache/bench/rig_trials_v1_views{4,8}.json`:
//! per trial one random rig watching 300 consecutive frames of a held-out motion,
//! 2–5 px noise with that sigma stated, plus the toolkit's swaps, outliers and
//! occlusions). Per trial:
//!
//! - untouched: the true rig's health (any camera flagged is a false alarm), the
//!   default refinement (moves only flagged cameras) and, on the first
//!   `UPOSE3D_RIG_TRIALS_FULL_LIMIT` trials (default 20), a refinement of every camera;
//! - bumped: one camera (trial mod views) turned 1–3° about a random axis and moved
//!   30–100 mm in a random direction; its verdict, the other cameras' verdicts, and
//!   after the default refinement its rotation and position error against the truth,
//!   with the wall time of that refinement (one thread).
//!
//! `UPOSE3D_RIG_TRIALS_DIR` (default `training/.cache/bench`) and
//! `UPOSE3D_RIG_TRIALS_LIMIT` (trials per set) change what is read.

use std::path::PathBuf;
use std::time::Instant;

use nalgebra::{Rotation3, Vector3};
use upose3d::camera::Camera;
use upose3d::eval::BenchSet;
use upose3d::pipeline::validate;
use upose3d::rigfit::{
    camera_health, moved_camera, refine_rig, FreeCameras, RefineOptions, Verdict, OFF_RATIO,
};
use upose3d::schema::{TriangulateOptions, TriangulateRequest};

const VIEW_COUNTS: [usize; 2] = [4, 8];
const BUMP_DEGREES: (f64, f64) = (1.0, 3.0);
const BUMP_MM: (f64, f64) = (30.0, 100.0);
const SEED: u64 = 18;
/// The acceptance bounds on the refined camera: rotation (degrees), position (mm).
const BOUND_DEG: f64 = 0.1;
const BOUND_MM: f64 = 5.0;
/// Trials per set that also refine every camera of the untouched rig.
const DEFAULT_FULL_LIMIT: usize = 20;

/// SplitMix64 uniform numbers.
struct Random(u64);

impl Random {
    fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }

    fn range(&mut self, (low, high): (f64, f64)) -> f64 {
        low + (high - low) * self.uniform()
    }

    fn direction(&mut self) -> Vector3<f64> {
        loop {
            let v =
                Vector3::new(self.uniform(), self.uniform(), self.uniform()).map(|c| 2.0 * c - 1.0);
            let norm = v.norm();
            if norm > 0.1 && norm <= 1.0 {
                return v / norm;
            }
        }
    }
}

fn angle_deg(a: &Camera, b: &Camera) -> f64 {
    let relative = a.rotation_camera_from_world() * b.rotation_camera_from_world().transpose();
    Rotation3::from_matrix_unchecked(relative)
        .angle()
        .to_degrees()
}

/// `(p50, p95, max)` of the values.
fn spread(values: &mut [f64]) -> (f64, f64, f64) {
    if values.is_empty() {
        return (f64::NAN, f64::NAN, f64::NAN);
    }
    values.sort_by(f64::total_cmp);
    let at = |q: f64| values[((values.len() - 1) as f64 * q).round() as usize];
    (at(0.5), at(0.95), values[values.len() - 1])
}

#[derive(Default)]
struct Tally {
    trials: usize,
    untouched_flagged: usize,
    untouched_default_moved: usize,
    full_rotation: Vec<f64>,
    full_position: Vec<f64>,
    bumped_off: usize,
    bumped_flagged: usize,
    others_flagged: usize,
    refused: Vec<String>,
    rotation_error: Vec<f64>,
    position_error: Vec<f64>,
    refine_seconds: Vec<f64>,
    bumped_ratio: Vec<f64>,
    reprojection_before: Vec<f64>,
    reprojection_after: Vec<f64>,
    /// Per trial: how far the bump moves the bumped camera's true keypoints in
    /// its image (RMS, in the trial's keypoint sigma), and whether it was `off`.
    visible_bump: Vec<(f64, bool)>,
    /// The refinement's stated sd of the bumped camera (NaN when not stated).
    rotation_sd: Vec<f64>,
    position_sd: Vec<f64>,
}

fn main() {
    // `cargo test --all-targets` runs bench binaries without `--bench`: stay quick there.
    if !std::env::args().any(|a| a == "--bench") {
        println!("rig_trials: run with `cargo bench --bench rig_trials`");
        return;
    }
    let dir = std::env::var("UPOSE3D_RIG_TRIALS_DIR")
        .map_or_else(|_| PathBuf::from("training/.cache/bench"), PathBuf::from);
    let limit = std::env::var("UPOSE3D_RIG_TRIALS_LIMIT")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(usize::MAX);
    let full_limit = std::env::var("UPOSE3D_RIG_TRIALS_FULL_LIMIT")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(DEFAULT_FULL_LIMIT);
    for views in VIEW_COUNTS {
        let path = dir.join(format!("rig_trials_v1_views{views}.json"));
        if !path.exists() {
            println!(
                "{}: missing; make it with .venv/bin/python training/scripts/make_rig_trials.py",
                path.display()
            );
            continue;
        }
        let set = match BenchSet::read(&path) {
            Ok(set) => set,
            Err(e) => {
                println!("{}: {e}", path.display());
                continue;
            }
        };
        let mut tally = run_set(&set, views, limit, full_limit);
        report(&path, views, &mut tally);
    }
}

fn run_set(set: &BenchSet, views: usize, limit: usize, full_limit: usize) -> Tally {
    let mut tally = Tally::default();
    let mut random = Random(SEED + views as u64);
    for (trial, sample) in set.samples.iter().take(limit).enumerate() {
        let request = TriangulateRequest {
            cameras: Some(sample.cameras.clone()),
            rig: None,
            joints: set.joints.clone(),
            frames: sample.frames.clone(),
            options: TriangulateOptions::default(),
        };
        let clip = match validate(sample.cameras.clone(), &request) {
            Ok(clip) => clip,
            Err(e) => {
                tally.refused.push(format!("trial {trial}: {e}"));
                continue;
            }
        };
        tally.trials += 1;
        let truth = clip.cameras.clone();
        let health = camera_health(&truth, &clip.frames);
        tally.untouched_flagged += health.iter().filter(|h| h.is_flagged()).count();
        match refine_rig(&truth, &clip.frames, &RefineOptions::default()) {
            Ok(r) if r.applied => tally.untouched_default_moved += 1,
            Ok(_) => {}
            Err(e) => tally.refused.push(format!("trial {trial} untouched: {e}")),
        }
        let all = RefineOptions {
            free: FreeCameras::All,
            focal: false,
        };
        if trial >= full_limit {
            // the every-camera refinement is the slow one: a sample of trials is enough
        } else if let Ok(full) = refine_rig(&truth, &clip.frames, &all) {
            for change in &full.changes {
                tally.full_rotation.push(change.rotation_deg);
                tally.full_position.push(change.position);
            }
        }

        let bumped = trial % views;
        let axis = random.direction();
        let degrees = random.range(BUMP_DEGREES);
        let shift = random.direction() * random.range(BUMP_MM);
        let mut believed = truth.clone();
        believed[bumped] =
            moved_camera(&truth[bumped], axis, degrees, shift).expect("a moved camera");
        let started = Instant::now();
        let refined = refine_rig(&believed, &clip.frames, &RefineOptions::default());
        tally.refine_seconds.push(started.elapsed().as_secs_f64());
        if std::env::var_os("UPOSE3D_RIG_TRIALS_VERBOSE").is_some() {
            let distance: Vec<f64> = truth.iter().map(|c| c.centre_in_world().norm()).collect();
            println!("trial {trial}: bumped {bumped} by {degrees:.2}° and {:.1} mm; centre distances {distance:.0?}", shift.norm());
            for h in camera_health(&believed, &clip.frames) {
                println!("  {h:?}");
            }
            match &refined {
                Err(e) => println!("  {e}"),
                Ok(r) => {
                    let named = RefineOptions {
                        free: FreeCameras::Named(vec![truth[bumped].name().to_string()]),
                        focal: false,
                    };
                    let from_truth =
                        refine_rig(&truth, &clip.frames, &named).expect("from the truth");
                    let from_believed =
                        refine_rig(&believed, &clip.frames, &named).expect("from the believed");
                    println!(
                        "  cost before {:.1} after {:.1}; free={:?}; stated sd {:?}° {:?} mm; from truth: cost {:.1} -> {:.1}, error {:.3}° {:.1} mm; only bumped free from believed: cost {:.1}, error {:.3}° {:.1} mm",
                        r.robust_cost_before, r.robust_cost_after,
                        r.changes.iter().filter(|c| c.refined).map(|c| c.camera.clone()).collect::<Vec<_>>(),
                        r.changes[bumped].rotation_sd_deg,
                        r.changes[bumped].position_sd,
                        from_truth.robust_cost_before, from_truth.robust_cost_after,
                        angle_deg(&from_truth.cameras[bumped], &truth[bumped]),
                        (from_truth.cameras[bumped].centre_in_world() - truth[bumped].centre_in_world()).norm(),
                        from_believed.robust_cost_after,
                        angle_deg(&from_believed.cameras[bumped], &truth[bumped]),
                        (from_believed.cameras[bumped].centre_in_world() - truth[bumped].centre_in_world()).norm(),
                    );
                }
            }
        }
        match refined {
            Ok(r) => {
                let verdict = r.health_before[bumped].verdict;
                tally.bumped_off += usize::from(verdict == Verdict::Off);
                tally.visible_bump.push((
                    visible_displacement(sample, &truth[bumped], &believed[bumped], bumped),
                    verdict == Verdict::Off,
                ));
                tally.bumped_ratio.push(r.health_before[bumped].ratio);
                tally.bumped_flagged += usize::from(r.health_before[bumped].is_flagged());
                tally.others_flagged += r
                    .health_before
                    .iter()
                    .enumerate()
                    .filter(|(c, h)| *c != bumped && h.is_flagged())
                    .count();
                tally
                    .rotation_error
                    .push(angle_deg(&r.cameras[bumped], &truth[bumped]));
                tally.position_error.push(
                    (r.cameras[bumped].centre_in_world() - truth[bumped].centre_in_world()).norm(),
                );
                let change = &r.changes[bumped];
                tally
                    .rotation_sd
                    .push(change.rotation_sd_deg.unwrap_or(f64::NAN));
                tally
                    .position_sd
                    .push(change.position_sd.unwrap_or(f64::NAN));
                tally.reprojection_before.push(r.reprojection_px_before);
                tally.reprojection_after.push(r.reprojection_px_after);
            }
            Err(e) => tally.refused.push(format!("trial {trial} bumped: {e}")),
        }
    }
    tally
}

/// RMS over the frames and joints in its image of how far the believed camera
/// puts the true 3D joints from where the true camera does, over the median
/// sigma of the camera's reported keypoints: what any test from this camera's
/// images can see of the bump, in the units of the verdict's ratio.
fn visible_displacement(
    sample: &upose3d::eval::BenchSample,
    truth: &Camera,
    believed: &Camera,
    view: usize,
) -> f64 {
    let mut squared = Vec::new();
    for frame in &sample.joints3d_mm {
        for joint in frame {
            let point = Vector3::from(*joint);
            if let (Ok(a), Ok(b)) = (truth.project(&point), believed.project(&point)) {
                if truth.contains_pixel(&a) {
                    squared.push((a - b).norm_squared());
                }
            }
        }
    }
    let mut sigmas: Vec<f64> = sample
        .frames
        .iter()
        .filter_map(|f| f.views.get(view)?.sigma.as_ref())
        .flat_map(|s| s.iter().flatten().map(|[sx, sy]| 0.5 * (sx + sy)))
        .collect();
    sigmas.sort_by(f64::total_cmp);
    match (squared.is_empty(), sigmas.get(sigmas.len() / 2)) {
        (false, Some(sigma)) => (squared.iter().sum::<f64>() / squared.len() as f64).sqrt() / sigma,
        _ => f64::NAN,
    }
}

/// Within the acceptance bounds; how the errors compare with the stated sd; and
/// the same bounds on the trials whose stated sd allows them (at most half the
/// bound: a 2-sd margin). Reads the tally before its vectors are sorted.
fn precision_lines(t: &Tally) {
    let rows: Vec<(f64, f64, f64, f64)> = (0..t.rotation_error.len())
        .map(|i| {
            (
                t.rotation_error[i],
                t.position_error[i],
                t.rotation_sd[i],
                t.position_sd[i],
            )
        })
        .collect();
    let within = |r: f64, p: f64| r <= BOUND_DEG && p <= BOUND_MM;
    let count = rows.iter().filter(|(r, p, _, _)| within(*r, *p)).count();
    println!(
        "  within {BOUND_DEG}° and {BOUND_MM} mm: {count} of {}",
        rows.len()
    );
    let stated: Vec<_> = rows.iter().filter(|row| row.3.is_finite()).collect();
    let mut position_sd: Vec<f64> = stated.iter().map(|row| row.3).collect();
    let mut rotation_sd: Vec<f64> = stated.iter().map(|row| row.2).collect();
    let (s50, s95, _) = spread(&mut position_sd);
    let (o50, o95, _) = spread(&mut rotation_sd);
    let inside = |k: f64| {
        stated
            .iter()
            .filter(|(r, p, rs, ps)| *r <= k * rs && *p <= k * ps)
            .count()
    };
    println!(
        "  stated sd of the bumped camera ({} trials): rotation p50 {o50:.4}° p95 {o95:.4}°, position p50 {s50:.2} p95 {s95:.2} mm; errors within 2 sd on both: {}, within 3 sd: {}",
        stated.len(),
        inside(2.0),
        inside(3.0)
    );
    let allowed: Vec<_> = stated
        .iter()
        .filter(|(_, _, rs, ps)| *rs <= 0.5 * BOUND_DEG && *ps <= 0.5 * BOUND_MM)
        .collect();
    println!(
        "  where the stated sd is at most half the bounds ({} trials): within {BOUND_DEG}° and {BOUND_MM} mm: {}",
        allowed.len(),
        allowed.iter().filter(|(r, p, _, _)| within(*r, *p)).count()
    );
}

/// How visible the bumps were in their camera's images, and how often `off` was
/// said where the bump moved the keypoints by at least the verdict's threshold.
fn visibility_lines(t: &Tally) {
    let mut visible: Vec<f64> = t.visible_bump.iter().map(|(v, _)| *v).collect();
    let (v5, v50) = match visible.len() {
        0 => return,
        n => {
            visible.sort_by(f64::total_cmp);
            (visible[(n - 1) / 20], visible[n / 2])
        }
    };
    let below = visible.iter().filter(|v| **v < OFF_RATIO).count();
    let (seen, seen_off) = t
        .visible_bump
        .iter()
        .filter(|(v, _)| *v >= OFF_RATIO)
        .fold((0, 0), |(n, off), (_, o)| (n + 1, off + usize::from(*o)));
    println!(
        "  the bump as the bumped camera's images show it (RMS displacement of its true keypoints, in sigma): p5 {v5:.2}, median {v50:.2}; under the off threshold {OFF_RATIO} in {below} trials; off in {seen_off} of the {seen} trials at or above it"
    );
}

fn report(path: &std::path::Path, views: usize, t: &mut Tally) {
    let n = t.trials.max(1) as f64;
    println!("{} ({views} cameras, {} trials)", path.display(), t.trials);
    println!(
        "  untouched rig: {} camera(s) flagged in {} trials; default refinement applied in {}",
        t.untouched_flagged, t.trials, t.untouched_default_moved
    );
    let (r50, r95, rmax) = spread(&mut t.full_rotation);
    let (p50, p95, pmax) = spread(&mut t.full_position);
    println!("  untouched rig, every camera refined: rotation change p50 {r50:.4}° p95 {r95:.4}° max {rmax:.4}°; position change p50 {p50:.2} p95 {p95:.2} max {pmax:.2} mm");
    println!(
        "  bumped camera (1–3°, 30–100 mm): off in {:.1} % of trials, flagged (off or suspect) in {:.1} %; other cameras flagged: {}",
        100.0 * t.bumped_off as f64 / n,
        100.0 * t.bumped_flagged as f64 / n,
        t.others_flagged
    );
    t.bumped_ratio.sort_by(f64::total_cmp);
    if let Some(lowest) = t.bumped_ratio.first() {
        let p5 = t.bumped_ratio[(t.bumped_ratio.len() - 1) / 20];
        println!("  bumped camera's systematic error in sigma: lowest {lowest:.2}, p5 {p5:.2}, median {:.2}", t.bumped_ratio[t.bumped_ratio.len() / 2]);
    }
    visibility_lines(t);
    precision_lines(t);
    let (r50, r95, rmax) = spread(&mut t.rotation_error);
    let (p50, p95, pmax) = spread(&mut t.position_error);
    println!("  after refinement: rotation error p50 {r50:.4}° p95 {r95:.4}° max {rmax:.4}°; position error p50 {p50:.2} p95 {p95:.2} max {pmax:.2} mm");
    let (b50, _, _) = spread(&mut t.reprojection_before);
    let (a50, _, _) = spread(&mut t.reprojection_after);
    println!(
        "  mean reprojection error (median over trials): {b50:.2} px before, {a50:.2} px after"
    );
    let (s50, s95, smax) = spread(&mut t.refine_seconds);
    println!("  health + refinement wall time (one thread): p50 {s50:.2} s p95 {s95:.2} s max {smax:.2} s");
    for line in &t.refused {
        println!("  refused: {line}");
    }
}
