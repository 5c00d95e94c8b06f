//! TRC marker files (OpenSim, Pose2Sim): tab-separated, `PathFileType 4`.

use std::io::Write;

use crate::schema::FrameOutput;

/// Axes of the exported files (TRC, BVH).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum TrcAxes {
    /// OpenSim's Y-up frame as Pose2Sim writes it: (X, Y, Z) = world (y, z, x).
    Opensim,
    /// The calibration's world frame unchanged.
    World,
}

/// Writes a TRC marker file (tab-separated, `PathFileType 4`); missing points are empty.
pub fn write_trc(
    out: &mut impl Write,
    file_name: &str,
    joints: &[String],
    frames: &[FrameOutput],
    rate: f64,
    units: &str,
    axes: TrcAxes,
) -> std::io::Result<()> {
    writeln!(out, "PathFileType\t4\t(X/Y/Z)\t{file_name}")?;
    writeln!(out, "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames")?;
    let n = frames.len();
    writeln!(
        out,
        "{rate}\t{rate}\t{n}\t{}\t{units}\t{rate}\t1\t{n}",
        joints.len()
    )?;
    let names: Vec<String> = joints.iter().map(|j| format!("{j}\t\t")).collect();
    writeln!(
        out,
        "Frame#\tTime\t{}",
        names.join("\t").trim_end_matches('\t')
    )?;
    let axes_row: Vec<String> = (1..=joints.len())
        .map(|i| format!("X{i}\tY{i}\tZ{i}"))
        .collect();
    writeln!(out, "\t\t{}", axes_row.join("\t"))?;
    writeln!(out)?;
    for (t, frame) in frames.iter().enumerate() {
        write!(out, "{}\t{}", t + 1, t as f64 / rate)?;
        for point in &frame.keypoints3d {
            match point {
                Some([x, y, z]) => {
                    let [a, b, c] = match axes {
                        TrcAxes::Opensim => [*y, *z, *x],
                        TrcAxes::World => [*x, *y, *z],
                    };
                    write!(out, "\t{a}\t{b}\t{c}")?;
                }
                None => write!(out, "\t\t\t")?,
            }
        }
        writeln!(out)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::export::tests::frame;

    #[test]
    fn trc_files_have_the_opensim_header_and_empty_cells_for_missing_points() {
        let joints = vec!["nose".to_string(), "left_hip".to_string()];
        let frames = vec![
            frame(vec![Some([1.0, 2.0, 3.0]), None]),
            frame(vec![Some([4.0, 5.0, 6.0]), Some([7.0, 8.0, 9.0])]),
        ];
        let mut out = Vec::new();
        write_trc(
            &mut out,
            "take.trc",
            &joints,
            &frames,
            60.0,
            "m",
            TrcAxes::Opensim,
        )
        .expect("write");
        let text = String::from_utf8(out).expect("utf8");
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], "PathFileType\t4\t(X/Y/Z)\ttake.trc");
        assert_eq!(lines[2], "60\t60\t2\t2\tm\t60\t1\t2");
        assert_eq!(lines[3], "Frame#\tTime\tnose\t\t\tleft_hip");
        assert_eq!(lines[4], "\t\tX1\tY1\tZ1\tX2\tY2\tZ2");
        assert_eq!(lines[5], "");
        // OpenSim axes: (X, Y, Z) = world (y, z, x).
        assert_eq!(lines[6], "1\t0\t2\t3\t1\t\t\t");
        assert_eq!(lines[7].split('\t').count(), 8);
        assert!(lines[7].starts_with("2\t0.016666"));
    }
}
