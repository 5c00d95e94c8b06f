//! A take with several people (`upose3d run --max-persons N`): the 2D persons
//! of every view go through the server's own association, tracking and
//! per-person solve (`Pipeline::solve_persons`); the JSON holds every person,
//! and each person gets its own TRC (and C3D) file.

use std::collections::BTreeMap;
use std::time::Instant;

use serde::Serialize;

use super::{failed, solve_keypoints, FramePersons2d, TakeError, TakeFiles, Written};
use crate::camera::{cameras_from_specs, CameraSpec};
use crate::export::{write_c3d, write_trc, OutputFormat, Track};
use crate::pipeline::{map_persons, null_frames, rig_units, PersonsClip, Pipeline};
use crate::schema::{FrameOutput, Method, PersonsFrameOutput, TrackOutput, TriangulateOptions};
use crate::sync::SyncReport;
use crate::triangulate::mle::Solver3d;

/// Per frame, camera and 2D person: the keypoints (`null` where missing).
pub type Persons2dByFrame = Vec<Vec<Vec<Vec<Option<[f64; 2]>>>>>;

/// What `upose3d run --max-persons N` (N > 1) writes as JSON.
#[derive(Serialize)]
pub struct PersonsTakeOutput {
    pub joints: Vec<String>,
    pub units: String,
    pub method: Method,
    pub cameras: Vec<String>,
    pub frame_rate: f64,
    /// Per frame: every 3D person (id, 3D, covariance, reprojection, which 2D
    /// person of each camera) and the 2D persons that made none.
    pub frames: Vec<PersonsFrameOutput>,
    pub tracks: Vec<TrackOutput>,
    /// Per frame and camera, every 2D person's keypoints; `views_2d` indexes them.
    pub persons2d: Persons2dByFrame,
    /// Their sigma (px), in the same layout: what `upose3d refine-rig` weighs
    /// them by when it refines the rig from this take.
    pub persons_sigma2d: Persons2dByFrame,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sync: Option<SyncReport>,
    pub warnings: Vec<String>,
    pub timing_s: BTreeMap<String, f64>,
}

impl PersonsTakeOutput {
    /// One person's frames over the take: its 3D where it was found, null elsewhere.
    pub fn person_frames(&self, id: u32) -> Vec<FrameOutput> {
        let mut frames = null_frames(self.frames.len(), self.joints.len());
        for (frame, out) in self.frames.iter().zip(frames.iter_mut()) {
            if let Some(person) = frame.persons.iter().find(|p| p.id == id) {
                *out = person.pose.clone();
            }
        }
        frames
    }
}

/// Associates, tracks and solves every person of the take and writes its files.
#[allow(clippy::too_many_arguments)]
pub async fn solve_persons_and_write(
    pipeline: &Pipeline,
    specs: &[CameraSpec],
    joints: &[String],
    frames_2d: Vec<FramePersons2d>,
    options: &TriangulateOptions,
    files: &TakeFiles<'_>,
    sync: Option<SyncReport>,
    mut timing_s: BTreeMap<String, f64>,
) -> Result<(PersonsTakeOutput, Written), TakeError> {
    let started = Instant::now();
    let cameras = cameras_from_specs(specs).map_err(|e| TakeError::Solve(e.to_string()))?;
    let units = rig_units(specs).map_err(|e| TakeError::Solve(e.to_string()))?;
    let frames = map_persons(&frames_2d, |p| solve_keypoints(Some(p), joints.len()));
    let clip = PersonsClip::new(cameras, units, joints.to_vec(), frames, Solver3d::Newton)
        .with_mirror_check()
        .for_take();
    let (clip, solved) = pipeline
        .solve_persons(clip, options)
        .await
        .map_err(|e| TakeError::Solve(e.to_string()))?;
    timing_s.insert("solve_3d".into(), started.elapsed().as_secs_f64());
    let output = PersonsTakeOutput {
        joints: clip.joints.clone(),
        units: clip.units.clone(),
        method: options.method,
        cameras: clip.cameras.iter().map(|c| c.name().to_string()).collect(),
        frame_rate: files.frame_rate,
        frames: solved.frames,
        tracks: solved.tracks,
        persons2d: map_persons(&frames_2d, |p| {
            p.iter().map(|k| Some([k.xy.x, k.xy.y])).collect()
        }),
        persons_sigma2d: map_persons(&frames_2d, |p| {
            p.iter().map(|k| Some([k.sigma.x, k.sigma.y])).collect()
        }),
        sync,
        warnings: solved.warnings,
        timing_s,
    };
    let written = write_persons_outputs(&output, files)?;
    Ok((output, written))
}

/// Writes the JSON of every person and, per person, `<name>.person<id>.trc`
/// (and `.c3d`); the BVH and the viewer are one-person files and are skipped
/// with the reason.
pub fn write_persons_outputs(
    output: &PersonsTakeOutput,
    files: &TakeFiles<'_>,
) -> Result<Written, TakeError> {
    let out_dir = files.out_dir;
    std::fs::create_dir_all(out_dir).map_err(|e| failed(out_dir, &e))?;
    let mut written = Written::default();
    let mut save = |path: std::path::PathBuf, bytes: Vec<u8>| {
        std::fs::write(&path, bytes).map_err(|e| failed(&path, &e))?;
        written.files.push(path);
        Ok::<(), TakeError>(())
    };
    let name = files.name;
    if files.formats.contains(&OutputFormat::Json) {
        let path = out_dir.join(format!("{name}.json"));
        let json = serde_json::to_vec(output).map_err(|e| failed(&path, &e))?;
        save(path, json)?;
    }
    for track in &output.tracks {
        let stem = format!("{name}.person{}", track.id);
        let frames = output.person_frames(track.id);
        if files.formats.contains(&OutputFormat::Trc) {
            let path = out_dir.join(format!("{stem}.trc"));
            let mut trc = Vec::new();
            write_trc(
                &mut trc,
                &format!("{stem}.trc"),
                &output.joints,
                &frames,
                output.frame_rate,
                &output.units,
                files.axes,
            )
            .map_err(|e| failed(&path, &e))?;
            save(path, trc)?;
        }
        if files.formats.contains(&OutputFormat::C3d) {
            let path = out_dir.join(format!("{stem}.c3d"));
            let track = Track::new(&output.joints, &output.units, output.frame_rate, &frames)
                .with_cameras(&output.cameras);
            let mut c3d = Vec::new();
            write_c3d(&mut c3d, &track).map_err(|e| failed(&path, &e))?;
            save(path, c3d)?;
        }
    }
    for (format, ext) in [(OutputFormat::Bvh, "bvh"), (OutputFormat::Html, "html")] {
        if files.formats.contains(&format) {
            written.skipped.push(format!(
                "{name}.{ext}: written for one-person takes only (--max-persons 1); each person has its TRC"
            ));
        }
    }
    Ok(written)
}
