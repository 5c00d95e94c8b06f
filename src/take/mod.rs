//! Offline processing of a recorded take (`upose3d run`): per-camera videos
//! (decoded by an `ffmpeg` subprocess) or image sequences plus a calibration
//! file in, 3D keypoints out as JSON and as a TRC marker file (OpenSim,
//! Pose2Sim). The 2D stage tracks each camera frame to frame; the 3D stage is
//! the server's own (`Pipeline::solve_clip`), run once over the whole take.

use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdout, Command, Stdio};
use std::sync::Arc;
use std::time::Instant;

use image::RgbImage;
use serde::Serialize;
use thiserror::Error;

use crate::camera::{cameras_from_specs, Camera, CameraSpec};
use crate::estimator::persons::frame_backward_crops;
use crate::estimator::{
    BlazePose, Keypoint2d, MirrorCheck, PersonPose, PersonsTracker, Tracker, ViewPose,
};
use crate::export::viewer::{viewer_page, ViewerData};
use crate::export::{
    write_bvh, write_c3d, write_trc, Keypoints2dByFrame, OutputFormat, Track, TrcAxes,
};
use crate::pipeline::{
    null_frames, relabel_mirrored, rig_units, Clip, Pipeline, DEFAULT_KEYPOINT_SCORE,
};
use crate::rigfit::CameraHealth;
use crate::schema::{FrameOutput, Method, TriangulateOptions};
use crate::skeleton::{fit_skeleton, FitReport};
use crate::sync::SyncReport;

mod persons;
use crate::triangulate::mle::{Solver3d, ViewKeypoints, DEFAULT_SIGMA_PX};
pub use persons::{solve_persons_and_write, PersonsTakeOutput};

/// Image files an image-sequence folder may hold.
const IMAGE_EXTENSIONS: [&str; 3] = ["jpg", "jpeg", "png"];
/// Video files a take folder may hold.
const VIDEO_EXTENSIONS: [&str; 5] = ["mp4", "avi", "mov", "mkv", "webm"];
/// 2D keypoints below this score stay out of the 3D solve (as `/v1/poses`).
pub const KEYPOINT_SCORE: f64 = DEFAULT_KEYPOINT_SCORE;

#[derive(Debug, Error)]
pub enum TakeError {
    #[error("{path}: {message}")]
    Input { path: PathBuf, message: String },
    #[error("camera {camera}: {message}")]
    Camera { camera: String, message: String },
    #[error("ffmpeg/ffprobe: {message} (install the Debian package `ffmpeg`)")]
    Ffmpeg { message: String },
    #[error("2D estimator: {0}")]
    Estimator(String),
    #[error("3D: {0}")]
    Solve(String),
    #[error("writing {path}: {message}")]
    Output { path: PathBuf, message: String },
}

fn input_error(path: &Path, message: impl Into<String>) -> TakeError {
    TakeError::Input {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// Where one camera's frames come from.
#[derive(Debug, Clone)]
pub enum FrameSource {
    Video(PathBuf),
    Images(Vec<PathBuf>),
}

fn has_extension(path: &Path, extensions: &[&str]) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| extensions.contains(&e.to_ascii_lowercase().as_str()))
}

/// Lowercase letters and digits only: `cam_01` and `cam01` are the same camera.
fn canonical(name: &str) -> String {
    name.chars()
        .filter(char::is_ascii_alphanumeric)
        .map(|c| c.to_ascii_lowercase())
        .collect()
}

/// The digits of a name as a number (`cam_03` → 3).
fn number_in(name: &str) -> Option<u64> {
    let digits: String = name.chars().filter(char::is_ascii_digit).collect();
    digits.parse().ok()
}

/// Every video file or image folder of `dir`, by stem.
fn candidates(dir: &Path) -> Result<Vec<(String, FrameSource)>, TakeError> {
    let entries = std::fs::read_dir(dir).map_err(|e| input_error(dir, e.to_string()))?;
    let mut found = Vec::new();
    for entry in entries.flatten() {
        let path = entry.path();
        let stem = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        if path.is_dir() {
            let mut images: Vec<PathBuf> = std::fs::read_dir(&path)
                .map_err(|e| input_error(&path, e.to_string()))?
                .flatten()
                .map(|e| e.path())
                .filter(|p| has_extension(p, &IMAGE_EXTENSIONS))
                .collect();
            images.sort();
            if !images.is_empty() {
                found.push((stem, FrameSource::Images(images)));
            }
        } else if has_extension(&path, &VIDEO_EXTENSIONS) {
            found.push((stem, FrameSource::Video(path)));
        }
    }
    found.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(found)
}

/// Pairs every camera with its video or image folder: same name, else same
/// name without separators, else same number.
pub fn match_sources(dir: &Path, cameras: &[Camera]) -> Result<Vec<FrameSource>, TakeError> {
    let found = candidates(dir)?;
    cameras
        .iter()
        .map(|camera| {
            let name = camera.name();
            let by = |f: &dyn Fn(&str) -> bool| {
                let hits: Vec<&FrameSource> = found
                    .iter()
                    .filter(|(s, _)| f(s))
                    .map(|(_, src)| src)
                    .collect();
                (hits.len() == 1).then(|| hits[0].clone())
            };
            by(&|s| s == name)
                .or_else(|| by(&|s| canonical(s) == canonical(name)))
                .or_else(|| by(&|s| number_in(s).is_some() && number_in(s) == number_in(name)))
                .ok_or_else(|| TakeError::Camera {
                    camera: name.to_string(),
                    message: format!(
                        "no video or image folder in {} matches this camera (found: {})",
                        dir.display(),
                        found
                            .iter()
                            .map(|f| f.0.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    ),
                })
        })
        .collect()
}

/// Reads one camera's frames in order.
pub enum FrameReader {
    Video {
        child: Child,
        stdout: BufReader<ChildStdout>,
        width: u32,
        height: u32,
    },
    Images {
        paths: std::vec::IntoIter<PathBuf>,
    },
}

fn ffprobe_size(path: &Path) -> Result<(u32, u32), TakeError> {
    let output = Command::new("ffprobe")
        .args(["-v", "error", "-select_streams", "v:0", "-show_entries"])
        .args(["stream=width,height", "-of", "csv=p=0:s=x"])
        .arg(path)
        .output()
        .map_err(|e| TakeError::Ffmpeg {
            message: e.to_string(),
        })?;
    let text = String::from_utf8_lossy(&output.stdout);
    let mut parts = text.trim().split('x').map(|v| v.trim().parse::<u32>());
    match (parts.next(), parts.next()) {
        (Some(Ok(w)), Some(Ok(h))) if w > 0 && h > 0 => Ok((w, h)),
        _ => Err(input_error(
            path,
            format!(
                "ffprobe found no video stream ({})",
                String::from_utf8_lossy(&output.stderr).trim()
            ),
        )),
    }
}

/// Frames in a video as its container states them (no decoding).
pub fn ffprobe_frames(path: &Path) -> Option<usize> {
    let output = Command::new("ffprobe")
        .args(["-v", "error", "-select_streams", "v:0", "-show_entries"])
        .args(["stream=nb_frames", "-of", "csv=p=0"])
        .arg(path)
        .output()
        .ok()?;
    String::from_utf8_lossy(&output.stdout).trim().parse().ok()
}

/// Frame rate of a video, frames per second.
pub fn ffprobe_rate(path: &Path) -> Option<f64> {
    let output = Command::new("ffprobe")
        .args(["-v", "error", "-select_streams", "v:0", "-show_entries"])
        .args(["stream=r_frame_rate", "-of", "csv=p=0"])
        .arg(path)
        .output()
        .ok()?;
    let text = String::from_utf8_lossy(&output.stdout);
    let (num, den) = text.trim().split_once('/')?;
    let rate = num.parse::<f64>().ok()? / den.parse::<f64>().ok()?;
    (rate.is_finite() && rate > 0.0).then_some(rate)
}

impl FrameReader {
    pub fn open(source: &FrameSource) -> Result<Self, TakeError> {
        match source {
            FrameSource::Images(paths) => Ok(Self::Images {
                paths: paths.clone().into_iter(),
            }),
            FrameSource::Video(path) => {
                let (width, height) = ffprobe_size(path)?;
                let mut child = Command::new("ffmpeg")
                    .args(["-v", "error", "-i"])
                    .arg(path)
                    .args(["-f", "rawvideo", "-pix_fmt", "rgb24", "-"])
                    .stdout(Stdio::piped())
                    .stderr(Stdio::null())
                    .spawn()
                    .map_err(|e| TakeError::Ffmpeg {
                        message: e.to_string(),
                    })?;
                let stdout = child.stdout.take().ok_or_else(|| TakeError::Ffmpeg {
                    message: "no stdout".into(),
                })?;
                Ok(Self::Video {
                    child,
                    stdout: BufReader::new(stdout),
                    width,
                    height,
                })
            }
        }
    }

    /// The next frame, `None` at the end.
    pub fn next_frame(&mut self) -> Option<Result<RgbImage, TakeError>> {
        match self {
            Self::Images { paths } => paths.next().map(|path| {
                image::open(&path)
                    .map(|i| i.to_rgb8())
                    .map_err(|e| input_error(&path, e.to_string()))
            }),
            Self::Video {
                stdout,
                width,
                height,
                ..
            } => {
                let mut buffer = vec![0u8; *width as usize * *height as usize * 3];
                match stdout.read_exact(&mut buffer) {
                    Ok(()) => RgbImage::from_raw(*width, *height, buffer).map(Ok),
                    Err(_) => None,
                }
            }
        }
    }
}

impl Drop for FrameReader {
    fn drop(&mut self) {
        if let Self::Video { child, .. } = self {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// What `upose3d run` writes as JSON.
#[derive(Serialize)]
pub struct TakeOutput {
    pub joints: Vec<String>,
    pub units: String,
    pub method: Method,
    pub cameras: Vec<String>,
    pub frame_rate: f64,
    pub frames: Vec<FrameOutput>,
    /// Per frame and camera: the 2D keypoints (`null` where the view had no pose).
    pub keypoints2d: Keypoints2dByFrame,
    /// Per frame and camera: each keypoint's sigma, px, `null` where the solve did
    /// not use it (score under the threshold); with `keypoints2d` the input of
    /// `upose3d refine-rig`.
    pub sigma2d: Keypoints2dByFrame,
    /// Every camera's health from the take's keypoints (`ok | suspect | off | unknown`).
    pub rig_health: Vec<CameraHealth>,
    /// The cameras' frame offsets (`--sync auto` or `--offsets`), when asked for.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sync: Option<SyncReport>,
    pub timing_s: std::collections::BTreeMap<String, f64>,
}

/// The 2D results of one frame kept for the solve: per camera, the 33 keypoints.
pub type Frame2d = Vec<Option<Vec<Keypoint2d>>>;

/// The 2D persons of one frame: per camera, each person's 33 keypoints (at most
/// one person when a take is run for one).
pub type FramePersons2d = Vec<Vec<Vec<Keypoint2d>>>;

/// The 2D stage of a take: every frame, and the views relabelled as mirrored.
pub struct Take2d {
    pub frames: Vec<FramePersons2d>,
    /// `(frame, cameras)` whose left/right labels were mirrored and swapped back
    /// (one person per view only: with several, which is which is not known yet).
    pub mirrored_views: Vec<(usize, Vec<usize>)>,
}

impl Take2d {
    /// Each view's first (one-person takes: only) person, per frame.
    pub fn single_person(&self) -> Vec<Frame2d> {
        self.frames
            .iter()
            .map(|frame| {
                frame
                    .iter()
                    .map(|persons| persons.first().cloned())
                    .collect()
            })
            .collect()
    }
}

/// The next frame of every camera, `None` when any camera has ended.
fn next_images(readers: &mut [FrameReader]) -> Option<Result<Vec<Arc<RgbImage>>, TakeError>> {
    let mut images = Vec::with_capacity(readers.len());
    for reader in readers.iter_mut() {
        match reader.next_frame()? {
            Ok(frame) => images.push(Arc::new(frame)),
            Err(e) => return Some(Err(e)),
        }
    }
    Some(Ok(images))
}

/// Decoded frames a take keeps to track people found late back into (all its
/// cameras' images together): at most this many bytes ...
pub const TRACK_BACK_BYTES: usize = 256 << 20;
/// ... and at most this many frames.
pub const MAX_TRACK_BACK_FRAMES: usize = 30;

/// The last frames' images and poses (oldest first), newest included.
type RecentFrames = std::collections::VecDeque<(Vec<Arc<RgbImage>>, Vec<Vec<PersonPose>>)>;

/// How many frames before the newest a take can track back into, from the size
/// of one frame's images.
fn track_back_depth(images: &[Arc<RgbImage>]) -> usize {
    let bytes: usize = images.iter().map(|i| i.as_raw().len()).sum();
    (TRACK_BACK_BYTES / bytes.max(1)).min(MAX_TRACK_BACK_FRAMES)
}

/// Tracks the newest frame's people that the frames before it lack back
/// through `recent`; returns how many frames before the newest gained someone.
async fn track_back_recent(
    blazepose: &BlazePose,
    recent: &mut RecentFrames,
    max_persons: usize,
) -> Result<usize, crate::estimator::EstimatorError> {
    let frames = recent.make_contiguous();
    let mut changed = 0;
    for i in (0..frames.len().saturating_sub(1)).rev() {
        let (older, newer) = frames.split_at_mut(i + 1);
        let (images, earlier) = &mut older[i];
        let Some(crops) = frame_backward_crops(&newer[0].1, earlier, max_persons) else {
            break;
        };
        blazepose
            .add_tracked_back(images, &crops, earlier, max_persons)
            .await?;
        changed += 1;
    }
    Ok(changed)
}

/// Each view's persons' keypoints.
fn persons_keypoints(poses: &[Vec<PersonPose>]) -> FramePersons2d {
    poses
        .iter()
        .map(|view| view.iter().map(|p| p.keypoints.clone()).collect())
        .collect()
}

/// Runs the 2D stage over every frame of every camera, tracking per camera: one
/// person per view (`max_persons` 1, mirrored views relabelled) or up to
/// `max_persons`, people found late tracked back through the last frames
/// (`TRACK_BACK_BYTES`, `MAX_TRACK_BACK_FRAMES`).
pub async fn estimate_take_2d(
    blazepose: &BlazePose,
    mirror: &MirrorCheck,
    readers: &mut [FrameReader],
    max_frames: Option<usize>,
    max_persons: usize,
    mut progress: impl FnMut(usize),
) -> Result<Take2d, TakeError> {
    let mut tracker = Tracker::new(readers.len());
    let mut persons_tracker = PersonsTracker::new(readers.len());
    let mut recent = RecentFrames::new();
    let mut frames = Vec::new();
    let mut mirrored_views = Vec::new();
    while max_frames.is_none_or(|m| frames.len() < m) {
        let Some(images) = next_images(readers) else {
            break;
        };
        let images = images?;
        let estimator_error =
            |e: crate::estimator::EstimatorError| TakeError::Estimator(e.to_string());
        if max_persons > 1 {
            let poses = blazepose
                .estimate_persons(&images, persons_tracker.tracked(), max_persons)
                .await
                .map_err(estimator_error)?;
            persons_tracker.update(&poses);
            frames.push(persons_keypoints(&poses));
            let depth = track_back_depth(&images);
            recent.push_back((images, poses));
            while recent.len() > depth + 1 {
                recent.pop_front();
            }
            let changed = track_back_recent(blazepose, &mut recent, max_persons)
                .await
                .map_err(estimator_error)?;
            let newest = frames.len() - 1;
            for back in 1..=changed {
                frames[newest - back] = persons_keypoints(&recent[recent.len() - 1 - back].1);
            }
        } else {
            let poses = blazepose
                .estimate(&images, &tracker.crops())
                .await
                .map_err(estimator_error)?;
            tracker.update(poses.iter().map(Some));
            let mut poses: Vec<Option<ViewPose>> = poses.into_iter().map(Some).collect();
            let mirrored = relabel_mirrored(mirror, &mut poses);
            if !mirrored.is_empty() {
                mirrored_views.push((frames.len(), mirrored));
            }
            frames.push(
                poses
                    .iter()
                    .map(|p| {
                        p.as_ref()
                            .and_then(ViewPose::person)
                            .map(|p| vec![p.keypoints.clone()])
                            .unwrap_or_default()
                    })
                    .collect(),
            );
        }
        progress(frames.len());
    }
    Ok(Take2d {
        frames,
        mirrored_views,
    })
}

/// One view's person as the 3D stage takes it: keypoints under
/// [`KEYPOINT_SCORE`] left out.
pub fn solve_keypoints(view: Option<&[Keypoint2d]>, joints: usize) -> ViewKeypoints {
    let (keypoints, sigma) = (0..joints)
        .map(|k| match view.and_then(|v| v.get(k)) {
            Some(kp) if kp.score.is_none_or(|s| s >= KEYPOINT_SCORE) => {
                (Some([kp.xy.x, kp.xy.y]), [kp.sigma.x, kp.sigma.y])
            }
            _ => (None, [DEFAULT_SIGMA_PX; 2]),
        })
        .unzip();
    ViewKeypoints { keypoints, sigma }
}

/// The 3D stage's clip from the 2D results.
pub fn take_clip(
    specs: &[CameraSpec],
    joints: &[String],
    frames: &[Frame2d],
    solver: Solver3d,
) -> Result<Clip, TakeError> {
    let cameras = cameras_from_specs(specs).map_err(|e| TakeError::Solve(e.to_string()))?;
    let units = rig_units(specs).map_err(|e| TakeError::Solve(e.to_string()))?;
    let frames = frames
        .iter()
        .map(|frame| {
            frame
                .iter()
                .map(|view| solve_keypoints(view.as_deref(), joints.len()))
                .collect()
        })
        .collect();
    Ok(Clip {
        cameras,
        units,
        joints: joints.to_vec(),
        frames,
        solver,
        image_density: None,
        noise_unstated: false,
    })
}

/// Where and how a take's files are written.
pub struct TakeFiles<'a> {
    pub out_dir: &'a Path,
    /// File stem.
    pub name: &'a str,
    pub axes: TrcAxes,
    pub formats: &'a [OutputFormat],
    pub frame_rate: f64,
}

/// Solves the whole take and writes its files.
#[allow(clippy::too_many_arguments)]
pub async fn solve_and_write(
    pipeline: &Pipeline,
    specs: &[CameraSpec],
    blazepose: &BlazePose,
    frames_2d: Vec<Frame2d>,
    options: &TriangulateOptions,
    files: &TakeFiles<'_>,
    sync: Option<SyncReport>,
    mut timing_s: std::collections::BTreeMap<String, f64>,
) -> Result<(TakeOutput, Written), TakeError> {
    let started = Instant::now();
    let clip = take_clip(specs, &blazepose.joints, &frames_2d, Solver3d::Newton)?;
    let (clip, solved) = pipeline
        .solve_take_clip(clip, options)
        .await
        .map_err(|e| TakeError::Solve(e.to_string()))?;
    timing_s.insert("solve_3d".into(), started.elapsed().as_secs_f64());
    let output = TakeOutput {
        joints: clip.joints.clone(),
        units: clip.units.clone(),
        method: options.method,
        cameras: clip.cameras.iter().map(|c| c.name().to_string()).collect(),
        frame_rate: files.frame_rate,
        keypoints2d: frames_2d
            .iter()
            .map(|frame| {
                frame
                    .iter()
                    .map(|v| {
                        v.as_ref()
                            .map(|kps| kps.iter().map(|k| Some([k.xy.x, k.xy.y])).collect())
                    })
                    .collect()
            })
            .collect(),
        sigma2d: frames_2d
            .iter()
            .map(|frame| {
                frame
                    .iter()
                    .map(|v| {
                        v.as_ref().map(|kps| {
                            kps.iter()
                                .map(|k| {
                                    k.score
                                        .is_none_or(|s| s >= KEYPOINT_SCORE)
                                        .then_some([k.sigma.x, k.sigma.y])
                                })
                                .collect()
                        })
                    })
                    .collect()
            })
            .collect(),
        rig_health: solved.health,
        frames: solved.frames,
        sync,
        timing_s,
    };
    let written = write_outputs(
        &output,
        specs,
        files.out_dir,
        files.name,
        files.axes,
        files.formats,
    )?;
    Ok((output, written))
}

/// What `write_outputs` wrote besides the files themselves.
#[derive(Debug, Default)]
pub struct Written {
    pub files: Vec<PathBuf>,
    /// The skeleton fit's report, when the BVH was asked for.
    pub skeleton: Option<FitReport>,
    /// Files asked for but not written, and why (the others are written).
    pub skipped: Vec<String>,
}

/// The skeleton fit's JSON beside the BVH: lengths, markers, fitted keypoints.
#[derive(Serialize)]
struct SkeletonFile<'a> {
    units: &'a str,
    axes: &'static str,
    frame_rate: f64,
    joints: &'a [String],
    bones: std::collections::BTreeMap<&'static str, f64>,
    /// BVH joint → keypoint it sits on.
    markers: std::collections::BTreeMap<&'static str, &'a str>,
    /// Per frame and keypoint, world frame (`null` where the solve had none).
    keypoints3d: &'a [Vec<Option<[f64; 3]>>],
    distance_to_solved: &'a FitReport,
}

/// The error of a file that could not be written.
fn failed(path: &Path, e: &dyn std::fmt::Display) -> TakeError {
    TakeError::Output {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// Writes the take's files in `formats` into `out_dir` as `<name>.<ext>`.
pub fn write_outputs(
    output: &TakeOutput,
    specs: &[CameraSpec],
    out_dir: &Path,
    name: &str,
    axes: TrcAxes,
    formats: &[OutputFormat],
) -> Result<Written, TakeError> {
    std::fs::create_dir_all(out_dir).map_err(|e| TakeError::Output {
        path: out_dir.to_path_buf(),
        message: e.to_string(),
    })?;
    let path = |ext: &str| out_dir.join(format!("{name}.{ext}"));
    let save = |path: PathBuf, bytes: Vec<u8>, written: &mut Written| {
        std::fs::write(&path, bytes).map_err(|e| failed(&path, &e))?;
        written.files.push(path);
        Ok::<(), TakeError>(())
    };
    let track = Track::new(
        &output.joints,
        &output.units,
        output.frame_rate,
        &output.frames,
    )
    .with_cameras(&output.cameras);
    let mut written = Written::default();
    if formats.contains(&OutputFormat::Json) {
        let json = serde_json::to_vec(output).map_err(|e| failed(&path("json"), &e))?;
        save(path("json"), json, &mut written)?;
    }
    if formats.contains(&OutputFormat::Trc) {
        let mut trc = Vec::new();
        write_trc(
            &mut trc,
            &format!("{name}.trc"),
            &output.joints,
            &output.frames,
            output.frame_rate,
            &output.units,
            axes,
        )
        .map_err(|e| failed(&path("trc"), &e))?;
        save(path("trc"), trc, &mut written)?;
    }
    if formats.contains(&OutputFormat::C3d) {
        let mut c3d = Vec::new();
        write_c3d(&mut c3d, &track).map_err(|e| failed(&path("c3d"), &e))?;
        save(path("c3d"), c3d, &mut written)?;
    }
    // A take the skeleton cannot be fitted to (a limb never seen) still gets
    // every other file: the BVH is skipped with the reason.
    let fit = match formats
        .contains(&OutputFormat::Bvh)
        .then(|| fit_skeleton(&track, axes))
    {
        Some(Err(e)) => {
            written.skipped.push(format!("{name}.bvh: {e}"));
            None
        }
        other => other.and_then(Result::ok),
    };
    let fit = if let Some(fit) = fit {
        let mut bvh = Vec::new();
        write_bvh(&mut bvh, &fit, output.frame_rate).map_err(|e| failed(&path("bvh"), &e))?;
        save(path("bvh"), bvh, &mut written)?;
        let file = SkeletonFile {
            units: &output.units,
            axes: match axes {
                TrcAxes::Opensim => "opensim",
                TrcAxes::World => "world",
            },
            frame_rate: output.frame_rate,
            joints: &output.joints,
            bones: fit.bone_lengths().into_iter().collect(),
            markers: fit
                .skeleton
                .joints
                .iter()
                .zip(&fit.skeleton.marker_index)
                .filter_map(|(j, k)| Some((j.name, output.joints[(*k)?].as_str())))
                .collect(),
            keypoints3d: &fit.keypoints3d,
            distance_to_solved: &fit.report,
        };
        let json = serde_json::to_vec(&file).map_err(|e| failed(&path("skeleton.json"), &e))?;
        save(path("skeleton.json"), json, &mut written)?;
        let mut fitted_frames = null_frames(fit.keypoints3d.len(), output.joints.len());
        for (frame, points) in fitted_frames.iter_mut().zip(&fit.keypoints3d) {
            frame.keypoints3d.clone_from(points);
        }
        let mut trc = Vec::new();
        write_trc(
            &mut trc,
            &format!("{name}.fitted.trc"),
            &output.joints,
            &fitted_frames,
            output.frame_rate,
            &output.units,
            axes,
        )
        .map_err(|e| failed(&path("fitted.trc"), &e))?;
        save(path("fitted.trc"), trc, &mut written)?;
        Some(fit)
    } else {
        None
    };
    if formats.contains(&OutputFormat::Html) {
        let cameras = cameras_from_specs(specs).map_err(|e| failed(&path("html"), &e))?;
        let mut data = ViewerData::single_person(
            name,
            &track,
            &cameras,
            fit.as_ref().map(|f| f.keypoints3d.as_slice()),
        );
        data.keypoints2d = Some(output.keypoints2d.clone());
        let page = viewer_page(Some(&data)).map_err(|e| failed(&path("html"), &e))?;
        save(path("html"), page.into_bytes(), &mut written)?;
    }
    written.skeleton = fit.map(|f| f.report);
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_names_match_files_with_or_without_separators() {
        assert_eq!(canonical("cam_01"), canonical("Cam01"));
        assert_eq!(number_in("cam_03"), Some(3));
        assert_eq!(number_in("cam03"), number_in("camera-3"));
    }
}
