//! κ–a action tokens (paper Eq. 2–4): the tokenizer of the ego's motion and its detokenizer.
//! The vocabulary they live in is `crate::spec::Vocab`.
pub mod action;

pub use action::{ActionTokenizer, KinematicPoint};
