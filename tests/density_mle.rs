//! The RLE densities against independently computed values, and the MLE solve on
//! exact synthetic rigs: robustness to a gross-outlier view and honest covariances.

mod tolerance;

use std::path::PathBuf;
use std::sync::Arc;

use nalgebra::{Vector2, Vector3};
use upose3d::camera::{Camera, CameraSpec, DistortionModel, DistortionSpec};
use upose3d::density::{
    FlowTable, KeypointDensity, RealNvp, ResidualModel, TableSpec, RLE_LAPLACE_SCALE,
};
use upose3d::triangulate::mle::{solve_joint, Branch, MleObservation, MleParams, Solver3d};
use upose3d::triangulate::{triangulate_dlt, DltParams, Observation};

fn fixture(path: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(path)
}

/// A smaller grid than the default, so debug-build tests stay quick; same step.
const TEST_TABLE: TableSpec = TableSpec {
    half_width: 7.0,
    step: 0.05,
};

fn fixture_flow() -> RealNvp {
    RealNvp::from_file(&fixture("flow/fixture.flow.json")).expect("fixture flow")
}

#[test]
fn flow_log_density_matches_the_independent_numpy_values() {
    let flow = fixture_flow();
    let golden: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fixture("flow/fixture.flow.golden.json")).unwrap(),
    )
    .unwrap();
    assert!(golden["points"].as_array().unwrap().len() > 10);
    // NumPy float64 vs Rust float64: the float64 reordering tolerance, with the power check.
    tolerance::check_flow_golden(&flow, &golden, 1);
}

#[test]
fn flow_gradient_matches_finite_differences() {
    let flow = fixture_flow();
    let h = 1e-6;
    for y in [
        Vector2::new(0.3, -0.7),
        Vector2::new(-2.0, 1.5),
        Vector2::new(4.0, 3.0),
        Vector2::new(0.0, 0.0),
    ] {
        let (_, gradient) = flow.log_density_and_gradient(&y);
        let numeric = Vector2::new(
            (flow.log_density(&(y + Vector2::new(h, 0.0)))
                - flow.log_density(&(y - Vector2::new(h, 0.0))))
                / (2.0 * h),
            (flow.log_density(&(y + Vector2::new(0.0, h)))
                - flow.log_density(&(y - Vector2::new(0.0, h))))
                / (2.0 * h),
        );
        assert!(
            (gradient - numeric).norm() <= 1e-6 * gradient.norm().max(1.0),
            "{y}: {gradient} vs {numeric}"
        );
    }
}

#[test]
fn the_table_reproduces_the_flow() {
    let flow = fixture_flow();
    let table = FlowTable::new(flow.clone(), TEST_TABLE);
    let mut worst = (0.0f64, 0.0f64);
    for i in 0..200 {
        let y = Vector2::new((i as f64 * 0.37).sin() * 6.0, (i as f64 * 0.53).cos() * 6.0);
        let (value, gradient, _) = table.log_density_gradient_hessian(&y);
        let (exact, exact_gradient) = flow.log_density_and_gradient(&y);
        worst.0 = worst.0.max((value - exact).abs());
        worst.1 = worst
            .1
            .max((gradient - exact_gradient).norm() / exact_gradient.norm().max(1.0));
    }
    // LeakyReLU kinks make log G only piecewise smooth, which bounds what a cubic
    // table can do; these errors are far below what moves a 3D solution.
    assert!(
        worst.0 < 5e-3 && worst.1 < 5e-2,
        "value error {}, relative gradient error {}",
        worst.0,
        worst.1
    );
    assert!(TableSpec::default().step <= TEST_TABLE.step);
    // Outside the grid: continuous across the border, concave, and still decaying.
    let edge = TEST_TABLE.half_width - 2.0 * TEST_TABLE.step;
    let (inside, _, _) = table.log_density_gradient_hessian(&Vector2::new(edge - 1e-9, 0.3));
    let (outside, _, _) = table.log_density_gradient_hessian(&Vector2::new(edge + 1e-9, 0.3));
    assert!((inside - outside).abs() < 1e-6, "{inside} vs {outside}");
    let (near, _, _) = table.log_density_gradient_hessian(&Vector2::new(edge + 1.0, 0.3));
    let (far, _, far_hessian) = table.log_density_gradient_hessian(&Vector2::new(edge + 30.0, 0.3));
    assert!(
        far < near
            && far_hessian
                .symmetric_eigen()
                .eigenvalues
                .iter()
                .all(|v| *v <= 1e-12)
    );
}

#[test]
fn rle_keypoint_density_gradient_matches_finite_differences() {
    let table = Arc::new(FlowTable::new(fixture_flow(), TEST_TABLE));
    let model = ResidualModel::Rle {
        scale: RLE_LAPLACE_SCALE,
        flow: table,
    };
    let density =
        KeypointDensity::new(Vector2::new(500.0, 300.0), Vector2::new(3.0, 4.0), model).unwrap();
    let h = 1e-5;
    for x in [Vector2::new(503.1, 296.2), Vector2::new(489.0, 310.0)] {
        let analytic = density.evaluate(&x).gradient;
        let numeric = Vector2::new(
            (density.evaluate(&(x + Vector2::new(h, 0.0))).value
                - density.evaluate(&(x - Vector2::new(h, 0.0))).value)
                / (2.0 * h),
            (density.evaluate(&(x + Vector2::new(0.0, h))).value
                - density.evaluate(&(x - Vector2::new(0.0, h))).value)
                / (2.0 * h),
        );
        assert!(
            (analytic - numeric).norm() <= 1e-4 * analytic.norm().max(1.0),
            "{analytic} vs {numeric}"
        );
    }
}

/// `count` cameras on a circle of 4 m radius in the horizontal plane, spanning
/// `spread` radians of yaw, all looking at the origin (mm).
fn ring(count: usize, spread: f64) -> Vec<Camera> {
    ring_in(count, spread, 1.0, "mm")
}

/// The same rig with world units `per_mm` times millimetres.
fn ring_in(count: usize, spread: f64, per_mm: f64, units: &str) -> Vec<Camera> {
    (0..count)
        .map(|i| {
            let yaw = if count > 1 {
                spread * i as f64 / (count - 1) as f64
            } else {
                0.0
            };
            let spec = CameraSpec {
                name: format!("cam{i}"),
                width: 1920,
                height: 1080,
                intrinsics: [[1200.0, 0.0, 960.0], [0.0, 1200.0, 540.0], [0.0, 0.0, 1.0]],
                distortion: DistortionSpec {
                    model: DistortionModel::Opencv,
                    coefficients: vec![-0.08, 0.01, 0.0005, -0.0005, 0.0],
                },
                rotation: None,
                rvec: Some([0.0, yaw, 0.0]),
                translation: [0.0, 0.0, 4000.0 * per_mm],
                units: Some(units.into()),
            };
            Camera::from_spec(&spec).unwrap()
        })
        .collect()
}

fn laplace() -> ResidualModel {
    ResidualModel::Laplace {
        scale: RLE_LAPLACE_SCALE,
    }
}

fn image_observations(
    pixels: &[Vector2<f64>],
    sigma: f64,
    model: &ResidualModel,
) -> Vec<MleObservation> {
    pixels
        .iter()
        .enumerate()
        .map(|(view, pixel)| MleObservation {
            view,
            branch: Branch::Image,
            density: KeypointDensity::new(*pixel, Vector2::new(sigma, sigma), model.clone())
                .unwrap(),
        })
        .collect()
}

fn dlt(cameras: &[Camera], pixels: &[Vector2<f64>], sigma: f64) -> Vector3<f64> {
    let observations: Vec<Observation> = pixels
        .iter()
        .enumerate()
        .map(|(v, p)| Observation::from_raw_pixel(&cameras[v], v, *p, 1.0 / sigma).unwrap())
        .collect();
    triangulate_dlt(cameras, &observations, &DltParams::default()).unwrap()
}

#[test]
fn mle_beats_dlt_with_a_gross_outlier_view_and_says_which_view_it_discounted() {
    let cameras = ring(4, 1.6);
    let truth = Vector3::new(120.0, -250.0, 60.0);
    let mut pixels: Vec<Vector2<f64>> =
        cameras.iter().map(|c| c.project(&truth).unwrap()).collect();
    let noise = [
        Vector2::new(2.0, -1.5),
        Vector2::new(-1.0, 2.5),
        Vector2::new(1.5, 1.0),
    ];
    for (p, n) in pixels.iter_mut().zip(noise) {
        *p += n;
    }
    pixels[3] += Vector2::new(70.0, -40.0); // the gross outlier, with the same (honest-looking) sigma
    let sigma = 2.5;
    let init = dlt(&cameras, &pixels, sigma);
    for solver in [Solver3d::Lbfgs, Solver3d::Newton] {
        let params = MleParams {
            solver,
            ..MleParams::for_units("mm")
        };
        let mle = solve_joint(
            &cameras,
            &image_observations(&pixels, sigma, &laplace()),
            init,
            &params,
        )
        .unwrap();
        let (mle_error, dlt_error) = (
            (mle.estimate.point_in_world - truth).norm(),
            (init - truth).norm(),
        );
        assert!(
            mle_error < 0.5 * dlt_error,
            "{solver:?}: MLE {mle_error} mm vs DLT {dlt_error} mm"
        );
        assert_eq!(mle.views_discounted, vec![3], "{solver:?}");
        assert!(mle.covariance.is_some());
    }
}

#[test]
fn the_solution_does_not_depend_on_the_rig_units() {
    let truth_mm = Vector3::new(150.0, -320.0, 90.0);
    let (mm, m) = (ring(4, 1.8), ring_in(4, 1.8, 1e-3, "m"));
    let pixels: Vec<Vector2<f64>> = mm
        .iter()
        .enumerate()
        .map(|(i, c)| {
            c.project(&truth_mm).unwrap() + Vector2::new(2.0 * (i as f64).sin(), -1.5 + i as f64)
        })
        .collect();
    let observations = image_observations(&pixels, 3.0, &ResidualModel::StudentT { dof: 3.0 });
    for solver in [Solver3d::Lbfgs, Solver3d::Newton] {
        let in_mm = solve_joint(
            &mm,
            &observations,
            dlt(&mm, &pixels, 3.0),
            &MleParams {
                solver,
                ..MleParams::for_units("mm")
            },
        )
        .unwrap();
        let in_m = solve_joint(
            &m,
            &observations,
            dlt(&m, &pixels, 3.0),
            &MleParams {
                solver,
                ..MleParams::for_units("m")
            },
        )
        .unwrap();
        assert!(in_mm.converged && in_m.converged, "{solver:?}");
        let gap = (in_m.estimate.point_in_world * 1e3 - in_mm.estimate.point_in_world).norm();
        assert!(
            gap < 1e-2,
            "{solver:?}: m and mm solutions differ by {gap} mm"
        );
        assert!(
            in_mm.iterations > 0 && in_m.iterations > 0,
            "{solver:?} must move off the DLT start"
        );
    }
}

#[test]
fn lbfgs_and_newton_reach_the_same_optimum() {
    let cameras = ring(3, 1.2);
    let truth = Vector3::new(-80.0, 100.0, 200.0);
    let pixels: Vec<Vector2<f64>> = cameras
        .iter()
        .enumerate()
        .map(|(i, c)| c.project(&truth).unwrap() + Vector2::new(1.0 - i as f64, 0.5 * i as f64))
        .collect();
    let observations = image_observations(&pixels, 2.0, &ResidualModel::Gaussian);
    let init = dlt(&cameras, &pixels, 2.0) + Vector3::new(5.0, -5.0, 5.0);
    let lbfgs = solve_joint(&cameras, &observations, init, &MleParams::for_units("mm")).unwrap();
    let newton = solve_joint(
        &cameras,
        &observations,
        init,
        &MleParams {
            solver: Solver3d::Newton,
            ..MleParams::for_units("mm")
        },
    )
    .unwrap();
    assert!(lbfgs.converged && newton.converged);
    assert!((lbfgs.estimate.point_in_world - newton.estimate.point_in_world).norm() < 1e-2);
}

fn covariance_for(cameras: &[Camera], truth: &Vector3<f64>) -> nalgebra::Matrix3<f64> {
    let pixels: Vec<Vector2<f64>> = cameras.iter().map(|c| c.project(truth).unwrap()).collect();
    let observations = image_observations(&pixels, 2.0, &ResidualModel::Gaussian);
    let estimate =
        solve_joint(cameras, &observations, *truth, &MleParams::for_units("mm")).unwrap();
    estimate.covariance.expect("positive definite")
}

#[test]
fn covariance_shrinks_as_views_are_added() {
    let truth = Vector3::new(10.0, 20.0, 30.0);
    let traces: Vec<f64> = [2, 3, 4, 6, 8]
        .iter()
        .map(|&n| covariance_for(&ring(n, 3.0), &truth).trace())
        .collect();
    for pair in traces.windows(2) {
        assert!(pair[1] < pair[0], "{traces:?}");
    }
}

#[test]
fn covariance_grows_along_the_viewing_ray_for_nearly_parallel_views() {
    let truth = Vector3::zeros();
    let cameras = ring(2, 0.05);
    let covariance = covariance_for(&cameras, &truth);
    let ray = (cameras[0].centre_in_world() - truth).normalize();
    let eigen = covariance.symmetric_eigen();
    let largest = eigen.eigenvalues.imax();
    let axis = eigen.eigenvectors.column(largest);
    assert!(
        axis.dot(&ray).abs() > 0.95,
        "largest axis {axis} vs ray {ray}"
    );
    let along = ray.dot(&(covariance * ray));
    let across = eigen
        .eigenvalues
        .iter()
        .cloned()
        .fold(f64::INFINITY, f64::min);
    assert!(along > 100.0 * across, "along {along} vs across {across}");
}
