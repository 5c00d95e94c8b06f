//! BVH (Biovision hierarchy) of a fitted skeleton: the joint tree with its
//! rest offsets (one set of bone lengths for the take, so they are constant by
//! construction), then per frame the root's position and every joint's
//! rotation as `Zrotation Xrotation Yrotation` in degrees, in the character
//! frame (Y up) that `skeleton` fits in.

use std::io::Write;

use nalgebra::Vector3;

use crate::skeleton::{euler_zxy_degrees, FittedSkeleton};

/// A leaf's end site continues its bone by this fraction (viewers draw it).
const END_SITE_FRACTION: f64 = 0.25;
const ROOT_CHANNELS: &str =
    "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation";
const JOINT_CHANNELS: &str = "CHANNELS 3 Zrotation Xrotation Yrotation";

fn vector(v: &Vector3<f64>) -> String {
    format!("{:.6} {:.6} {:.6}", v.x, v.y, v.z)
}

fn write_joint(
    out: &mut impl Write,
    fit: &FittedSkeleton,
    offsets: &[Vector3<f64>],
    index: usize,
    depth: usize,
    order: &mut Vec<usize>,
) -> std::io::Result<()> {
    let joint = &fit.skeleton.joints[index];
    let pad = "\t".repeat(depth);
    let keyword = if joint.parent.is_none() {
        "ROOT"
    } else {
        "JOINT"
    };
    writeln!(out, "{pad}{keyword} {}", joint.name)?;
    writeln!(out, "{pad}{{")?;
    writeln!(out, "{pad}\tOFFSET {}", vector(&offsets[index]))?;
    let channels = if joint.parent.is_none() {
        ROOT_CHANNELS
    } else {
        JOINT_CHANNELS
    };
    writeln!(out, "{pad}\t{channels}")?;
    order.push(index);
    let children: Vec<usize> = (0..fit.skeleton.joints.len())
        .filter(|&c| fit.skeleton.joints[c].parent == Some(index))
        .collect();
    if children.is_empty() {
        let tail = offsets[index]
            .try_normalize(f64::MIN_POSITIVE)
            .unwrap_or_else(|| Vector3::from(joint.direction))
            * offsets[index].norm()
            * END_SITE_FRACTION;
        writeln!(out, "{pad}\tEnd Site")?;
        writeln!(out, "{pad}\t{{")?;
        writeln!(out, "{pad}\t\tOFFSET {}", vector(&tail))?;
        writeln!(out, "{pad}\t}}")?;
    }
    for child in children {
        write_joint(out, fit, offsets, child, depth + 1, order)?;
    }
    writeln!(out, "{pad}}}")
}

/// Writes the fitted skeleton as BVH at `frame_rate`.
pub fn write_bvh(
    out: &mut impl Write,
    fit: &FittedSkeleton,
    frame_rate: f64,
) -> std::io::Result<()> {
    let offsets = fit.offsets();
    let mut order = Vec::with_capacity(offsets.len());
    writeln!(out, "HIERARCHY")?;
    write_joint(out, fit, &offsets, 0, 0, &mut order)?;
    writeln!(out, "MOTION")?;
    writeln!(out, "Frames: {}", fit.poses.len())?;
    writeln!(out, "Frame Time: {:.9}", 1.0 / frame_rate)?;
    for pose in &fit.poses {
        let mut values = Vec::with_capacity(3 + 3 * order.len());
        values.extend([pose.root.x, pose.root.y, pose.root.z]);
        for &joint in &order {
            values.extend(euler_zxy_degrees(&pose.local[joint]));
        }
        let line: Vec<String> = values.iter().map(|v| format!("{v:.6}")).collect();
        writeln!(out, "{}", line.join(" "))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::export::{Track, TrcAxes};
    use crate::schema::FrameOutput;
    use crate::skeleton::fit::tests::{coco17_names, walking_frames};
    use crate::skeleton::fit_skeleton;

    #[test]
    fn the_hierarchy_has_one_offset_per_joint_and_the_motion_one_line_per_frame() {
        let names = coco17_names();
        let frames: Vec<FrameOutput> = walking_frames(5);
        let track = Track::new(&names, "mm", 25.0, &frames);
        let fit = fit_skeleton(&track, TrcAxes::Opensim).expect("fit");
        let mut out = Vec::new();
        write_bvh(&mut out, &fit, 25.0).expect("write");
        let text = String::from_utf8(out).expect("utf8");
        let joints = fit.skeleton.joints.len();
        assert_eq!(text.matches("JOINT ").count() + 1, joints);
        let motion: Vec<&str> = text
            .split("MOTION\n")
            .nth(1)
            .expect("motion")
            .lines()
            .collect();
        assert_eq!(motion[0], "Frames: 5");
        assert_eq!(motion[1], "Frame Time: 0.040000000");
        assert_eq!(motion.len(), 2 + 5);
        assert_eq!(motion[2].split(' ').count(), 3 + 3 * joints);
        assert_eq!(text.matches('{').count(), text.matches('}').count());
    }
}
