//! The one error type of the pipeline: what went wrong, with the JSON path of the
//! request field to blame where there is one. The HTTP layer maps each variant to
//! a status; the offline tools print it.

use thiserror::Error;

#[derive(Debug, Clone, Error, PartialEq)]
pub enum PipelineError {
    /// Well-formed but semantically invalid input; `field` is its JSON path
    /// (`frames[3].views[1].keypoints`).
    #[error("{field}: {message}")]
    Invalid { field: String, message: String },
    /// The input is over one of the pipeline's limits (`field` when one field is to blame).
    #[error("{message}")]
    TooLarge {
        field: Option<String>,
        message: String,
    },
    /// A stage needs models that are still loading.
    #[error("models are still loading")]
    NotReady,
    /// A stage failed for a reason that is not the input's fault.
    #[error("{message}")]
    Internal { message: String },
}

impl PipelineError {
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self::Invalid {
            field: field.into(),
            message: message.into(),
        }
    }

    pub fn too_large(message: impl Into<String>) -> Self {
        Self::TooLarge {
            field: None,
            message: message.into(),
        }
    }

    pub fn too_large_at(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self::TooLarge {
            field: Some(field.into()),
            message: message.into(),
        }
    }

    pub fn internal(message: impl Into<String>) -> Self {
        Self::Internal {
            message: message.into(),
        }
    }

    /// The JSON path of the field to blame, if any.
    pub fn field(&self) -> Option<&str> {
        match self {
            Self::Invalid { field, .. } => Some(field),
            Self::TooLarge { field, .. } => field.as_deref(),
            Self::NotReady | Self::Internal { .. } => None,
        }
    }
}
