//! A bone-length prior on solved 3D keypoints (`options.bone_lengths`), the way
//! aniposelib's limb constraints work, but on the solve's own uncertainty: per
//! frame, the keypoints move to minimise
//! `Σ_j (x_j − x̂_j)ᵀ C_j⁻¹ (x_j − x̂_j) + Σ_b ((|x_a − x_b| − L_b) / σ_b)²`,
//! the Gaussian (Laplace) form of each joint's likelihood around its MLE `x̂_j`
//! with covariance `C_j`, plus one term per bone with `σ_b = BONE_SD_FRACTION · L_b`.
//! Gauss–Newton; the new covariances are the blocks of the inverse Hessian.

use nalgebra::{Cholesky, DMatrix, DVector, Matrix3, Vector3};

use crate::schema::{covariance_from_upper, upper_from_covariance, FrameOutput};

/// Limb bones and the two widths, by their ends' canonical names.
pub const BONES: [(&str, &str, &str); 10] = [
    ("left_thigh", "left_hip", "left_knee"),
    ("right_thigh", "right_hip", "right_knee"),
    ("left_shank", "left_knee", "left_ankle"),
    ("right_shank", "right_knee", "right_ankle"),
    ("left_upper_arm", "left_shoulder", "left_elbow"),
    ("right_upper_arm", "right_shoulder", "right_elbow"),
    ("left_forearm", "left_elbow", "left_wrist"),
    ("right_forearm", "right_elbow", "right_wrist"),
    ("shoulder_width", "left_shoulder", "right_shoulder"),
    ("hip_width", "left_hip", "right_hip"),
];

/// The prior's standard deviation as a fraction of the bone's length: people's
/// bones do not change, but keypoints do not sit on the same spot of the joint
/// in every pose (a knee keypoint moves ~1–2 cm on the skin as the knee bends).
pub const BONE_SD_FRACTION: f64 = 0.03;
const GAUSS_NEWTON_ITERATIONS: usize = 10;
const CONVERGED_STEP: f64 = 1e-9;

/// One bone of the prior: joint indices and length.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BonePrior {
    pub name: &'static str,
    pub a: usize,
    pub b: usize,
    pub length: f64,
}

/// The bones among `joints`, with the index of each end.
pub fn bones_among(joints: &[String]) -> Vec<(&'static str, usize, usize)> {
    let index = |name: &str| joints.iter().position(|j| j == name);
    BONES
        .iter()
        .filter_map(|(name, a, b)| Some((*name, index(a)?, index(b)?)))
        .collect()
}

/// Every bone's median length over the frames that see both its ends.
pub fn fitted_lengths(joints: &[String], frames: &[FrameOutput]) -> Vec<BonePrior> {
    bones_among(joints)
        .into_iter()
        .filter_map(|(name, a, b)| {
            let mut d: Vec<f64> = frames
                .iter()
                .filter_map(|f| {
                    let (pa, pb) = (
                        f.keypoints3d.get(a)?.as_ref()?,
                        f.keypoints3d.get(b)?.as_ref()?,
                    );
                    Some((Vector3::from(*pa) - Vector3::from(*pb)).norm())
                })
                .collect();
            if d.is_empty() {
                return None;
            }
            d.sort_by(f64::total_cmp);
            Some(BonePrior {
                name,
                a,
                b,
                length: d[d.len() / 2],
            })
        })
        .collect()
}

/// Moves one frame's keypoints under the prior; joints without a point or a
/// positive-definite covariance, and bones missing an end, are left out.
/// Returns the joints that moved.
pub fn apply_to_frame(frame: &mut FrameOutput, bones: &[BonePrior]) -> Vec<usize> {
    // The joints in play and the inverse of each covariance.
    let mut vars: Vec<usize> = Vec::new();
    let mut precision: Vec<Matrix3<f64>> = Vec::new();
    let slot = |vars: &Vec<usize>, j: usize| vars.iter().position(|&v| v == j);
    let mut active = Vec::new();
    for bone in bones {
        let mut ok = true;
        for j in [bone.a, bone.b] {
            if slot(&vars, j).is_some() {
                continue;
            }
            let p = frame.keypoints3d.get(j).copied().flatten();
            let c = frame.covariance.get(j).copied().flatten();
            match (p, c.and_then(|c| covariance_from_upper(&c).try_inverse())) {
                (Some(_), Some(inv)) if Cholesky::new(inv).is_some() => {
                    vars.push(j);
                    precision.push(inv);
                }
                _ => ok = false,
            }
        }
        if ok && bone.length > 0.0 {
            active.push(*bone);
        }
    }
    active.retain(|b| slot(&vars, b.a).is_some() && slot(&vars, b.b).is_some());
    if active.is_empty() {
        return Vec::new();
    }
    let n = vars.len();
    let observed: Vec<Vector3<f64>> = vars
        .iter()
        .map(|&j| Vector3::from(frame.keypoints3d[j].unwrap_or_default()))
        .collect();
    let mut x = observed.clone();
    let mut hessian = DMatrix::zeros(3 * n, 3 * n);
    for _ in 0..GAUSS_NEWTON_ITERATIONS {
        hessian.fill(0.0);
        let mut gradient = DVector::zeros(3 * n);
        for i in 0..n {
            hessian
                .view_mut((3 * i, 3 * i), (3, 3))
                .copy_from(&precision[i]);
            gradient
                .rows_mut(3 * i, 3)
                .copy_from(&(precision[i] * (x[i] - observed[i])));
        }
        for bone in &active {
            let (ia, ib) = (
                slot(&vars, bone.a).unwrap_or(0),
                slot(&vars, bone.b).unwrap_or(0),
            );
            let d = x[ia] - x[ib];
            let Some(u) = d.try_normalize(f64::MIN_POSITIVE) else {
                continue;
            };
            let sd = BONE_SD_FRACTION * bone.length;
            let r = (d.norm() - bone.length) / sd;
            let g = u / sd;
            let outer = g * g.transpose();
            for (p, sp) in [(ia, 1.0), (ib, -1.0)] {
                gradient.rows_mut(3 * p, 3).axpy(sp * r, &g, 1.0);
                for (q, sq) in [(ia, 1.0), (ib, -1.0)] {
                    let mut block = hessian.view_mut((3 * p, 3 * q), (3, 3));
                    block += outer * (sp * sq);
                }
            }
        }
        let Some(chol) = hessian.clone().cholesky() else {
            return Vec::new();
        };
        let step = chol.solve(&(-&gradient));
        for (i, xi) in x.iter_mut().enumerate() {
            *xi += step.rows(3 * i, 3).into_owned();
        }
        if step.amax() < CONVERGED_STEP * (1.0 + x.iter().map(|v| v.amax()).fold(0.0, f64::max)) {
            break;
        }
    }
    let Some(inverse) = hessian.cholesky().map(|c| c.inverse()) else {
        return Vec::new();
    };
    for (i, &j) in vars.iter().enumerate() {
        frame.keypoints3d[j] = Some([x[i].x, x[i].y, x[i].z]);
        frame.covariance[j] = Some(upper_from_covariance(
            &inverse.fixed_view::<3, 3>(3 * i, 3 * i).into_owned(),
        ));
    }
    vars
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names() -> Vec<String> {
        ["left_hip", "left_knee", "left_ankle"]
            .iter()
            .map(|s| s.to_string())
            .collect()
    }

    fn frame(points: [[f64; 3]; 3], sd: [f64; 3]) -> FrameOutput {
        FrameOutput {
            keypoints3d: points.iter().map(|p| Some(*p)).collect(),
            covariance: sd
                .iter()
                .map(|s| Some([s * s, 0.0, 0.0, s * s, 0.0, s * s]))
                .collect(),
            reprojection_error_px: vec![None; 3],
            views_used: vec![Vec::new(); 3],
            views_discounted: Vec::new(),
        }
    }

    #[test]
    fn a_long_thigh_shrinks_towards_its_length_and_the_sure_end_stays() {
        let bones = [BonePrior {
            name: "left_thigh",
            a: 0,
            b: 1,
            length: 400.0,
        }];
        // Hip sure (1 mm), knee unsure (30 mm), thigh measured 460 mm.
        let mut f = frame(
            [[0.0, 0.0, 900.0], [0.0, 0.0, 440.0], [0.0, 0.0, 40.0]],
            [1.0, 30.0, 5.0],
        );
        let moved = apply_to_frame(&mut f, &bones);
        assert_eq!(moved, vec![0, 1]);
        let hip = f.keypoints3d[0].expect("hip");
        let knee = f.keypoints3d[1].expect("knee");
        assert!((hip[2] - 900.0).abs() < 1.0, "{hip:?}");
        let thigh = hip[2] - knee[2];
        // Between the measurement and the prior, much nearer the prior (σ 12 mm vs 30 mm).
        assert!(thigh > 400.0 && thigh < 420.0, "{thigh}");
        // The knee's covariance shrinks along the bone, not across it.
        let c = f.covariance[1].expect("cov");
        assert!(c[5] < 900.0 && (c[0] - 900.0).abs() < 1e-6, "{c:?}");
        // The ankle has no bone in the prior: untouched.
        assert_eq!(f.keypoints3d[2], Some([0.0, 0.0, 40.0]));
    }

    #[test]
    fn fitted_lengths_are_medians_and_points_at_their_length_do_not_move() {
        let frames: Vec<FrameOutput> = [398.0, 400.0, 430.0]
            .iter()
            .map(|&l| {
                frame(
                    [[0.0, 0.0, 900.0], [0.0, 0.0, 900.0 - l], [0.0, 0.0, 0.0]],
                    [5.0; 3],
                )
            })
            .collect();
        let bones = fitted_lengths(&names(), &frames);
        assert_eq!(bones.len(), 2);
        assert_eq!((bones[0].name, bones[0].length), ("left_thigh", 400.0));
        let mut f = frames[1].clone();
        f.keypoints3d[2] = Some([0.0, 0.0, 500.0 - bones[1].length]);
        let before = f.keypoints3d.clone();
        apply_to_frame(&mut f, &bones);
        for (a, b) in f.keypoints3d.iter().zip(&before) {
            let (a, b) = (a.expect("a"), b.expect("b"));
            assert!((0..3).all(|i| (a[i] - b[i]).abs() < 1e-6), "{a:?} {b:?}");
        }
    }

    #[test]
    fn joints_without_a_covariance_keep_their_points() {
        let bones = [BonePrior {
            name: "left_thigh",
            a: 0,
            b: 1,
            length: 400.0,
        }];
        let mut f = frame(
            [[0.0, 0.0, 900.0], [0.0, 0.0, 440.0], [0.0, 0.0, 40.0]],
            [1.0, 30.0, 5.0],
        );
        f.covariance[1] = None;
        assert!(apply_to_frame(&mut f, &bones).is_empty());
        assert_eq!(f.keypoints3d[1], Some([0.0, 0.0, 440.0]));
    }
}
