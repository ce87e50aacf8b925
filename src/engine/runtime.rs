//! The ONNX Runtime library and the process-wide environment (one per process, shared).
use std::path::PathBuf;
use std::sync::OnceLock;

use ort::environment::Environment;

use super::error::EngineError;

pub const ORT_VERSION: &str = env!("DAP_ORT_VERSION");
/// Where scripts/bootstrap.sh put the library on the machine that built this binary.
pub const BUILD_PATH: &str = env!("DAP_ORT_BUILD_PATH");

static ENV: OnceLock<Result<Environment, String>> = OnceLock::new();

/// Candidate library paths, in order: the explicit setting (config, flag or ORT_DYLIB_PATH),
/// beside the binary, the path recorded at build time.
pub fn candidates(explicit: Option<&str>) -> Vec<PathBuf> {
    let mut c = Vec::new();
    if let Some(p) = explicit.filter(|p| !p.is_empty()) {
        c.push(PathBuf::from(p));
    }
    if let Ok(p) = std::env::var("ORT_DYLIB_PATH") {
        if !p.is_empty() {
            c.push(PathBuf::from(p));
        }
    }
    if let Some(dir) = std::env::current_exe().ok().and_then(|e| e.parent().map(PathBuf::from)) {
        c.push(dir.join(format!("libonnxruntime.so.{ORT_VERSION}")));
        c.push(dir.join("libonnxruntime.so"));
    }
    c.push(PathBuf::from(BUILD_PATH));
    c
}

/// Finds the library, loads it once and builds the shared environment.
pub fn environment(explicit: Option<&str>) -> Result<&'static Environment, EngineError> {
    let r = ENV.get_or_init(|| {
        let path = candidates(explicit).into_iter().find(|p| p.is_file()).ok_or_else(|| {
            format!(
                "ONNX Runtime {ORT_VERSION} library not found: run `scripts/bootstrap.sh ort` and set \
                 ORT_DYLIB_PATH to the path it prints (or place libonnxruntime.so.{ORT_VERSION} beside the binary)"
            )
        })?;
        let builder =
            ort::init_from(&path).map_err(|e| format!("{}: cannot load ONNX Runtime: {e}", path.display()))?;
        builder
            .with_name("dap")
            .build()
            .map_err(|e| format!("{}: cannot create the ONNX Runtime environment: {e}", path.display()))
    });
    r.as_ref().map_err(|e| EngineError::Library(e.clone()))
}
