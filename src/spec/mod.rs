//! The model's data contract as its manifest states it (docs/ONNX_CONTRACT.md): the BEV raster
//! spec and the unified vocabulary with its κ–a bins. One definition, read by the engine, the
//! scene format, the post-tuner and the clients; it imports nothing of theirs.
mod raster;
mod vocab;

#[cfg(test)]
pub(crate) use raster::models_raster;
pub use raster::RasterSpec;
pub use vocab::{ActionSpec, Vocab, VocabSpec, TYPE_ACTION, TYPE_BEV, TYPE_COMMAND, TYPE_QUERY};
