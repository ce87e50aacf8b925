//! Token spaces of the model: κ–a action tokens (paper Eq. 2–4) and the unified vocabulary.
pub mod action;
pub mod vocab;

pub use action::{ActionTokenizer, KinematicPoint};
pub use vocab::Vocab;
