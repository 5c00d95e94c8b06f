//! Offline rig refinement (`upose3d refine-rig`): the 2D inputs it reads besides a
//! take's videos (a `upose3d run` result, a `/v1/triangulate` request body) turned
//! into a clip, the refined calibration written in the format that was read, and the
//! report (`RefineReport`, also the body of `POST /v1/rigs/{id}/refine`).

use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_json::Value;
use utoipa::ToSchema;

use crate::calib::{self, CalibFormat};
use crate::camera::CameraSpec;
use crate::pipeline::{validate, Clip, PipelineError};
use crate::rigfit::{CameraChange, CameraHealth, Refinement};
use crate::schema::{FrameInput, TriangulateOptions, TriangulateRequest, ViewInput};

#[derive(Debug, thiserror::Error)]
pub enum RigFileError {
    #[error("{path}: {message}")]
    Input { path: String, message: String },
    #[error(transparent)]
    Pipeline(#[from] PipelineError),
    #[error(transparent)]
    Calibration(#[from] calib::CalibError),
}

fn input_error(path: &Path, message: impl Into<String>) -> RigFileError {
    RigFileError::Input {
        path: path.display().to_string(),
        message: message.into(),
    }
}

/// What a refinement reports: per camera the health before and after and the
/// change, the costs, and the refined rig.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct RefineReport {
    /// Whether the rig changed (false: `reason` says why).
    pub applied: bool,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// Frames and keypoints the refinement read.
    pub frames: usize,
    pub observations: usize,
    #[schema(value_type = Vec<Object>)]
    pub health_before: Vec<CameraHealthJson>,
    #[schema(value_type = Vec<Object>)]
    pub health_after: Vec<CameraHealthJson>,
    #[schema(value_type = Vec<Object>)]
    pub changes: Vec<CameraChangeJson>,
    /// Robust (Student-t) reprojection cost of every keypoint, before and after.
    pub robust_cost_before: f64,
    pub robust_cost_after: f64,
    /// Mean reprojection error of every keypoint, px.
    pub reprojection_px_before: f64,
    pub reprojection_px_after: f64,
    /// The refined rig (the original one when nothing changed).
    pub cameras: Vec<CameraSpec>,
    /// `?apply=true`: the version the refined rig was stored as.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub version: Option<u64>,
}

/// `CameraHealth` as serialized (kept as JSON so the report also deserializes).
pub type CameraHealthJson = Value;
/// `CameraChange` as serialized.
pub type CameraChangeJson = Value;

impl RefineReport {
    pub fn from_refinement(refinement: &Refinement, original: &[CameraSpec]) -> Self {
        let cameras = if refinement.applied {
            refinement
                .cameras
                .iter()
                .zip(original)
                .map(|(camera, spec)| refined_spec(camera.to_spec(), spec))
                .collect()
        } else {
            original.to_vec()
        };
        RefineReport {
            applied: refinement.applied,
            reason: refinement.reason.clone(),
            frames: refinement.frames,
            observations: refinement.observations,
            health_before: to_json(&refinement.health_before),
            health_after: to_json(&refinement.health_after),
            changes: to_json(&refinement.changes),
            robust_cost_before: refinement.robust_cost_before,
            robust_cost_after: refinement.robust_cost_after,
            reprojection_px_before: refinement.reprojection_px_before,
            reprojection_px_after: refinement.reprojection_px_after,
            cameras,
            version: None,
        }
    }
}

/// The refined camera in the original's form: rotation as `rvec` when the original
/// gave one.
fn refined_spec(mut refined: CameraSpec, original: &CameraSpec) -> CameraSpec {
    if original.rvec.is_some() {
        if let Some(r) = refined.rotation {
            let matrix = nalgebra::Matrix3::from_fn(|i, j| r[i][j]);
            refined.rvec = Some(
                nalgebra::Rotation3::from_matrix(&matrix)
                    .scaled_axis()
                    .into(),
            );
            refined.rotation = None;
        }
    }
    refined
}

fn to_json<T: Serialize>(items: &[T]) -> Vec<Value> {
    items
        .iter()
        .filter_map(|i| serde_json::to_value(i).ok())
        .collect()
}

/// Health and change lines for a terminal.
pub fn summary_lines(
    health: &[CameraHealth],
    changes: &[CameraChange],
    units: &str,
) -> Vec<String> {
    health
        .iter()
        .zip(changes)
        .map(|(h, c)| {
            format!(
                "  {:<12} {:<8} {:>6} keypoints  systematic {:>6.1} px = {:>5.2} sigma  offset ({:>6.1}, {:>6.1}) px  spread {:>5.1} px{}",
                h.camera,
                format!("{:?}", h.verdict).to_lowercase(),
                h.observations,
                h.systematic_px,
                h.ratio,
                h.mean_offset_px[0],
                h.mean_offset_px[1],
                h.spread_px,
                if c.refined {
                    format!(
                        "  → refined: {:.3}°, {:.4} {units}, focal {:+.2} %{}",
                        c.rotation_deg,
                        c.position,
                        c.focal_percent,
                        precision_note(c, units)
                    )
                } else {
                    String::new()
                }
            )
        })
        .collect()
}

/// `" (sd 0.058°, 0.0123 m)"` where the refinement stated its precision.
fn precision_note(change: &CameraChange, units: &str) -> String {
    match (change.rotation_sd_deg, change.position_sd) {
        (Some(rotation), Some(position)) => format!(" (sd {rotation:.3}°, {position:.4} {units})"),
        _ => String::new(),
    }
}

/// A clip from a JSON file of 2D: a `/v1/triangulate` request body (its cameras
/// are replaced by `specs`), a `upose3d run` result (`keypoints2d` with `sigma2d`)
/// or a multi-person one (`persons2d` with `persons_sigma2d`: every 3D person of a
/// frame is one clip frame of the 2D persons it was made from).
pub fn clip_from_json(path: &Path, specs: &[CameraSpec]) -> Result<Clip, RigFileError> {
    let bytes = std::fs::read(path).map_err(|e| input_error(path, e.to_string()))?;
    let value: Value =
        serde_json::from_slice(&bytes).map_err(|e| input_error(path, format!("not JSON: {e}")))?;
    let request = if value.get("keypoints2d").is_some() {
        request_from_take(path, &value, specs)?
    } else if value.get("persons2d").is_some() {
        request_from_persons_take(path, &value, specs)?
    } else {
        let mut request: TriangulateRequest = serde_json::from_value(value).map_err(|e| {
            input_error(
                path,
                format!("neither a upose3d run result nor a /v1/triangulate request: {e}"),
            )
        })?;
        request.cameras = None;
        request.rig = None;
        request
    };
    Ok(validate(specs.to_vec(), &request)?)
}

/// A run result's field `name`, or the error that names it.
fn take_field<'a>(path: &Path, take: &'a Value, name: &str) -> Result<&'a Value, RigFileError> {
    take.get(name)
        .ok_or_else(|| input_error(path, format!("no `{name}`")))
}

/// A run result's joint names and, per calibration camera, its index among the
/// result's cameras (a calibration camera the result lacks is an error).
fn joints_and_camera_order(
    path: &Path,
    take: &Value,
    specs: &[CameraSpec],
) -> Result<(Vec<String>, Vec<usize>), RigFileError> {
    let strings = |name: &str| -> Result<Vec<String>, RigFileError> {
        serde_json::from_value(take_field(path, take, name)?.clone())
            .map_err(|e| input_error(path, format!("{name}: {e}")))
    };
    let (joints, names) = (strings("joints")?, strings("cameras")?);
    let order = specs
        .iter()
        .map(|spec| {
            names.iter().position(|n| *n == spec.name).ok_or_else(|| {
                input_error(
                    path,
                    format!(
                        "the calibration's camera {} is not in the result ({names:?})",
                        spec.name
                    ),
                )
            })
        })
        .collect::<Result<_, _>>()?;
    Ok((joints, order))
}

/// The request of a run result's frames (its cameras come from the calibration).
fn request_of(joints: Vec<String>, frames: Vec<FrameInput>) -> TriangulateRequest {
    TriangulateRequest {
        cameras: None,
        rig: None,
        joints,
        frames,
        options: TriangulateOptions::default(),
    }
}

/// The `/v1/triangulate` request of a `upose3d run` result, its cameras matched by name.
fn request_from_take(
    path: &Path,
    take: &Value,
    specs: &[CameraSpec],
) -> Result<TriangulateRequest, RigFileError> {
    let field = |name: &str| take_field(path, take, name);
    let (joints, order) = joints_and_camera_order(path, take, specs)?;
    type PerView<T> = Vec<Vec<Option<Vec<Option<T>>>>>;
    let keypoints: PerView<[f64; 2]> = serde_json::from_value(field("keypoints2d")?.clone())
        .map_err(|e| input_error(path, format!("keypoints2d: {e}")))?;
    let sigma: PerView<[f64; 2]> = serde_json::from_value(field("sigma2d")?.clone()).map_err(|e| {
        input_error(path, format!("sigma2d: {e} (results of upose3d run before rig refinement lack it: run again)"))
    })?;
    let frames = keypoints
        .iter()
        .zip(&sigma)
        .map(|(frame_keypoints, frame_sigma)| FrameInput {
            views: order
                .iter()
                .zip(specs)
                .map(|(&view, spec)| {
                    view_input(
                        spec,
                        frame_keypoints.get(view),
                        frame_sigma.get(view),
                        joints.len(),
                    )
                })
                .collect(),
        })
        .collect();
    Ok(request_of(joints, frames))
}

/// Per frame, camera and 2D person of a multi-person run result: a value per joint.
type PersonsPerView<T> = Vec<Vec<Vec<Vec<Option<T>>>>>;

/// The 3D persons of one frame of a multi-person run result: per person, which 2D
/// person of each camera it was made from.
#[derive(serde::Deserialize)]
struct PersonsFrame {
    persons: Vec<PersonViews>,
}

#[derive(serde::Deserialize)]
struct PersonViews {
    views_2d: std::collections::BTreeMap<String, usize>,
}

/// The `/v1/triangulate` request of a multi-person `upose3d run` result: one frame
/// per 3D person and frame, each view the 2D person that person was made from.
fn request_from_persons_take(
    path: &Path,
    take: &Value,
    specs: &[CameraSpec],
) -> Result<TriangulateRequest, RigFileError> {
    let field = |name: &str| take_field(path, take, name);
    let parse = |name: &str, hint: &str| {
        serde_json::from_value::<PersonsPerView<[f64; 2]>>(field(name)?.clone())
            .map_err(|e| input_error(path, format!("{name}: {e}{hint}")))
    };
    let (joints, order) = joints_and_camera_order(path, take, specs)?;
    let keypoints = parse("persons2d", "")?;
    let sigma = parse(
        "persons_sigma2d",
        " (multi-person results of upose3d run before rig refinement from them lack it: run again)",
    )?;
    let frames: Vec<PersonsFrame> = serde_json::from_value(field("frames")?.clone())
        .map_err(|e| input_error(path, format!("frames: {e}")))?;
    let mut inputs = Vec::new();
    for (f, frame) in frames.iter().enumerate() {
        for person in &frame.persons {
            let views = specs
                .iter()
                .zip(&order)
                .map(|(spec, &view)| {
                    let chosen = person.views_2d.get(&spec.name).map(|&p| (view, p));
                    let pick = |per_view: &PersonsPerView<[f64; 2]>| {
                        chosen.and_then(|(view, p)| per_view.get(f)?.get(view)?.get(p).cloned())
                    };
                    view_input(
                        spec,
                        Some(&pick(&keypoints)),
                        Some(&pick(&sigma)),
                        joints.len(),
                    )
                })
                .collect();
            inputs.push(FrameInput { views });
        }
    }
    Ok(request_of(joints, inputs))
}

/// One view of a run result: keypoints where both a pixel and a sigma are given.
fn view_input(
    spec: &CameraSpec,
    keypoints: Option<&Option<Vec<Option<[f64; 2]>>>>,
    sigma: Option<&Option<Vec<Option<[f64; 2]>>>>,
    joints: usize,
) -> ViewInput {
    let (keypoints, sigma) = (
        keypoints.and_then(Option::as_ref),
        sigma.and_then(Option::as_ref),
    );
    let (keypoints, sigma) = (0..joints)
        .map(|j| {
            let kp = keypoints.and_then(|k| k.get(j).copied().flatten());
            let s = sigma.and_then(|s| s.get(j).copied().flatten());
            match (kp, s) {
                (Some(kp), Some(s)) => (Some(kp), Some(s)),
                _ => (None, None),
            }
        })
        .unzip();
    ViewInput {
        camera: spec.name.clone(),
        keypoints: Some(keypoints),
        persons: None,
        sigma: Some(sigma),
        scores: None,
    }
}

/// Writes the refined cameras to `out` in the format its extension names (`.toml`:
/// anipose / Pose2Sim, `.json`: native).
pub fn write_calibration(out: &Path, specs: &[CameraSpec]) -> Result<(), RigFileError> {
    let format = match out.extension().and_then(|e| e.to_str()) {
        Some("toml") => CalibFormat::Toml,
        Some("json") => CalibFormat::Json,
        _ => {
            return Err(input_error(
                out,
                "write the refined calibration as .toml (anipose / Pose2Sim) or .json (native)",
            ))
        }
    };
    let text = calib::export(format, specs)?;
    std::fs::write(out, text).map_err(|e| input_error(out, e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(name: &str, x: f64) -> CameraSpec {
        serde_json::from_value(serde_json::json!({
            "name": name, "width": 1920, "height": 1080,
            "K": [[1000.0, 0.0, 960.0], [0.0, 1000.0, 540.0], [0.0, 0.0, 1.0]],
            "rvec": [0.0, 0.0, 0.0], "t": [x, 0.0, 4000.0], "units": "mm"
        }))
        .expect("camera")
    }

    /// Joint `j` of 2D person `p` in camera `v` of frame `f`, with a sigma that
    /// names the same four numbers.
    fn pixel(f: usize, v: usize, p: usize, j: usize) -> [f64; 2] {
        [
            100.0 * v as f64 + 10.0 * p as f64 + j as f64,
            500.0 + f as f64,
        ]
    }

    #[test]
    fn a_multi_person_run_result_gives_one_clip_frame_per_3d_person_from_its_own_2d_persons() {
        let specs = vec![
            spec("cam01", 0.0),
            spec("cam02", 500.0),
            spec("cam03", -500.0),
        ];
        let joints = ["a", "b", "c"];
        // The result lists its cameras in another order than the calibration.
        let names = ["cam02", "cam01", "cam03"];
        let persons =
            |f: usize, v: usize, count: usize, of: fn(usize, usize, usize, usize) -> [f64; 2]| {
                (0..count)
                    .map(|p| {
                        (0..joints.len())
                            .map(|j| Some(of(f, v, p, j)))
                            .collect::<Vec<_>>()
                    })
                    .collect::<Vec<_>>()
            };
        let sigma_of = |_: usize, _: usize, p: usize, _: usize| [1.0 + p as f64, 2.0];
        let persons2d: Vec<Vec<_>> = (0..2)
            .map(|f| (0..3).map(|v| persons(f, v, 2, pixel)).collect())
            .collect();
        let sigma2d: Vec<Vec<_>> = (0..2)
            .map(|f| (0..3).map(|v| persons(f, v, 2, sigma_of)).collect())
            .collect();
        let take = serde_json::json!({
            "joints": joints, "units": "mm", "method": "mle", "cameras": names, "frame_rate": 60.0,
            "frames": [
                {"persons": [
                    {"id": 0, "views_2d": {"cam02": 1, "cam01": 0, "cam03": 1}},
                    {"id": 1, "views_2d": {"cam01": 1, "cam02": 0}}
                ], "unmatched": []},
                {"persons": [{"id": 0, "views_2d": {"cam03": 0, "cam01": 1}}], "unmatched": []}
            ],
            "persons2d": persons2d, "persons_sigma2d": sigma2d
        });
        let dir = std::env::temp_dir().join(format!("upose3d-rigfile-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let path = dir.join("take.json");
        std::fs::write(&path, serde_json::to_vec(&take).expect("json")).expect("write");
        let clip = clip_from_json(&path, &specs).expect("a multi-person result reads");
        assert_eq!(clip.frames.len(), 3, "three 3D persons over the two frames");
        // Clip views follow the calibration (cam01, cam02, cam03); the result's
        // view index of cam01 is 1, of cam02 0, of cam03 2.
        let expect = |f: usize, view: usize, p: usize| -> Vec<Option<[f64; 2]>> {
            (0..joints.len())
                .map(|j| Some(pixel(f, view, p, j)))
                .collect()
        };
        assert_eq!(clip.frames[0][0].keypoints, expect(0, 1, 0));
        assert_eq!(clip.frames[0][1].keypoints, expect(0, 0, 1));
        assert_eq!(clip.frames[0][2].keypoints, expect(0, 2, 1));
        assert_eq!(
            clip.frames[0][1].sigma[0],
            [2.0, 2.0],
            "the sigma of 2D person 1"
        );
        assert_eq!(
            clip.frames[1][2].keypoints,
            vec![None; 3],
            "person 1 was not made from cam03"
        );
        assert_eq!(clip.frames[2][0].keypoints, expect(1, 1, 1));
        assert_eq!(clip.frames[2][1].keypoints, vec![None; 3]);
        // Without the sigma the result is refused with the reason.
        let mut old = take.clone();
        old.as_object_mut()
            .expect("object")
            .remove("persons_sigma2d");
        std::fs::write(&path, serde_json::to_vec(&old).expect("json")).expect("write");
        let error = match clip_from_json(&path, &specs) {
            Ok(_) => panic!("a result without persons_sigma2d was read"),
            Err(e) => e.to_string(),
        };
        assert!(error.contains("persons_sigma2d"), "{error}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
