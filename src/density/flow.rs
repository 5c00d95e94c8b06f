//! The RealNVP normalizing flow of an RLE head, read from `*.flow.json`
//! (docs/flow.md), with an exact log-density and its analytic gradient.

use std::path::Path;

use nalgebra::{Matrix2, Vector2};
use serde::Deserialize;

use super::DensityError;

/// The `format` tag of the flow files this build reads.
pub const FLOW_FORMAT: &str = "upose3d-realnvp-v1";
/// Dimension of a keypoint residual.
const DIM: usize = 2;
/// Linear layers per scale or translation net.
const LAYERS_PER_NET: usize = 3;
/// `log(2π)`: normalizer of the 2-D standard normal base.
const LOG_TWO_PI: f64 = 1.837_877_066_409_345_5;
/// Largest accepted hidden width (bounds memory and work per evaluation).
const MAX_HIDDEN: usize = 1024;
/// Largest accepted number of coupling layers.
const MAX_COUPLINGS: usize = 64;

/// `y = W v + b`, `W` row-major `[out][in]`.
#[derive(Debug, Clone)]
pub struct Linear {
    pub weight: Vec<f64>,
    pub bias: Vec<f64>,
    pub inputs: usize,
    pub outputs: usize,
}

impl Linear {
    fn forward(&self, input: &[f64], output: &mut [f64]) {
        for (o, out) in output.iter_mut().enumerate().take(self.outputs) {
            let row = &self.weight[o * self.inputs..(o + 1) * self.inputs];
            *out = self.bias[o] + row.iter().zip(input).map(|(w, x)| w * x).sum::<f64>();
        }
    }

    /// `grad_input = Wᵀ grad_output`.
    fn backward(&self, grad_output: &[f64], grad_input: &mut [f64]) {
        grad_input[..self.inputs].fill(0.0);
        for (o, g) in grad_output.iter().enumerate().take(self.outputs) {
            let row = &self.weight[o * self.inputs..(o + 1) * self.inputs];
            for (gi, w) in grad_input.iter_mut().zip(row) {
                *gi += w * g;
            }
        }
    }
}

/// One coupling layer: its mask and its scale and translation nets.
#[derive(Debug, Clone)]
pub struct FlowLayer {
    pub mask: [f64; DIM],
    pub scale: [Linear; LAYERS_PER_NET],
    pub translation: [Linear; LAYERS_PER_NET],
}

/// A 2-D RealNVP with a standard-normal base density.
#[derive(Debug, Clone)]
pub struct RealNvp {
    pub layers: Vec<FlowLayer>,
    pub leaky_relu_slope: f64,
    /// Scale `b` of the Laplace residual base `Q` (docs/flow.md).
    pub q_scale: f64,
    hidden: usize,
}

#[derive(Deserialize)]
struct LinearFile {
    weight: Vec<Vec<f64>>,
    bias: Vec<f64>,
}

#[derive(Deserialize)]
struct LayerFile {
    s: Vec<LinearFile>,
    t: Vec<LinearFile>,
}

#[derive(Deserialize)]
struct QFile {
    family: String,
    scale: f64,
}

#[derive(Deserialize)]
struct FlowFile {
    format: String,
    dim: usize,
    leaky_relu_slope: f64,
    q: QFile,
    base: String,
    masks: Vec<Vec<f64>>,
    layers: Vec<LayerFile>,
}

fn linear(file: LinearFile, field: &str) -> Result<Linear, DensityError> {
    let outputs = file.weight.len();
    let inputs = file.weight.first().map_or(0, Vec::len);
    if outputs == 0 || inputs == 0 || outputs > MAX_HIDDEN || inputs > MAX_HIDDEN {
        return Err(DensityError::invalid(
            field,
            format!("weight is {outputs}×{inputs}"),
        ));
    }
    if file.weight.iter().any(|row| row.len() != inputs) || file.bias.len() != outputs {
        return Err(DensityError::invalid(
            field,
            "ragged weight or bias of the wrong length",
        ));
    }
    let weight: Vec<f64> = file.weight.into_iter().flatten().collect();
    if weight.iter().chain(&file.bias).any(|v| !v.is_finite()) {
        return Err(DensityError::invalid(field, "non-finite parameter"));
    }
    Ok(Linear {
        weight,
        bias: file.bias,
        inputs,
        outputs,
    })
}

fn net(files: Vec<LinearFile>, field: &str) -> Result<[Linear; LAYERS_PER_NET], DensityError> {
    if files.len() != LAYERS_PER_NET {
        return Err(DensityError::invalid(
            field,
            format!("{} linear layers, expected {LAYERS_PER_NET}", files.len()),
        ));
    }
    let mut layers = files
        .into_iter()
        .enumerate()
        .map(|(i, f)| linear(f, &format!("{field}[{i}]")));
    let (a, b, c) = (layers.next(), layers.next(), layers.next());
    match (a, b, c) {
        (Some(a), Some(b), Some(c)) => {
            let (a, b, c) = (a?, b?, c?);
            let chained = a.inputs == DIM
                && b.inputs == a.outputs
                && c.inputs == b.outputs
                && c.outputs == DIM;
            if !chained || a.outputs != b.outputs {
                return Err(DensityError::invalid(field, "shapes must be 2 → H → H → 2"));
            }
            Ok([a, b, c])
        }
        _ => Err(DensityError::invalid(field, "missing layers")),
    }
}

impl RealNvp {
    pub fn from_json(text: &str) -> Result<Self, DensityError> {
        let file: FlowFile = serde_json::from_str(text)
            .map_err(|e| DensityError::invalid("(file)", e.to_string()))?;
        if file.format != FLOW_FORMAT {
            return Err(DensityError::invalid(
                "format",
                format!("`{}`, expected `{FLOW_FORMAT}`", file.format),
            ));
        }
        if file.dim != DIM || file.base != "standard_normal" {
            return Err(DensityError::invalid(
                "dim",
                "only 2-D flows with a standard_normal base are supported",
            ));
        }
        if file.q.family != "laplace" || !(file.q.scale.is_finite() && file.q.scale > 0.0) {
            return Err(DensityError::invalid(
                "q",
                "q must be a laplace family with a positive scale",
            ));
        }
        if file.masks.len() != file.layers.len()
            || file.layers.is_empty()
            || file.layers.len() > MAX_COUPLINGS
        {
            return Err(DensityError::invalid(
                "masks",
                "one mask per layer, 1 to 64 layers",
            ));
        }
        let mut layers = Vec::with_capacity(file.layers.len());
        for (l, (mask, layer)) in file.masks.into_iter().zip(file.layers).enumerate() {
            let mask: [f64; DIM] = match mask.as_slice() {
                [a, b] if [*a, *b].iter().all(|m| *m == 0.0 || *m == 1.0) => [*a, *b],
                _ => {
                    return Err(DensityError::invalid(
                        format!("masks[{l}]"),
                        "a mask is two 0/1 entries",
                    ))
                }
            };
            let scale = net(layer.s, &format!("layers[{l}].s"))?;
            let translation = net(layer.t, &format!("layers[{l}].t"))?;
            layers.push(FlowLayer {
                mask,
                scale,
                translation,
            });
        }
        let hidden = layers
            .iter()
            .flat_map(|l| l.scale.iter().chain(&l.translation))
            .map(|n| n.outputs)
            .max()
            .unwrap_or(DIM);
        if !(file.leaky_relu_slope.is_finite()) {
            return Err(DensityError::invalid("leaky_relu_slope", "must be finite"));
        }
        Ok(Self {
            layers,
            leaky_relu_slope: file.leaky_relu_slope,
            q_scale: file.q.scale,
            hidden,
        })
    }

    pub fn from_file(path: &Path) -> Result<Self, DensityError> {
        let text = std::fs::read_to_string(path).map_err(|e| DensityError::Read {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        Self::from_json(&text)
    }

    /// `log G(y)` (docs/flow.md).
    pub fn log_density(&self, y: &Vector2<f64>) -> f64 {
        let mut scratch = Scratch::new(self.hidden);
        let mut z = [y.x, y.y];
        let mut log_det = 0.0;
        for layer in self.layers.iter().rev() {
            let (next, s_sum) = self.couple(layer, &z, &mut scratch);
            z = next;
            log_det -= s_sum;
        }
        -0.5 * (z[0] * z[0] + z[1] * z[1]) - LOG_TWO_PI + log_det
    }

    /// `log G(y)` and `∇_y log G(y)`, by reverse-mode differentiation through the couplings.
    pub fn log_density_and_gradient(&self, y: &Vector2<f64>) -> (f64, Vector2<f64>) {
        let mut scratch = Scratch::new(self.hidden);
        // Forward through layers L-1 … 0, remembering each layer's input.
        let mut inputs: Vec<[f64; DIM]> = Vec::with_capacity(self.layers.len());
        let mut z = [y.x, y.y];
        let mut log_det = 0.0;
        for layer in self.layers.iter().rev() {
            inputs.push(z);
            let (next, s_sum) = self.couple(layer, &z, &mut scratch);
            z = next;
            log_det -= s_sum;
        }
        let log_base = -0.5 * (z[0] * z[0] + z[1] * z[1]) - LOG_TWO_PI;
        // Backward: d(log_base + log_det)/dz, layer by layer.
        let mut grad = [-z[0], -z[1]];
        for (layer, input) in self.layers.iter().zip(inputs.iter().rev()) {
            grad = self.couple_backward(layer, input, &grad, &mut scratch);
        }
        (log_base + log_det, Vector2::new(grad[0], grad[1]))
    }

    fn activate(&self, v: &mut [f64]) {
        for x in v {
            if *x < 0.0 {
                *x *= self.leaky_relu_slope;
            }
        }
    }

    /// Runs a 3-layer net, keeping pre-activations for the backward pass.
    fn run_net(
        &self,
        net: &[Linear; LAYERS_PER_NET],
        input: &[f64; DIM],
        s: &mut Scratch,
    ) -> [f64; DIM] {
        net[0].forward(input, &mut s.pre1[..net[0].outputs]);
        s.act1[..net[0].outputs].copy_from_slice(&s.pre1[..net[0].outputs]);
        self.activate(&mut s.act1[..net[0].outputs]);
        net[1].forward(&s.act1[..net[0].outputs], &mut s.pre2[..net[1].outputs]);
        s.act2[..net[1].outputs].copy_from_slice(&s.pre2[..net[1].outputs]);
        self.activate(&mut s.act2[..net[1].outputs]);
        let mut out = [0.0; DIM];
        net[2].forward(&s.act2[..net[1].outputs], &mut out);
        out
    }

    /// Gradient of `gᵀ net(input)` with respect to `input` (the net was just run on it).
    fn net_backward(
        &self,
        net: &[Linear; LAYERS_PER_NET],
        g: &[f64; DIM],
        s: &mut Scratch,
    ) -> [f64; DIM] {
        let (h1, h2) = (net[0].outputs, net[1].outputs);
        net[2].backward(g, &mut s.grad2[..h2]);
        for (gi, pre) in s.grad2[..h2].iter_mut().zip(&s.pre2[..h2]) {
            if *pre < 0.0 {
                *gi *= self.leaky_relu_slope;
            }
        }
        net[1].backward(&s.grad2[..h2], &mut s.grad1[..h1]);
        for (gi, pre) in s.grad1[..h1].iter_mut().zip(&s.pre1[..h1]) {
            if *pre < 0.0 {
                *gi *= self.leaky_relu_slope;
            }
        }
        let mut out = [0.0; DIM];
        net[0].backward(&s.grad1[..h1], &mut out);
        out
    }

    /// One inverse coupling: `z → (1−m)(z − t)e^{−s} + m z`, returning `Σ s`.
    fn couple(&self, layer: &FlowLayer, z: &[f64; DIM], s: &mut Scratch) -> ([f64; DIM], f64) {
        let m = layer.mask;
        let zm = [m[0] * z[0], m[1] * z[1]];
        let raw_s = self.run_net(&layer.scale, &zm, s);
        let sc = [
            raw_s[0].tanh() * (1.0 - m[0]),
            raw_s[1].tanh() * (1.0 - m[1]),
        ];
        let raw_t = self.run_net(&layer.translation, &zm, s);
        let tr = [raw_t[0] * (1.0 - m[0]), raw_t[1] * (1.0 - m[1])];
        let out = [
            (1.0 - m[0]) * (z[0] - tr[0]) * (-sc[0]).exp() + zm[0],
            (1.0 - m[1]) * (z[1] - tr[1]) * (-sc[1]).exp() + zm[1],
        ];
        (out, sc[0] + sc[1])
    }

    /// Pulls `grad` (d objective / d output of `couple`) back to its input, adding the
    /// `−Σ s` log-determinant term.
    fn couple_backward(
        &self,
        layer: &FlowLayer,
        z: &[f64; DIM],
        grad: &[f64; DIM],
        s: &mut Scratch,
    ) -> [f64; DIM] {
        let m = layer.mask;
        let zm = [m[0] * z[0], m[1] * z[1]];
        let free = [1.0 - m[0], 1.0 - m[1]];
        let raw_t = self.run_net(&layer.translation, &zm, s);
        let tr = [raw_t[0] * free[0], raw_t[1] * free[1]];
        let raw_s = self.run_net(&layer.scale, &zm, s);
        let tanh = [raw_s[0].tanh(), raw_s[1].tanh()];
        let e = [(-tanh[0] * free[0]).exp(), (-tanh[1] * free[1]).exp()];
        let diff = [z[0] - tr[0], z[1] - tr[1]];
        // d out_d / d s_d = −free·diff·e ; the log-det adds −1 per unit of s.
        let g_sc = [
            -grad[0] * free[0] * diff[0] * e[0] - 1.0 * free[0],
            -grad[1] * free[1] * diff[1] * e[1] - 1.0 * free[1],
        ];
        let g_raw_s = [
            g_sc[0] * free[0] * (1.0 - tanh[0] * tanh[0]),
            g_sc[1] * free[1] * (1.0 - tanh[1] * tanh[1]),
        ];
        let g_tr = [-grad[0] * free[0] * e[0], -grad[1] * free[1] * e[1]];
        let g_raw_t = [g_tr[0] * free[0], g_tr[1] * free[1]];
        // Direct path through z (free part) and through zm = m ⊙ z.
        let mut g_z = [
            grad[0] * (free[0] * e[0] + m[0]),
            grad[1] * (free[1] * e[1] + m[1]),
        ];
        let from_s = self.net_backward(&layer.scale, &g_raw_s, s);
        let _ = self.run_net(&layer.translation, &zm, s);
        let from_t = self.net_backward(&layer.translation, &g_raw_t, s);
        for d in 0..DIM {
            g_z[d] += m[d] * (from_s[d] + from_t[d]);
        }
        g_z
    }

    /// The Hessian of `log G` by central differences of the analytic gradient.
    pub fn log_density_hessian(&self, y: &Vector2<f64>) -> Matrix2<f64> {
        const STEP: f64 = 1e-4;
        let mut h = Matrix2::zeros();
        for d in 0..DIM {
            let mut dy = Vector2::zeros();
            dy[d] = STEP;
            let g_plus = self.log_density_and_gradient(&(y + dy)).1;
            let g_minus = self.log_density_and_gradient(&(y - dy)).1;
            h.set_column(d, &((g_plus - g_minus) / (2.0 * STEP)));
        }
        0.5 * (h + h.transpose())
    }
}

/// Per-evaluation buffers for hidden activations (sized once per call).
struct Scratch {
    pre1: Vec<f64>,
    act1: Vec<f64>,
    pre2: Vec<f64>,
    act2: Vec<f64>,
    grad1: Vec<f64>,
    grad2: Vec<f64>,
}

impl Scratch {
    fn new(hidden: usize) -> Self {
        let v = || vec![0.0; hidden];
        Self {
            pre1: v(),
            act1: v(),
            pre2: v(),
            act2: v(),
            grad1: v(),
            grad2: v(),
        }
    }
}
