//! `upose3d eval-persons`: the synthetic multi-person benchmark
//! (`upose3d-multiperson-bench-v1`, `training/scripts/make_multiperson_set.py`)
//! through the multi-person path of `/v1/triangulate` in process
//! (`pipeline::validate_persons` + `Pipeline::solve_persons`), scored against the
//! ground truth: actor-frames found, identity switches, persons made from the
//! bystander, mixed persons, and each actor's MPJPE against solving that actor
//! alone (its own 2D persons, the same method).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::run::EvalMethod;
use super::EvalError;
use crate::camera::CameraSpec;
use crate::pipeline::{validate, validate_persons, Pipeline};
use crate::schema::{
    FrameInput, NumberOrAuto, PersonInput, PersonsFrameOutput, TriangulateOptions,
    TriangulateRequest, ViewInput,
};

/// The `format` of a multi-person benchmark file.
pub const PERSONS_FORMAT: &str = "upose3d-multiperson-bench-v1";
/// The owner of a 2D person that is the bystander.
const BYSTANDER: i64 = -1;

/// One multi-person benchmark file.
#[derive(Debug, Deserialize)]
pub struct PersonsSet {
    pub format: String,
    pub units: String,
    pub joints: Vec<String>,
    pub clips: Vec<PersonsClipSample>,
    #[serde(default)]
    pub generator: serde_json::Value,
}

/// One clip: several actors in one rig, with each 2D person's owner.
#[derive(Debug, Deserialize)]
pub struct PersonsClipSample {
    pub id: usize,
    pub actors: usize,
    #[serde(default)]
    pub frame_rate: Option<f64>,
    pub cameras: Vec<CameraSpec>,
    /// `/v1/triangulate` frames with `persons` per view.
    pub frames: Vec<FrameInput>,
    /// `[frame][view][person]`: the actor of each 2D person, −1 for the bystander.
    pub owners: Vec<Vec<Vec<i64>>>,
    /// `[actor][frame][joint]` ground truth, mm.
    pub joints3d_mm: Vec<Vec<Vec<[f64; 3]>>>,
    #[serde(default)]
    pub min_pelvis_distance_mm: Option<f64>,
}

impl PersonsSet {
    /// Reads and checks a benchmark file.
    pub fn read(path: &Path) -> Result<Self, EvalError> {
        let bytes = std::fs::read(path).map_err(|source| EvalError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let set: PersonsSet =
            serde_json::from_slice(&bytes).map_err(|e| EvalError::invalid(path, e.to_string()))?;
        if set.format != PERSONS_FORMAT {
            return Err(EvalError::invalid(
                path,
                format!("format {:?}, expected {PERSONS_FORMAT:?}", set.format),
            ));
        }
        for clip in &set.clips {
            clip.check()
                .map_err(|m| EvalError::invalid(path, format!("clip {}: {m}", clip.id)))?;
        }
        Ok(set)
    }
}

impl PersonsClipSample {
    fn check(&self) -> Result<(), String> {
        if self.owners.len() != self.frames.len() || self.joints3d_mm.len() != self.actors {
            return Err("owners / joints3d_mm do not match frames / actors".into());
        }
        for (frame, owners) in self.frames.iter().zip(&self.owners) {
            if frame.views.len() != owners.len() {
                return Err("owners per view do not match the views".into());
            }
            for (view, owners) in frame.views.iter().zip(owners) {
                if view.persons.as_ref().map_or(0, Vec::len) != owners.len() {
                    return Err("owners do not match the persons of a view".into());
                }
            }
        }
        Ok(())
    }

    /// The multi-person `/v1/triangulate` request of the clip.
    pub fn request(&self, joints: &[String], options: &TriangulateOptions) -> TriangulateRequest {
        TriangulateRequest {
            cameras: Some(self.cameras.clone()),
            rig: None,
            joints: joints.to_vec(),
            frames: self.frames.clone(),
            options: options.clone(),
        }
    }

    /// One actor alone: each view's 2D person of that actor (or no keypoints).
    fn solo_request(
        &self,
        actor: usize,
        joints: &[String],
        options: &TriangulateOptions,
    ) -> TriangulateRequest {
        let frames = self
            .frames
            .iter()
            .zip(&self.owners)
            .map(|(frame, owners)| FrameInput {
                views: frame
                    .views
                    .iter()
                    .zip(owners)
                    .map(|(view, owners)| {
                        let person = owners
                            .iter()
                            .position(|&o| o == actor as i64)
                            .and_then(|p| view.persons.as_ref()?.get(p));
                        solo_view(&view.camera, person, joints.len())
                    })
                    .collect(),
            })
            .collect();
        TriangulateRequest {
            cameras: Some(self.cameras.clone()),
            rig: None,
            joints: joints.to_vec(),
            frames,
            options: options.clone(),
        }
    }

    /// `[frame]`: the actors listed in at least two views.
    fn visible_actors(&self) -> Vec<Vec<usize>> {
        self.owners
            .iter()
            .map(|views| {
                (0..self.actors)
                    .filter(|&a| {
                        views
                            .iter()
                            .filter(|owners| owners.contains(&(a as i64)))
                            .count()
                            >= 2
                    })
                    .collect()
            })
            .collect()
    }
}

fn solo_view(camera: &str, person: Option<&PersonInput>, joints: usize) -> ViewInput {
    match person {
        Some(person) => ViewInput {
            camera: camera.to_string(),
            keypoints: Some(person.keypoints.clone()),
            persons: None,
            sigma: person.sigma.clone(),
            scores: person.scores.clone(),
        },
        None => ViewInput {
            camera: camera.to_string(),
            keypoints: Some(vec![None; joints]),
            persons: None,
            sigma: None,
            scores: None,
        },
    }
}

/// The figures of one method on a multi-person set.
#[derive(Debug, Clone, Default, Serialize)]
pub struct PersonsReport {
    pub method: String,
    pub clips: usize,
    /// Actor-frames where the actor is listed in at least two views.
    pub actor_frames: usize,
    /// Of those, the ones a 3D person stands for (its 2D persons are mostly that actor's).
    pub found: usize,
    pub found_fraction: f64,
    /// Changes of the id that stands for an actor, inside a clip.
    pub id_switches: usize,
    /// 3D persons that took the bystander's 2D person.
    pub persons_with_bystander: usize,
    /// 3D persons whose 2D persons belong to more than one actor.
    pub mixed_persons: usize,
    /// 3D persons that stand for an actor another person of the frame stands for.
    pub split_persons: usize,
    /// Mean joint error of the found actor-frames, mm, on the joints both this
    /// and the solo solve answered.
    pub mpjpe_mm: f64,
    /// The same joints solved from each actor's own 2D persons alone.
    pub solo_mpjpe_mm: f64,
    /// `mpjpe_mm / solo_mpjpe_mm`.
    pub mpjpe_ratio: f64,
    /// Fraction of the found actor-frames' joints answered (multi / solo).
    pub answered_fraction: f64,
    pub solo_answered_fraction: f64,
    /// Per actor count (2 … 5): actor-frames, found, id switches, MPJPE ratio.
    pub by_actors: BTreeMap<usize, ActorCountReport>,
    /// Association (matching + tracking) time per frame, ms.
    pub association_ms_per_frame: f64,
    /// The whole multi-person request per frame, ms.
    pub total_ms_per_frame: f64,
}

/// The figures of the clips with one actor count.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ActorCountReport {
    pub clips: usize,
    pub actor_frames: usize,
    pub found: usize,
    pub id_switches: usize,
    pub mpjpe_mm: f64,
    pub solo_mpjpe_mm: f64,
}

/// The score of one or more clips (running sums).
#[derive(Debug, Default)]
pub struct Tally {
    /// Actor-frames where the actor is listed in at least two views.
    pub actor_frames: usize,
    /// Of those, the ones a 3D person stands for.
    pub found: usize,
    pub id_switches: usize,
    /// 3D persons that took the bystander's 2D person.
    pub with_bystander: usize,
    /// 3D persons whose 2D persons belong to more than one owner.
    pub mixed: usize,
    /// Extra 3D persons for an actor already stood for in the frame.
    pub split: usize,
    error_sum: f64,
    solo_error_sum: f64,
    common_joints: usize,
    answered: usize,
    solo_answered: usize,
    joints_scored: usize,
}

impl Tally {
    fn add(&mut self, other: &Tally) {
        self.actor_frames += other.actor_frames;
        self.found += other.found;
        self.id_switches += other.id_switches;
        self.with_bystander += other.with_bystander;
        self.mixed += other.mixed;
        self.split += other.split;
        self.error_sum += other.error_sum;
        self.solo_error_sum += other.solo_error_sum;
        self.common_joints += other.common_joints;
        self.answered += other.answered;
        self.solo_answered += other.solo_answered;
        self.joints_scored += other.joints_scored;
    }

    fn mpjpe(&self) -> (f64, f64) {
        let n = self.common_joints.max(1) as f64;
        (self.error_sum / n, self.solo_error_sum / n)
    }
}

/// The actor a 3D person stands for (most of its 2D persons; none when the
/// bystander is the most), and whether its 2D persons belong to several owners.
fn owner_of(
    views_2d: &BTreeMap<String, usize>,
    camera_index: &BTreeMap<&str, usize>,
    owners: &[Vec<i64>],
) -> (Option<usize>, bool, bool) {
    let mut counts: BTreeMap<i64, usize> = BTreeMap::new();
    for (camera, person) in views_2d {
        let owner = camera_index
            .get(camera.as_str())
            .and_then(|&v| owners.get(v)?.get(*person))
            .copied()
            .unwrap_or(BYSTANDER);
        *counts.entry(owner).or_default() += 1;
    }
    let with_bystander = counts.contains_key(&BYSTANDER);
    let mixed = counts.len() > 1;
    let best = counts
        .iter()
        .max_by_key(|(owner, count)| (**count, -**owner))
        .map(|(owner, _)| *owner);
    let actor = best.filter(|&o| o >= 0).map(|o| o as usize);
    (actor, mixed, with_bystander)
}

fn point_error(a: &Option<[f64; 3]>, truth: &[f64; 3]) -> Option<f64> {
    let a = a.as_ref()?;
    Some(((a[0] - truth[0]).powi(2) + (a[1] - truth[1]).powi(2) + (a[2] - truth[2]).powi(2)).sqrt())
}

/// Scores one clip's answer against the truth and, when given, the solo
/// answers (`[actor][frame][joint]`; the MPJPE is on the joints both answered).
pub fn score_clip(
    clip: &PersonsClipSample,
    frames: &[PersonsFrameOutput],
    solo: Option<&[Vec<Vec<Option<[f64; 3]>>>]>,
) -> Tally {
    let camera_index: BTreeMap<&str, usize> = clip
        .frames
        .first()
        .map(|f| {
            f.views
                .iter()
                .enumerate()
                .map(|(v, view)| (view.camera.as_str(), v))
                .collect()
        })
        .unwrap_or_default();
    let visible = clip.visible_actors();
    let mut tally = Tally::default();
    let mut last_id: Vec<Option<u32>> = vec![None; clip.actors];
    for (f, output) in frames.iter().enumerate() {
        let owners = &clip.owners[f];
        let mut by_actor: BTreeMap<usize, Vec<&crate::schema::PersonOutput>> = BTreeMap::new();
        for person in &output.persons {
            let (actor, mixed, with_bystander) = owner_of(&person.views_2d, &camera_index, owners);
            tally.mixed += usize::from(mixed);
            tally.with_bystander += usize::from(with_bystander);
            if let Some(actor) = actor {
                by_actor.entry(actor).or_default().push(person);
            }
        }
        for &actor in &visible[f] {
            tally.actor_frames += 1;
            let Some(persons) = by_actor.get(&actor) else {
                continue;
            };
            tally.found += 1;
            tally.split += persons.len() - 1;
            let person = persons
                .iter()
                .max_by_key(|p| p.views_2d.len())
                .copied()
                .unwrap_or(persons[0]);
            if last_id[actor].is_some_and(|id| id != person.id) {
                tally.id_switches += 1;
            }
            last_id[actor] = Some(person.id);
            let Some(solo) = solo else { continue };
            let truth = &clip.joints3d_mm[actor][f];
            for (j, gt) in truth.iter().enumerate() {
                let multi = person
                    .pose
                    .keypoints3d
                    .get(j)
                    .and_then(|p| point_error(p, gt));
                let alone = solo[actor][f].get(j).and_then(|p| point_error(p, gt));
                tally.joints_scored += 1;
                tally.answered += usize::from(multi.is_some());
                tally.solo_answered += usize::from(alone.is_some());
                if let (Some(m), Some(s)) = (multi, alone) {
                    tally.error_sum += m;
                    tally.solo_error_sum += s;
                    tally.common_joints += 1;
                }
            }
        }
    }
    tally
}

/// Runs `method` over every clip of the set, multi-person and solo, and scores it.
pub async fn evaluate_persons(
    pipeline: &Pipeline,
    set: &PersonsSet,
    method: EvalMethod,
    acceleration_sd: NumberOrAuto,
) -> Result<PersonsReport, EvalError> {
    let mut options = TriangulateOptions::default();
    method.set_options(&mut options, acceleration_sd);
    let failed = |clip: usize, message: String| EvalError::Sample {
        method: method.name(),
        sample: clip,
        message,
    };
    let mut total = Tally::default();
    let mut by_count: BTreeMap<usize, (usize, Tally)> = BTreeMap::new();
    let (mut association_ms, mut total_ms, mut frame_count) = (0.0, 0.0, 0usize);
    for clip in &set.clips {
        let mut options = options.clone();
        if options.acceleration_sd.is_some() {
            options.frame_rate = clip.frame_rate;
        }
        let request = clip.request(&set.joints, &options);
        let started = Instant::now();
        let persons_clip = validate_persons(clip.cameras.clone(), &request)
            .map_err(|e| failed(clip.id, e.to_string()))?;
        let (_, solved) = pipeline
            .solve_persons(persons_clip, &options)
            .await
            .map_err(|e| failed(clip.id, e.to_string()))?;
        total_ms += started.elapsed().as_secs_f64() * 1e3;
        association_ms += solved
            .stages
            .iter()
            .filter(|(s, _)| *s == "association")
            .map(|(_, d)| d.as_secs_f64() * 1e3)
            .sum::<f64>();
        frame_count += clip.frames.len();
        let mut solo = Vec::with_capacity(clip.actors);
        for actor in 0..clip.actors {
            let request = clip.solo_request(actor, &set.joints, &options);
            let single = validate(clip.cameras.clone(), &request)
                .map_err(|e| failed(clip.id, e.to_string()))?;
            let (_, alone) = pipeline
                .solve_clip(single, &options)
                .await
                .map_err(|e| failed(clip.id, e.to_string()))?;
            solo.push(
                alone
                    .frames
                    .into_iter()
                    .map(|f| f.keypoints3d)
                    .collect::<Vec<_>>(),
            );
        }
        let tally = score_clip(clip, &solved.frames, Some(&solo));
        total.add(&tally);
        let entry = by_count.entry(clip.actors).or_default();
        entry.0 += 1;
        entry.1.add(&tally);
    }
    let (mpjpe_mm, solo_mpjpe_mm) = total.mpjpe();
    let frames = frame_count.max(1) as f64;
    Ok(PersonsReport {
        method: method.name().to_string(),
        clips: set.clips.len(),
        actor_frames: total.actor_frames,
        found: total.found,
        found_fraction: total.found as f64 / total.actor_frames.max(1) as f64,
        id_switches: total.id_switches,
        persons_with_bystander: total.with_bystander,
        mixed_persons: total.mixed,
        split_persons: total.split,
        mpjpe_mm,
        solo_mpjpe_mm,
        mpjpe_ratio: mpjpe_mm / solo_mpjpe_mm,
        answered_fraction: total.answered as f64 / total.joints_scored.max(1) as f64,
        solo_answered_fraction: total.solo_answered as f64 / total.joints_scored.max(1) as f64,
        by_actors: by_count
            .into_iter()
            .map(|(actors, (clips, t))| {
                let (mpjpe_mm, solo_mpjpe_mm) = t.mpjpe();
                (
                    actors,
                    ActorCountReport {
                        clips,
                        actor_frames: t.actor_frames,
                        found: t.found,
                        id_switches: t.id_switches,
                        mpjpe_mm,
                        solo_mpjpe_mm,
                    },
                )
            })
            .collect(),
        association_ms_per_frame: association_ms / frames,
        total_ms_per_frame: total_ms / frames,
    })
}

/// The report file of `upose3d eval-persons`.
#[derive(Debug, Serialize)]
pub struct PersonsEvalFile {
    pub set: PathBuf,
    pub generator: serde_json::Value,
    pub command: String,
    pub git_head: Option<String>,
    pub models: Vec<String>,
    pub reports: Vec<PersonsReport>,
}
