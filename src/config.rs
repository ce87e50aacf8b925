//! One configuration struct: defaults, then a TOML file, then the environment and flags
//! (applied by the binary). Every field is documented once, here.
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::engine::CandidateConfig;
use crate::post_tune::PostTuneConfig;

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// gRPC listen address (env DAP_ADDR, flag --addr).
    pub addr: String,
    /// Prometheus /metrics listen address, separate from the API (env DAP_METRICS_ADDR).
    pub metrics_addr: String,
    /// Model directory holding manifest.json and the graphs (env DAP_MODEL_DIR).
    pub model_dir: PathBuf,
    /// ONNX Runtime shared library; empty: ORT_DYLIB_PATH, beside the binary, the build's path.
    pub ort_dylib_path: String,
    pub scheduler: SchedulerConfig,
    pub limits: Limits,
    pub log: LogConfig,
    pub post_tune: PostTuneConfig,
    pub candidates: CandidateConfig,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SchedulerConfig {
    /// Most rows (scenes × samples) in one batch.
    pub max_batch_size: usize,
    /// Most rows decoding at once per lane, over all its cohorts (continuous mode).
    pub max_inflight_rows: usize,
    /// Most cohorts (batches admitted together) decoding at once per lane, continuous mode.
    pub max_cohorts: usize,
    /// "continuous": new requests join between the decode steps of running ones;
    /// "wave": a lane admits a new batch only when the previous one has finished.
    pub batching: BatchingMode,
    /// Milliseconds a batch waits for more requests, only while it is not full (Triton's meaning).
    pub max_queue_delay_ms: u64,
    /// Queued requests beyond which new ones get RESOURCE_EXHAUSTED at once.
    pub max_queue_size: usize,
    /// Concurrent executor lanes, each with its own ONNX Runtime sessions and thread.
    pub lanes: usize,
    /// ONNX Runtime intra-op threads per lane.
    pub intra_threads: usize,
    /// Let ONNX Runtime's threads spin while idle (faster hand-off, burns CPU).
    pub spinning: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BatchingMode {
    Continuous,
    Wave,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Limits {
    /// Largest SamplingOptions.num_samples accepted.
    pub max_num_samples: u32,
    /// Largest gRPC message accepted, in bytes.
    pub max_message_bytes: usize,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LogConfig {
    /// "text" or "json"; the level comes from RUST_LOG (default info).
    pub format: String,
}

/// The shipped default model: `models/dap-fixture` under the working directory, else under the
/// source tree the binary was built from.
pub fn default_model_dir() -> PathBuf {
    let rel = Path::new("models").join("dap-fixture");
    if rel.join("manifest.json").is_file() {
        return rel;
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).join(rel)
}

impl Default for Config {
    fn default() -> Self {
        Self {
            addr: "127.0.0.1:50051".into(),
            metrics_addr: "127.0.0.1:9090".into(),
            model_dir: default_model_dir(),
            ort_dylib_path: String::new(),
            scheduler: SchedulerConfig::default(),
            limits: Limits::default(),
            log: LogConfig::default(),
            post_tune: PostTuneConfig::default(),
            candidates: CandidateConfig::default(),
        }
    }
}

impl Default for SchedulerConfig {
    fn default() -> Self {
        Self {
            max_batch_size: 16,
            max_inflight_rows: 32,
            max_cohorts: 2,
            batching: BatchingMode::Continuous,
            max_queue_delay_ms: 2,
            max_queue_size: 256,
            lanes: 1,
            intra_threads: 2,
            spinning: false,
        }
    }
}

impl Default for Limits {
    fn default() -> Self {
        Self { max_num_samples: 16, max_message_bytes: 4 << 20 }
    }
}

impl Default for LogConfig {
    fn default() -> Self {
        Self { format: "text".into() }
    }
}

impl Config {
    /// Defaults, overridden by `file` when given; errors name the file and the key.
    pub fn load(file: Option<&Path>) -> Result<Self, String> {
        let cfg = match file {
            None => Self::default(),
            Some(p) => {
                let text = std::fs::read_to_string(p).map_err(|e| format!("{}: cannot read: {e}", p.display()))?;
                toml::from_str(&text).map_err(|e| format!("{}: {}", p.display(), e.to_string().trim()))?
            }
        };
        Ok(cfg)
    }

    /// Refuses invalid values, naming the key.
    pub fn validate(&self) -> Result<(), String> {
        let addr = |k: &str, v: &str| {
            v.parse::<std::net::SocketAddr>().map(|_| ()).map_err(|e| format!("{k}: expected host:port, got {v:?} ({e})"))
        };
        addr("addr", &self.addr)?;
        addr("metrics_addr", &self.metrics_addr)?;
        let s = &self.scheduler;
        let pos = |k: &str, v: usize| if v == 0 { Err(format!("{k}: must be at least 1")) } else { Ok(()) };
        pos("scheduler.max_batch_size", s.max_batch_size)?;
        pos("scheduler.max_queue_size", s.max_queue_size)?;
        pos("scheduler.max_cohorts", s.max_cohorts)?;
        if s.max_inflight_rows < s.max_batch_size {
            return Err(format!(
                "scheduler.max_inflight_rows: {} is below scheduler.max_batch_size {}",
                s.max_inflight_rows, s.max_batch_size
            ));
        }
        pos("scheduler.lanes", s.lanes)?;
        pos("scheduler.intra_threads", s.intra_threads)?;
        if self.limits.max_num_samples == 0 {
            return Err("limits.max_num_samples: must be at least 1".into());
        }
        if self.limits.max_num_samples as usize > s.max_batch_size {
            return Err(format!(
                "limits.max_num_samples: {} exceeds scheduler.max_batch_size {} (candidates of one request share a batch)",
                self.limits.max_num_samples, s.max_batch_size
            ));
        }
        if self.limits.max_message_bytes < 1024 {
            return Err("limits.max_message_bytes: must be at least 1024".into());
        }
        if self.log.format != "text" && self.log.format != "json" {
            return Err(format!("log.format: expected \"text\" or \"json\", got {:?}", self.log.format));
        }
        self.candidates.validate()?;
        self.post_tune.validate()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid() {
        assert!(Config::default().validate().is_ok());
    }

    #[test]
    fn bad_values_name_the_key() {
        let mut c = Config::default();
        c.scheduler.max_batch_size = 0;
        assert!(c.validate().unwrap_err().starts_with("scheduler.max_batch_size"));
        let mut c = Config::default();
        c.addr = "nowhere".into();
        assert!(c.validate().unwrap_err().starts_with("addr"));
    }

    #[test]
    fn unknown_keys_are_refused() {
        let dir = std::env::temp_dir().join(format!("dap-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("c.toml");
        std::fs::write(&p, "[scheduler]\nmax_batch = 3\n").unwrap();
        let e = Config::load(Some(&p)).unwrap_err();
        assert!(e.contains("c.toml") && e.contains("max_batch"), "{e}");
    }
}
