//! Scores predictions against a set's ground truth: MPJPE, PA-MPJPE and PCK@50 mm on
//! the joints every compared method answered (the fair, common set), each method's
//! coverage and own-answer error, per corruption group, and covariance calibration.

use std::collections::BTreeMap;

use nalgebra::Vector3;
use serde::Serialize;

use super::metrics::{
    pck, similarity_aligned_errors, CovarianceCalibration, Stats, PCK_THRESHOLD_MM,
};
use super::run::{EvalMethod, Predictions};
use super::set::BenchSet;

/// One group's figures for one method.
#[derive(Clone, Debug, Serialize)]
pub struct GroupScore {
    /// Joints of the group (ground truth defined).
    pub joints: usize,
    /// Of those, answered by every compared method.
    pub common_joints: usize,
    pub mpjpe_mm: Stats,
    pub pa_mpjpe_mm: Stats,
    pub pck50: Option<f64>,
    /// Fraction of the group's joints this method answered.
    pub own_coverage: Option<f64>,
    pub own_mpjpe_mm: Stats,
}

/// A method's figures on a set.
#[derive(Clone, Debug, Serialize)]
pub struct MethodScore {
    pub method: EvalMethod,
    #[serde(flatten)]
    pub all: GroupScore,
    pub null_joints: usize,
    pub covariance_calibration: Option<CovarianceCalibration>,
    pub ms_per_frame: Stats,
    pub frames_per_solve: usize,
    pub per_corruption: BTreeMap<String, GroupScore>,
}

/// Errors of one method over `[sample][joint]`.
struct Errors {
    /// Euclidean error, NaN where not answered.
    plain: Vec<Vec<f64>>,
    /// After per-sample similarity alignment over the sample's common joints.
    aligned: Vec<Vec<f64>>,
}

fn vector(p: &[f64; 3]) -> Vector3<f64> {
    Vector3::new(p[0], p[1], p[2])
}

/// The ground truth of the scored frame, `[sample][joint]`.
fn truth(set: &BenchSet) -> Vec<Vec<Vector3<f64>>> {
    set.samples
        .iter()
        .map(|s| s.joints3d_mm[set.centre_frame].iter().map(vector).collect())
        .collect()
}

/// `[sample][joint]`: answered by every method (and the truth is finite).
fn common_set(truth: &[Vec<Vector3<f64>>], predictions: &[Predictions]) -> Vec<Vec<bool>> {
    truth
        .iter()
        .enumerate()
        .map(|(n, joints)| {
            joints
                .iter()
                .enumerate()
                .map(|(j, t)| {
                    t.iter().all(|x| x.is_finite())
                        && predictions.iter().all(|p| p.points[n][j].is_some())
                })
                .collect()
        })
        .collect()
}

fn errors_of(
    truth: &[Vec<Vector3<f64>>],
    prediction: &Predictions,
    common: &[Vec<bool>],
) -> Errors {
    let mut plain = Vec::with_capacity(truth.len());
    let mut aligned = Vec::with_capacity(truth.len());
    for (n, joints) in truth.iter().enumerate() {
        let answers = &prediction.points[n];
        plain.push(
            joints
                .iter()
                .zip(answers)
                .map(|(t, p)| p.map_or(f64::NAN, |p| (vector(&p) - t).norm()))
                .collect(),
        );
        let chosen: Vec<usize> = (0..joints.len()).filter(|&j| common[n][j]).collect();
        let predicted: Vec<Vector3<f64>> = chosen
            .iter()
            .filter_map(|&j| answers[j].as_ref().map(vector))
            .collect();
        let expected: Vec<Vector3<f64>> = chosen.iter().map(|&j| joints[j]).collect();
        let mut row = vec![f64::NAN; joints.len()];
        if let Some(errors) = similarity_aligned_errors(&predicted, &expected) {
            for (&j, e) in chosen.iter().zip(errors) {
                row[j] = e;
            }
        }
        aligned.push(row);
    }
    Errors { plain, aligned }
}

fn group_score(
    errors: &Errors,
    common: &[Vec<bool>],
    member: &dyn Fn(usize, usize) -> bool,
) -> GroupScore {
    let (mut plain, mut aligned, mut own) = (Vec::new(), Vec::new(), Vec::new());
    let mut joints = 0;
    for (n, row) in errors.plain.iter().enumerate() {
        for (j, &e) in row.iter().enumerate() {
            if !member(n, j) {
                continue;
            }
            joints += 1;
            if e.is_finite() {
                own.push(e);
            }
            if common[n][j] {
                plain.push(e);
                aligned.push(errors.aligned[n][j]);
            }
        }
    }
    GroupScore {
        joints,
        common_joints: plain.len(),
        mpjpe_mm: Stats::of(&plain),
        pa_mpjpe_mm: Stats::of(&aligned),
        pck50: pck(&plain, PCK_THRESHOLD_MM),
        own_coverage: (joints > 0).then(|| own.len() as f64 / joints as f64),
        own_mpjpe_mm: Stats::of(&own),
    }
}

fn covariance_pairs(
    truth: &[Vec<Vector3<f64>>],
    prediction: &Predictions,
) -> Vec<(Vector3<f64>, [f64; 6])> {
    let mut pairs = Vec::new();
    for (n, joints) in truth.iter().enumerate() {
        for (j, t) in joints.iter().enumerate() {
            if let (Some(p), Some(c)) = (prediction.points[n][j], prediction.covariance[n][j]) {
                pairs.push((vector(&p) - t, c));
            }
        }
    }
    pairs
}

/// Scores every method on the joints all of them answered.
pub fn score(set: &BenchSet, predictions: &[Predictions]) -> Vec<MethodScore> {
    let truth = truth(set);
    let common = common_set(&truth, predictions);
    let valid = |n: usize, j: usize| truth[n][j].iter().all(|x| x.is_finite());
    predictions
        .iter()
        .map(|prediction| {
            let errors = errors_of(&truth, prediction, &common);
            let all = group_score(&errors, &common, &valid);
            let per_corruption = set
                .groups()
                .into_iter()
                .map(|(name, bit)| {
                    let member =
                        |n: usize, j: usize| valid(n, j) && set.in_group(&set.samples[n], j, bit);
                    (name, group_score(&errors, &common, &member))
                })
                .collect();
            let answered = errors
                .plain
                .iter()
                .flatten()
                .filter(|e| e.is_finite())
                .count();
            MethodScore {
                method: prediction.method,
                null_joints: all.joints - answered,
                all,
                covariance_calibration: CovarianceCalibration::of(&covariance_pairs(
                    &truth, prediction,
                )),
                ms_per_frame: Stats::of(&prediction.ms_per_frame),
                frames_per_solve: prediction.window,
                per_corruption,
            }
        })
        .collect()
}
