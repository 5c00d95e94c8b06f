//! Densities of one 2D keypoint, the likelihood terms of the 3D solve
//! (docs/flow.md): RLE (a Laplace residual base times a RealNVP flow, Li et al.
//! ICCV 2021), and plain Gaussian, Laplace and Student-t densities for sources that
//! give only sigma. Every density is evaluated as `−log P(x)` with its gradient in `x` and a
//! positive semi-definite curvature (a Gauss-Newton / IRLS approximation of the
//! Hessian) for the solver and the covariance.

mod cache;
mod flow;
mod residual;
mod table;

pub use cache::{cache_path, cached_table, CacheOutcome, TABLE_CACHE_EXTENSION};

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
/// and tabulated (the table read from its cache beside the flow when current), or
/// the Laplace base alone for a model without a flow file.
pub fn rle_density(flow_path: Option<&std::path::Path>) -> Result<ResidualModel, DensityError> {
    match flow_path {
        Some(path) => {
            let unreadable = |message: String| DensityError::Read {
                path: path.display().to_string(),
                message,
            };
            let bytes = std::fs::read(path).map_err(|e| unreadable(e.to_string()))?;
            let text = std::str::from_utf8(&bytes).map_err(|e| unreadable(e.to_string()))?;
            let flow = RealNvp::from_json(text)?;
            let scale = flow.q_scale;
            let cache = cache_path(path);
            let (table, outcome) = cached_table(flow, &bytes, TableSpec::default(), &cache);
            match &outcome {
                CacheOutcome::Hit => {
                    tracing::debug!(cache = %cache.display(), "flow table read from its cache")
                }
                CacheOutcome::Built { reason, stored } => tracing::info!(
                    cache = %cache.display(), reason = %reason, stored = *stored,
                    "flow table built from the flow"
                ),
            }
            Ok(ResidualModel::Rle {
                scale,
                flow: std::sync::Arc::new(table),
            })
        }
        None => Ok(ResidualModel::Laplace {
            scale: RLE_LAPLACE_SCALE,
        }),
    }
}
