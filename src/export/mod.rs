//! Result files people open in their own tools: TRC (OpenSim, Pose2Sim), C3D
//! (biomechanics), BVH (a fitted skeleton, animation) and a self-contained HTML
//! viewer. Every writer takes a [`Track`]: the solved frames of one take or
//! request with their joint names, units and rate. Writers only format; the
//! skeleton they export is fitted by `crate::skeleton`.

pub mod bvh;
pub mod c3d;
pub mod trc;
pub mod viewer;

use nalgebra::SymmetricEigen;

use crate::schema::{covariance_from_upper, FrameOutput};

pub use bvh::write_bvh;
pub use c3d::{write_c3d, C3dError};
pub use trc::{write_trc, TrcAxes};

/// Per frame and camera, one 2D point per keypoint (raw pixels), `None` where
/// the view had no pose or the point is missing.
pub type Keypoints2dByFrame = Vec<Vec<Option<Vec<Option<[f64; 2]>>>>>;

/// Files `upose3d run` can write (`--formats`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum OutputFormat {
    /// `<name>.json`: every frame's 3D, 2D, sigmas, rig health, timings.
    Json,
    /// `<name>.trc`: OpenSim / Pose2Sim markers.
    Trc,
    /// `<name>.c3d`: points, residuals, sd channels.
    C3d,
    /// `<name>.bvh` of the fitted skeleton, with `<name>.skeleton.json` and `<name>.fitted.trc`.
    Bvh,
    /// `<name>.html`: the viewer with the take embedded.
    Html,
}

/// Every format, the default of `upose3d run`.
pub const ALL_FORMATS: [OutputFormat; 5] = [
    OutputFormat::Json,
    OutputFormat::Trc,
    OutputFormat::C3d,
    OutputFormat::Bvh,
    OutputFormat::Html,
];

/// The solved frames of one take, as the writers read them.
#[derive(Debug, Clone, Copy)]
pub struct Track<'a> {
    pub joints: &'a [String],
    /// World units of the rig (`unknown` when the calibration does not say).
    pub units: &'a str,
    pub frame_rate: f64,
    pub frames: &'a [FrameOutput],
    /// The rig's camera names, in the order `views_used` refers to.
    pub cameras: &'a [String],
}

impl<'a> Track<'a> {
    pub fn new(
        joints: &'a [String],
        units: &'a str,
        frame_rate: f64,
        frames: &'a [FrameOutput],
    ) -> Self {
        Track {
            joints,
            units,
            frame_rate,
            frames,
            cameras: &[],
        }
    }

    pub fn with_cameras(self, cameras: &'a [String]) -> Self {
        Track { cameras, ..self }
    }
}

/// The largest standard deviation of a covariance (its largest axis), 0 for
/// one that is not positive.
pub fn largest_sd(c: &[f64; 6]) -> f64 {
    let eigen = SymmetricEigen::new(covariance_from_upper(c));
    eigen.eigenvalues.max().max(0.0).sqrt()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn frame(points: Vec<Option<[f64; 3]>>) -> FrameOutput {
        let n = points.len();
        FrameOutput {
            keypoints3d: points,
            covariance: vec![None; n],
            reprojection_error_px: vec![None; n],
            views_used: vec![Vec::new(); n],
            views_discounted: Vec::new(),
        }
    }

    #[test]
    fn the_largest_sd_is_the_root_of_the_largest_eigenvalue() {
        assert!((largest_sd(&[4.0, 0.0, 0.0, 9.0, 0.0, 1.0]) - 3.0).abs() < 1e-12);
        // [[2,1],[1,2]] has eigenvalues 1 and 3.
        assert!((largest_sd(&[2.0, 1.0, 0.0, 2.0, 0.0, 0.5]) - 3f64.sqrt()).abs() < 1e-12);
        assert_eq!(largest_sd(&[-1.0, 0.0, 0.0, -1.0, 0.0, -1.0]), 0.0);
    }
}
