//! Synthetic rigs and skeleton-sized point sets shared by the benchmarks.

#![allow(dead_code)]

use nalgebra::{Vector2, Vector3};
use upose3d::camera::{Camera, CameraSpec, DistortionModel, DistortionSpec};

/// `count` cameras around the origin on a 4 m circle, heights alternating, mm.
pub fn ring(count: usize) -> Vec<Camera> {
    (0..count)
        .map(|i| {
            let yaw = std::f64::consts::TAU * i as f64 / count as f64;
            let tilt = if i % 2 == 0 { 0.15 } else { -0.1 };
            let spec = CameraSpec {
                name: format!("cam{i:02}"),
                width: 1920,
                height: 1080,
                intrinsics: [[1150.0, 0.0, 960.0], [0.0, 1150.0, 540.0], [0.0, 0.0, 1.0]],
                distortion: DistortionSpec {
                    model: DistortionModel::Opencv,
                    coefficients: vec![-0.06, 0.01, 0.0004, -0.0003, 0.0],
                },
                rotation: None,
                rvec: Some([tilt, yaw, 0.0]),
                translation: [0.0, 0.0, 4000.0],
                units: Some("mm".into()),
            };
            Camera::from_spec(&spec).expect("valid synthetic camera")
        })
        .collect()
}

/// 17 points spread like a standing person (mm), deterministic.
pub fn skeleton_points() -> Vec<Vector3<f64>> {
    (0..17)
        .map(|k| {
            let k = k as f64;
            Vector3::new(
                180.0 * (k * 1.7).sin(),
                -800.0 + 100.0 * k,
                120.0 * (k * 0.9).cos(),
            )
        })
        .collect()
}

/// A small deterministic generator (SplitMix64) so the benches need no extra crates.
pub struct SplitMix(pub u64);

impl SplitMix {
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    pub fn range(&mut self, low: f64, high: f64) -> f64 {
        low + (high - low) * self.uniform()
    }

    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f64 {
        let u = self.uniform().max(1e-300);
        let v = self.uniform();
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }

    pub fn normal2(&mut self, scale: f64) -> Vector2<f64> {
        Vector2::new(self.normal(), self.normal()) * scale
    }
}
