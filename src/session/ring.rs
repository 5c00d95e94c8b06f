//! A session's frame buffer: the last frames by absolute index, bounded, and
//! the plan of each solve (which frames it sees, which it makes final).

use std::collections::VecDeque;
use std::ops::Range;

/// Frames by absolute index: `start ..` the next index, at most `capacity` held.
#[derive(Debug, Clone)]
pub struct FrameRing<T> {
    start: u64,
    frames: VecDeque<T>,
    capacity: usize,
}

/// A push past the ring's capacity.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RingFull {
    pub capacity: usize,
}

impl<T> FrameRing<T> {
    pub fn new(capacity: usize) -> Self {
        Self {
            start: 0,
            frames: VecDeque::with_capacity(capacity.min(64)),
            capacity,
        }
    }

    /// The absolute index of the oldest frame held.
    pub fn start(&self) -> u64 {
        self.start
    }

    /// The absolute index the next frame gets.
    pub fn next_index(&self) -> u64 {
        self.start + self.frames.len() as u64
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Room for `count` more frames.
    pub fn has_room(&self, count: usize) -> bool {
        self.frames.len() + count <= self.capacity
    }

    pub fn push(&mut self, frame: T) -> Result<(), RingFull> {
        if !self.has_room(1) {
            return Err(RingFull {
                capacity: self.capacity,
            });
        }
        self.frames.push_back(frame);
        Ok(())
    }

    /// Drops the newest frames back to `next_index` (an append undone).
    pub fn truncate_to(&mut self, next_index: u64) {
        let keep = next_index.saturating_sub(self.start) as usize;
        self.frames.truncate(keep);
    }

    /// Forgets every frame before `index`.
    pub fn drop_before(&mut self, index: u64) {
        while self.start < index && self.frames.pop_front().is_some() {
            self.start += 1;
        }
    }

    /// The frames of `range` that the ring holds, oldest first.
    pub fn range(&self, range: Range<u64>) -> impl Iterator<Item = &T> {
        let from = range.start.saturating_sub(self.start) as usize;
        let to = range.end.saturating_sub(self.start) as usize;
        self.frames
            .range(from.min(self.frames.len())..to.min(self.frames.len()))
    }
}

/// One solve of a session: the frames it sees and the frames it makes final.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SolveSpan {
    pub solve: Range<u64>,
    pub answer: Range<u64>,
}

/// The solve after frames up to `received` (exclusive) have arrived, when the
/// first unanswered frame is `unanswered` and the oldest held is `held_from`:
/// frames `lag` behind the newest become final (all of them with `flush`), and
/// the solve sees `history` frames before them and every frame after.
pub fn solve_span(
    received: u64,
    unanswered: u64,
    held_from: u64,
    lag: usize,
    history: usize,
    flush: bool,
) -> Option<SolveSpan> {
    let final_to = if flush {
        received
    } else {
        received.saturating_sub(lag as u64)
    };
    (final_to > unanswered).then(|| SolveSpan {
        solve: unanswered.saturating_sub(history as u64).max(held_from)..received,
        answer: unanswered..final_to,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_ring_keeps_absolute_indices_and_its_bound() {
        let mut ring = FrameRing::new(3);
        for i in 0..3 {
            ring.push(i).unwrap();
        }
        assert_eq!(ring.push(3), Err(RingFull { capacity: 3 }));
        ring.drop_before(2);
        assert_eq!((ring.start(), ring.next_index(), ring.len()), (2, 3, 1));
        ring.push(3).unwrap();
        ring.push(4).unwrap();
        assert_eq!(ring.range(3..5).copied().collect::<Vec<_>>(), vec![3, 4]);
        assert_eq!(
            ring.range(0..10).copied().collect::<Vec<_>>(),
            vec![2, 3, 4]
        );
        ring.truncate_to(3);
        assert_eq!(ring.next_index(), 3);
        ring.drop_before(100);
        assert!(ring.is_empty());
        assert_eq!(ring.start(), 3, "drops only what it holds");
    }

    #[test]
    fn causal_sessions_answer_every_frame_as_it_arrives() {
        let span = solve_span(1, 0, 0, 0, 0, false).unwrap();
        assert_eq!(
            span,
            SolveSpan {
                solve: 0..1,
                answer: 0..1
            }
        );
        let span = solve_span(11, 10, 0, 0, 4, false).unwrap();
        assert_eq!(
            span,
            SolveSpan {
                solve: 6..11,
                answer: 10..11
            }
        );
    }

    #[test]
    fn a_lag_waits_for_the_future_and_a_flush_ends_the_wait() {
        assert_eq!(solve_span(3, 0, 0, 3, 0, false), None);
        let span = solve_span(4, 0, 0, 3, 2, false).unwrap();
        assert_eq!(
            span,
            SolveSpan {
                solve: 0..4,
                answer: 0..1
            }
        );
        let span = solve_span(4, 1, 0, 3, 2, true).unwrap();
        assert_eq!(
            span,
            SolveSpan {
                solve: 0..4,
                answer: 1..4
            }
        );
        assert_eq!(solve_span(4, 4, 0, 3, 2, true), None, "nothing left");
    }

    #[test]
    fn history_never_reaches_before_the_oldest_frame_held() {
        let span = solve_span(30, 20, 18, 0, 8, false).unwrap();
        assert_eq!(span.solve, 18..30);
    }

    /// Fed one frame at a time, every frame is answered exactly once, in order,
    /// `lag` frames late, and the flush answers the rest.
    #[test]
    fn every_frame_is_answered_once_in_order() {
        for lag in [0, 1, 5] {
            let mut unanswered = 0;
            let mut answered = Vec::new();
            for received in 1..=20 {
                if let Some(span) = solve_span(received, unanswered, 0, lag, 3, false) {
                    assert_eq!(span.answer.end + lag as u64, received);
                    answered.extend(span.answer.clone());
                    unanswered = span.answer.end;
                }
            }
            if let Some(span) = solve_span(20, unanswered, 0, lag, 3, true) {
                answered.extend(span.answer);
            }
            assert_eq!(answered, (0..20).collect::<Vec<_>>(), "lag {lag}");
        }
    }
}
