//! Several people per view with the BlazePose pair: every detection the
//! detector keeps after NMS (not only the best), each person's crop tracked
//! from its previous frame's landmarks, new people picked up by the detector on
//! every frame, a lost track re-detected at once, two crops that converged on
//! one person kept once, and (for a clip held whole) people the detector first
//! found after its first frame tracked back to where they came in. Which 2D
//! person is which across views is the association's business (`associate`),
//! not this module's.

use std::sync::Arc;

use image::RgbImage;

use super::blazepose::{BlazePose, CropJob, PersonPose, RoiSource, ViewPose};
use super::roi::Roi;
use super::EstimatorError;

/// A detection is the person of a tracked crop when their centres are closer
/// than this fraction of the larger crop's side (a body ROI is about 2.5 torso
/// lengths wide, so this is under one torso length).
pub const SAME_PERSON_CENTRE: f64 = 0.3;
/// Two poses of one view are one person when the median distance of their
/// keypoints is under this fraction of the larger ROI's side.
pub const DUPLICATE_POSE: f64 = 0.08;

/// One crop of a view: its ROI, where it came from and the detector's score.
pub type Crop = (Roi, RoiSource, Option<f64>);

/// Per-view crops of the people tracked from the previous frame.
#[derive(Debug, Clone, Default)]
pub struct PersonsTracker {
    rois: Vec<Vec<Roi>>,
}

impl PersonsTracker {
    pub fn new(views: usize) -> Self {
        Self {
            rois: vec![Vec::new(); views],
        }
    }

    /// A tracker continuing these crops (one list per view).
    pub fn from_tracked(rois: Vec<Vec<Roi>>) -> Self {
        Self { rois }
    }

    /// Each view's tracked crops.
    pub fn tracked(&self) -> &[Vec<Roi>] {
        &self.rois
    }

    /// Takes this frame's poses, one list per view (empty: nothing tracked).
    pub fn update(&mut self, poses: &[Vec<PersonPose>]) {
        self.rois = poses
            .iter()
            .map(|view| view.iter().filter_map(|p| p.next_roi).collect())
            .collect();
    }
}

/// The crops of one view: its tracked crops first, then the detections that are
/// none of the tracked people, at most `max` in all. The second list holds, per
/// tracked crop, the best detection of that same person (the retry when its
/// track is lost).
pub fn view_crops(
    tracked: &[Roi],
    detected: &[(Roi, f64)],
    max: usize,
) -> (Vec<Crop>, Vec<Option<(Roi, f64)>>) {
    let mut crops: Vec<Crop> = tracked
        .iter()
        .take(max)
        .map(|&roi| (roi, RoiSource::Tracking, None))
        .collect();
    let mut retries: Vec<Option<(Roi, f64)>> = vec![None; crops.len()];
    for &(roi, score) in detected {
        let same = crops
            .iter()
            .take(retries.len())
            .position(|(t, _, _)| same_person(t, &roi));
        match same {
            Some(t) => {
                // Detections come best first: the first one is the retry.
                retries[t].get_or_insert((roi, score));
            }
            None if crops.len() < max => crops.push((roi, RoiSource::Detector, Some(score))),
            None => {}
        }
    }
    (crops, retries)
}

/// The crops to try one frame earlier in a view: the people of `later` (the
/// view's poses one frame on) whom none of `earlier` (its poses in the earlier
/// frame) is, each at the ROI its own landmarks give, while the view holds fewer
/// than `max` people.
pub fn backward_crops(later: &[PersonPose], earlier: &[PersonPose], max: usize) -> Vec<Roi> {
    let room = max.saturating_sub(earlier.len());
    later
        .iter()
        .map(landmark_roi)
        .filter(|roi| !earlier.iter().any(|e| same_person(&landmark_roi(e), roi)))
        .take(room)
        .collect()
}

/// Per view, [`backward_crops`] of a frame (`later`: the next frame's poses per
/// view); `None` when no view has one.
pub fn frame_backward_crops(
    later: &[Vec<PersonPose>],
    earlier: &[Vec<PersonPose>],
    max: usize,
) -> Option<Vec<Vec<Roi>>> {
    let crops: Vec<Vec<Roi>> = later
        .iter()
        .zip(earlier)
        .map(|(later, earlier)| backward_crops(later, earlier, max))
        .collect();
    crops.iter().any(|c| !c.is_empty()).then_some(crops)
}

/// `existing` and, after them, the poses `found` by tracking back that repeat
/// none of them, at most `max` in all.
pub fn with_tracked_back(
    existing: Vec<PersonPose>,
    found: Vec<PersonPose>,
    max: usize,
) -> Vec<PersonPose> {
    let mut kept = existing;
    for pose in found {
        if kept.len() < max && !kept.iter().any(|k| is_repeat(k, &pose)) {
            kept.push(pose);
        }
    }
    kept
}

/// Where a pose's own landmarks put its person (the crop it ran on, without them).
fn landmark_roi(pose: &PersonPose) -> Roi {
    pose.next_roi.unwrap_or(pose.roi)
}

/// Whether two crops are centred on one person.
fn same_person(a: &Roi, b: &Roi) -> bool {
    let distance = (a.centre[0] - b.centre[0]).hypot(a.centre[1] - b.centre[1]);
    distance < SAME_PERSON_CENTRE * a.width.max(b.width)
}

/// The poses to keep, in their order: a pose that repeats one with a higher
/// pose score (two crops on one person) is dropped.
pub fn distinct_poses(poses: Vec<PersonPose>) -> Vec<PersonPose> {
    let mut order: Vec<usize> = (0..poses.len()).collect();
    order.sort_by(|&a, &b| poses[b].pose_score.total_cmp(&poses[a].pose_score));
    let mut kept: Vec<usize> = Vec::new();
    for p in order {
        if !kept.iter().any(|&k| is_repeat(&poses[p], &poses[k])) {
            kept.push(p);
        }
    }
    kept.sort_unstable();
    poses
        .into_iter()
        .enumerate()
        .filter(|(p, _)| kept.contains(p))
        .map(|(_, pose)| pose)
        .collect()
}

/// Whether two poses of one view are the same person.
fn is_repeat(a: &PersonPose, b: &PersonPose) -> bool {
    let mut distances: Vec<f64> = a
        .keypoints
        .iter()
        .zip(&b.keypoints)
        .map(|(p, q)| (p.xy - q.xy).norm())
        .filter(|d| d.is_finite())
        .collect();
    if distances.is_empty() {
        return false;
    }
    distances.sort_by(f64::total_cmp);
    let median = distances[distances.len() / 2];
    median < DUPLICATE_POSE * a.roi.width.max(b.roi.width)
}

impl BlazePose {
    /// Up to `max_persons` poses per view: the detector runs on every view, the
    /// crops are the tracked ones (`tracked[i]`, from [`PersonsTracker`]) and
    /// the new detections, and the landmark model runs on all of them in one
    /// batch. A tracked crop that loses its person is retried from the
    /// detector in the same frame.
    pub async fn estimate_persons(
        &self,
        images: &[Arc<RgbImage>],
        tracked: &[Vec<Roi>],
        max_persons: usize,
    ) -> Result<Vec<Vec<PersonPose>>, EstimatorError> {
        let views: Vec<usize> = (0..images.len()).collect();
        let detected = self.detections(images, &views).await?;
        let mut jobs = Vec::new();
        let mut retries = Vec::new();
        for (view, found) in detected.iter().enumerate() {
            let tracked = tracked.get(view).map_or(&[][..], Vec::as_slice);
            let (crops, retry) = view_crops(tracked, found, max_persons);
            for (t, (roi, source, detection_score)) in crops.into_iter().enumerate() {
                jobs.push(CropJob {
                    view,
                    roi,
                    source,
                    detection_score,
                });
                retries.push(retry.get(t).copied().flatten());
            }
        }
        let first = self.landmarks_batch(images, &jobs).await?;
        let mut by_view: Vec<Vec<PersonPose>> = vec![Vec::new(); images.len()];
        let mut again = Vec::new();
        for ((job, pose), retry) in jobs.iter().zip(first).zip(retries) {
            match (pose, retry) {
                (ViewPose::Person(person), _) => by_view[job.view].push(*person),
                (ViewPose::NoPerson { .. }, Some((roi, score))) => again.push(CropJob {
                    view: job.view,
                    roi,
                    source: RoiSource::Detector,
                    detection_score: Some(score),
                }),
                (ViewPose::NoPerson { .. }, None) => {}
            }
        }
        let second = self.landmarks_batch(images, &again).await?;
        for (job, pose) in again.iter().zip(second) {
            if let ViewPose::Person(person) = pose {
                by_view[job.view].push(*person);
            }
        }
        Ok(by_view.into_iter().map(distinct_poses).collect())
    }

    /// The landmark model on crops carried from a neighbouring frame (no
    /// detector): per view, the poses of the crops that found a person.
    pub async fn track_persons(
        &self,
        images: &[Arc<RgbImage>],
        crops: &[Vec<Roi>],
    ) -> Result<Vec<Vec<PersonPose>>, EstimatorError> {
        let jobs: Vec<CropJob> = crops
            .iter()
            .enumerate()
            .take(images.len())
            .flat_map(|(view, rois)| {
                rois.iter().map(move |&roi| CropJob {
                    view,
                    roi,
                    source: RoiSource::Tracking,
                    detection_score: None,
                })
            })
            .collect();
        let mut by_view: Vec<Vec<PersonPose>> = vec![Vec::new(); images.len()];
        for (job, pose) in jobs.iter().zip(self.landmarks_batch(images, &jobs).await?) {
            if let ViewPose::Person(person) = pose {
                by_view[job.view].push(*person);
            }
        }
        Ok(by_view)
    }

    /// Tracks back into one frame (`images` and its poses `earlier`, per view):
    /// the people of `crops` ([`frame_backward_crops`]) that its images show
    /// join its poses ([`with_tracked_back`]).
    pub async fn add_tracked_back(
        &self,
        images: &[Arc<RgbImage>],
        crops: &[Vec<Roi>],
        earlier: &mut [Vec<PersonPose>],
        max: usize,
    ) -> Result<(), EstimatorError> {
        let found = self.track_persons(images, crops).await?;
        for (poses, found) in earlier.iter_mut().zip(found) {
            *poses = with_tracked_back(std::mem::take(poses), found, max);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::Vector2;

    use super::*;
    use crate::estimator::Keypoint2d;

    fn roi_at(x: f64, y: f64, side: f64) -> Roi {
        Roi {
            centre: [x, y],
            width: side,
            height: side,
            rotation: 0.0,
        }
    }

    fn pose_at(x: f64, y: f64, score: f64) -> PersonPose {
        let keypoints = (0..33)
            .map(|k| Keypoint2d {
                xy: Vector2::new(x + k as f64, y + 2.0 * k as f64),
                sigma: Vector2::new(2.0, 2.0),
                score: Some(0.9),
            })
            .collect();
        let mut pose = PersonPose::from_box([x - 50.0, y - 100.0, 100.0, 200.0], keypoints);
        pose.pose_score = score;
        pose
    }

    #[test]
    fn tracked_crops_come_first_and_their_detections_become_retries() {
        let tracked = [roi_at(100.0, 100.0, 200.0)];
        let detected = [
            (roi_at(110.0, 95.0, 210.0), 0.9),   // the tracked person
            (roi_at(600.0, 100.0, 200.0), 0.8),  // a new person
            (roi_at(1200.0, 100.0, 200.0), 0.7), // beyond the limit
        ];
        let (crops, retries) = view_crops(&tracked, &detected, 2);
        assert_eq!(crops.len(), 2);
        assert_eq!(crops[0].1, RoiSource::Tracking);
        assert_eq!(crops[1].1, RoiSource::Detector);
        assert_eq!(crops[1].0.centre, [600.0, 100.0]);
        assert_eq!(retries, vec![Some((detected[0].0, 0.9))]);
    }

    #[test]
    fn a_limit_of_one_keeps_the_tracked_person_only() {
        let tracked = [roi_at(100.0, 100.0, 200.0)];
        let detected = [(roi_at(600.0, 100.0, 200.0), 0.99)];
        let (crops, retries) = view_crops(&tracked, &detected, 1);
        assert_eq!(crops.len(), 1);
        assert_eq!(crops[0].1, RoiSource::Tracking);
        assert_eq!(retries, vec![None]);
    }

    #[test]
    fn two_crops_on_one_person_keep_the_better_pose() {
        let poses = vec![
            pose_at(100.0, 100.0, 0.7),
            pose_at(400.0, 100.0, 0.9),
            pose_at(103.0, 101.0, 0.95),
        ];
        let kept = distinct_poses(poses);
        assert_eq!(kept.len(), 2);
        assert_eq!(kept[0].pose_score, 0.9);
        assert_eq!(kept[1].pose_score, 0.95);
    }

    #[test]
    fn only_people_new_to_the_earlier_frame_are_tracked_back() {
        let later = [pose_at(100.0, 100.0, 0.9), pose_at(600.0, 100.0, 0.9)];
        let earlier = [pose_at(105.0, 98.0, 0.9)];
        let crops = backward_crops(&later, &earlier, 4);
        assert_eq!(crops.len(), 1);
        assert_eq!(crops[0].centre, later[1].roi.centre);
        assert!(
            backward_crops(&later, &earlier, 1).is_empty(),
            "the view is full"
        );
        assert_eq!(backward_crops(&later, &[], 4).len(), 2);
        assert!(backward_crops(&[], &earlier, 4).is_empty());
    }

    #[test]
    fn tracked_back_poses_join_unless_repeated_or_over_the_limit() {
        let existing = vec![pose_at(100.0, 100.0, 0.9)];
        let found = vec![
            pose_at(102.0, 101.0, 0.95), // the existing person again
            pose_at(600.0, 100.0, 0.8),
            pose_at(1200.0, 100.0, 0.8),
        ];
        let kept = with_tracked_back(existing.clone(), found.clone(), 4);
        assert_eq!(kept.len(), 3);
        assert_eq!(kept[0].pose_score, 0.9, "existing poses stay first");
        assert_eq!(kept[1].roi.centre, found[1].roi.centre);
        assert_eq!(with_tracked_back(existing, found, 2).len(), 2);
    }

    #[test]
    fn people_side_by_side_are_both_kept() {
        // 60 px apart with 200 px crops: further than DUPLICATE_POSE × 200 = 16 px.
        let kept = distinct_poses(vec![pose_at(100.0, 100.0, 0.8), pose_at(160.0, 100.0, 0.8)]);
        assert_eq!(kept.len(), 2);
    }
}
