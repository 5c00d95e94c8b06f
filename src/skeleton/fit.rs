//! The skeleton fit: one set of bone lengths for the take and, per frame, the
//! root's position and the joints' rotations that best explain the solved 3D
//! keypoints under their covariances (weighted inverse kinematics).
//!
//! Alternation: lengths from the median distances between the keypoints; per
//! frame, an analytic start (each segment's frame from its keypoints, the
//! previous frame's rotation where the keypoints are missing) refined by
//! Levenberg–Marquardt on the whitened residuals, with a weak prior on every
//! non-root rotation (it settles the twists the keypoints cannot see) and soft
//! limits on the hinges; then the lengths again, by weighted least squares with
//! the poses held (the positions are linear in the lengths).

use nalgebra::{Cholesky, DMatrix, DVector, Matrix3, Rotation3, SMatrix, SVector, Unit, Vector3};

use super::{
    forward_kinematics, hinge_rotation, Bone, Dof, Pose, Site, Skeleton, SkeletonError, BONES,
};
use crate::export::{largest_sd, Track, TrcAxes};
use crate::schema::covariance_from_upper;

/// Rounds of lengths ↔ poses.
const ALTERNATIONS: usize = 3;
/// Levenberg–Marquardt per frame.
const LM_ITERATIONS: usize = 40;
const LM_START_DAMPING: f64 = 1e-3;
const LM_MIN_RELATIVE_DECREASE: f64 = 1e-12;
/// Forward-difference step for the rotation parameters (radians) and, times the
/// take's scale, for the root's position.
const JACOBIAN_STEP: f64 = 1e-6;
/// The prior's standard deviation on every non-root rotation: weak, so that it
/// only decides what the keypoints leave free.
const PRIOR_ROTATION_SD_RAD: f64 = std::f64::consts::PI;
/// Weight of a hinge's flexion beyond its limits, per radian (whitened units).
const LIMIT_WEIGHT: f64 = 100.0;
/// Below this, a direction is too short to define a frame.
const MIN_DIRECTION: f64 = 1e-9;

type Lengths = [f64; BONES.len()];

/// One keypoint as the fit sees it: position in the character frame and the
/// whitening matrix of its covariance (`W` with `WᵀW = C⁻¹`).
#[derive(Debug, Clone, Copy)]
struct Observation {
    position: Vector3<f64>,
    whiten: Matrix3<f64>,
}

/// Per frame, per keypoint.
type FrameObservations = Vec<Option<Observation>>;

/// How well the fitted keypoints follow the solved ones.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct FitReport {
    /// Distance from fitted to solved keypoints, rig units.
    pub mean: f64,
    pub p95: f64,
    pub max: f64,
    /// Keypoints compared.
    pub count: usize,
    /// Frames with no keypoint at all: their pose repeats the previous one.
    pub frames_without_data: Vec<usize>,
}

/// The fit of one person over a take.
#[derive(Debug, Clone)]
pub struct FittedSkeleton {
    pub skeleton: Skeleton,
    pub axes: TrcAxes,
    /// Per bone (`BONES` order), rig units; bones the tree does not use are 0.
    pub lengths: Lengths,
    /// Per frame, in the character frame.
    pub poses: Vec<Pose>,
    /// Per frame and keypoint of the take, world frame; `None` where the solve had none.
    pub keypoints3d: Vec<Vec<Option<[f64; 3]>>>,
    pub report: FitReport,
}

impl FittedSkeleton {
    /// Each joint's rest offset from its parent, character frame.
    pub fn offsets(&self) -> Vec<Vector3<f64>> {
        self.skeleton.offsets(&self.lengths)
    }

    /// The lengths of the bones the tree uses, by name.
    pub fn bone_lengths(&self) -> Vec<(&'static str, f64)> {
        self.skeleton
            .bones()
            .into_iter()
            .map(|b| (b.name(), self.lengths[b.index()]))
            .collect()
    }
}

/// The character frame from the world frame.
pub fn character_from_world(axes: TrcAxes) -> Matrix3<f64> {
    match axes {
        // (X, Y, Z) = world (y, z, x), as the TRC writes it.
        TrcAxes::Opensim => Matrix3::new(0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0),
        TrcAxes::World => Matrix3::identity(),
    }
}

/// The whitening of a covariance, `None` if it is not positive definite.
fn whitening(covariance: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    let chol = Cholesky::new(*covariance)?;
    chol.l().try_inverse()
}

/// A typical standard deviation of the take (for keypoints without a covariance).
fn typical_sd(track: &Track) -> f64 {
    let mut sds: Vec<f64> = track
        .frames
        .iter()
        .flat_map(|f| f.covariance.iter().flatten().map(largest_sd))
        .filter(|s| *s > 0.0 && s.is_finite())
        .collect();
    if sds.is_empty() {
        return 1.0;
    }
    sds.sort_by(f64::total_cmp);
    sds[sds.len() / 2]
}

fn observations(track: &Track, axes: TrcAxes) -> Vec<FrameObservations> {
    let m = character_from_world(axes);
    let fallback = Matrix3::identity() / typical_sd(track);
    track
        .frames
        .iter()
        .map(|frame| {
            frame
                .keypoints3d
                .iter()
                .enumerate()
                .map(|(k, point)| {
                    let p = point.filter(|p| p.iter().all(|v| v.is_finite()))?;
                    let whiten = frame
                        .covariance
                        .get(k)
                        .copied()
                        .flatten()
                        .and_then(|c| whitening(&(m * covariance_from_upper(&c) * m.transpose())))
                        .unwrap_or(fallback);
                    Some(Observation {
                        position: m * Vector3::from(p),
                        whiten,
                    })
                })
                .collect()
        })
        .collect()
}

fn site_position(site: Site, names: &[String], frame: &FrameObservations) -> Option<Vector3<f64>> {
    let at = |name: &str| {
        let k = names.iter().position(|n| n == name)?;
        frame.get(k).copied().flatten().map(|o| o.position)
    };
    match site {
        Site::Keypoint(a) => at(a),
        Site::Mid(a, b) => Some((at(a)? + at(b)?) / 2.0),
    }
}

fn median(values: &mut [f64]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    values.sort_by(f64::total_cmp);
    Some(values[values.len() / 2])
}

/// Median length of every bone the tree uses, its mirror's where it has no data.
fn initial_lengths(
    skeleton: &Skeleton,
    names: &[String],
    frames: &[FrameObservations],
) -> Result<Lengths, SkeletonError> {
    let measured = |bone: Bone| {
        let (a, b, factor) = bone.ends();
        let mut d: Vec<f64> = frames
            .iter()
            .filter_map(|f| {
                Some((site_position(a, names, f)? - site_position(b, names, f)?).norm())
            })
            .map(|d| d * factor)
            .collect();
        median(&mut d)
    };
    let mut lengths = [0.0; BONES.len()];
    for bone in skeleton.bones() {
        lengths[bone.index()] = measured(bone)
            .or_else(|| measured(bone.mirror()))
            .ok_or(SkeletonError::NoBoneData { bone: bone.name() })?;
    }
    Ok(lengths)
}

/// The rotation taking local X to `x` and local Y into the plane of `x` and `y_hint`.
fn frame_from(x: Vector3<f64>, y_hint: Vector3<f64>) -> Option<Rotation3<f64>> {
    let x = x.try_normalize(MIN_DIRECTION)?;
    let y = (y_hint - x * x.dot(&y_hint)).try_normalize(MIN_DIRECTION)?;
    let z = x.cross(&y);
    Some(Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[
        x, y, z,
    ])))
}

/// The smallest rotation taking direction `from` to `to`.
fn swing(from: Vector3<f64>, to: Vector3<f64>) -> Option<Rotation3<f64>> {
    let (from, to) = (
        from.try_normalize(MIN_DIRECTION)?,
        to.try_normalize(MIN_DIRECTION)?,
    );
    Rotation3::rotation_between(&from, &to).or_else(|| {
        // Opposite: half a turn about any perpendicular axis.
        let axis = from
            .cross(&Vector3::x())
            .try_normalize(MIN_DIRECTION)
            .unwrap_or(Vector3::y());
        Some(Rotation3::from_axis_angle(
            &Unit::new_unchecked(axis),
            std::f64::consts::PI,
        ))
    })
}

/// The analytic start of one frame: every segment's rotation from its
/// keypoints, the previous frame's rotation where they are missing.
fn initial_pose(
    skeleton: &Skeleton,
    names: &[String],
    frame: &FrameObservations,
    previous: &Pose,
) -> Pose {
    use Site::Keypoint as K;
    let at = |site: Site| site_position(site, names, frame);
    let dir = |a: Site, b: Site| Some(at(b)? - at(a)?);
    // From a joint's keypoint to its first child's (the bone it turns).
    let marker = |j: usize| {
        let k = skeleton.marker_index[j]?;
        frame.get(k).copied().flatten().map(|o| o.position)
    };
    let to_child = |j: usize| Some(marker(first_child(skeleton, j)?)? - marker(j)?);
    let n = skeleton.joints.len();
    let mut local = previous.local.clone();
    let mut global: Vec<Rotation3<f64>> = Vec::with_capacity(n);
    for (i, joint) in skeleton.joints.iter().enumerate() {
        let parent = joint.parent.map_or(Rotation3::identity(), |p| global[p]);
        let up = |g: &Rotation3<f64>| g * Vector3::y();
        let wanted: Option<Rotation3<f64>> = match joint.name {
            "Hips" => dir(K("right_hip"), K("left_hip")).and_then(|x| {
                let y =
                    dir(super::PELVIS, super::THORAX).unwrap_or(up(&(parent * previous.local[i])));
                frame_from(x, y)
            }),
            "Spine" => dir(super::PELVIS, super::THORAX)
                .and_then(|d| Some(swing(up(&parent), d)? * parent)),
            "Chest" => dir(K("right_shoulder"), K("left_shoulder")).and_then(|x| {
                let y = dir(super::THORAX, super::HEAD).unwrap_or(up(&parent));
                frame_from(x, y)
            }),
            "Neck" => {
                dir(super::THORAX, super::HEAD).and_then(|d| Some(swing(up(&parent), d)? * parent))
            }
            "Head" => dir(K("right_ear"), K("left_ear")).and_then(|x| {
                let nose = dir(super::HEAD, K("nose"))?;
                frame_from(x, nose.cross(&x))
            }),
            "LeftUpLeg" | "RightUpLeg" | "LeftArm" | "RightArm" => {
                let limb = match joint.name {
                    "LeftArm" => Limb::LeftArm,
                    "RightArm" => Limb::RightArm,
                    _ => Limb::Leg,
                };
                let lower = first_child(skeleton, i).and_then(to_child);
                limb_frame(to_child(i), lower, &parent, limb)
            }
            "LeftFoot" | "RightFoot" => {
                to_child(i).and_then(|d| Some(swing(parent * Vector3::z(), d)? * parent))
            }
            _ => None,
        };
        match (joint.dof, wanted) {
            (Dof::Fixed, _) => local[i] = Rotation3::identity(),
            (Dof::Ball, Some(g)) => local[i] = parent.inverse() * g,
            (Dof::Hinge { axis, min, max }, _) => {
                if let Some(v) = to_child(i) {
                    let rest = Vector3::from(joint_child_direction(skeleton, i));
                    let v_local = parent.inverse() * v;
                    let angle = hinge_angle(axis, rest, v_local).clamp(min, max);
                    local[i] = hinge_rotation(axis, angle);
                }
            }
            (Dof::Ball, None) => {}
        }
        global.push(parent * local[i]);
    }
    let root = at(super::PELVIS).unwrap_or(previous.root);
    Pose { root, local }
}

/// A joint's first child.
fn first_child(skeleton: &Skeleton, joint: usize) -> Option<usize> {
    skeleton.joints.iter().position(|j| j.parent == Some(joint))
}

/// The rest direction of a joint's first child.
fn joint_child_direction(skeleton: &Skeleton, joint: usize) -> [f64; 3] {
    first_child(skeleton, joint).map_or([0.0, -1.0, 0.0], |c| skeleton.joints[c].direction)
}

/// The angle about `axis` that turns `rest` closest to `v`.
fn hinge_angle(axis: [f64; 3], rest: Vector3<f64>, v: Vector3<f64>) -> f64 {
    let a = Vector3::from(axis);
    let r = rest - a * a.dot(&rest);
    let w = v - a * a.dot(&v);
    a.dot(&r.cross(&w)).atan2(r.dot(&w))
}

#[derive(Clone, Copy)]
enum Limb {
    Leg,
    LeftArm,
    RightArm,
}

/// The upper segment's frame: its bone along the rest direction, the hinge's
/// bend in the plane the rest pose bends in (the parent's frame decides when
/// the limb is straight).
fn limb_frame(
    upper: Option<Vector3<f64>>,
    lower: Option<Vector3<f64>>,
    parent: &Rotation3<f64>,
    limb: Limb,
) -> Option<Rotation3<f64>> {
    let u = upper?.try_normalize(MIN_DIRECTION)?;
    let bend = lower
        .map(|v| v - u * u.dot(&v))
        .and_then(|b| b.try_normalize(1e-3 * upper.map_or(1.0, |x| x.norm())));
    let columns = match limb {
        // The leg hangs along −Y and bends back (−Z).
        Limb::Leg => {
            let y = -u;
            let z = bend.map(|b| -b).unwrap_or(parent * Vector3::z());
            let z = (z - y * y.dot(&z)).try_normalize(MIN_DIRECTION)?;
            [y.cross(&z), y, z]
        }
        // The arms point along ±X and bend forward (+Z).
        Limb::LeftArm | Limb::RightArm => {
            let x = if matches!(limb, Limb::LeftArm) { u } else { -u };
            let z = bend.unwrap_or(parent * Vector3::z());
            let z = (z - x * x.dot(&z)).try_normalize(MIN_DIRECTION)?;
            [x, z.cross(&x), z]
        }
    };
    Some(Rotation3::from_matrix_unchecked(Matrix3::from_columns(
        &columns,
    )))
}

/// The frame's parameters: the root position, then each joint's (axis-angle
/// for a ball, the angle for a hinge).
fn pose_parameters(skeleton: &Skeleton, pose: &Pose) -> DVector<f64> {
    let mut p = vec![pose.root.x, pose.root.y, pose.root.z];
    for (joint, r) in skeleton.joints.iter().zip(&pose.local) {
        match joint.dof {
            Dof::Ball => p.extend(r.scaled_axis().iter()),
            Dof::Hinge { axis, .. } => {
                let a = Vector3::from(axis).normalize();
                p.push(r.scaled_axis().dot(&a));
            }
            Dof::Fixed => {}
        }
    }
    DVector::from_vec(p)
}

fn pose_from_parameters(skeleton: &Skeleton, p: &DVector<f64>) -> Pose {
    let mut at = 3;
    let local = skeleton
        .joints
        .iter()
        .map(|joint| match joint.dof {
            Dof::Ball => {
                let v = Vector3::new(p[at], p[at + 1], p[at + 2]);
                at += 3;
                Rotation3::from_scaled_axis(v)
            }
            Dof::Hinge { axis, .. } => {
                at += 1;
                hinge_rotation(axis, p[at - 1])
            }
            Dof::Fixed => Rotation3::identity(),
        })
        .collect();
    Pose {
        root: Vector3::new(p[0], p[1], p[2]),
        local,
    }
}

/// The whitened residuals of one frame, the prior and the limits.
fn residuals(
    skeleton: &Skeleton,
    offsets: &[Vector3<f64>],
    frame: &FrameObservations,
    p: &DVector<f64>,
) -> DVector<f64> {
    let pose = pose_from_parameters(skeleton, p);
    let (position, _) = forward_kinematics(skeleton, offsets, &pose);
    let mut r = Vec::new();
    for (i, joint) in skeleton.joints.iter().enumerate() {
        if let Some(obs) = skeleton.marker_index[i].and_then(|k| frame.get(k).copied().flatten()) {
            r.extend((obs.whiten * (position[i] - obs.position)).iter());
        }
        if joint.parent.is_none() {
            continue;
        }
        match joint.dof {
            Dof::Ball => r.extend(
                pose.local[i]
                    .scaled_axis()
                    .iter()
                    .map(|w| w / PRIOR_ROTATION_SD_RAD),
            ),
            Dof::Hinge { axis, min, max } => {
                let angle = pose.local[i]
                    .scaled_axis()
                    .dot(&Vector3::from(axis).normalize());
                r.push(LIMIT_WEIGHT * ((min - angle).max(0.0) + (angle - max).max(0.0)));
            }
            Dof::Fixed => {}
        }
    }
    DVector::from_vec(r)
}

/// Levenberg–Marquardt on one frame from `start`.
fn refine_pose(
    skeleton: &Skeleton,
    offsets: &[Vector3<f64>],
    frame: &FrameObservations,
    start: &Pose,
    scale: f64,
) -> Pose {
    let mut p = pose_parameters(skeleton, start);
    let mut r = residuals(skeleton, offsets, frame, &p);
    let mut cost = r.norm_squared();
    let mut damping = LM_START_DAMPING;
    for _ in 0..LM_ITERATIONS {
        let mut jacobian = DMatrix::zeros(r.len(), p.len());
        for c in 0..p.len() {
            let h = if c < 3 {
                JACOBIAN_STEP * scale
            } else {
                JACOBIAN_STEP
            };
            let mut q = p.clone();
            q[c] += h;
            let column = (residuals(skeleton, offsets, frame, &q) - &r) / h;
            jacobian.set_column(c, &column);
        }
        let jtj = jacobian.transpose() * &jacobian;
        let gradient = jacobian.transpose() * &r;
        let mut improved = false;
        for _ in 0..10 {
            let mut a = jtj.clone();
            for d in 0..a.nrows() {
                a[(d, d)] += damping * (jtj[(d, d)] + 1e-12);
            }
            let Some(step) = a.cholesky().map(|c| c.solve(&(-&gradient))) else {
                damping *= 10.0;
                continue;
            };
            let q = &p + &step;
            let rq = residuals(skeleton, offsets, frame, &q);
            let cq = rq.norm_squared();
            if cq < cost {
                let decrease = (cost - cq) / cost.max(f64::MIN_POSITIVE);
                p = q;
                r = rq;
                cost = cq;
                damping = (damping / 3.0).max(1e-12);
                improved = decrease > LM_MIN_RELATIVE_DECREASE;
                break;
            }
            damping *= 4.0;
        }
        if !improved {
            break;
        }
    }
    pose_from_parameters(skeleton, &p)
}

/// Each joint's position as `root + A · lengths` for fixed rotations.
fn length_design(skeleton: &Skeleton, pose: &Pose) -> Vec<SMatrix<f64, 3, { BONES.len() }>> {
    let (_, global) = forward_kinematics(skeleton, &skeleton.offsets(&[0.0; BONES.len()]), pose);
    let mut design: Vec<SMatrix<f64, 3, { BONES.len() }>> =
        Vec::with_capacity(skeleton.joints.len());
    for joint in &skeleton.joints {
        let mut a = joint.parent.map_or(SMatrix::zeros(), |p| design[p]);
        if let (Some(parent), Some(bone)) = (joint.parent, joint.bone) {
            let column = global[parent] * Vector3::from(joint.direction);
            let mut col = a.column_mut(bone.index());
            col += column;
        }
        design.push(a);
    }
    design
}

/// The lengths that best explain every frame with the poses held.
fn refit_lengths(
    skeleton: &Skeleton,
    frames: &[FrameObservations],
    poses: &[Pose],
    previous: &Lengths,
) -> Lengths {
    const N: usize = BONES.len();
    let mut normal = SMatrix::<f64, N, N>::zeros();
    let mut rhs = SVector::<f64, N>::zeros();
    for (frame, pose) in frames.iter().zip(poses) {
        let design = length_design(skeleton, pose);
        for (i, a) in design.iter().enumerate() {
            let Some(obs) = skeleton.marker_index[i].and_then(|k| frame.get(k).copied().flatten())
            else {
                continue;
            };
            let wa = obs.whiten * a;
            normal += wa.transpose() * wa;
            rhs += wa.transpose() * (obs.whiten * (obs.position - pose.root));
        }
    }
    let used = skeleton.bones();
    let mut lengths = *previous;
    let index: Vec<usize> = used
        .iter()
        .map(|b| b.index())
        .filter(|&b| normal[(b, b)] > 0.0)
        .collect();
    let sub = DMatrix::from_fn(index.len(), index.len(), |r, c| {
        normal[(index[r], index[c])]
    });
    let sub_rhs = DVector::from_fn(index.len(), |r, _| rhs[index[r]]);
    if let Some(solution) = sub.cholesky().map(|c| c.solve(&sub_rhs)) {
        for (k, &b) in index.iter().enumerate() {
            if solution[k].is_finite() && solution[k] > 0.0 {
                lengths[b] = solution[k];
            }
        }
    }
    lengths
}

/// Fits the skeleton to a take's solved keypoints.
pub fn fit_skeleton(track: &Track, axes: TrcAxes) -> Result<FittedSkeleton, SkeletonError> {
    if track.frames.is_empty() {
        return Err(SkeletonError::NoFrames);
    }
    let joints = track.joints.len();
    if let Some((frame, f)) = track
        .frames
        .iter()
        .enumerate()
        .find(|(_, f)| f.keypoints3d.len() != joints)
    {
        return Err(SkeletonError::Ragged {
            frame,
            got: f.keypoints3d.len(),
            joints,
        });
    }
    let skeleton = Skeleton::for_keypoints(track.joints)?;
    let names = track.joints;
    let frames = observations(track, axes);
    let mut lengths = initial_lengths(&skeleton, names, &frames)?;
    let scale = lengths
        .iter()
        .copied()
        .fold(0.0, f64::max)
        .max(f64::MIN_POSITIVE);
    let without_data: Vec<usize> = frames
        .iter()
        .enumerate()
        .filter(|(_, f)| f.iter().all(Option::is_none))
        .map(|(t, _)| t)
        .collect();
    let mut poses: Vec<Pose> = Vec::with_capacity(frames.len());
    for alternation in 0..ALTERNATIONS {
        let offsets = skeleton.offsets(&lengths);
        let mut previous = Pose::rest(skeleton.joints.len());
        let mut next = Vec::with_capacity(frames.len());
        for (t, frame) in frames.iter().enumerate() {
            let pose = if without_data.binary_search(&t).is_ok() {
                previous.clone()
            } else {
                let start = match poses.get(t) {
                    Some(p) if alternation > 0 => p.clone(),
                    _ => initial_pose(&skeleton, names, frame, &previous),
                };
                refine_pose(&skeleton, &offsets, frame, &start, scale)
            };
            previous = pose.clone();
            next.push(pose);
        }
        poses = next;
        if alternation + 1 < ALTERNATIONS {
            lengths = refit_lengths(&skeleton, &frames, &poses, &lengths);
        }
    }
    let world_from_character = character_from_world(axes).transpose();
    let offsets = skeleton.offsets(&lengths);
    let mut distances = Vec::new();
    let keypoints3d: Vec<Vec<Option<[f64; 3]>>> = poses
        .iter()
        .zip(track.frames)
        .map(|(pose, solved)| {
            let (position, _) = forward_kinematics(&skeleton, &offsets, pose);
            let mut fitted = vec![None; joints];
            for (i, k) in skeleton.marker_index.iter().enumerate() {
                let Some(k) = *k else { continue };
                let Some(s) = solved.keypoints3d[k] else {
                    continue;
                };
                let w = world_from_character * position[i];
                distances.push((w - Vector3::from(s)).norm());
                fitted[k] = Some([w.x, w.y, w.z]);
            }
            fitted
        })
        .collect();
    Ok(FittedSkeleton {
        skeleton,
        axes,
        lengths,
        poses,
        keypoints3d,
        report: report(distances, without_data),
    })
}

fn report(mut distances: Vec<f64>, frames_without_data: Vec<usize>) -> FitReport {
    if distances.is_empty() {
        return FitReport {
            frames_without_data,
            ..FitReport::default()
        };
    }
    distances.sort_by(f64::total_cmp);
    let count = distances.len();
    FitReport {
        mean: distances.iter().sum::<f64>() / count as f64,
        p95: distances[((count as f64 * 0.95).ceil() as usize).clamp(1, count) - 1],
        max: distances[count - 1],
        count,
        frames_without_data,
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::schema::FrameOutput;

    pub(crate) use crate::skeleton::coco17_names;

    /// Lengths of the synthetic person, mm.
    fn truth_lengths() -> Lengths {
        let mut l = [0.0; BONES.len()];
        for (bone, mm) in [
            (Bone::HipHalf, 110.0),
            (Bone::Spine, 520.0),
            (Bone::ShoulderHalf, 180.0),
            (Bone::Neck, 230.0),
            (Bone::EarHalf, 75.0),
            (Bone::Nose, 95.0),
            (Bone::LeftThigh, 440.0),
            (Bone::RightThigh, 445.0),
            (Bone::LeftShank, 420.0),
            (Bone::RightShank, 415.0),
            (Bone::LeftUpperArm, 290.0),
            (Bone::RightUpperArm, 295.0),
            (Bone::LeftForearm, 260.0),
            (Bone::RightForearm, 255.0),
        ] {
            l[bone.index()] = mm;
        }
        l
    }

    /// A pose of the model itself: every ball turned, hinges flexed within limits.
    fn truth_pose(skeleton: &Skeleton, t: usize) -> Pose {
        let s = t as f64 * 0.37;
        let local = skeleton
            .joints
            .iter()
            .enumerate()
            .map(|(i, j)| {
                let k = i as f64;
                match j.dof {
                    Dof::Ball if j.parent.is_none() => {
                        // Standing up in the world: Y of the character is world z.
                        Rotation3::from_scaled_axis(Vector3::new(0.1 * s.sin(), 0.3 + s, 0.05))
                    }
                    Dof::Ball => Rotation3::from_scaled_axis(Vector3::new(
                        0.3 * (s + k).sin(),
                        0.4 * (1.3 * s + k).cos(),
                        0.25 * (0.7 * s - k).sin(),
                    )),
                    Dof::Hinge { axis, .. } => {
                        hinge_rotation(axis, 0.2 + 0.8 * (s + k).sin().abs())
                    }
                    Dof::Fixed => Rotation3::identity(),
                }
            })
            .collect();
        Pose {
            root: Vector3::new(100.0 * s, 950.0, 20.0 * s.cos()),
            local,
        }
    }

    /// Keypoints of the model in world (OpenSim axes), sd 10 mm.
    pub(crate) fn walking_frames(n: usize) -> Vec<FrameOutput> {
        let names = coco17_names();
        let skeleton = Skeleton::for_keypoints(&names).expect("skeleton");
        let offsets = skeleton.offsets(&truth_lengths());
        let world = character_from_world(TrcAxes::Opensim).transpose();
        (0..n)
            .map(|t| {
                let (position, _) =
                    forward_kinematics(&skeleton, &offsets, &truth_pose(&skeleton, t));
                let mut keypoints = vec![None; names.len()];
                for (i, k) in skeleton.marker_index.iter().enumerate() {
                    if let Some(k) = k {
                        let w = world * position[i];
                        keypoints[*k] = Some([w.x, w.y, w.z]);
                    }
                }
                let covariance = keypoints
                    .iter()
                    .map(|p| p.map(|_| [100.0, 0.0, 0.0, 100.0, 0.0, 100.0]))
                    .collect();
                FrameOutput {
                    covariance,
                    reprojection_error_px: vec![Some(1.0); names.len()],
                    views_used: vec![Vec::new(); names.len()],
                    views_discounted: Vec::new(),
                    keypoints3d: keypoints,
                }
            })
            .collect()
    }

    #[test]
    fn keypoints_of_the_model_itself_are_fitted_exactly_with_their_lengths() {
        let names = coco17_names();
        let frames = walking_frames(12);
        let fit =
            fit_skeleton(&Track::new(&names, "mm", 30.0, &frames), TrcAxes::Opensim).expect("fit");
        // The weak rotation prior costs a little: under 2 % of the keypoints' 10 mm sd.
        assert!(fit.report.max < 0.2, "{:?}", fit.report);
        assert_eq!(fit.report.count, 12 * 15, "eyes are no markers");
        let truth = truth_lengths();
        for (name, length) in fit.bone_lengths() {
            let bone = BONES.iter().find(|b| b.name() == name).expect("bone");
            assert!(
                (length - truth[bone.index()]).abs() < 0.1,
                "{name}: {length}"
            );
        }
        let eye = names.iter().position(|n| n == "left_eye").expect("eye");
        assert!(fit.keypoints3d.iter().all(|f| f[eye].is_none()));
    }

    #[test]
    fn a_noisy_keypoint_with_a_large_covariance_moves_more_than_a_sure_one() {
        let names = coco17_names();
        let mut frames = walking_frames(8);
        let wrist = names.iter().position(|n| n == "left_wrist").expect("wrist");
        let elbow = names.iter().position(|n| n == "left_elbow").expect("elbow");
        for f in &mut frames {
            for (k, sd2) in [(wrist, 1.0e4), (elbow, 1.0)] {
                let p = f.keypoints3d[k].as_mut().expect("point");
                p[0] += 60.0;
                f.covariance[k] = Some([sd2, 0.0, 0.0, sd2, 0.0, sd2]);
            }
        }
        let fit =
            fit_skeleton(&Track::new(&names, "mm", 30.0, &frames), TrcAxes::Opensim).expect("fit");
        let moved = |k: usize| {
            let a = Vector3::from(fit.keypoints3d[3][k].expect("fitted"));
            let b = Vector3::from(frames[3].keypoints3d[k].expect("solved"));
            (a - b).norm()
        };
        assert!(
            moved(wrist) > 5.0 * moved(elbow),
            "wrist {} elbow {}",
            moved(wrist),
            moved(elbow)
        );
    }

    #[test]
    fn empty_frames_repeat_the_previous_pose_and_are_reported() {
        let names = coco17_names();
        let mut frames = walking_frames(6);
        frames[2].keypoints3d = vec![None; names.len()];
        frames[2].covariance = vec![None; names.len()];
        let fit =
            fit_skeleton(&Track::new(&names, "mm", 30.0, &frames), TrcAxes::Opensim).expect("fit");
        assert_eq!(fit.report.frames_without_data, vec![2]);
        assert_eq!(fit.poses[2], fit.poses[1]);
        assert!(fit.keypoints3d[2].iter().all(Option::is_none));
    }

    #[test]
    fn a_take_that_never_sees_a_bone_or_has_no_frames_is_refused() {
        let names = coco17_names();
        assert_eq!(
            fit_skeleton(&Track::new(&names, "mm", 30.0, &[]), TrcAxes::Opensim).err(),
            Some(SkeletonError::NoFrames)
        );
        let mut frames = walking_frames(3);
        for k in ["left_ear", "right_ear"] {
            let i = names.iter().position(|n| n == k).expect("ear");
            frames.iter_mut().for_each(|f| f.keypoints3d[i] = None);
        }
        assert_eq!(
            fit_skeleton(&Track::new(&names, "mm", 30.0, &frames), TrcAxes::Opensim).err(),
            Some(SkeletonError::NoBoneData { bone: "neck" })
        );
    }
}
