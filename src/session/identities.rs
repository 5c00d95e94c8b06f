//! Person identities across a multi-person session's solves: each solve tracks
//! the people of its own frames with ids of its own; the frames it shares with
//! what was already answered (its history) say which of its ids is which person
//! of the session — the one whose 2D people (per camera, which person of the
//! view) it took most often — and a person seen for the first time gets a new id.

use std::collections::{BTreeMap, VecDeque};

use crate::schema::PersonsFrameOutput;

/// Per camera, the index of the 2D person a 3D person took.
type Members = BTreeMap<String, usize>;

/// The session ids of the people of the answered frames still in the history.
#[derive(Debug, Default)]
pub struct Identities {
    answered: VecDeque<(u64, Vec<(u32, Members)>)>,
    next_id: u32,
}

impl Identities {
    /// Window id → session id for a solve whose frames start at `window_start`:
    /// by the most shared 2D members over the frames already answered, one to one,
    /// new ids for the rest (in window-id order).
    pub fn map_window(
        &mut self,
        window_start: u64,
        frames: &[PersonsFrameOutput],
    ) -> BTreeMap<u32, u32> {
        let mut votes: BTreeMap<(u32, u32), usize> = BTreeMap::new();
        for (index, answered) in &self.answered {
            let Some(frame) = index
                .checked_sub(window_start)
                .and_then(|k| frames.get(k as usize))
            else {
                continue;
            };
            for person in &frame.persons {
                for (session_id, members) in answered {
                    let shared = person
                        .views_2d
                        .iter()
                        .filter(|(camera, p)| members.get(*camera) == Some(p))
                        .count();
                    if shared > 0 {
                        *votes.entry((person.id, *session_id)).or_default() += shared;
                    }
                }
            }
        }
        let mut pairs: Vec<((u32, u32), usize)> = votes.into_iter().collect();
        pairs.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
        let mut mapping = BTreeMap::new();
        let mut taken = std::collections::BTreeSet::new();
        for ((window_id, session_id), _) in pairs {
            if !mapping.contains_key(&window_id) && taken.insert(session_id) {
                mapping.insert(window_id, session_id);
            }
        }
        let mut window_ids: Vec<u32> = frames
            .iter()
            .flat_map(|f| f.persons.iter().map(|p| p.id))
            .collect();
        window_ids.sort_unstable();
        window_ids.dedup();
        for id in window_ids {
            mapping.entry(id).or_insert_with(|| {
                let new = self.next_id;
                self.next_id += 1;
                new
            });
        }
        mapping
    }

    /// Remembers an answered frame's people (their ids already the session's).
    pub fn record(&mut self, index: u64, frame: &PersonsFrameOutput) {
        let persons = frame
            .persons
            .iter()
            .map(|p| (p.id, p.views_2d.clone()))
            .collect();
        self.answered.push_back((index, persons));
    }

    /// Forgets the answered frames before `index` (out of every later solve's history).
    pub fn forget_before(&mut self, index: u64) {
        while self.answered.front().is_some_and(|(i, _)| *i < index) {
            self.answered.pop_front();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::schema::{FrameOutput, PersonOutput};

    fn person(id: u32, members: &[(&str, usize)]) -> PersonOutput {
        PersonOutput {
            id,
            pose: FrameOutput {
                keypoints3d: Vec::new(),
                covariance: Vec::new(),
                reprojection_error_px: Vec::new(),
                views_used: Vec::new(),
                views_discounted: Vec::new(),
            },
            views_2d: members.iter().map(|(c, p)| (c.to_string(), *p)).collect(),
        }
    }

    fn frame(persons: Vec<PersonOutput>) -> PersonsFrameOutput {
        PersonsFrameOutput {
            persons,
            unmatched: Vec::new(),
        }
    }

    #[test]
    fn ids_follow_the_shared_history_and_newcomers_get_new_ids() {
        let mut ids = Identities::default();
        // First solve: two people, no history: ids 0 and 1 in window order.
        let first = vec![frame(vec![
            person(5, &[("a", 0), ("b", 1)]),
            person(9, &[("a", 1), ("b", 0)]),
        ])];
        let mapping = ids.map_window(0, &first);
        assert_eq!(mapping, BTreeMap::from([(5, 0), (9, 1)]));
        let mut answered = first[0].clone();
        for p in &mut answered.persons {
            p.id = mapping[&p.id];
        }
        ids.record(0, &answered);
        // Second solve: frame 0 again (history) with the window's ids swapped, and
        // a third person appears in frame 1.
        let second = vec![
            frame(vec![
                person(0, &[("a", 1), ("b", 0)]),
                person(1, &[("a", 0), ("b", 1)]),
            ]),
            frame(vec![
                person(0, &[("a", 1), ("b", 0)]),
                person(1, &[("a", 0), ("b", 1)]),
                person(2, &[("a", 2), ("b", 2)]),
            ]),
        ];
        let mapping = ids.map_window(0, &second);
        assert_eq!(mapping, BTreeMap::from([(0, 1), (1, 0), (2, 2)]));
        ids.forget_before(1);
        assert!(ids.answered.is_empty());
    }
}
