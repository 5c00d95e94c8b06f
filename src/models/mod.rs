//! The model registry: every ONNX model in the model directory, its validated
//! metadata (DESIGN.md "Model files"), and a pool of ONNX Runtime sessions per
//! model that runs inference off the async threads.

mod metadata;
mod pool;
mod registry;

pub use metadata::{KindDetails, ModelKind, ModelMetadata, Preprocessing, TensorSpec};
pub use pool::{NamedTensor, PoolUsage, SessionPool, TensorMap};
pub use registry::{build_session, LoadedModel, ModelRegistry, RegistryOptions};

use std::path::PathBuf;

use thiserror::Error;

#[derive(Debug, Error)]
pub enum ModelError {
    #[error("cannot read model directory {path}: {message}")]
    ReadDir { path: PathBuf, message: String },
    #[error("model {model}: ONNX Runtime failed to load it: {message}")]
    Load { model: String, message: String },
    #[error("model {model}: metadata key `{key}` is missing")]
    MissingMetadata { model: String, key: &'static str },
    #[error("model {model}: metadata key `{key}` is invalid: {message}")]
    InvalidMetadata {
        model: String,
        key: &'static str,
        message: String,
    },
    #[error("model {model}: {message}")]
    InvalidSignature { model: String, message: String },
    #[error("model {model}: flow file {path} named in metadata is missing")]
    MissingFlow { model: String, path: PathBuf },
    #[error("model {model}: inference failed: {message}")]
    Inference { model: String, message: String },
    #[error("model {model}: warm-up inference failed: {message}")]
    WarmUp { model: String, message: String },
    #[error("model {model}: the session pool is closed")]
    PoolClosed { model: String },
    #[error("model {model} is in both {first} and {second}")]
    Duplicate {
        model: String,
        first: PathBuf,
        second: PathBuf,
    },
}
