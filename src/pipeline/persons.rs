//! Several people in one `/v1/triangulate` request (views with `persons`):
//! validation, then per frame the association of the views' 2D persons
//! (`associate::Associator`), identities over the frames (`associate::Tracker`),
//! and each person's own 3D solve over the frames it was found in
//! (`Pipeline::solve_clip`: the same methods, temporal prior and compiler
//! windows as a single-person request, per person).

use std::collections::BTreeMap;
use std::time::Instant;

use nalgebra::{Vector2, Vector3};
use rayon::prelude::*;

use super::clip::{
    camera_slot, missing_view, noise_unstated, person_observations, request_rig, score_threshold,
    solver_3d, validate_frame_count, Clip, PersonParts, MAX_KEYPOINTS,
};
use super::error::PipelineError;
use super::solve::{mm_per_unit, RigCheck};
use super::{Pipeline, StageTimes};
use crate::associate::{
    AssociationParams, Associator, BodyLimits, Tracker, TrackerParams, Unmatched,
    DEFAULT_MIN_COMMON_JOINTS,
};
use crate::camera::{Camera, CameraSpec};
use crate::estimator::{Keypoint2d, MirrorCheck};
use crate::schema::{
    FrameOutput, PersonOutput, PersonsFrameOutput, TrackOutput, TriangulateOptions,
    TriangulateRequest, UnmatchedOutput, UnmatchedReason, ViewInput,
};
use crate::triangulate::mle::{Solver3d, ViewKeypoints};

/// Most 2D persons one view of one frame may list.
pub const MAX_PERSONS_PER_VIEW: usize = 16;
/// Most pairs of 2D persons in different views of the same frame, summed over
/// a request's frames: the association's work grows with them (4 views × 5
/// persons make 150 a frame; 16 views × 5, 3,000).
pub const MAX_ASSOCIATION_PAIRS: usize = 500_000;

/// A validated multi-person request: per frame, camera and 2D person, keypoints
/// and sigma as a single-person view has them.
pub struct PersonsClip {
    pub cameras: Vec<Camera>,
    pub units: String,
    pub joints: Vec<String>,
    /// `[frame][camera in rig order][person]`.
    pub frames: Vec<Vec<Vec<ViewKeypoints>>>,
    /// `(frame, camera, person) → earlier person` for persons that repeat one
    /// (their keypoints are cleared).
    duplicates: BTreeMap<(usize, usize, usize), usize>,
    solver: Solver3d,
    /// Relabel each person's views mirrored against its other views (the
    /// images-in paths, as their one-person 2D stage does).
    mirror: Option<MirrorCheck>,
    /// As `Clip::noise_unstated`: no person gave `sigma` or `scores`.
    noise_unstated: bool,
    /// A take: each person's temporal solve runs over windows of the take
    /// (`Pipeline::solve_take_clip`) instead of refusing long clips.
    take: bool,
    /// Whether each person's solve judges the rig.
    rig_check: RigCheck,
}

/// The answer of a multi-person request.
pub struct SolvedPersons {
    pub frames: Vec<PersonsFrameOutput>,
    pub tracks: Vec<TrackOutput>,
    pub stages: StageTimes,
    /// The warnings of every person's solve, once each.
    pub warnings: Vec<String>,
}

/// Checks a request whose views list `persons` (a view may instead give one
/// person's `keypoints`) and returns its persons in camera order.
pub fn validate_persons(
    specs: Vec<CameraSpec>,
    request: &TriangulateRequest,
) -> Result<PersonsClip, PipelineError> {
    let (cameras, units) = request_rig(&specs, request)?;
    validate_person_sizes(request)?;
    let threshold = score_threshold(&request.options)?;
    let joints = request.joints.len();
    let mut frames = Vec::with_capacity(request.frames.len());
    for (f, frame) in request.frames.iter().enumerate() {
        let mut by_camera: Vec<Option<Vec<ViewKeypoints>>> = vec![None; cameras.len()];
        for (v, view) in frame.views.iter().enumerate() {
            let path = format!("frames[{f}].views[{v}]");
            let index = camera_slot(
                &cameras,
                &by_camera,
                &view.camera,
                &format!("{path}.camera"),
            )?;
            by_camera[index] = Some(view_persons(view, joints, &path, threshold)?);
        }
        frames.push(
            by_camera
                .into_iter()
                .map(Option::unwrap_or_default)
                .collect(),
        );
    }
    Ok(PersonsClip::new(
        cameras,
        units,
        request.joints.clone(),
        frames,
        solver_3d(request.options.solver),
    )
    .with_noise_unstated(noise_unstated(request)))
}

impl PersonsClip {
    /// The clip of `frames[frame][camera in rig order][person]`. A person that
    /// repeats an earlier one of its view exactly is listed as such and never
    /// taken: the association sees no keypoints of it.
    pub fn new(
        cameras: Vec<Camera>,
        units: String,
        joints: Vec<String>,
        mut frames: Vec<Vec<Vec<ViewKeypoints>>>,
        solver: Solver3d,
    ) -> Self {
        let mut duplicates = BTreeMap::new();
        for (f, frame) in frames.iter_mut().enumerate() {
            for (c, persons) in frame.iter_mut().enumerate() {
                for (p, q) in repeated_persons(persons) {
                    duplicates.insert((f, c, p), q);
                    persons[p].keypoints.fill(None);
                }
            }
        }
        Self {
            cameras,
            units,
            joints,
            frames,
            duplicates,
            solver,
            mirror: None,
            noise_unstated: false,
            take: false,
            rig_check: RigCheck::Judge,
        }
    }

    /// The clip of a caller that judges the rig elsewhere (a session's appends).
    pub fn without_rig_check(mut self) -> Self {
        self.rig_check = RigCheck::Skip;
        self
    }

    /// The clip of a recorded take (`upose3d run`): persons tracked longer than
    /// one temporal solve are solved in windows.
    pub fn for_take(mut self) -> Self {
        self.take = true;
        self
    }

    /// The clip of a request that said nothing of its keypoints' noise
    /// (`Clip::noise_unstated`).
    pub fn with_noise_unstated(mut self, unstated: bool) -> Self {
        self.noise_unstated = unstated;
        self
    }

    /// A 413 when the frames hold more pairs of 2D persons in different views
    /// than [`MAX_ASSOCIATION_PAIRS`] (the association's work grows with them).
    pub fn check_association_pairs(&self) -> Result<(), PipelineError> {
        let pairs: usize = self
            .frames
            .iter()
            .map(|frame| pairs_across_views(frame.iter().map(Vec::len)))
            .sum();
        if pairs > MAX_ASSOCIATION_PAIRS {
            return Err(too_many_pairs(pairs));
        }
        Ok(())
    }

    /// The clip with the left/right mirror check on every person's views.
    pub fn with_mirror_check(mut self) -> Self {
        self.mirror = Some(MirrorCheck::new(&self.cameras, &self.joints));
        self
    }
}

/// Relabels the views of one person's frame whose left/right labels are
/// mirrored against its other views; returns how many.
fn relabel_mirrored_views(mirror: &MirrorCheck, frame: &mut [ViewKeypoints]) -> usize {
    let views: Vec<Option<Vec<Keypoint2d>>> = frame
        .iter()
        .map(|view| {
            view.keypoints.iter().any(Option::is_some).then(|| {
                view.keypoints
                    .iter()
                    .zip(&view.sigma)
                    .map(|(k, s)| Keypoint2d {
                        xy: k.map_or(Vector2::repeat(f64::NAN), Vector2::from),
                        sigma: Vector2::from(*s),
                        // A missing joint takes no part in the check.
                        score: k.map_or(Some(0.0), |_| None),
                    })
                    .collect()
            })
        })
        .collect();
    let mirrored = mirror.mirrored(&views);
    for &c in &mirrored {
        mirror.relabel(&mut frame[c].keypoints);
        mirror.relabel(&mut frame[c].sigma);
    }
    mirrored.len()
}

fn validate_person_sizes(request: &TriangulateRequest) -> Result<(), PipelineError> {
    validate_frame_count(request)?;
    let mut persons = 0;
    let mut pairs = 0;
    for (f, frame) in request.frames.iter().enumerate() {
        let counts: Vec<usize> = frame
            .views
            .iter()
            .map(|view| view.persons.as_ref().map_or(1, Vec::len))
            .collect();
        if let Some((v, &count)) = counts
            .iter()
            .enumerate()
            .find(|(_, &n)| n > MAX_PERSONS_PER_VIEW)
        {
            return Err(PipelineError::too_large_at(
                format!("frames[{f}].views[{v}].persons"),
                format!("{count} persons; at most {MAX_PERSONS_PER_VIEW} per view"),
            ));
        }
        persons += counts.iter().sum::<usize>();
        pairs += pairs_across_views(counts.into_iter());
    }
    if pairs > MAX_ASSOCIATION_PAIRS {
        return Err(too_many_pairs(pairs));
    }
    let keypoints = persons * request.joints.len();
    if keypoints > MAX_KEYPOINTS {
        return Err(PipelineError::too_large(format!(
            "{keypoints} keypoints (persons × joints over all frames and views); at most {MAX_KEYPOINTS} per request"
        )));
    }
    Ok(())
}

/// `f` of every 2D person of `frames[frame][camera][person]`, in the same layout.
pub fn map_persons<T, U>(frames: &[Vec<Vec<T>>], f: impl Fn(&T) -> U) -> Vec<Vec<Vec<U>>> {
    frames
        .iter()
        .map(|frame| {
            frame
                .iter()
                .map(|persons| persons.iter().map(&f).collect())
                .collect()
        })
        .collect()
}

/// The pairs of 2D persons in different views of one frame, from each view's count.
fn pairs_across_views(counts: impl Iterator<Item = usize>) -> usize {
    let (total, squares) = counts.fold((0, 0), |(t, s), n| (t + n, s + n * n));
    (total * total - squares) / 2
}

fn too_many_pairs(pairs: usize) -> PipelineError {
    PipelineError::too_large(format!(
        "{pairs} pairs of 2D persons in different views to associate; at most \
         {MAX_ASSOCIATION_PAIRS} per request (fewer frames, cameras or persons per request)"
    ))
}

/// The 2D persons of one view: its `persons`, or its `keypoints` as one person.
fn view_persons(
    view: &ViewInput,
    joints: usize,
    path: &str,
    threshold: f64,
) -> Result<Vec<ViewKeypoints>, PipelineError> {
    match (&view.keypoints, &view.persons) {
        (Some(_), Some(_)) => Err(PipelineError::invalid(
            format!("{path}.persons"),
            "give `keypoints` (one person) or `persons`, not both",
        )),
        (None, None) => Err(PipelineError::invalid(
            format!("{path}.persons"),
            "missing: give `persons` (or one person's `keypoints`)",
        )),
        (Some(keypoints), None) => {
            let person = PersonParts {
                keypoints,
                sigma: view.sigma.as_deref(),
                scores: view.scores.as_deref(),
            };
            Ok(vec![person_observations(&person, joints, path, threshold)?])
        }
        (None, Some(persons)) => {
            if view.sigma.is_some() || view.scores.is_some() {
                return Err(PipelineError::invalid(
                    format!("{path}.sigma"),
                    "with `persons`, give `sigma` and `scores` inside each person",
                ));
            }
            persons
                .iter()
                .enumerate()
                .map(|(p, person)| {
                    let parts = PersonParts {
                        keypoints: &person.keypoints,
                        sigma: person.sigma.as_deref(),
                        scores: person.scores.as_deref(),
                    };
                    person_observations(&parts, joints, &format!("{path}.persons[{p}]"), threshold)
                })
                .collect()
        }
    }
}

/// `(person, earlier person)` for every person whose keypoints repeat an
/// earlier one's exactly (and that has any).
fn repeated_persons(persons: &[ViewKeypoints]) -> Vec<(usize, usize)> {
    let mut repeated = Vec::new();
    for (p, person) in persons.iter().enumerate() {
        if person.keypoints.iter().all(Option::is_none) {
            continue;
        }
        if let Some(q) = (0..p).find(|&q| persons[q].keypoints == person.keypoints) {
            repeated.push((p, q));
        }
    }
    repeated
}

/// One person found in one frame: its id and the 2D person of each camera.
struct Found {
    id: u32,
    members: Vec<Option<usize>>,
}

/// The association and identities of every frame.
struct Associated {
    found: Vec<Vec<Found>>,
    unmatched: Vec<Vec<UnmatchedOutput>>,
}

impl PersonsClip {
    /// Associates every frame (in parallel) and tracks the persons over them.
    fn associate(&self) -> Associated {
        let params = AssociationParams {
            min_common_joints: DEFAULT_MIN_COMMON_JOINTS.min(self.joints.len()),
            ..AssociationParams::default()
        };
        let associator = Associator::new(&self.cameras, params)
            .with_body_limits(BodyLimits::for_joints(&self.joints, &self.units));
        let associations: Vec<_> = self
            .frames
            .par_iter()
            .map(|frame| {
                let views: Vec<Vec<&[Option<[f64; 2]>]>> = frame
                    .iter()
                    .map(|persons| persons.iter().map(|p| p.keypoints.as_slice()).collect())
                    .collect();
                associator.associate(&views)
            })
            .collect();
        let mut tracker = Tracker::new(TrackerParams::for_unit(mm_per_unit(&self.units)));
        let mut found = Vec::with_capacity(associations.len());
        let mut unmatched = Vec::with_capacity(associations.len());
        for (f, association) in associations.into_iter().enumerate() {
            let rough: Vec<_> = association
                .groups
                .iter()
                .map(|g| g.joints.clone())
                .collect();
            let ids = tracker.assign(f, &rough);
            found.push(
                ids.into_iter()
                    .zip(association.groups)
                    .map(|(id, group)| Found {
                        id,
                        members: group.members,
                    })
                    .collect(),
            );
            unmatched.push(
                association
                    .unmatched
                    .into_iter()
                    .map(|(v, p, why)| self.unmatched_output(f, v, p, why))
                    .collect(),
            );
        }
        Associated { found, unmatched }
    }

    fn unmatched_output(
        &self,
        frame: usize,
        view: usize,
        person: usize,
        why: Unmatched,
    ) -> UnmatchedOutput {
        let duplicate_of = self.duplicates.get(&(frame, view, person)).copied();
        let reason = match (duplicate_of, why) {
            (Some(_), _) => UnmatchedReason::Duplicate,
            (None, Unmatched::TooFewKeypoints) => UnmatchedReason::TooFewKeypoints,
            (None, Unmatched::NoMatch) => UnmatchedReason::NoMatch,
        };
        UnmatchedOutput {
            camera: self.cameras[view].name().to_string(),
            person,
            reason,
            duplicate_of,
        }
    }

    fn views_2d(&self, members: &[Option<usize>]) -> BTreeMap<String, usize> {
        members
            .iter()
            .enumerate()
            .filter_map(|(v, m)| m.map(|p| (self.cameras[v].name().to_string(), p)))
            .collect()
    }

    /// The single-person clip of one id over `first..=last`: the 2D person it
    /// took in each camera where it was found, nothing elsewhere; and how many
    /// of its views were relabelled as mirrored.
    fn person_clip(
        &self,
        first: usize,
        members_by_frame: &BTreeMap<usize, &[Option<usize>]>,
        last: usize,
    ) -> (Clip, usize) {
        let joints = self.joints.len();
        let mut relabelled = 0;
        let frames = (first..=last)
            .map(|f| {
                let members = members_by_frame.get(&f);
                let mut frame: Vec<ViewKeypoints> = (0..self.cameras.len())
                    .map(|v| {
                        members
                            .and_then(|m| m[v])
                            .map_or_else(|| missing_view(joints), |p| self.frames[f][v][p].clone())
                    })
                    .collect();
                if let Some(mirror) = &self.mirror {
                    relabelled += relabel_mirrored_views(mirror, &mut frame);
                }
                frame
            })
            .collect();
        let clip = Clip {
            cameras: self.cameras.clone(),
            units: self.units.clone(),
            joints: self.joints.clone(),
            frames,
            solver: self.solver,
            image_density: None,
            noise_unstated: self.noise_unstated,
        };
        (clip, relabelled)
    }
}

impl Pipeline {
    /// Associates, tracks and solves every person of a multi-person clip.
    pub async fn solve_persons(
        &self,
        clip: PersonsClip,
        options: &TriangulateOptions,
    ) -> Result<(PersonsClip, SolvedPersons), PipelineError> {
        let started = Instant::now();
        let (clip, associated) = tokio::task::spawn_blocking(move || {
            let associated = clip.associate();
            (clip, associated)
        })
        .await
        .map_err(|e| PipelineError::internal(format!("association task failed: {e}")))?;
        let mut stages = StageTimes::default();
        stages.push("association", started.elapsed());

        let mut by_id: BTreeMap<u32, BTreeMap<usize, &[Option<usize>]>> = BTreeMap::new();
        for (f, found) in associated.found.iter().enumerate() {
            for person in found {
                by_id
                    .entry(person.id)
                    .or_default()
                    .insert(f, &person.members);
            }
        }
        let mut frames: Vec<PersonsFrameOutput> = associated
            .unmatched
            .iter()
            .map(|unmatched| PersonsFrameOutput {
                persons: Vec::new(),
                unmatched: unmatched.clone(),
            })
            .collect();
        let mut tracks = Vec::with_capacity(by_id.len());
        let mut warnings: Vec<String> = Vec::new();
        let limits = BodyLimits::for_joints(&clip.joints, &clip.units);
        for (id, members_by_frame) in &by_id {
            let (Some(&first), Some(&last)) = (
                members_by_frame.keys().next(),
                members_by_frame.keys().next_back(),
            ) else {
                continue;
            };
            let (person_clip, relabelled) = clip.person_clip(first, members_by_frame, last);
            if relabelled > 0 {
                warnings.push(format!(
                    "person {id}: {relabelled} view(s) had mirrored left/right labels and were relabelled"
                ));
            }
            let (_, solved) = if clip.take {
                self.solve_take_clip_checked(person_clip, options, clip.rig_check)
                    .await?
            } else {
                self.solve_clip_checked(person_clip, options, clip.rig_check)
                    .await?
            };
            stages.add(&solved.stages);
            for warning in solved.warnings {
                if !warnings.contains(&warning) {
                    warnings.push(warning);
                }
            }
            let mut dropped = 0;
            for (offset, mut pose) in solved.frames.into_iter().enumerate() {
                let f = first + offset;
                let Some(members) = members_by_frame.get(&f) else {
                    continue;
                };
                if let Some(limits) = &limits {
                    dropped += drop_impossible_joints(limits, &mut pose);
                }
                frames[f].persons.push(PersonOutput {
                    id: *id,
                    pose,
                    views_2d: clip.views_2d(members),
                });
            }
            if dropped > 0 {
                warnings.push(format!(
                    "person {id}: {dropped} joint(s) left out where a bone to them would be longer than any human's"
                ));
            }
            tracks.push(TrackOutput {
                id: *id,
                first_frame: first,
                last_frame: last,
                frames: members_by_frame.len(),
                temporal_prior: solved.temporal_prior,
                sigma_scale: solved.sigma_scale,
                placement_sd: solved.placement_sd,
            });
        }
        Ok((
            clip,
            SolvedPersons {
                frames,
                tracks,
                stages,
                warnings,
            },
        ))
    }
}

/// Leaves out the joints of one person's frame that no body could have where
/// they are ([`BodyLimits::impossible_joints`]: a wrist 1.3 m from its elbow);
/// returns how many.
fn drop_impossible_joints(limits: &BodyLimits, pose: &mut FrameOutput) -> usize {
    let joints: Vec<Option<Vector3<f64>>> = pose
        .keypoints3d
        .iter()
        .map(|p| p.map(Vector3::from))
        .collect();
    let impossible = limits.impossible_joints(&joints);
    // A method without covariances (dlt) or reprojection errors leaves those empty.
    for &joint in &impossible {
        if let Some(point) = pose.keypoints3d.get_mut(joint) {
            *point = None;
        }
        if let Some(covariance) = pose.covariance.get_mut(joint) {
            *covariance = None;
        }
        if let Some(error) = pose.reprojection_error_px.get_mut(joint) {
            *error = None;
        }
        if let Some(views) = pose.views_used.get_mut(joint) {
            views.clear();
        }
        if let Some(views) = pose.views_discounted.get_mut(joint) {
            views.clear();
        }
    }
    impossible.len()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names() -> Vec<String> {
        ["left_shoulder", "left_elbow", "left_wrist"]
            .iter()
            .map(|s| s.to_string())
            .collect()
    }

    fn pose(covariances: bool) -> FrameOutput {
        let joints = 3;
        FrameOutput {
            keypoints3d: vec![
                Some([0.0, 0.0, 1400.0]),
                Some([0.0, 0.0, 1120.0]),
                Some([0.0, 0.0, 0.0]), // a wrist 1.12 m from its elbow
            ],
            covariance: if covariances {
                vec![Some([1.0; 6]); joints]
            } else {
                Vec::new()
            },
            reprojection_error_px: Vec::new(),
            views_used: vec![vec!["cam0".to_string(), "cam1".to_string()]; joints],
            views_discounted: vec![Vec::new(); joints],
        }
    }

    #[test]
    fn a_joint_no_body_could_have_is_left_out_with_or_without_covariances() {
        let limits = BodyLimits::for_joints(&names(), "mm").expect("limits");
        for covariances in [true, false] {
            let mut frame = pose(covariances);
            assert_eq!(drop_impossible_joints(&limits, &mut frame), 1);
            assert_eq!(frame.keypoints3d[2], None);
            assert!(frame.views_used[2].is_empty());
            assert!(frame.keypoints3d[1].is_some(), "the elbow stays");
            if covariances {
                assert_eq!(frame.covariance[2], None);
            }
        }
    }
}
