//! Criterion benchmarks of the 3D maximum-likelihood stage: one frame of 17 joints,
//! image and compiler branches with RealNVP flow densities (tabulated), DLT
//! initialization included, on one thread; and its scaling over 2 to 32 views.

#[path = "support/rig.rs"]
mod rig;

use std::path::PathBuf;
use std::sync::Arc;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use nalgebra::Vector2;
use upose3d::camera::Camera;
use upose3d::density::{
    FlowTable, KeypointDensity, RealNvp, ResidualModel, TableSpec, RLE_LAPLACE_SCALE,
};
use upose3d::triangulate::mle::{solve_joint, Branch, MleObservation, MleParams, Solver3d};
use upose3d::triangulate::{triangulate_dlt, DltParams, Observation};

const SIGMA_PX: f64 = 3.0;

/// The shipped compiler's flow when it exists, else the test fixture flow (the same
/// architecture, so the same cost: the table makes evaluation independent of weights).
fn flow_model() -> ResidualModel {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let shipped = std::fs::read_dir(root.join("models")).ok().and_then(|dir| {
        dir.flatten()
            .map(|e| e.path())
            .find(|p| p.to_string_lossy().ends_with(".flow.json"))
    });
    let path = shipped.unwrap_or_else(|| root.join("tests/fixtures/flow/fixture.flow.json"));
    let flow = RealNvp::from_file(&path).expect("flow file");
    ResidualModel::Rle {
        scale: RLE_LAPLACE_SCALE,
        flow: Arc::new(FlowTable::new(flow, TableSpec::default())),
    }
}

/// One joint's terms: per view an image-branch and a compiler-branch density.
struct JointProblem {
    terms: Vec<MleObservation>,
    init_observations: Vec<Observation>,
}

fn frame_problems(cameras: &[Camera], model: &ResidualModel) -> Vec<JointProblem> {
    let mut noise = rig::SplitMix(17);
    rig::skeleton_points()
        .iter()
        .map(|point| {
            let mut terms = Vec::new();
            let mut init_observations = Vec::new();
            for (view, camera) in cameras.iter().enumerate() {
                let raw = camera.project(point).expect("visible") + noise.normal2(SIGMA_PX);
                let undistorted =
                    camera.project_undistorted(point).expect("visible") + noise.normal2(SIGMA_PX);
                let sigma = Vector2::new(SIGMA_PX, SIGMA_PX);
                for (branch, mu) in [(Branch::Image, raw), (Branch::Compiler, undistorted)] {
                    let density =
                        KeypointDensity::new(mu, sigma, model.clone()).expect("valid sigma");
                    terms.push(MleObservation {
                        view,
                        branch,
                        density,
                    });
                }
                init_observations.push(
                    Observation::from_raw_pixel(camera, view, raw, 1.0 / SIGMA_PX)
                        .expect("undistorts"),
                );
            }
            JointProblem {
                terms,
                init_observations,
            }
        })
        .collect()
}

/// DLT + MLE for every joint of the frame, sequentially (one thread).
fn solve_frame(cameras: &[Camera], problems: &[JointProblem], params: &MleParams) -> usize {
    problems
        .iter()
        .filter_map(|p| {
            let init =
                triangulate_dlt(cameras, &p.init_observations, &DltParams::default()).ok()?;
            solve_joint(cameras, &p.terms, init, params).ok()
        })
        .count()
}

fn bench_frame(c: &mut Criterion) {
    let model = flow_model();
    let mut group = c.benchmark_group("mle_frame_17_joints_2_branches");
    for solver in [Solver3d::Lbfgs, Solver3d::Newton] {
        let params = MleParams {
            solver,
            ..MleParams::for_units("mm")
        };
        for views in [2usize, 4, 8, 16, 32] {
            let cameras = rig::ring(views);
            let problems = frame_problems(&cameras, &model);
            group.bench_with_input(
                BenchmarkId::new(format!("{solver:?}"), views),
                &views,
                |b, _| b.iter(|| solve_frame(&cameras, &problems, &params)),
            );
        }
    }
    group.finish();
}

criterion_group!(benches, bench_frame);
criterion_main!(benches);
