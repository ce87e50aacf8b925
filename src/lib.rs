//! DAP planner service: gRPC front end, scheduler, ONNX Runtime engine, κ–a tokens and the
//! Frenet post-tuner (paper §3.3).
pub mod client;
pub mod config;
pub mod engine;
pub mod error;
#[cfg(feature = "fault-injection")]
pub mod fault;
pub mod fuzzing;
pub mod memory;
pub mod metrics;
pub mod post_tune;
pub mod reload;
pub mod scene;
pub mod scheduler;
pub mod service;
pub mod telemetry;
pub mod tokens;

/// Generated from proto/dap/v1/planner.proto.
pub mod proto {
    tonic::include_proto!("dap.v1");
    /// Encoded descriptor set, served by reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/dap_descriptor.bin"));
}
