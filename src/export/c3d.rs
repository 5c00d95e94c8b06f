//! C3D files (Visual3D, Mokka, OpenSim's importers): one point per joint in the
//! world frame, float data, the reprojection error as the point residual (−1
//! where the joint is null), and one analog channel per joint with the largest
//! standard deviation of its covariance.
//!
//! Layout (C3D.org's "C3D file format" manual): a 512-byte header block, the
//! parameter section from block 2 (groups `POINT`, `ANALOG`, `TRIAL`,
//! `MANUFACTURER`), then per frame the points (X, Y, Z, residual word as
//! float32) followed by the analog samples (float32), little-endian (Intel).

use std::io::Write;

use thiserror::Error;

use super::{largest_sd, Track};

/// C3D blocks are 512 bytes.
const BLOCK_BYTES: usize = 512;
/// The key byte of the header and of the parameter section.
const C3D_KEY: u8 = 0x50;
/// Processor type 84: Intel (little-endian).
const PROCESSOR_INTEL: u8 = 84;
/// Parameter data types.
const TYPE_CHAR: i8 = -1;
const TYPE_INT16: i8 = 2;
const TYPE_FLOAT: i8 = 4;
/// Residual resolution in pixels: `POINT:SCALE` is minus this (float data).
/// The residual byte holds 0..=255 steps, so errors clamp at 63.75 px.
pub const RESIDUAL_STEP_PX: f64 = 0.25;
/// The residual byte's largest value.
const RESIDUAL_MAX_STEPS: f64 = 255.0;
/// Bits 8..=14 of the residual word mark the cameras that saw the point.
const CAMERA_MASK_BITS: usize = 7;
/// The header's frame fields are 16-bit.
pub const MAX_FRAMES: usize = u16::MAX as usize;
/// `POINT:USED` and `ANALOG:USED` are 16-bit.
const MAX_POINTS: usize = i16::MAX as usize;
/// A C3D name or label is at most this long (one byte of length, and readers' limits).
const MAX_LABEL_CHARS: usize = 32;

#[derive(Debug, Error)]
pub enum C3dError {
    #[error("C3D holds at most {MAX_FRAMES} frames; the take has {frames}")]
    TooManyFrames { frames: usize },
    #[error("C3D holds at most {MAX_POINTS} points; the take has {points}")]
    TooManyPoints { points: usize },
    #[error("the frame rate must be positive and finite, got {rate}")]
    BadRate { rate: f64 },
    #[error("frame {frame}: {got} keypoints for {joints} joints")]
    Ragged {
        frame: usize,
        got: usize,
        joints: usize,
    },
    #[error("{0}")]
    Io(#[from] std::io::Error),
}

/// One parameter's value.
enum Value {
    Int16(Vec<i16>),
    Float(Vec<f32>),
    /// Fixed-width, space-padded strings (dimensions `[width, count]`).
    Strings(Vec<String>),
    /// One string (dimension `[len]`).
    Text(String),
}

struct Parameter {
    name: &'static str,
    value: Value,
    description: &'static str,
}

struct Group {
    name: &'static str,
    description: &'static str,
    parameters: Vec<Parameter>,
}

fn param(name: &'static str, value: Value, description: &'static str) -> Parameter {
    Parameter {
        name,
        value,
        description,
    }
}

/// A C3D label: ASCII, at most 32 characters (others replaced by `_`).
fn c3d_label(name: &str) -> String {
    name.chars()
        .map(|c| if c.is_ascii_graphic() { c } else { '_' })
        .take(MAX_LABEL_CHARS)
        .collect()
}

impl Value {
    fn type_code(&self) -> i8 {
        match self {
            Value::Int16(_) => TYPE_INT16,
            Value::Float(_) => TYPE_FLOAT,
            Value::Strings(_) | Value::Text(_) => TYPE_CHAR,
        }
    }

    /// Dimensions and data bytes.
    fn encode(&self) -> (Vec<u8>, Vec<u8>) {
        match self {
            Value::Int16(v) if v.len() == 1 => (Vec::new(), v[0].to_le_bytes().to_vec()),
            Value::Int16(v) => (
                vec![v.len() as u8],
                v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ),
            Value::Float(v) if v.len() == 1 => (Vec::new(), v[0].to_le_bytes().to_vec()),
            Value::Float(v) => (
                vec![v.len() as u8],
                v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ),
            Value::Text(s) => (vec![s.len().max(1) as u8], padded(s, s.len().max(1))),
            Value::Strings(items) => {
                let width = items.iter().map(String::len).max().unwrap_or(1).max(1);
                let dims = vec![width as u8, items.len() as u8];
                (dims, items.iter().flat_map(|s| padded(s, width)).collect())
            }
        }
    }
}

fn padded(text: &str, width: usize) -> Vec<u8> {
    let mut bytes: Vec<u8> = text.bytes().take(width).collect();
    bytes.resize(width, b' ');
    bytes
}

/// The parameter section's records, group ids from 1.
fn parameter_records(groups: &[Group]) -> Vec<u8> {
    let mut out = Vec::new();
    for (index, group) in groups.iter().enumerate() {
        let id = (index + 1) as i8;
        push_record(&mut out, group.name, -id, &[], group.description);
        for p in &group.parameters {
            let (dims, data) = p.value.encode();
            let mut body = vec![p.value.type_code() as u8, dims.len() as u8];
            body.extend(&dims);
            body.extend(&data);
            push_record(&mut out, p.name, id, &body, p.description);
        }
    }
    out
}

/// Name length, id, name, offset to the next record, body, description.
fn push_record(out: &mut Vec<u8>, name: &str, id: i8, body: &[u8], description: &str) {
    out.push(name.len() as u8);
    out.push(id as u8);
    out.extend(name.as_bytes());
    // From the offset field itself to the next record.
    let offset = 2 + body.len() + 1 + description.len();
    out.extend((offset as i16).to_le_bytes());
    out.extend(body);
    out.push(description.len() as u8);
    out.extend(description.as_bytes());
}

/// Blocks the parameter section needs (its 4-byte header included) with
/// `DATA_START` written as `data_start`.
fn parameter_blocks(groups: &[Group]) -> usize {
    (4 + parameter_records(groups).len()).div_ceil(BLOCK_BYTES)
}

/// The residual word of one point: reprojection error in `RESIDUAL_STEP_PX`
/// steps in the low byte, the first 7 cameras that saw it in bits 8..=14.
fn residual_word(error_px: Option<f64>, cameras_seen: &[usize]) -> f32 {
    let steps = error_px
        .filter(|e| e.is_finite() && *e >= 0.0)
        .map_or(0.0, |e| {
            (e / RESIDUAL_STEP_PX).round().min(RESIDUAL_MAX_STEPS)
        });
    let mask: u16 = cameras_seen
        .iter()
        .filter(|&&c| c < CAMERA_MASK_BITS)
        .fold(0, |m, &c| m | (1 << (8 + c)));
    f32::from(mask) + steps as f32
}

/// The groups of a take's file; `data_start` is the first data block.
fn groups(track: &Track, data_start: usize) -> Vec<Group> {
    let labels: Vec<String> = track.joints.iter().map(|j| c3d_label(j)).collect();
    let sd_labels: Vec<String> = track
        .joints
        .iter()
        .map(|j| c3d_label(&format!("{j}_sd")))
        .collect();
    let n = track.joints.len();
    let frames = track.frames.len();
    let rate = track.frame_rate as f32;
    let units = if track.units == "unknown" {
        ""
    } else {
        track.units
    };
    vec![
        Group {
            name: "POINT",
            description: "3D keypoints",
            parameters: vec![
                param("USED", Value::Int16(vec![n as i16]), "points per frame"),
                param(
                    "SCALE",
                    Value::Float(vec![-(RESIDUAL_STEP_PX as f32)]),
                    "float data; residual step in pixels",
                ),
                param("RATE", Value::Float(vec![rate]), "frames per second"),
                param(
                    "DATA_START",
                    Value::Int16(vec![data_start as i16]),
                    "first data block",
                ),
                param("FRAMES", Value::Int16(vec![frames as u16 as i16]), "frames"),
                param("LABELS", Value::Strings(labels), "joint names"),
                param(
                    "DESCRIPTIONS",
                    Value::Strings(track.joints.iter().map(|_| "keypoint".into()).collect()),
                    "",
                ),
                param("UNITS", Value::Text(units.into()), "world units of the rig"),
            ],
        },
        Group {
            name: "ANALOG",
            description: "largest standard deviation of each joint",
            parameters: vec![
                param("USED", Value::Int16(vec![n as i16]), "channels"),
                param("RATE", Value::Float(vec![rate]), "samples per second"),
                param("GEN_SCALE", Value::Float(vec![1.0]), ""),
                param("SCALE", Value::Float(vec![1.0; n]), ""),
                param("OFFSET", Value::Int16(vec![0; n]), ""),
                param("LABELS", Value::Strings(sd_labels), ""),
                param(
                    "DESCRIPTIONS",
                    Value::Strings(
                        track
                            .joints
                            .iter()
                            .map(|_| "largest sd of the covariance, 0 if null".into())
                            .collect(),
                    ),
                    "",
                ),
                param(
                    "UNITS",
                    Value::Strings(vec![units.to_string(); n]),
                    "world units of the rig",
                ),
            ],
        },
        Group {
            name: "TRIAL",
            description: "",
            parameters: vec![
                param(
                    "ACTUAL_START_FIELD",
                    Value::Int16(vec![1, 0]),
                    "first frame",
                ),
                param(
                    "ACTUAL_END_FIELD",
                    Value::Int16(vec![frames as u16 as i16, 0]),
                    "last frame",
                ),
            ],
        },
        Group {
            name: "MANUFACTURER",
            description: "",
            parameters: vec![
                param("COMPANY", Value::Text("upose3d".into()), ""),
                param(
                    "SOFTWARE",
                    Value::Text(format!("upose3d {}", env!("CARGO_PKG_VERSION"))),
                    "",
                ),
            ],
        },
    ]
}

fn header(points: usize, analog: usize, frames: usize, rate: f64, data_start: usize) -> Vec<u8> {
    let mut h = vec![0u8; BLOCK_BYTES];
    h[0] = 2;
    h[1] = C3D_KEY;
    let mut word = |index: usize, value: u16| {
        h[2 * index..2 * index + 2].copy_from_slice(&value.to_le_bytes())
    };
    word(1, points as u16);
    word(2, analog as u16);
    word(3, 1);
    word(4, frames as u16);
    word(5, 0);
    word(8, data_start as u16);
    word(9, 1);
    h[12..16].copy_from_slice(&(-(RESIDUAL_STEP_PX as f32)).to_le_bytes());
    h[20..24].copy_from_slice(&(rate as f32).to_le_bytes());
    h
}

/// Writes the take as C3D.
pub fn write_c3d(out: &mut impl Write, track: &Track) -> Result<(), C3dError> {
    let (n, frames) = (track.joints.len(), track.frames.len());
    if frames > MAX_FRAMES {
        return Err(C3dError::TooManyFrames { frames });
    }
    if n > MAX_POINTS {
        return Err(C3dError::TooManyPoints { points: n });
    }
    if !(track.frame_rate.is_finite() && track.frame_rate > 0.0) {
        return Err(C3dError::BadRate {
            rate: track.frame_rate,
        });
    }
    if let Some((frame, f)) = track
        .frames
        .iter()
        .enumerate()
        .find(|(_, f)| f.keypoints3d.len() != n)
    {
        return Err(C3dError::Ragged {
            frame,
            got: f.keypoints3d.len(),
            joints: n,
        });
    }
    // DATA_START depends on the parameter section's size, which does not
    // depend on DATA_START's value (a fixed-size int16).
    let data_start = 2 + parameter_blocks(&groups(track, 0));
    let groups = groups(track, data_start);
    out.write_all(&header(n, n, frames, track.frame_rate, data_start))?;
    let records = parameter_records(&groups);
    let blocks = data_start - 2;
    let mut section = vec![1, C3D_KEY, blocks as u8, PROCESSOR_INTEL];
    section.extend(records);
    section.resize(blocks * BLOCK_BYTES, 0);
    out.write_all(&section)?;
    let camera_index = |name: &String| track.cameras.iter().position(|c| c == name);
    for frame in track.frames {
        let mut bytes = Vec::with_capacity(n * 20);
        for k in 0..n {
            let values = match frame.keypoints3d[k] {
                Some([x, y, z]) => {
                    let seen: Vec<usize> = frame
                        .views_used
                        .get(k)
                        .map(|v| v.iter().filter_map(camera_index).collect())
                        .unwrap_or_default();
                    let error = frame.reprojection_error_px.get(k).copied().flatten();
                    [x as f32, y as f32, z as f32, residual_word(error, &seen)]
                }
                None => [0.0, 0.0, 0.0, -1.0],
            };
            bytes.extend(values.iter().flat_map(|v| v.to_le_bytes()));
        }
        for k in 0..n {
            let sd = match (
                frame.keypoints3d[k],
                frame.covariance.get(k).copied().flatten(),
            ) {
                (Some(_), Some(c)) => largest_sd(&c),
                _ => 0.0,
            };
            bytes.extend((sd as f32).to_le_bytes());
        }
        out.write_all(&bytes)?;
    }
    // Pad the data to whole blocks, as some readers expect.
    let data_bytes = frames * n * 20;
    let pad = data_bytes.div_ceil(BLOCK_BYTES) * BLOCK_BYTES - data_bytes;
    out.write_all(&vec![0u8; pad])?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::export::tests::frame;

    fn read_f32(bytes: &[u8], at: usize) -> f32 {
        f32::from_le_bytes([bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]])
    }

    fn read_u16(bytes: &[u8], at: usize) -> u16 {
        u16::from_le_bytes([bytes[at], bytes[at + 1]])
    }

    fn written(track: &Track) -> Vec<u8> {
        let mut out = Vec::new();
        write_c3d(&mut out, track).expect("write");
        out
    }

    #[test]
    fn the_header_states_points_frames_rate_and_where_the_data_starts() {
        let joints = vec!["nose".to_string(), "left_hip".to_string()];
        let frames = vec![
            frame(vec![Some([1.0, 2.0, 3.0]), None]),
            frame(vec![Some([4.0, 5.0, 6.0]), Some([7.0, 8.0, 9.0])]),
        ];
        let track = Track::new(&joints, "mm", 50.0, &frames);
        let bytes = written(&track);
        assert_eq!((bytes[0], bytes[1]), (2, C3D_KEY));
        assert_eq!(read_u16(&bytes, 2), 2, "points");
        assert_eq!(read_u16(&bytes, 4), 2, "analog per frame");
        assert_eq!((read_u16(&bytes, 6), read_u16(&bytes, 8)), (1, 2));
        assert_eq!(read_f32(&bytes, 20), 50.0);
        let data_start = read_u16(&bytes, 16) as usize;
        assert_eq!(bytes[512 + 1], C3D_KEY);
        assert_eq!(bytes[512 + 2] as usize, data_start - 2);
        let data = (data_start - 1) * BLOCK_BYTES;
        // frame 1: nose, then the null hip (residual −1), then 2 analog values.
        assert_eq!(read_f32(&bytes, data + 8), 3.0);
        assert_eq!(read_f32(&bytes, data + 16 + 12), -1.0);
        assert_eq!(read_f32(&bytes, data + 40), 4.0);
        assert_eq!(bytes.len() % BLOCK_BYTES, 0);
    }

    #[test]
    fn the_residual_word_holds_the_error_in_quarter_pixels_and_the_cameras() {
        assert_eq!(residual_word(Some(2.6), &[]), 10.0);
        assert_eq!(residual_word(Some(1000.0), &[]), 255.0);
        assert_eq!(residual_word(Some(0.0), &[0, 2]), (256 + 1024) as f32);
        assert_eq!(
            residual_word(None, &[9]),
            0.0,
            "an eighth camera has no bit"
        );
    }

    #[test]
    fn parameter_records_chain_by_their_offsets_to_the_last_one() {
        let joints = vec!["a".to_string()];
        let frames = vec![frame(vec![None])];
        let records = parameter_records(&groups(&Track::new(&joints, "m", 30.0, &frames), 3));
        let (mut at, mut names) = (0, Vec::new());
        while at < records.len() {
            let len = records[at] as usize;
            names.push(String::from_utf8_lossy(&records[at + 2..at + 2 + len]).into_owned());
            let offset_at = at + 2 + len;
            let offset = i16::from_le_bytes([records[offset_at], records[offset_at + 1]]);
            at = offset_at + offset as usize;
        }
        assert_eq!(at, records.len());
        assert!(names.contains(&"LABELS".to_string()) && names.contains(&"POINT".to_string()));
    }

    #[test]
    fn too_many_frames_ragged_frames_and_a_bad_rate_are_refused() {
        let joints = vec!["a".to_string(), "b".to_string()];
        let ragged = vec![frame(vec![None])];
        let err = write_c3d(&mut Vec::new(), &Track::new(&joints, "m", 30.0, &ragged));
        assert!(matches!(err, Err(C3dError::Ragged { frame: 0, .. })));
        let frames = vec![frame(vec![None, None])];
        let err = write_c3d(&mut Vec::new(), &Track::new(&joints, "m", 0.0, &frames));
        assert!(matches!(err, Err(C3dError::BadRate { .. })));
        let many = vec![frame(vec![None, None]); MAX_FRAMES + 1];
        let err = write_c3d(&mut Vec::new(), &Track::new(&joints, "m", 30.0, &many));
        assert!(matches!(err, Err(C3dError::TooManyFrames { .. })));
    }
}
