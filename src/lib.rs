//! DAP planner service: gRPC front end, scheduler, ONNX Runtime engine, κ–a tokens and the
//! Frenet post-tuner (paper §3.3).
//!
//! A request goes service → scheduler → engine (encode, decode, sample) → post_tune → reply.
//! Each module imports only modules below it (tests/layers.rs checks it), bottom first:
//! - `spec` (the manifest's raster and vocabulary spec), `error`, `memory`, `proto`;
//! - `tokens` (κ–a), `post_tune` (paper §3.3), `scene` (the scene file format), `raster`
//!   (structured observations drawn as the model's raster);
//! - `engine` (ONNX Runtime graphs, encode, decode, sample);
//! - `config`, `metrics`, `telemetry`;
//! - `scheduler` (queue, batches, executor lanes);
//! - `service` (gRPC handlers) and `client` (what dap-cli needs);
//! - `reload` (a service whose model can be swapped); the binaries above them all.
pub mod client;
pub mod config;
pub mod engine;
pub mod error;
pub mod memory;
pub mod metrics;
pub mod post_tune;
pub mod raster;
pub mod reload;
pub mod scene;
pub mod scheduler;
pub mod service;
pub mod spec;
pub mod telemetry;
pub mod tokens;

/// Generated from proto/dap/v1/planner.proto.
pub mod proto {
    tonic::include_proto!("dap.v1");
    /// Encoded descriptor set, served by reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/dap_descriptor.bin"));
}
