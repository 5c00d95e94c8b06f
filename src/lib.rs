//! upose3d: multi-view 3D human pose estimation with honest uncertainty (UPose3D).
//!
//! The module layout follows the pipeline (see `docs/ARCHITECTURE.md`): the
//! front ends (`api` for HTTP, `take` and `eval` for the CLI) call `pipeline`,
//! which drives the stages (`estimator` for 2D, `compiler`, `triangulate` for
//! 3D) over `camera` geometry and `density` models; `schema` is the data
//! contract they share, `models` the ONNX model registry, `telemetry` what every
//! stage costs.

pub mod api;
pub mod associate;
pub mod calib;
pub mod camera;
pub mod compiler;
pub mod config;
pub mod density;
pub mod estimator;
pub mod eval;
pub mod export;
pub mod models;
pub mod pipeline;
pub mod rigfile;
pub mod rigfit;
pub mod rigs;
pub mod runtime;
pub mod schema;
pub mod server;
pub mod session;
pub mod skeleton;
pub mod stats;
pub mod sync;
pub mod take;
pub mod telemetry;
pub mod triangulate;
