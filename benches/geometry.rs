//! Geometry benchmarks: DLT for 17 joints × {2, 4, 8, 16, 32} views, RANSAC for 17
//! joints × 8 views, undistortion of one point (opencv, opencv rational, fisheye),
//! projection with its Jacobian, and one window of point clouds.
//!
//! Run with `cargo bench --bench geometry`.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use nalgebra::{Matrix3, Vector2, Vector3};
use upose3d::camera::{Camera, CameraSpec, DistortionModel, DistortionSpec};
use upose3d::triangulate::{
    build_point_clouds, triangulate_dlt, triangulate_ransac, DltParams, Observation, RansacParams,
};

const JOINTS: usize = 17;

fn distortion(model: DistortionModel) -> DistortionSpec {
    let coefficients = match model {
        DistortionModel::None => vec![],
        DistortionModel::Opencv => vec![-0.12, 0.04, -0.0011, 0.0006, -0.003],
        DistortionModel::Fisheye => vec![-0.03, 0.004, -0.0012, 0.0002],
    };
    DistortionSpec {
        model,
        coefficients,
    }
}

fn rational() -> DistortionSpec {
    DistortionSpec {
        model: DistortionModel::Opencv,
        coefficients: vec![-0.21, 0.06, 0.0007, -0.0004, -0.008, 0.03, 0.002, 0.0005],
    }
}

fn camera(index: usize, count: usize, distortion: DistortionSpec) -> Camera {
    let angle = index as f64 * std::f64::consts::TAU / count as f64;
    let centre = Vector3::new(5.0 * angle.cos(), 5.0 * angle.sin(), 1.5);
    let forward = (Vector3::new(0.0, 0.0, 1.0) - centre).normalize();
    let right = forward.cross(&Vector3::z()).normalize();
    let down = forward.cross(&right);
    let r = Matrix3::from_rows(&[right.transpose(), down.transpose(), forward.transpose()]);
    let t = -(r * centre);
    Camera::from_spec(&CameraSpec {
        name: format!("cam{index}"),
        width: 1920,
        height: 1080,
        intrinsics: [[1100.0, 0.0, 960.0], [0.0, 1100.0, 540.0], [0.0, 0.0, 1.0]],
        distortion,
        rotation: Some(std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)]))),
        rvec: None,
        translation: t.into(),
        units: Some("m".into()),
    })
    .expect("valid benchmark camera")
}

fn rig(count: usize) -> Vec<Camera> {
    (0..count)
        .map(|i| camera(i, count, distortion(DistortionModel::Opencv)))
        .collect()
}

fn skeleton() -> Vec<Vector3<f64>> {
    (0..JOINTS)
        .map(|k| {
            let s = k as f64 / JOINTS as f64;
            Vector3::new(0.3 * (7.0 * s).sin(), 0.2 * (5.0 * s).cos(), 0.1 + 1.7 * s)
        })
        .collect()
}

fn observations(cameras: &[Camera], joints: &[Vector3<f64>]) -> Vec<Vec<Observation>> {
    joints
        .iter()
        .map(|p| {
            cameras
                .iter()
                .enumerate()
                .map(|(v, c)| {
                    let pixel = c.project(p).expect("joint in front of every camera");
                    Observation::from_raw_pixel(c, v, pixel, 1.0).expect("undistortion converges")
                })
                .collect()
        })
        .collect()
}

fn bench_dlt(c: &mut Criterion) {
    let mut group = c.benchmark_group("dlt_17_joints");
    for views in [2, 4, 8, 16, 32] {
        let cameras = rig(views);
        let per_joint = observations(&cameras, &skeleton());
        let params = DltParams::default();
        group.bench_with_input(BenchmarkId::from_parameter(views), &views, |b, _| {
            b.iter(|| {
                for obs in &per_joint {
                    black_box(triangulate_dlt(&cameras, black_box(obs), &params).ok());
                }
            })
        });
    }
    group.finish();
}

fn bench_ransac(c: &mut Criterion) {
    let cameras = rig(8);
    let mut per_joint = observations(&cameras, &skeleton());
    for obs in &mut per_joint {
        // One outlier view per joint.
        let moved = obs[2].raw_pixel + Vector2::new(80.0, 40.0);
        obs[2] = Observation::from_raw_pixel(&cameras[2], 2, moved, 1.0)
            .expect("undistortion converges");
    }
    let (params, dlt) = (RansacParams::default(), DltParams::default());
    c.bench_function("ransac_17_joints_8_views", |b| {
        b.iter(|| {
            for obs in &per_joint {
                black_box(triangulate_ransac(&cameras, black_box(obs), &params, &dlt).ok());
            }
        })
    });
}

fn bench_undistortion(c: &mut Criterion) {
    let mut group = c.benchmark_group("undistort_point");
    for (name, spec) in [
        ("opencv5", distortion(DistortionModel::Opencv)),
        ("opencv_rational", rational()),
        ("fisheye", distortion(DistortionModel::Fisheye)),
    ] {
        let camera = camera(0, 1, spec);
        let raw = Vector2::new(1650.0, 930.0);
        group.bench_function(name, |b| {
            b.iter(|| black_box(camera.undistorted_from_raw_pixel(black_box(&raw)).ok()))
        });
    }
    group.finish();
}

fn bench_projection(c: &mut Criterion) {
    let mut group = c.benchmark_group("project_with_jacobian");
    for (name, spec) in [
        ("opencv5", distortion(DistortionModel::Opencv)),
        ("fisheye", distortion(DistortionModel::Fisheye)),
    ] {
        let camera = camera(0, 1, spec);
        let point = Vector3::new(0.3, -0.2, 1.4);
        group.bench_function(name, |b| {
            b.iter(|| black_box(camera.project_with_jacobian(black_box(&point)).ok()))
        });
    }
    group.finish();
}

fn bench_point_clouds(c: &mut Criterion) {
    const FRAMES: usize = 27;
    let cameras = rig(4);
    let joints = skeleton();
    let frame: Vec<Vec<Option<[f64; 2]>>> = cameras
        .iter()
        .map(|c| {
            joints
                .iter()
                .map(|p| c.project(p).ok().map(Into::into))
                .collect()
        })
        .collect();
    let sigma: Vec<Vec<Option<[f64; 2]>>> = cameras
        .iter()
        .map(|_| vec![Some([3.0, 3.0]); JOINTS])
        .collect();
    let keypoints = vec![frame; FRAMES];
    let sigmas = vec![sigma; FRAMES];
    c.bench_function("point_clouds_27_frames_17_joints_4_views", |b| {
        b.iter(|| black_box(build_point_clouds(&cameras, black_box(&keypoints), &sigmas).ok()))
    });
}

criterion_group!(
    benches,
    bench_dlt,
    bench_ransac,
    bench_undistortion,
    bench_projection,
    bench_point_clouds
);
criterion_main!(benches);
