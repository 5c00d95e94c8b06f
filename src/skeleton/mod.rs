//! A kinematic skeleton for the body keypoints: the joint tree, its bones and
//! degrees of freedom, forward kinematics, and (in [`fit`]) the fit of one set
//! of bone lengths per take and per-frame joint rotations to the solved 3D
//! keypoints under their covariances.
//!
//! Frames: the skeleton lives in a Y-up "character" frame (the BVH's): the rest
//! pose faces +Z with the arms out along ±X (a T-pose), the person's left on +X.
//! `axes` maps the rig's world frame into it.
//!
//! Joints that sit between keypoints (the pelvis, the thorax, the head's
//! centre) are midpoints; zero-length joints (`Spine`, `Neck`) let the spine and
//! the neck bend apart from the hip and shoulder lines. Knees and elbows are
//! hinges with flexion limits, the one joint limit that is cheap and that the
//! keypoints alone cannot enforce.

pub mod fit;

use nalgebra::{Rotation3, Unit, Vector3};
use thiserror::Error;

pub use fit::{fit_skeleton, FitReport, FittedSkeleton};

/// Kinds of bones: one length each per take.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Bone {
    HipHalf,
    Spine,
    ShoulderHalf,
    Neck,
    EarHalf,
    Nose,
    LeftThigh,
    RightThigh,
    LeftShank,
    RightShank,
    LeftFoot,
    RightFoot,
    LeftUpperArm,
    RightUpperArm,
    LeftForearm,
    RightForearm,
}

/// Every bone, in the order of `FittedSkeleton::bone_lengths`.
pub const BONES: [Bone; 16] = [
    Bone::HipHalf,
    Bone::Spine,
    Bone::ShoulderHalf,
    Bone::Neck,
    Bone::EarHalf,
    Bone::Nose,
    Bone::LeftThigh,
    Bone::RightThigh,
    Bone::LeftShank,
    Bone::RightShank,
    Bone::LeftFoot,
    Bone::RightFoot,
    Bone::LeftUpperArm,
    Bone::RightUpperArm,
    Bone::LeftForearm,
    Bone::RightForearm,
];

/// A place on the body: one keypoint, or the midpoint of two.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Site {
    Keypoint(&'static str),
    Mid(&'static str, &'static str),
}

const PELVIS: Site = Site::Mid("left_hip", "right_hip");
const THORAX: Site = Site::Mid("left_shoulder", "right_shoulder");
const HEAD: Site = Site::Mid("left_ear", "right_ear");

impl Bone {
    pub fn index(self) -> usize {
        BONES.iter().position(|b| *b == self).unwrap_or(0)
    }

    pub fn name(self) -> &'static str {
        match self {
            Bone::HipHalf => "hip_half_width",
            Bone::Spine => "spine",
            Bone::ShoulderHalf => "shoulder_half_width",
            Bone::Neck => "neck",
            Bone::EarHalf => "ear_half_width",
            Bone::Nose => "nose",
            Bone::LeftThigh => "left_thigh",
            Bone::RightThigh => "right_thigh",
            Bone::LeftShank => "left_shank",
            Bone::RightShank => "right_shank",
            Bone::LeftFoot => "left_foot",
            Bone::RightFoot => "right_foot",
            Bone::LeftUpperArm => "left_upper_arm",
            Bone::RightUpperArm => "right_upper_arm",
            Bone::LeftForearm => "left_forearm",
            Bone::RightForearm => "right_forearm",
        }
    }

    /// The two sites whose distance is the bone's length (twice it for the
    /// half widths, which are measured end to end).
    pub fn ends(self) -> (Site, Site, f64) {
        use Site::Keypoint as K;
        match self {
            Bone::HipHalf => (K("left_hip"), K("right_hip"), 0.5),
            Bone::Spine => (PELVIS, THORAX, 1.0),
            Bone::ShoulderHalf => (K("left_shoulder"), K("right_shoulder"), 0.5),
            Bone::Neck => (THORAX, HEAD, 1.0),
            Bone::EarHalf => (K("left_ear"), K("right_ear"), 0.5),
            Bone::Nose => (HEAD, K("nose"), 1.0),
            Bone::LeftThigh => (K("left_hip"), K("left_knee"), 1.0),
            Bone::RightThigh => (K("right_hip"), K("right_knee"), 1.0),
            Bone::LeftShank => (K("left_knee"), K("left_ankle"), 1.0),
            Bone::RightShank => (K("right_knee"), K("right_ankle"), 1.0),
            Bone::LeftFoot => (K("left_ankle"), K("left_foot_index"), 1.0),
            Bone::RightFoot => (K("right_ankle"), K("right_foot_index"), 1.0),
            Bone::LeftUpperArm => (K("left_shoulder"), K("left_elbow"), 1.0),
            Bone::RightUpperArm => (K("right_shoulder"), K("right_elbow"), 1.0),
            Bone::LeftForearm => (K("left_elbow"), K("left_wrist"), 1.0),
            Bone::RightForearm => (K("right_elbow"), K("right_wrist"), 1.0),
        }
    }

    /// The same bone on the other side (itself for the midline).
    pub fn mirror(self) -> Bone {
        match self {
            Bone::LeftThigh => Bone::RightThigh,
            Bone::RightThigh => Bone::LeftThigh,
            Bone::LeftShank => Bone::RightShank,
            Bone::RightShank => Bone::LeftShank,
            Bone::LeftFoot => Bone::RightFoot,
            Bone::RightFoot => Bone::LeftFoot,
            Bone::LeftUpperArm => Bone::RightUpperArm,
            Bone::RightUpperArm => Bone::LeftUpperArm,
            Bone::LeftForearm => Bone::RightForearm,
            Bone::RightForearm => Bone::LeftForearm,
            other => other,
        }
    }
}

/// How a joint may turn relative to its parent.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Dof {
    /// Three rotations (axis-angle parameters).
    Ball,
    /// One rotation about `axis` (parent frame), flexion limited to `[min, max]` radians.
    Hinge { axis: [f64; 3], min: f64, max: f64 },
    /// No rotation (a leaf: its rotation moves nothing).
    Fixed,
}

impl Dof {
    pub fn parameters(self) -> usize {
        match self {
            Dof::Ball => 3,
            Dof::Hinge { .. } => 1,
            Dof::Fixed => 0,
        }
    }
}

/// A joint of the tree: where it sits relative to its parent in the rest pose.
#[derive(Debug, Clone, PartialEq)]
pub struct Joint {
    /// The BVH name.
    pub name: &'static str,
    pub parent: Option<usize>,
    /// Rest direction from the parent (unit, or zero) and the bone giving its length.
    pub direction: [f64; 3],
    pub bone: Option<Bone>,
    pub dof: Dof,
    /// The keypoint it sits on, if any.
    pub marker: Option<&'static str>,
}

/// Knee and elbow flexion range.
const HINGE_MIN_RAD: f64 = -10.0 * std::f64::consts::PI / 180.0;
const HINGE_MAX_RAD: f64 = 160.0 * std::f64::consts::PI / 180.0;
const X: [f64; 3] = [1.0, 0.0, 0.0];
const NEG_X: [f64; 3] = [-1.0, 0.0, 0.0];
const NEG_Y: [f64; 3] = [0.0, -1.0, 0.0];
const Y: [f64; 3] = [0.0, 1.0, 0.0];
const Z: [f64; 3] = [0.0, 0.0, 1.0];
const ZERO: [f64; 3] = [0.0; 3];

fn joint(
    name: &'static str,
    parent: usize,
    direction: [f64; 3],
    bone: Option<Bone>,
    dof: Dof,
    marker: Option<&'static str>,
) -> Joint {
    Joint {
        name,
        parent: Some(parent),
        direction,
        bone,
        dof,
        marker,
    }
}

fn hinge(axis: [f64; 3]) -> Dof {
    Dof::Hinge {
        axis,
        min: HINGE_MIN_RAD,
        max: HINGE_MAX_RAD,
    }
}

/// The body's joint tree, root first, parents before children. Knee flexion
/// turns the shank back (about +X); elbow flexion turns the forearm forward.
fn body_tree() -> Vec<Joint> {
    let root = Joint {
        name: "Hips",
        parent: None,
        direction: ZERO,
        bone: None,
        dof: Dof::Ball,
        marker: None,
    };
    vec![
        root,
        joint(
            "LeftUpLeg",
            0,
            X,
            Some(Bone::HipHalf),
            Dof::Ball,
            Some("left_hip"),
        ),
        joint(
            "LeftLeg",
            1,
            NEG_Y,
            Some(Bone::LeftThigh),
            hinge(X),
            Some("left_knee"),
        ),
        joint(
            "LeftFoot",
            2,
            NEG_Y,
            Some(Bone::LeftShank),
            Dof::Ball,
            Some("left_ankle"),
        ),
        joint(
            "LeftToeBase",
            3,
            Z,
            Some(Bone::LeftFoot),
            Dof::Fixed,
            Some("left_foot_index"),
        ),
        joint(
            "RightUpLeg",
            0,
            NEG_X,
            Some(Bone::HipHalf),
            Dof::Ball,
            Some("right_hip"),
        ),
        joint(
            "RightLeg",
            5,
            NEG_Y,
            Some(Bone::RightThigh),
            hinge(X),
            Some("right_knee"),
        ),
        joint(
            "RightFoot",
            6,
            NEG_Y,
            Some(Bone::RightShank),
            Dof::Ball,
            Some("right_ankle"),
        ),
        joint(
            "RightToeBase",
            7,
            Z,
            Some(Bone::RightFoot),
            Dof::Fixed,
            Some("right_foot_index"),
        ),
        joint("Spine", 0, ZERO, None, Dof::Ball, None),
        joint("Chest", 9, Y, Some(Bone::Spine), Dof::Ball, None),
        joint("Neck", 10, ZERO, None, Dof::Ball, None),
        joint("Head", 11, Y, Some(Bone::Neck), Dof::Ball, None),
        joint("Nose", 12, Z, Some(Bone::Nose), Dof::Fixed, Some("nose")),
        joint(
            "LeftEar",
            12,
            X,
            Some(Bone::EarHalf),
            Dof::Fixed,
            Some("left_ear"),
        ),
        joint(
            "RightEar",
            12,
            NEG_X,
            Some(Bone::EarHalf),
            Dof::Fixed,
            Some("right_ear"),
        ),
        joint(
            "LeftArm",
            10,
            X,
            Some(Bone::ShoulderHalf),
            Dof::Ball,
            Some("left_shoulder"),
        ),
        joint(
            "LeftForeArm",
            16,
            X,
            Some(Bone::LeftUpperArm),
            hinge(NEG_Y),
            Some("left_elbow"),
        ),
        joint(
            "LeftHand",
            17,
            X,
            Some(Bone::LeftForearm),
            Dof::Fixed,
            Some("left_wrist"),
        ),
        joint(
            "RightArm",
            10,
            NEG_X,
            Some(Bone::ShoulderHalf),
            Dof::Ball,
            Some("right_shoulder"),
        ),
        joint(
            "RightForeArm",
            19,
            NEG_X,
            Some(Bone::RightUpperArm),
            hinge(Y),
            Some("right_elbow"),
        ),
        joint(
            "RightHand",
            20,
            NEG_X,
            Some(Bone::RightForearm),
            Dof::Fixed,
            Some("right_wrist"),
        ),
    ]
}

/// Keypoints the skeleton cannot do without.
pub const REQUIRED_KEYPOINTS: [&str; 12] = [
    "left_hip",
    "right_hip",
    "left_knee",
    "right_knee",
    "left_ankle",
    "right_ankle",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
];

#[derive(Debug, Error, PartialEq)]
pub enum SkeletonError {
    #[error("the skeleton needs the keypoint `{name}`, which the joints do not include")]
    MissingKeypoint { name: &'static str },
    #[error("no frame sees both ends of the {bone} (nor of its mirror image)")]
    NoBoneData { bone: &'static str },
    #[error("the take has no frames")]
    NoFrames,
    #[error("frame {frame}: {got} keypoints for {joints} joints")]
    Ragged {
        frame: usize,
        got: usize,
        joints: usize,
    },
}

/// The joint tree for a set of keypoint names, and where each marker is.
#[derive(Debug, Clone, PartialEq)]
pub struct Skeleton {
    pub joints: Vec<Joint>,
    /// Per joint, the index of its marker in the keypoint list.
    pub marker_index: Vec<Option<usize>>,
}

impl Skeleton {
    /// The body tree for these keypoints: leaves whose keypoint is absent are
    /// dropped; the head is kept only with both ears and the nose.
    pub fn for_keypoints(names: &[String]) -> Result<Skeleton, SkeletonError> {
        let index_of = |name: &str| names.iter().position(|n| n == name);
        if let Some(name) = REQUIRED_KEYPOINTS.iter().find(|n| index_of(n).is_none()) {
            return Err(SkeletonError::MissingKeypoint { name });
        }
        let has_head = ["nose", "left_ear", "right_ear"]
            .iter()
            .all(|n| index_of(n).is_some());
        let tree = body_tree();
        let keep: Vec<bool> = tree
            .iter()
            .map(|j| match j.name {
                "Neck" | "Head" | "Nose" | "LeftEar" | "RightEar" => has_head,
                _ if j.dof == Dof::Fixed => j.marker.and_then(index_of).is_some(),
                _ => true,
            })
            .collect();
        let mut new_index = vec![None; tree.len()];
        let mut joints = Vec::new();
        for (old, mut j) in tree.into_iter().enumerate() {
            if !keep[old] {
                continue;
            }
            j.parent = j.parent.and_then(|p| new_index[p]);
            new_index[old] = Some(joints.len());
            joints.push(j);
        }
        // A ball joint without children moves nothing: make it a leaf.
        for i in 0..joints.len() {
            let has_child = joints.iter().any(|c| c.parent == Some(i));
            if !has_child && joints[i].parent.is_some() {
                joints[i].dof = Dof::Fixed;
            }
        }
        let marker_index = joints.iter().map(|j| j.marker.and_then(index_of)).collect();
        Ok(Skeleton {
            joints,
            marker_index,
        })
    }

    /// Bones this tree uses.
    pub fn bones(&self) -> Vec<Bone> {
        BONES
            .iter()
            .copied()
            .filter(|b| self.joints.iter().any(|j| j.bone == Some(*b)))
            .collect()
    }

    /// Rotation parameters in all (the root's position not included).
    pub fn rotation_parameters(&self) -> usize {
        self.joints.iter().map(|j| j.dof.parameters()).sum()
    }

    /// Each joint's offset from its parent in the rest pose.
    pub fn offsets(&self, lengths: &[f64; BONES.len()]) -> Vec<Vector3<f64>> {
        self.joints
            .iter()
            .map(|j| Vector3::from(j.direction) * j.bone.map_or(0.0, |b| lengths[b.index()]))
            .collect()
    }
}

/// One frame's pose: the root's position and every joint's rotation relative
/// to its parent (identity for leaves).
#[derive(Debug, Clone, PartialEq)]
pub struct Pose {
    pub root: Vector3<f64>,
    pub local: Vec<Rotation3<f64>>,
}

impl Pose {
    pub fn rest(joints: usize) -> Pose {
        Pose {
            root: Vector3::zeros(),
            local: vec![Rotation3::identity(); joints],
        }
    }
}

/// Every joint's position and rotation in the character frame.
pub fn forward_kinematics(
    skeleton: &Skeleton,
    offsets: &[Vector3<f64>],
    pose: &Pose,
) -> (Vec<Vector3<f64>>, Vec<Rotation3<f64>>) {
    let n = skeleton.joints.len();
    let mut position = Vec::with_capacity(n);
    let mut global = Vec::with_capacity(n);
    for (i, joint) in skeleton.joints.iter().enumerate() {
        match joint.parent {
            None => {
                position.push(pose.root + offsets[i]);
                global.push(pose.local[i]);
            }
            Some(p) => {
                position.push(position[p] + global[p] * offsets[i]);
                global.push(global[p] * pose.local[i]);
            }
        }
    }
    (position, global)
}

/// The rotation of a hinge by `angle` about its axis.
pub fn hinge_rotation(axis: [f64; 3], angle: f64) -> Rotation3<f64> {
    Rotation3::from_axis_angle(&Unit::new_normalize(Vector3::from(axis)), angle)
}

/// BVH `Zrotation Xrotation Yrotation` angles in degrees: `R = Rz(z)·Rx(x)·Ry(y)`.
pub fn euler_zxy_degrees(r: &Rotation3<f64>) -> [f64; 3] {
    let m = r.matrix();
    let sx = m[(2, 1)].clamp(-1.0, 1.0);
    let x = sx.asin();
    let (z, y) = if x.cos() > 1e-9 {
        ((-m[(0, 1)]).atan2(m[(1, 1)]), (-m[(2, 0)]).atan2(m[(2, 2)]))
    } else {
        // Gimbal lock: only z ± y is defined; put it all in z.
        (m[(1, 0)].atan2(m[(0, 0)]), 0.0)
    };
    [z.to_degrees(), x.to_degrees(), y.to_degrees()]
}

/// The COCO-17 keypoint names (tests).
#[cfg(test)]
pub(crate) fn coco17_names() -> Vec<String> {
    [
        "nose",
        "left_eye",
        "right_eye",
        "left_ear",
        "right_ear",
        "left_shoulder",
        "right_shoulder",
        "left_elbow",
        "right_elbow",
        "left_wrist",
        "right_wrist",
        "left_hip",
        "right_hip",
        "left_knee",
        "right_knee",
        "left_ankle",
        "right_ankle",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn euler_angles_compose_back_to_the_rotation() {
        for (ax, ay, az) in [(0.3, -1.2, 2.0), (1.5, 0.2, -0.4), (-0.7, 3.0, 0.1)] {
            let r = Rotation3::from_euler_angles(ax, ay, az);
            let [z, x, y] = euler_zxy_degrees(&r);
            let back = Rotation3::from_axis_angle(&Vector3::z_axis(), z.to_radians())
                * Rotation3::from_axis_angle(&Vector3::x_axis(), x.to_radians())
                * Rotation3::from_axis_angle(&Vector3::y_axis(), y.to_radians());
            assert!((back.matrix() - r.matrix()).norm() < 1e-12);
        }
        // Gimbal lock (x = 90°) still composes back.
        let r = Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::FRAC_PI_2)
            * Rotation3::from_axis_angle(&Vector3::y_axis(), 0.4);
        let [z, x, y] = euler_zxy_degrees(&r);
        let back = Rotation3::from_axis_angle(&Vector3::z_axis(), z.to_radians())
            * Rotation3::from_axis_angle(&Vector3::x_axis(), x.to_radians())
            * Rotation3::from_axis_angle(&Vector3::y_axis(), y.to_radians());
        assert!((back.matrix() - r.matrix()).norm() < 1e-9);
    }

    #[test]
    fn coco17_has_no_toes_and_blazepose_names_keep_them() {
        let coco = Skeleton::for_keypoints(&coco17_names()).expect("coco");
        assert!(coco.joints.iter().all(|j| j.name != "LeftToeBase"));
        assert_eq!(
            coco.joints
                .iter()
                .find(|j| j.name == "LeftFoot")
                .map(|j| j.dof),
            Some(Dof::Fixed),
            "the ankle has nothing to turn"
        );
        let mut names = coco17_names();
        names.push("left_foot_index".into());
        let with_toe = Skeleton::for_keypoints(&names).expect("toe");
        assert!(with_toe.joints.iter().any(|j| j.name == "LeftToeBase"));
        assert!(with_toe.joints.iter().all(|j| j.name != "RightToeBase"));
        for (i, j) in with_toe.joints.iter().enumerate() {
            assert!(j.parent.is_none_or(|p| p < i), "parents come first");
        }
    }

    #[test]
    fn a_missing_limb_keypoint_is_refused() {
        let names: Vec<String> = coco17_names()
            .into_iter()
            .filter(|n| n != "left_wrist")
            .collect();
        assert_eq!(
            Skeleton::for_keypoints(&names),
            Err(SkeletonError::MissingKeypoint { name: "left_wrist" })
        );
    }

    #[test]
    fn the_rest_pose_is_a_t_pose_with_the_left_side_on_plus_x() {
        let skeleton = Skeleton::for_keypoints(&coco17_names()).expect("coco");
        let mut lengths = [0.0; BONES.len()];
        for b in BONES {
            lengths[b.index()] = 1.0 + b.index() as f64;
        }
        let offsets = skeleton.offsets(&lengths);
        let (position, _) =
            forward_kinematics(&skeleton, &offsets, &Pose::rest(skeleton.joints.len()));
        let at = |name: &str| {
            let i = skeleton
                .joints
                .iter()
                .position(|j| j.name == name)
                .expect(name);
            position[i]
        };
        assert!(at("LeftHand").x > at("LeftArm").x && at("RightHand").x < 0.0);
        assert!(at("LeftFoot").y < at("LeftLeg").y && at("Head").y > at("Chest").y);
        let thigh = (at("LeftLeg") - at("LeftUpLeg")).norm();
        assert!((thigh - lengths[Bone::LeftThigh.index()]).abs() < 1e-12);
    }
}
