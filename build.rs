//! Compiles proto/dap/v1/planner.proto with the pure-Rust `protox` (no `protoc` needed), writes
//! the descriptor set that server reflection serves, and records where scripts/bootstrap.sh
//! installs the pinned ONNX Runtime library, so that the binary finds it by itself.
use prost::Message;
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "proto/dap/v1/planner.proto";
    println!("cargo:rerun-if-changed={proto}");
    println!("cargo:rerun-if-changed=scripts/ort.pin");
    println!("cargo:rerun-if-env-changed=DAP_CACHE");
    let fds = protox::compile([proto], ["proto"])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("dap_descriptor.bin"), fds.encode_to_vec())?;
    // A request that does not decode is INVALID_ARGUMENT, not tonic's INTERNAL (src/service/codec.rs).
    tonic_prost_build::configure()
        .build_server(true)
        .build_client(true)
        .codec_path("crate::service::codec::DapCodec")
        .compile_fds(fds)?;

    let pin = std::fs::read_to_string("scripts/ort.pin")?;
    let get = |k: &str| {
        pin.lines()
            .find_map(|l| l.strip_prefix(&format!("{k}=")))
            .map(str::trim)
            .map(String::from)
            .ok_or(format!("scripts/ort.pin: missing {k}"))
    };
    let (version, sha) = (get("ORT_VERSION")?, get("ORT_SHA256")?);
    let cache = std::env::var("DAP_CACHE")
        .ok()
        .or_else(|| std::env::var("HOME").ok().map(|h| format!("{h}/.cache/dap")))
        .unwrap_or_else(|| "/var/cache/dap".into());
    let short = sha.get(..8).unwrap_or(&sha);
    println!("cargo:rustc-env=DAP_ORT_VERSION={version}");
    println!("cargo:rustc-env=DAP_ORT_BUILD_PATH={cache}/ort-{version}-{short}/libonnxruntime.so.{version}");
    Ok(())
}
