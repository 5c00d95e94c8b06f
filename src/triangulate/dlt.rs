//! Confidence-weighted DLT triangulation on undistorted normalized coordinates.
//!
//! Each observation `(x, y)` of view `v` with `P_v = [R_v | t_v]` contributes the rows
//! `x P_v³ - P_v¹` and `y P_v³ - P_v²`. For a point `X` these evaluate to
//! `depth_v · (x - x̂)`: normalized error times depth. Rows are scaled by
//! `weight · f_v / depth_v` (`f_v` the mean focal length) so that every residual is a
//! pixel error times the observation's weight; the depths come from a first unscaled
//! solve (`depth_reweighting_passes`). The world frame is first centred on the cameras
//! and scaled to unit size (conditioning), rows are accumulated into a 4×4 triangular
//! factor by Givens rotations (no allocation), and the solution is the right singular
//! vector of its smallest singular value.

// NaN-aware guards: `!(x > bound)` is true for NaN on purpose, rejecting it.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use nalgebra::{Matrix3x4, Matrix4, RowVector4, Vector3, Vector4};

use super::{Observation, TriangulateError, MIN_VIEWS};
use crate::camera::Camera;

/// Default threshold on `σ₃ / σ₁` below which the views are degenerate (the null
/// space is at least two-dimensional: the point slides along a ray).
pub const DEFAULT_MIN_SINGULAR_VALUE_RATIO: f64 = 1e-10;
/// `|w|` of the homogeneous solution below which it is a point at infinity.
const MIN_HOMOGENEOUS_SCALE: f64 = 1e-12;
/// SVD convergence tolerance and iteration cap for the 4×4 factor.
const SVD_EPSILON: f64 = 1e-15;
const SVD_MAX_ITERATIONS: usize = 200;

/// Settings of the DLT.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DltParams {
    /// Re-solves with rows divided by the depths of the previous solution, turning the
    /// algebraic error into a pixel error (0 = plain algebraic DLT).
    pub depth_reweighting_passes: usize,
    /// Degeneracy threshold on `σ₃ / σ₁`.
    pub min_singular_value_ratio: f64,
}

impl Default for DltParams {
    fn default() -> Self {
        DltParams {
            depth_reweighting_passes: 1,
            min_singular_value_ratio: DEFAULT_MIN_SINGULAR_VALUE_RATIO,
        }
    }
}

/// Triangulates one point from at least two observations (views may not repeat in a
/// meaningful rig, but nothing here requires it). Errors when there are too few
/// observations, the geometry is degenerate, the solution is at infinity, or it lies
/// behind a camera that saw it.
pub fn triangulate_dlt(
    cameras: &[Camera],
    observations: &[Observation],
    params: &DltParams,
) -> Result<Vector3<f64>, TriangulateError> {
    if observations.len() < MIN_VIEWS {
        return Err(TriangulateError::TooFewViews {
            available: observations.len(),
            required: MIN_VIEWS,
        });
    }
    let systems = conditioned_systems(cameras, observations)?;
    let frame = &systems.frame;
    let mut point = solve(&systems, None, params)?;
    for _ in 0..params.depth_reweighting_passes {
        let depths: Vec<f64> = systems
            .projections
            .iter()
            .map(|p| (p.row(2) * point.push(1.0))[0])
            .collect();
        point = solve(&systems, Some(&depths), params)?;
    }
    let point_in_world = frame.world_from_conditioned(&point);
    for observation in observations {
        if let Some(camera) = cameras.get(observation.view) {
            if !(camera.point_in_camera(&point_in_world).z > 0.0) {
                return Err(TriangulateError::BehindCamera {
                    view: observation.view,
                });
            }
        }
    }
    Ok(point_in_world)
}

/// A similarity of the world frame: `point_in_world = scale · conditioned + origin`.
struct ConditioningFrame {
    origin: Vector3<f64>,
    scale: f64,
}

impl ConditioningFrame {
    /// Centred on the observing cameras, scaled by their mean distance to that centre.
    fn of_cameras<'a>(centres: impl Iterator<Item = &'a Vector3<f64>> + Clone) -> Self {
        let count = centres.clone().count().max(1) as f64;
        let origin = centres.clone().fold(Vector3::zeros(), |sum, c| sum + c) / count;
        let spread = centres.map(|c| (c - origin).norm()).sum::<f64>() / count;
        let scale = if spread.is_finite() && spread > f64::MIN_POSITIVE {
            spread
        } else {
            1.0
        };
        ConditioningFrame { origin, scale }
    }

    fn world_from_conditioned(&self, conditioned: &Vector3<f64>) -> Vector3<f64> {
        conditioned * self.scale + self.origin
    }

    /// `[R | t]` acting on conditioned coordinates: `[s R | R o + t]`.
    fn conditioned_projection(&self, camera: &Camera) -> Matrix3x4<f64> {
        let r = camera.rotation_camera_from_world();
        let mut p = Matrix3x4::zeros();
        p.fixed_view_mut::<3, 3>(0, 0).copy_from(&(r * self.scale));
        p.set_column(
            3,
            &(r * self.origin + camera.translation_camera_from_world()),
        );
        p
    }
}

/// The observations' projection matrices in the conditioned frame, with their
/// normalized coordinates and pixel-scaled weights.
struct ConditionedSystems {
    frame: ConditioningFrame,
    views: Vec<usize>,
    projections: Vec<Matrix3x4<f64>>,
    normalized: Vec<(f64, f64)>,
    pixel_weights: Vec<f64>,
}

fn conditioned_systems(
    cameras: &[Camera],
    observations: &[Observation],
) -> Result<ConditionedSystems, TriangulateError> {
    let mut observing = Vec::with_capacity(observations.len());
    for observation in observations {
        let camera = cameras
            .get(observation.view)
            .ok_or(TriangulateError::ViewOutOfRange {
                view: observation.view,
                views: cameras.len(),
            })?;
        let finite = observation.normalized.iter().all(|v| v.is_finite());
        if !(finite && observation.weight.is_finite() && observation.weight > 0.0) {
            return Err(TriangulateError::shape(
                format!("observation of view {}", observation.view),
                "needs finite coordinates and a finite positive weight",
            ));
        }
        observing.push(camera);
    }
    let frame = ConditioningFrame::of_cameras(observing.iter().map(|c| c.centre_in_world()));
    Ok(ConditionedSystems {
        views: observations.iter().map(|o| o.view).collect(),
        projections: observing
            .iter()
            .map(|c| frame.conditioned_projection(c))
            .collect(),
        normalized: observations
            .iter()
            .map(|o| (o.normalized.x, o.normalized.y))
            .collect(),
        pixel_weights: observations
            .iter()
            .zip(&observing)
            .map(|(o, c)| o.weight * c.intrinsics().mean_focal_length())
            .collect(),
        frame,
    })
}

/// Least-squares null vector of the stacked, weighted rows; `depths` (from a previous
/// solve) turn algebraic into pixel residuals.
fn solve(
    systems: &ConditionedSystems,
    depths: Option<&[f64]>,
    params: &DltParams,
) -> Result<Vector3<f64>, TriangulateError> {
    let mut factor = Matrix4::zeros();
    for (index, projection) in systems.projections.iter().enumerate() {
        let (x, y) = systems.normalized[index];
        let depth_scale = match depths.map(|d| d[index]) {
            Some(depth) if depth.is_finite() && depth > 0.0 => depth.recip(),
            Some(_) => {
                return Err(TriangulateError::BehindCamera {
                    view: systems.views[index],
                })
            }
            None => 1.0,
        };
        let scale = systems.pixel_weights[index] * depth_scale;
        let third = projection.row(2).into_owned();
        givens_accumulate(&mut factor, (third * x - projection.row(0)) * scale);
        givens_accumulate(&mut factor, (third * y - projection.row(1)) * scale);
    }
    null_vector_point(&factor, params)
}

/// Folds one row into the upper-triangular factor `R` of the stacked rows (`AᵀA = RᵀR`)
/// with Givens rotations.
fn givens_accumulate(factor: &mut Matrix4<f64>, row: RowVector4<f64>) {
    let mut row = row;
    for i in 0..4 {
        if row[i] == 0.0 {
            continue;
        }
        let diagonal = factor[(i, i)];
        let radius = diagonal.hypot(row[i]);
        let (cos, sin) = (diagonal / radius, row[i] / radius);
        for j in i..4 {
            let upper = factor[(i, j)];
            factor[(i, j)] = cos * upper + sin * row[j];
            row[j] = -sin * upper + cos * row[j];
        }
    }
}

/// The dehomogenized right singular vector of the smallest singular value, with the
/// degeneracy and infinity checks.
fn null_vector_point(
    factor: &Matrix4<f64>,
    params: &DltParams,
) -> Result<Vector3<f64>, TriangulateError> {
    let degenerate = TriangulateError::Degenerate {
        singular_value_ratio: 0.0,
    };
    if !factor.iter().all(|v| v.is_finite()) {
        return Err(degenerate);
    }
    let svd = factor
        .try_svd(false, true, SVD_EPSILON, SVD_MAX_ITERATIONS)
        .ok_or(degenerate.clone())?;
    let v_t = svd.v_t.ok_or(degenerate)?;
    let mut order = [0usize, 1, 2, 3];
    order.sort_by(|&a, &b| svd.singular_values[b].total_cmp(&svd.singular_values[a]));
    let largest = svd.singular_values[order[0]];
    let second_smallest = svd.singular_values[order[2]];
    let ratio = if largest > 0.0 {
        second_smallest / largest
    } else {
        0.0
    };
    if !(ratio >= params.min_singular_value_ratio) {
        return Err(TriangulateError::Degenerate {
            singular_value_ratio: ratio,
        });
    }
    let null: Vector4<f64> = v_t.row(order[3]).transpose();
    if !(null.w.abs() > MIN_HOMOGENEOUS_SCALE * null.xyz().norm()) {
        return Err(TriangulateError::PointAtInfinity);
    }
    Ok(null.xyz() / null.w)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::triangulate::tests::test_rig;
    use nalgebra::Vector2;

    fn observe(cameras: &[Camera], point: &Vector3<f64>) -> Vec<Observation> {
        cameras
            .iter()
            .enumerate()
            .map(|(v, c)| {
                let raw = c.project(point).unwrap();
                Observation::from_raw_pixel(c, v, raw, 1.0).unwrap()
            })
            .collect()
    }

    #[test]
    fn exact_on_noise_free_data() {
        for count in [2, 3, 8, 32] {
            let cameras = test_rig(count);
            let point = Vector3::new(0.3, -0.2, 0.5);
            let observations = observe(&cameras, &point);
            for passes in [0, 1] {
                let params = DltParams {
                    depth_reweighting_passes: passes,
                    ..Default::default()
                };
                let estimate = triangulate_dlt(&cameras, &observations, &params).unwrap();
                assert!(
                    (estimate - point).norm() < 1e-10,
                    "{count} views: {estimate}"
                );
            }
        }
    }

    #[test]
    fn weights_pull_towards_trusted_views() {
        let cameras = test_rig(4);
        let point = Vector3::new(0.0, 0.1, 0.2);
        let mut observations = observe(&cameras, &point);
        // Corrupt view 0 by 5 px; weighting it down must bring the estimate back.
        observations[0].raw_pixel += Vector2::new(5.0, 0.0);
        observations[0] =
            Observation::from_raw_pixel(&cameras[0], 0, observations[0].raw_pixel, 1.0).unwrap();
        let equal = triangulate_dlt(&cameras, &observations, &DltParams::default()).unwrap();
        observations[0].weight = 1e-3;
        let weighted = triangulate_dlt(&cameras, &observations, &DltParams::default()).unwrap();
        assert!((weighted - point).norm() < 0.1 * (equal - point).norm());
    }

    #[test]
    fn too_few_and_degenerate_views_are_errors() {
        let cameras = test_rig(2);
        let point = Vector3::new(0.0, 0.0, 0.0);
        let observations = observe(&cameras, &point);
        assert!(matches!(
            triangulate_dlt(&cameras, &observations[..1], &DltParams::default()),
            Err(TriangulateError::TooFewViews { .. })
        ));
        // The same camera twice: zero baseline, the point is only known up to its ray.
        let same = [
            observations[0],
            Observation {
                view: 0,
                ..observations[0]
            },
        ];
        assert!(matches!(
            triangulate_dlt(&cameras, &same, &DltParams::default()),
            Err(TriangulateError::Degenerate { .. }) | Err(TriangulateError::PointAtInfinity)
        ));
        let out_of_range = [
            observations[0],
            Observation {
                view: 7,
                ..observations[1]
            },
        ];
        assert!(matches!(
            triangulate_dlt(&cameras, &out_of_range, &DltParams::default()),
            Err(TriangulateError::ViewOutOfRange { view: 7, .. })
        ));
    }
}
