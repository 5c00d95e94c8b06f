//! The held-out synthetic sets the toolkit writes (`upose3d-synthetic-bench-v1`,
//! `training/scripts/make_bench_sets.py`): cameras, raw-pixel 2D with sigma per frame,
//! ground-truth 3D and the corruption bits of every observation.

use std::collections::BTreeMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::EvalError;
use crate::camera::CameraSpec;
use crate::schema::{FrameInput, Method, TriangulateOptions, TriangulateRequest};

/// The `format` of a benchmark file.
pub const BENCH_FORMAT: &str = "upose3d-synthetic-bench-v1";
/// The group of joints no corruption touched in any view.
pub const NOISE_ONLY: &str = "noise_only";

/// One benchmark file.
#[derive(Debug, Deserialize)]
pub struct BenchSet {
    pub format: String,
    pub units: String,
    pub joints: Vec<String>,
    /// The frame of every clip that is scored.
    pub centre_frame: usize,
    /// Corruption name → its bit in `labels`.
    pub corruption_bits: BTreeMap<String, u32>,
    pub samples: Vec<BenchSample>,
    /// How the file was made (script, seed, split, …), copied into reports.
    #[serde(default)]
    pub generator: serde_json::Value,
    #[serde(skip)]
    pub path: PathBuf,
}

/// One clip of one motion seen by one random rig.
#[derive(Debug, Deserialize)]
pub struct BenchSample {
    pub id: usize,
    pub cameras: Vec<CameraSpec>,
    /// `/v1/triangulate` frames: keypoints and sigma per view, raw pixels.
    pub frames: Vec<FrameInput>,
    /// `[frame][joint]` ground truth, mm.
    pub joints3d_mm: Vec<Vec<[f64; 3]>>,
    /// `[frame][view][joint]` corruption bits.
    pub labels: Vec<Vec<Vec<u32>>>,
}

impl BenchSet {
    /// Reads and checks a benchmark file.
    pub fn read(path: &Path) -> Result<Self, EvalError> {
        let bytes = std::fs::read(path).map_err(|source| EvalError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let mut set: BenchSet =
            serde_json::from_slice(&bytes).map_err(|e| EvalError::invalid(path, e.to_string()))?;
        set.path = path.to_path_buf();
        set.check()?;
        Ok(set)
    }

    fn check(&self) -> Result<(), EvalError> {
        let bad = |reason: String| Err(EvalError::invalid(&self.path, reason));
        if self.format != BENCH_FORMAT {
            return bad(format!(
                "format `{}`, expected `{BENCH_FORMAT}`",
                self.format
            ));
        }
        if self.samples.is_empty() {
            return bad("no samples".into());
        }
        let joints = self.joints.len();
        for s in &self.samples {
            let frames = s.frames.len();
            let views = s.cameras.len();
            let shaped = s.joints3d_mm.len() == frames
                && s.labels.len() == frames
                && self.centre_frame < frames
                && s.joints3d_mm.iter().all(|f| f.len() == joints)
                && s.labels
                    .iter()
                    .all(|f| f.len() == views && f.iter().all(|v| v.len() == joints))
                && s.frames.iter().all(|f| f.views.len() == views);
            if !shaped {
                return bad(format!("sample {} has inconsistent shapes", s.id));
            }
        }
        Ok(())
    }

    /// Views per sample (the first sample's; the toolkit writes one count per file).
    pub fn views(&self) -> usize {
        self.samples.first().map_or(0, |s| s.cameras.len())
    }

    /// Frames stored per sample.
    pub fn clip_frames(&self) -> usize {
        self.samples.first().map_or(0, |s| s.frames.len())
    }

    /// The `window` frames centred on the scored frame, and the scored frame's index
    /// within them.
    pub fn window_around_centre(&self, window: usize) -> Result<(Range<usize>, usize), EvalError> {
        let half = window / 2;
        let start = self.centre_frame.checked_sub(half);
        match start {
            Some(start) if start + window <= self.clip_frames() => {
                Ok((start..start + window, self.centre_frame - start))
            }
            _ => Err(EvalError::invalid(
                &self.path,
                format!(
                    "a window of {window} frames around frame {} does not fit the {} stored frames",
                    self.centre_frame,
                    self.clip_frames()
                ),
            )),
        }
    }

    /// The `/v1/triangulate` request of one sample over `frames`.
    pub fn request(
        &self,
        sample: &BenchSample,
        frames: Range<usize>,
        method: Method,
    ) -> TriangulateRequest {
        TriangulateRequest {
            cameras: Some(sample.cameras.clone()),
            rig: None,
            joints: self.joints.clone(),
            frames: sample.frames[frames].to_vec(),
            options: TriangulateOptions {
                method,
                ..Default::default()
            },
        }
    }

    /// The corruption groups: `noise_only` and one per non-zero bit, lower case.
    pub fn groups(&self) -> Vec<(String, u32)> {
        let mut groups = vec![(NOISE_ONLY.to_string(), 0)];
        groups.extend(
            self.corruption_bits
                .iter()
                .filter(|(_, &bit)| bit != 0)
                .map(|(name, &bit)| (name.to_lowercase(), bit)),
        );
        groups
    }

    /// The bits of any view's observation of `joint` in the scored frame.
    pub fn centre_bits(&self, sample: &BenchSample, joint: usize) -> u32 {
        sample.labels[self.centre_frame]
            .iter()
            .fold(0, |bits, view| bits | view[joint])
    }

    /// Whether the joint is in a group (`noise_only`: no bit at all).
    pub fn in_group(&self, sample: &BenchSample, joint: usize, bit: u32) -> bool {
        let bits = self.centre_bits(sample, joint);
        if bit == 0 {
            bits == 0
        } else {
            bits & bit != 0
        }
    }
}
