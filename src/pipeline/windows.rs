//! Takes longer than one temporal solve: a trajectory refinement (dense in 3 ×
//! frames unknowns per joint) runs over overlapping windows of the take, and each
//! frame is answered by the window in which it lies most centrally, so every
//! frame has neighbours on both sides wherever the take allows.

use super::clip::Clip;
use super::error::PipelineError;
use super::rig::{clip_health, health_warnings};
use super::solve::{RigCheck, Solved, MAX_TEMPORAL_FRAMES};
use super::{Pipeline, StageTimes};
use crate::rigfit::CameraHealth;
use crate::schema::{TemporalPriorOutput, TriangulateOptions};
use crate::stats::median;

/// Frames per window of a long take's temporal solve (within [`MAX_TEMPORAL_FRAMES`]).
pub const TAKE_WINDOW_FRAMES: usize = 48;
/// Frames shared by consecutive windows: each window's answers are kept only
/// where the frame lies nearer its centre than any other window's.
pub const TAKE_WINDOW_OVERLAP: usize = 16;

const _: () = assert!(TAKE_WINDOW_FRAMES <= MAX_TEMPORAL_FRAMES);
const _: () = assert!(TAKE_WINDOW_OVERLAP < TAKE_WINDOW_FRAMES);

/// One window of a take: the frames it solves and the frames it answers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TakeWindow {
    pub start: usize,
    pub end: usize,
    /// The frames `kept.0 .. kept.1` take this window's answers.
    pub kept: (usize, usize),
}

/// The windows covering `frames` frames: one when they fit in a window, else
/// windows of [`TAKE_WINDOW_FRAMES`] every `FRAMES − OVERLAP` frames, the last
/// one ending at the take's end; consecutive windows split their overlap in the middle.
pub fn take_windows(frames: usize) -> Vec<TakeWindow> {
    if frames <= TAKE_WINDOW_FRAMES {
        return vec![TakeWindow {
            start: 0,
            end: frames,
            kept: (0, frames),
        }];
    }
    let step = TAKE_WINDOW_FRAMES - TAKE_WINDOW_OVERLAP;
    let mut starts: Vec<usize> = (0..)
        .map(|i| i * step)
        .take_while(|&s| s + TAKE_WINDOW_FRAMES < frames)
        .collect();
    starts.push(frames - TAKE_WINDOW_FRAMES);
    let windows: Vec<(usize, usize)> = starts
        .iter()
        .map(|&s| (s, s + TAKE_WINDOW_FRAMES))
        .collect();
    (0..windows.len())
        .map(|i| {
            let (start, end) = windows[i];
            let from = if i == 0 {
                0
            } else {
                (windows[i - 1].1 + start) / 2
            };
            let to = match windows.get(i + 1) {
                Some(&(next_start, _)) => (end + next_start) / 2,
                None => frames,
            };
            TakeWindow {
                start,
                end,
                kept: (from, to),
            }
        })
        .collect()
}

impl Pipeline {
    /// [`Pipeline::solve_clip`] for a take of any length: with a temporal prior
    /// and more frames than one window, the clip is solved window by window
    /// ([`take_windows`]) and stitched; the rig health is the whole take's, the
    /// temporal prior reported is the per-joint median over the windows.
    pub async fn solve_take_clip(
        &self,
        clip: Clip,
        options: &TriangulateOptions,
    ) -> Result<(Clip, Solved), PipelineError> {
        self.solve_take_clip_checked(clip, options, RigCheck::Judge)
            .await
    }

    /// [`Pipeline::solve_take_clip`], judging the rig (once, on the whole clip) or not.
    pub async fn solve_take_clip_checked(
        &self,
        clip: Clip,
        options: &TriangulateOptions,
        rig_check: RigCheck,
    ) -> Result<(Clip, Solved), PipelineError> {
        if !options.asks_trajectories() || clip.frames.len() <= TAKE_WINDOW_FRAMES {
            return self.solve_clip_checked(clip, options, rig_check).await;
        }
        let mut parts = Vec::new();
        for window in take_windows(clip.frames.len()) {
            let part = Clip {
                frames: clip.frames[window.start..window.end].to_vec(),
                ..clip.clone()
            };
            let (_, solved) = self
                .solve_clip_checked(part, options, RigCheck::Skip)
                .await?;
            parts.push((window, solved));
        }
        let health = match rig_check {
            RigCheck::Judge => clip_health(&clip),
            RigCheck::Skip => Vec::new(),
        };
        Ok((clip, stitched(parts, health)))
    }
}

/// The take's answer from its windows' answers (each frame from the window that keeps it).
fn stitched(parts: Vec<(TakeWindow, Solved)>, health: Vec<CameraHealth>) -> Solved {
    let mut frames = Vec::new();
    let mut refined = Some(Vec::new());
    let mut stages = StageTimes::default();
    let mut priors = Vec::new();
    let mut placement_sd = None;
    for (window, solved) in parts {
        let keep = window.kept.0 - window.start..window.kept.1 - window.start;
        frames.extend(solved.frames.into_iter().skip(keep.start).take(keep.len()));
        refined = match (refined, solved.refined) {
            (Some(mut all), Some(part)) => {
                all.extend(part.into_iter().skip(keep.start).take(keep.len()));
                Some(all)
            }
            _ => None,
        };
        stages.add(&solved.stages);
        priors.extend(solved.temporal_prior);
        placement_sd = placement_sd.or(solved.placement_sd);
    }
    Solved {
        frames,
        refined,
        stages,
        temporal_prior: median_prior(&priors),
        sigma_scale: None,
        placement_sd,
        warnings: health_warnings(&health),
        health,
    }
}

/// Per joint (and for the noise scale), the median over the windows' priors.
fn median_prior(priors: &[TemporalPriorOutput]) -> Option<TemporalPriorOutput> {
    let first = priors.first()?;
    let finite_median = |values: Vec<f64>| {
        let mut finite: Vec<f64> = values.into_iter().filter(|v| v.is_finite()).collect();
        median(&mut finite)
    };
    let acceleration_sd = (0..first.acceleration_sd.len())
        .map(|j| {
            finite_median(
                priors
                    .iter()
                    .filter_map(|p| p.acceleration_sd.get(j).copied().flatten())
                    .collect(),
            )
        })
        .collect();
    Some(TemporalPriorOutput {
        noise_scale: finite_median(priors.iter().map(|p| p.noise_scale).collect())
            .unwrap_or(first.noise_scale),
        acceleration_sd,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every frame is kept by exactly one window, which contains it, and no
    /// window is longer than the temporal limit.
    fn assert_partition(frames: usize) {
        let windows = take_windows(frames);
        let mut next = 0;
        for w in &windows {
            assert!(w.end - w.start <= TAKE_WINDOW_FRAMES, "{w:?}");
            assert!(w.start <= w.kept.0 && w.kept.1 <= w.end, "{w:?}");
            assert_eq!(w.kept.0, next, "{frames}: {windows:?}");
            next = w.kept.1;
        }
        assert_eq!(next, frames, "{frames}: {windows:?}");
    }

    #[test]
    fn windows_partition_every_take_length() {
        for frames in [0, 1, 47, 48, 49, 63, 64, 65, 80, 81, 100, 1000, 10_001] {
            assert_partition(frames);
        }
        assert_eq!(take_windows(48).len(), 1);
        assert_eq!(take_windows(100).len(), 3);
    }

    #[test]
    fn a_kept_frame_has_neighbours_on_both_sides_inside_the_take() {
        // Away from the take's ends, every kept frame has at least a quarter
        // window of context on each side.
        let frames = 500;
        for w in take_windows(frames) {
            for t in w.kept.0..w.kept.1 {
                let before = t - w.start;
                let after = w.end - 1 - t;
                assert!(
                    before >= TAKE_WINDOW_OVERLAP / 2 || w.start == 0,
                    "frame {t} in {w:?}"
                );
                assert!(
                    after >= TAKE_WINDOW_OVERLAP / 2 - 1 || w.end == frames,
                    "frame {t} in {w:?}"
                );
            }
        }
    }

    #[test]
    fn the_reported_prior_is_the_median_of_the_windows() {
        let prior = |s: f64, a: Option<f64>| TemporalPriorOutput {
            noise_scale: s,
            acceleration_sd: vec![a, Some(2.0 * s)],
        };
        let m = median_prior(&[
            prior(1.0, Some(3.0)),
            prior(4.0, None),
            prior(2.0, Some(5.0)),
        ])
        .unwrap();
        assert_eq!(m.noise_scale, 2.0);
        assert_eq!(m.acceleration_sd, vec![Some(4.0), Some(4.0)]);
        assert!(median_prior(&[]).is_none());
    }
}
