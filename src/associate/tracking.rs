//! Identities over time: each frame's 3D persons are matched to the tracks of
//! the frames before (minimum-cost assignment on the median joint distance to
//! each track's constant-velocity prediction, gated); a person no track takes
//! starts a new track with a new id, and a track unseen for too long ends (a
//! person who comes back later gets a new id).

use nalgebra::Vector3;

use super::assignment::{min_cost_assignment, CostMatrix};
use super::matching::median_distance;

/// Settings of the tracker, in rig units.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackerParams {
    /// Largest median joint distance between a person and a track's prediction
    /// one frame after the track was last seen.
    pub gate: f64,
    /// How much the gate grows per further frame the track went unseen.
    pub gate_growth_per_frame: f64,
    /// Frames a track may go unseen before it ends.
    pub max_missed_frames: usize,
    /// An unseen track predicted closer than this (median joint distance) to a
    /// seen one ends: it is that person's shadow.
    pub shadow_distance: f64,
}

/// Default gate, millimetres: a person moves far less than this between frames,
/// and two people cannot stand closer than about a shoulder width.
pub const DEFAULT_GATE_MM: f64 = 400.0;
/// Default growth of the gate per unseen frame, millimetres.
pub const DEFAULT_GATE_GROWTH_MM: f64 = 100.0;
/// Default shadow distance, millimetres: less than two people can stand apart.
pub const DEFAULT_SHADOW_MM: f64 = 200.0;
/// Default frames a track survives unseen.
pub const DEFAULT_MAX_MISSED_FRAMES: usize = 15;
/// Weight of the newest displacement in a track's velocity.
const VELOCITY_SMOOTHING: f64 = 0.5;
/// The second round's gate, times the first's.
const SECOND_ROUND_GATE_FACTOR: f64 = 2.5;
/// Fewest joints a person and a track must share to be compared.
const MIN_SHARED_JOINTS: usize = 3;

impl TrackerParams {
    /// The defaults in a rig whose unit is `mm_per_unit` millimetres.
    pub fn for_unit(mm_per_unit: f64) -> Self {
        TrackerParams {
            gate: DEFAULT_GATE_MM / mm_per_unit,
            gate_growth_per_frame: DEFAULT_GATE_GROWTH_MM / mm_per_unit,
            max_missed_frames: DEFAULT_MAX_MISSED_FRAMES,
            shadow_distance: DEFAULT_SHADOW_MM / mm_per_unit,
        }
    }
}

struct Track {
    id: u32,
    joints: Vec<Option<Vector3<f64>>>,
    velocity: Vector3<f64>,
    last_frame: usize,
}

impl Track {
    fn predicted(&self, frame: usize) -> Vec<Option<Vector3<f64>>> {
        let shift = self.velocity * (frame - self.last_frame) as f64;
        self.joints.iter().map(|j| j.map(|p| p + shift)).collect()
    }

    fn update(&mut self, frame: usize, joints: &[Option<Vector3<f64>>]) {
        let gap = (frame - self.last_frame).max(1) as f64;
        let displacements: Vec<Vector3<f64>> = self
            .joints
            .iter()
            .zip(joints)
            .filter_map(|(old, new)| Some(new.as_ref()? - old.as_ref()?))
            .collect();
        if let Some(step) = coordinate_median(&displacements) {
            self.velocity =
                VELOCITY_SMOOTHING * step / gap + (1.0 - VELOCITY_SMOOTHING) * self.velocity;
        }
        let shift = self.velocity * gap;
        for (old, new) in self.joints.iter_mut().zip(joints) {
            *old = new.or_else(|| old.map(|p| p + shift));
        }
        self.last_frame = frame;
    }
}

/// The tracks of one clip (or session).
pub struct Tracker {
    params: TrackerParams,
    tracks: Vec<Track>,
    next_id: u32,
}

impl Tracker {
    pub fn new(params: TrackerParams) -> Self {
        Tracker {
            params,
            tracks: Vec::new(),
            next_id: 0,
        }
    }

    /// The id of each of this frame's persons (rough 3D per joint), in order.
    /// Frames must come in increasing order. Two rounds: the tracks and persons
    /// within the gate first, then the ones left within a looser gate (a person
    /// whose rough 3D was off for a frame keeps its id rather than starting a
    /// second track beside its own).
    pub fn assign(&mut self, frame: usize, persons: &[Vec<Option<Vector3<f64>>>]) -> Vec<u32> {
        let max_missed = self.params.max_missed_frames;
        self.tracks
            .retain(|t| frame.saturating_sub(t.last_frame) <= max_missed);
        let distances: Vec<Vec<Option<f64>>> = self
            .tracks
            .iter()
            .map(|track| {
                let predicted = track.predicted(frame);
                persons
                    .iter()
                    .map(|person| median_distance(&predicted, person, MIN_SHARED_JOINTS))
                    .collect()
            })
            .collect();
        let mut ids: Vec<Option<u32>> = vec![None; persons.len()];
        let mut taken = vec![false; self.tracks.len()];
        for gate_factor in [1.0, SECOND_ROUND_GATE_FACTOR] {
            let mut costs = CostMatrix::new(self.tracks.len(), persons.len());
            for (row, track) in self.tracks.iter().enumerate() {
                if taken[row] {
                    continue;
                }
                let gate = gate_factor * self.gate(frame, track);
                for (col, distance) in distances[row].iter().enumerate() {
                    match distance {
                        Some(d) if *d <= gate && ids[col].is_none() => costs.set(row, col, *d),
                        _ => {}
                    }
                }
            }
            for (row, col) in min_cost_assignment(&costs) {
                ids[col] = Some(self.tracks[row].id);
                taken[row] = true;
                self.tracks[row].update(frame, &persons[col]);
            }
        }
        self.drop_shadows(frame, &taken);
        ids.into_iter()
            .zip(persons)
            .map(|(id, person)| id.unwrap_or_else(|| self.start(frame, person)))
            .collect()
    }

    /// Ends every track that went unseen this frame while predicted onto a
    /// track that was seen: two tracks on one person would take turns.
    fn drop_shadows(&mut self, frame: usize, taken: &[bool]) {
        let seen: Vec<Vec<Option<Vector3<f64>>>> = self
            .tracks
            .iter()
            .zip(taken)
            .filter(|(_, &t)| t)
            .map(|(track, _)| track.joints.clone())
            .collect();
        let shadow = self.params.shadow_distance;
        let mut index = 0;
        self.tracks.retain(|track| {
            let keep = taken[index]
                || !seen.iter().any(|joints| {
                    median_distance(&track.predicted(frame), joints, MIN_SHARED_JOINTS)
                        .is_some_and(|d| d < shadow)
                });
            index += 1;
            keep
        });
    }

    /// The gate of a track in a frame: wider the longer it went unseen.
    fn gate(&self, frame: usize, track: &Track) -> f64 {
        let gap = frame.saturating_sub(track.last_frame).max(1);
        self.params.gate + self.params.gate_growth_per_frame * (gap - 1) as f64
    }

    fn start(&mut self, frame: usize, joints: &[Option<Vector3<f64>>]) -> u32 {
        let id = self.next_id;
        self.next_id += 1;
        self.tracks.push(Track {
            id,
            joints: joints.to_vec(),
            velocity: Vector3::zeros(),
            last_frame: frame,
        });
        id
    }
}

/// The per-axis median of displacements: one joint triangulated far off (nearly
/// parallel rays) does not throw the track's velocity.
fn coordinate_median(displacements: &[Vector3<f64>]) -> Option<Vector3<f64>> {
    if displacements.is_empty() {
        return None;
    }
    let mut axis = Vec::with_capacity(displacements.len());
    let mut median = Vector3::zeros();
    for a in 0..3 {
        axis.clear();
        axis.extend(displacements.iter().map(|d| d[a]));
        axis.sort_by(f64::total_cmp);
        median[a] = axis[axis.len() / 2];
    }
    Some(median)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn person(centre: Vector3<f64>) -> Vec<Option<Vector3<f64>>> {
        (0..6)
            .map(|j| Some(centre + Vector3::new(0.0, 40.0 * j as f64, 300.0 * j as f64)))
            .collect()
    }

    #[test]
    fn two_people_passing_close_keep_their_ids() {
        let mut tracker = Tracker::new(TrackerParams::for_unit(1.0));
        let mut first_ids = None;
        for frame in 0..60 {
            // Walk towards each other along x, 300 mm apart in y, 40 mm per frame.
            let t = frame as f64 * 40.0;
            let a = person(Vector3::new(-1200.0 + t, -150.0, 0.0));
            let b = person(Vector3::new(1200.0 - t, 150.0, 0.0));
            // Present them in an order that changes every frame.
            let (persons, swapped) = if frame % 3 == 0 {
                (vec![b, a], true)
            } else {
                (vec![a, b], false)
            };
            let ids = tracker.assign(frame, &persons);
            let (id_a, id_b) = if swapped {
                (ids[1], ids[0])
            } else {
                (ids[0], ids[1])
            };
            match first_ids {
                None => first_ids = Some((id_a, id_b)),
                Some(expected) => assert_eq!((id_a, id_b), expected, "frame {frame}"),
            }
        }
    }

    #[test]
    fn a_track_survives_a_short_gap_and_ends_after_a_long_one() {
        let mut tracker = Tracker::new(TrackerParams::for_unit(1.0));
        let at = |frame: usize| person(Vector3::new(20.0 * frame as f64, 0.0, 0.0));
        let id = tracker.assign(0, &[at(0)])[0];
        assert_eq!(tracker.assign(1, &[at(1)]), vec![id]);
        // Unseen for 5 frames, then seen where its velocity predicts.
        assert_eq!(tracker.assign(7, &[at(7)]), vec![id]);
        // Unseen for longer than the tracks live: a new id.
        let later = 8 + DEFAULT_MAX_MISSED_FRAMES;
        assert_ne!(tracker.assign(later, &[at(later)]), vec![id]);
    }

    #[test]
    fn a_person_far_from_every_track_gets_a_new_id() {
        let mut tracker = Tracker::new(TrackerParams::for_unit(1.0));
        let id = tracker.assign(0, &[person(Vector3::zeros())])[0];
        let ids = tracker.assign(
            1,
            &[
                person(Vector3::zeros()),
                person(Vector3::new(3000.0, 0.0, 0.0)),
            ],
        );
        assert_eq!(ids[0], id);
        assert_ne!(ids[1], id);
        // Metres: the same scene in a rig measured in m keeps the same answer.
        let mut in_metres = Tracker::new(TrackerParams::for_unit(1000.0));
        let scaled = |c: Vector3<f64>| {
            person(c)
                .into_iter()
                .map(|j| j.map(|p| p / 1000.0))
                .collect::<Vec<_>>()
        };
        let first = in_metres.assign(0, &[scaled(Vector3::zeros())])[0];
        let next = in_metres.assign(
            1,
            &[
                scaled(Vector3::zeros()),
                scaled(Vector3::new(3000.0, 0.0, 0.0)),
            ],
        );
        assert_eq!(next[0], first);
        assert_ne!(next[1], first);
    }
}
