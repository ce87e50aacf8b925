//! The error types at the service's boundaries. `service::status` maps [`PlanError`] to gRPC
//! status codes, in one place.
use std::path::{Path, PathBuf};

/// A model directory that cannot be served: names the file and the problem.
#[derive(Debug, thiserror::Error)]
#[error("{}: {msg}", path.display())]
pub struct ModelError {
    pub path: PathBuf,
    pub msg: String,
}

impl ModelError {
    pub fn file(path: &Path, msg: impl Into<String>) -> Self {
        Self { path: path.to_path_buf(), msg: msg.into() }
    }
}

/// Why one Plan did not produce a trajectory.
#[derive(Debug, Clone, thiserror::Error)]
pub enum PlanError {
    /// The request is malformed: `field` is its path, e.g. `bev_history[2]`.
    #[error("{field}: {msg}")]
    InvalidArgument { field: String, msg: String },
    #[error("model: no model named {0:?} is loaded")]
    ModelNotFound(String),
    #[error("server overloaded: {0}")]
    Overloaded(String),
    /// The request is well formed but cannot be planned in the server's present state (a
    /// PlanStream session whose history does not yet cover the model's H frames).
    #[error("failed precondition: {0}")]
    FailedPrecondition(String),
    #[error("deadline exceeded {0}")]
    DeadlineExceeded(String),
    #[error("request cancelled")]
    Cancelled,
    #[error("unavailable: {0}")]
    Unavailable(String),
    #[error("internal error: {0}")]
    Internal(String),
}

impl PlanError {
    pub fn invalid(field: impl Into<String>, msg: impl Into<String>) -> Self {
        Self::InvalidArgument { field: field.into(), msg: msg.into() }
    }
}
