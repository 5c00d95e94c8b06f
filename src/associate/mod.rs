//! Several people: which 2D persons of different views are one person
//! (`matching`, per frame, by geometry, refusing groups no human body could make), and which 3D person of one frame is
//! which of the next (`tracking`, stable ids). Knows cameras and keypoints only;
//! the pipeline (`pipeline::persons`) drives it and solves each person's 3D.

pub mod assignment;
pub mod matching;
pub mod tracking;

pub use matching::{
    metres_per_unit, AssociationParams, Associator, BodyLimits, FrameAssociation, Group, Unmatched,
    DEFAULT_MAX_RELATIVE_ERROR, DEFAULT_MIN_COMMON_JOINTS,
};
pub use tracking::{Tracker, TrackerParams};
