//! 2D estimation (DESIGN.md steps 1–2): person detection and 2D keypoints with
//! uncertainty. This sitting holds the BlazePose detector's decoding
//! (`docs/blazepose.md` §1); the landmark stage, tracking and the `rle` family follow.

pub mod detector;
