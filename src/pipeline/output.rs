//! Per-frame results in the contract's shape (`FrameOutput`): points, covariance
//! upper triangles, reprojection errors and the cameras used and discounted.

use crate::camera::Camera;
use crate::schema::FrameOutput;
use crate::triangulate::mle::MleEstimate;
use crate::triangulate::JointEstimate;

fn camera_names(cameras: &[Camera], views: &[usize]) -> Vec<String> {
    views
        .iter()
        .filter_map(|&v| cameras.get(v))
        .map(|c| c.name().to_string())
        .collect()
}

/// One frame of DLT / RANSAC estimates (no covariance unless given).
pub fn frame_output(
    cameras: &[Camera],
    frame: &[Option<JointEstimate>],
    covariance: &[Option<[f64; 6]>],
) -> FrameOutput {
    FrameOutput {
        keypoints3d: frame
            .iter()
            .map(|e| e.as_ref().map(|e| e.point_in_world.into()))
            .collect(),
        covariance: (0..frame.len())
            .map(|k| covariance.get(k).copied().flatten())
            .collect(),
        reprojection_error_px: frame
            .iter()
            .map(|e| {
                e.as_ref()
                    .map(|e| e.mean_reprojection_error_px)
                    .filter(|x| x.is_finite())
            })
            .collect(),
        views_used: frame
            .iter()
            .map(|e| {
                e.as_ref()
                    .map(|e| camera_names(cameras, &e.views_used))
                    .unwrap_or_default()
            })
            .collect(),
        views_discounted: Vec::new(),
    }
}

/// Whether an estimate has a positive-definite covariance whose largest standard
/// deviation is within `limit`.
pub fn within_sigma(estimate: &MleEstimate, limit: f64) -> bool {
    estimate
        .covariance
        .as_ref()
        .is_some_and(|c| c.symmetric_eigen().eigenvalues.max().sqrt() <= limit)
}

/// One frame of MLE estimates, with covariance and the discounted views.
pub fn mle_frame_output(cameras: &[Camera], frame: &[Option<MleEstimate>]) -> FrameOutput {
    let estimates: Vec<Option<JointEstimate>> = frame
        .iter()
        .map(|e| e.as_ref().map(|e| e.estimate.clone()))
        .collect();
    let covariance: Vec<Option<[f64; 6]>> = frame
        .iter()
        .map(|e| {
            e.as_ref()
                .and_then(|e| e.covariance.as_ref())
                .map(crate::schema::upper_from_covariance)
        })
        .collect();
    let mut output = frame_output(cameras, &estimates, &covariance);
    output.views_discounted = frame
        .iter()
        .map(|e| {
            e.as_ref()
                .map(|e| camera_names(cameras, &e.views_discounted))
                .unwrap_or_default()
        })
        .collect();
    output
}

/// `frames` frames with every joint null (no 3D could be made).
pub fn null_frames(frames: usize, joints: usize) -> Vec<FrameOutput> {
    (0..frames)
        .map(|_| FrameOutput {
            keypoints3d: vec![None; joints],
            covariance: vec![None; joints],
            reprojection_error_px: vec![None; joints],
            views_used: vec![Vec::new(); joints],
            views_discounted: Vec::new(),
        })
        .collect()
}
