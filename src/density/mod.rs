//! Densities of one 2D keypoint, the likelihood terms of the 3D solve
//! (docs/flow.md): RLE (a Laplace residual base times a RealNVP flow, Li et al.
//! ICCV 2021), and plain Gaussian, Laplace and Student-t densities for sources that
//! give only sigma. Every density is evaluated as `−log P(x)` with its gradient in `x` and a
//! positive semi-definite curvature (a Gauss-Newton / IRLS approximation of the
//! Hessian) for the solver and the covariance.

mod flow;
mod residual;
mod table;

pub use flow::{FlowLayer, Linear, RealNvp, FLOW_FORMAT};
pub use residual::{
    KeypointDensity, NegLogDensity, ResidualModel, DEFAULT_STUDENT_DOF, LAPLACE_SMOOTHING,
    RLE_LAPLACE_SCALE,
};
pub use table::{FlowTable, TableSpec};

use thiserror::Error;

#[derive(Debug, Error)]
pub enum DensityError {
    #[error("flow file {path}: {message}")]
    Read { path: String, message: String },
    #[error("flow: {field}: {message}")]
    Invalid { field: String, message: String },
}

impl DensityError {
    pub(crate) fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self::Invalid {
            field: field.into(),
            message: message.into(),
        }
    }
}

/// The density of a model's RLE residual: its RealNVP flow read from `flow_path`
/// and tabulated, or the Laplace base alone for a model without a flow file.
pub fn rle_density(flow_path: Option<&std::path::Path>) -> Result<ResidualModel, DensityError> {
    match flow_path {
        Some(path) => {
            let flow = RealNvp::from_file(path)?;
            Ok(ResidualModel::Rle {
                scale: flow.q_scale,
                flow: std::sync::Arc::new(FlowTable::new(flow, TableSpec::default())),
            })
        }
        None => Ok(ResidualModel::Laplace {
            scale: RLE_LAPLACE_SCALE,
        }),
    }
}
