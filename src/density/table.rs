//! A tabulated RealNVP log-density: `log G` sampled once on a regular grid and
//! read back by bicubic (Catmull-Rom) interpolation with analytic derivatives, so
//! the solver's hot path costs a few dozen multiplications per keypoint instead of
//! a pass through the flow's networks. Outside the grid, a concave second-order
//! continuation from its border.

use nalgebra::{Matrix2, Vector2};
use rayon::prelude::*;

use super::flow::RealNvp;
use super::residual::psd_part;

/// Cells kept between a continuation's anchor and the grid's edge (the 4×4 stencil).
const BORDER_CELLS: f64 = 2.0;

/// Grid extent and spacing, in normalized residual units (sigmas).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TableSpec {
    /// The grid covers `[-half_width, half_width]²`.
    pub half_width: f64,
    /// Spacing between samples.
    pub step: f64,
}

impl Default for TableSpec {
    /// ±12 sigmas at 1/20 sigma: 481² samples (1.8 MB); interpolation error of a few
    /// 1e-3 in `log G` at the flows' LeakyReLU kinks (see `tests/density_mle.rs`).
    fn default() -> Self {
        Self {
            half_width: 12.0,
            step: 0.05,
        }
    }
}

pub struct FlowTable {
    flow: RealNvp,
    spec: TableSpec,
    /// Samples per axis.
    size: usize,
    /// `log G` at `(-half_width + i·step, -half_width + j·step)`, row `i` major.
    values: Vec<f64>,
}

/// Catmull-Rom weights of the four samples around `t ∈ [0, 1)` and their first and
/// second derivatives in `t`.
fn cubic_weights(t: f64) -> ([f64; 4], [f64; 4], [f64; 4]) {
    let (t2, t3) = (t * t, t * t * t);
    let w = [
        0.5 * (-t3 + 2.0 * t2 - t),
        0.5 * (3.0 * t3 - 5.0 * t2 + 2.0),
        0.5 * (-3.0 * t3 + 4.0 * t2 + t),
        0.5 * (t3 - t2),
    ];
    let d = [
        0.5 * (-3.0 * t2 + 4.0 * t - 1.0),
        0.5 * (9.0 * t2 - 10.0 * t),
        0.5 * (-9.0 * t2 + 8.0 * t + 1.0),
        0.5 * (3.0 * t2 - 2.0 * t),
    ];
    let dd = [
        0.5 * (-6.0 * t + 4.0),
        0.5 * (18.0 * t - 10.0),
        0.5 * (-18.0 * t + 8.0),
        0.5 * (6.0 * t - 2.0),
    ];
    (w, d, dd)
}

impl FlowTable {
    /// Samples the flow on the grid (in parallel).
    pub fn new(flow: RealNvp, spec: TableSpec) -> Self {
        let size = (2.0 * spec.half_width / spec.step).round() as usize + 1;
        let coordinate = |i: usize| -spec.half_width + i as f64 * spec.step;
        let values: Vec<f64> = (0..size * size)
            .into_par_iter()
            .map(|index| {
                flow.log_density(&Vector2::new(
                    coordinate(index / size),
                    coordinate(index % size),
                ))
            })
            .collect();
        Self {
            flow,
            spec,
            size,
            values,
        }
    }

    /// A table from samples taken earlier (the cache); `None` unless `values`
    /// holds exactly the grid's samples.
    pub fn from_values(flow: RealNvp, spec: TableSpec, values: Vec<f64>) -> Option<Self> {
        let size = (2.0 * spec.half_width / spec.step).round() as usize + 1;
        (values.len() == size * size).then_some(Self {
            flow,
            spec,
            size,
            values,
        })
    }

    /// Samples per axis.
    pub fn size(&self) -> usize {
        self.size
    }

    /// `log G` at the grid's samples, row major.
    pub fn values(&self) -> &[f64] {
        &self.values
    }

    pub fn flow(&self) -> &RealNvp {
        &self.flow
    }

    pub fn spec(&self) -> TableSpec {
        self.spec
    }

    /// Grid cell and fractional position along one axis, when the 4×4 stencil fits.
    fn cell(&self, v: f64) -> Option<(usize, f64)> {
        let u = (v + self.spec.half_width) / self.spec.step;
        let i = u.floor();
        let fits = u.is_finite() && i >= 1.0 && (i as usize) + 2 < self.size;
        fits.then(|| (i as usize, u - i))
    }

    /// `log G(y)`, its gradient and Hessian. Outside the grid, the second-order
    /// continuation from the nearest point of the grid, keeping only the concave part
    /// of its Hessian: smooth across the border, and a density that keeps decaying in
    /// the far tail (where the flow, with its bounded `tanh` scales, is Gaussian-like).
    pub fn log_density_gradient_hessian(
        &self,
        y: &Vector2<f64>,
    ) -> (f64, Vector2<f64>, Matrix2<f64>) {
        if let (Some((i, tx)), Some((j, ty))) = (self.cell(y.x), self.cell(y.y)) {
            return self.interpolate(i, tx, j, ty);
        }
        let limit = self.spec.half_width - BORDER_CELLS * self.spec.step;
        let border = y.map(|v| {
            if v.is_finite() {
                v.clamp(-limit, limit)
            } else {
                0.0
            }
        });
        let (Some((i, tx)), Some((j, ty))) = (self.cell(border.x), self.cell(border.y)) else {
            let (value, gradient) = self.flow.log_density_and_gradient(y);
            return (value, gradient, self.flow.log_density_hessian(y));
        };
        let (value, gradient, hessian) = self.interpolate(i, tx, j, ty);
        let concave = -psd_part(&(-hessian));
        let d = y - border;
        (
            value + gradient.dot(&d) + 0.5 * d.dot(&(concave * d)),
            gradient + concave * d,
            concave,
        )
    }

    fn interpolate(
        &self,
        i: usize,
        tx: f64,
        j: usize,
        ty: f64,
    ) -> (f64, Vector2<f64>, Matrix2<f64>) {
        let (wx, dx, ddx) = cubic_weights(tx);
        let (wy, dy, ddy) = cubic_weights(ty);
        let (mut f, mut fx, mut fy, mut fxx, mut fxy, mut fyy) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        for a in 0..4 {
            let row =
                &self.values[(i + a - 1) * self.size + j - 1..(i + a - 1) * self.size + j + 3];
            let (mut r, mut ry, mut ryy) = (0.0, 0.0, 0.0);
            for b in 0..4 {
                r += wy[b] * row[b];
                ry += dy[b] * row[b];
                ryy += ddy[b] * row[b];
            }
            f += wx[a] * r;
            fx += dx[a] * r;
            fxx += ddx[a] * r;
            fy += wx[a] * ry;
            fxy += dx[a] * ry;
            fyy += wx[a] * ryy;
        }
        let h = self.spec.step;
        let gradient = Vector2::new(fx, fy) / h;
        let hessian = Matrix2::new(fxx, fxy, fxy, fyy) / (h * h);
        (f, gradient, hessian)
    }
}
