//! Association benchmarks: one frame's cross-view matching of P persons in V
//! views (4 views × 1, 2, 3, 5, 8 persons; 2, 4, 8, 16 views × 5 persons), and
//! the tracker's assignment of 5 persons to their tracks.
//!
//! Run with `cargo bench --bench associate`.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use nalgebra::Vector3;
use upose3d::associate::{AssociationParams, Associator, Tracker, TrackerParams};
use upose3d::camera::Camera;

#[path = "support/rig.rs"]
mod rig;

/// Pixel noise on every keypoint, px (uniform ±).
const NOISE_PX: f64 = 3.0;

/// `persons` skeletons side by side, 600 mm apart, in the rig's horizontal plane.
fn bodies(persons: usize) -> Vec<Vec<Vector3<f64>>> {
    let points = rig::skeleton_points();
    (0..persons)
        .map(|p| {
            let offset = Vector3::new(-1200.0 + 600.0 * p as f64, 0.0, 250.0 * (p % 2) as f64);
            points.iter().map(|q| q + offset).collect()
        })
        .collect()
}

/// Every camera's noisy view of the bodies, persons in a per-view order.
fn frame(
    cameras: &[Camera],
    bodies: &[Vec<Vector3<f64>>],
    seed: u64,
) -> Vec<Vec<Vec<Option<[f64; 2]>>>> {
    let mut random = rig::SplitMix(seed);
    cameras
        .iter()
        .enumerate()
        .map(|(v, camera)| {
            (0..bodies.len())
                .map(|i| {
                    bodies[(i + v) % bodies.len()]
                        .iter()
                        .map(|p| {
                            camera.project(p).ok().map(|px| {
                                [
                                    px.x + NOISE_PX * (2.0 * random.uniform() - 1.0),
                                    px.y + NOISE_PX * (2.0 * random.uniform() - 1.0),
                                ]
                            })
                        })
                        .collect()
                })
                .collect()
        })
        .collect()
}

fn bench_matching(c: &mut Criterion) {
    let mut group = c.benchmark_group("associate");
    let cases = [
        (4, 1),
        (4, 2),
        (4, 3),
        (4, 5),
        (4, 8),
        (2, 5),
        (8, 5),
        (16, 5),
    ];
    for (views, persons) in cases {
        let cameras = rig::ring(views);
        let views_2d = frame(&cameras, &bodies(persons), 7);
        let associator = Associator::new(&cameras, AssociationParams::default());
        let found = associator.associate(&views_2d).groups.len();
        assert_eq!(found, persons, "{views} views × {persons} persons");
        group.bench_with_input(
            BenchmarkId::new("frame", format!("{views}v_{persons}p")),
            &views_2d,
            |b, views_2d| b.iter(|| associator.associate(black_box(views_2d))),
        );
    }
    group.finish();
}

fn bench_tracking(c: &mut Criterion) {
    let cameras = rig::ring(4);
    let views_2d = frame(&cameras, &bodies(5), 11);
    let groups = Associator::new(&cameras, AssociationParams::default())
        .associate(&views_2d)
        .groups;
    let rough: Vec<_> = groups.iter().map(|g| g.joints.clone()).collect();
    c.bench_function("track/5_persons", |b| {
        let mut tracker = Tracker::new(TrackerParams::for_unit(1.0));
        let mut frame = 0;
        b.iter(|| {
            frame += 1;
            tracker.assign(frame, black_box(&rough))
        })
    });
}

criterion_group!(benches, bench_matching, bench_tracking);
criterion_main!(benches);
