//! The engine's one error type at its boundary. The scheduler turns it into the request's
//! `PlanError` in one place (`scheduler::engine_failure`); at start, the server reports it.
use super::graphs::Graph;

#[derive(Debug, Clone, thiserror::Error)]
pub enum EngineError {
    /// ONNX Runtime refused a call's inputs or failed while running it.
    #[error("{graph}: {msg}")]
    Runtime { graph: Graph, msg: String },
    /// A graph's output broke the contract: a missing output, the wrong size, NaN or Inf, a code
    /// or token outside its range.
    #[error("{graph}: {msg}")]
    Output { graph: Graph, msg: String },
    /// A decoded trajectory is not finite or has a negative speed (the last guard before the
    /// reply).
    #[error("{0}")]
    Trajectory(String),
    /// A batch's inputs disagree with the model or with each other.
    #[error("{0}")]
    Input(String),
    /// The ONNX Runtime library cannot be found or loaded (at start).
    #[error("{0}")]
    Library(String),
}

impl EngineError {
    pub fn runtime(graph: Graph, msg: impl Into<String>) -> Self {
        Self::Runtime { graph, msg: msg.into() }
    }

    pub fn output(graph: Graph, msg: impl Into<String>) -> Self {
        Self::Output { graph, msg: msg.into() }
    }
}
