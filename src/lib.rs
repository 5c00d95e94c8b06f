//! upose3d: multi-view 3D human pose estimation with honest uncertainty (UPose3D).
//!
//! The module layout follows the pipeline (see `docs/ARCHITECTURE.md`):
//! `camera` (calibrated camera model) → `calib` (calibration import) →
//! `triangulate` (point clouds, DLT, RANSAC) → `models` (ONNX model registry) →
//! `api` (HTTP surface), with `telemetry` recording what every stage costs.

pub mod api;
pub mod calib;
pub mod camera;
pub mod compiler;
pub mod config;
pub mod density;
pub mod estimator;
pub mod eval;
pub mod models;
pub mod rigs;
pub mod runtime;
pub mod server;
pub mod take;
pub mod telemetry;
pub mod triangulate;
