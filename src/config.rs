//! One configuration struct, in layers: defaults, then a TOML file, then the environment
//! (`DAP_<KEY>`, see [`env_name`]), then flags (applied by the binary). Every field is documented
//! once, here; docs/DEPLOYMENT.md lists every key with its variable (a test keeps it complete).
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::engine::graphs::SessionOptions;
use crate::engine::{CandidateConfig, Precision};
use crate::post_tune::PostTuneConfig;

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// gRPC listen address (flag --addr).
    pub addr: String,
    /// Prometheus /metrics listen address, separate from the API (flag --metrics-addr).
    pub metrics_addr: String,
    /// Model directory holding manifest.json and the graphs (flag --model-dir).
    pub model_dir: PathBuf,
    /// ONNX Runtime shared library; empty: ORT_DYLIB_PATH, beside the binary, the build's path.
    pub ort_dylib_path: String,
    /// The planner graph the lanes run: "fp32" (`graphs.planner`) or "int8"
    /// (`graphs.planner_int8`); a precision the model's manifest lacks is refused at start.
    pub precision: Precision,
    pub scheduler: SchedulerConfig,
    pub limits: Limits,
    pub log: LogConfig,
    pub post_tune: PostTuneConfig,
    pub candidates: CandidateConfig,
    pub tls: TlsConfig,
    pub auth: AuthConfig,
    pub drain: DrainConfig,
    pub transport: TransportConfig,
}

/// HTTP/2 and TCP settings of the gRPC port.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TransportConfig {
    /// Concurrent HTTP/2 streams (calls) one connection may open; a client waits for a free one.
    pub max_concurrent_streams: u32,
    /// Seconds between HTTP/2 pings on an idle connection.
    pub http2_keepalive_interval_s: f64,
    /// Seconds a ping may go unanswered before the connection is closed.
    pub http2_keepalive_timeout_s: f64,
    /// TCP keepalive idle time in seconds.
    pub tcp_keepalive_s: f64,
    /// Open connections on the gRPC port; one more is closed at once.
    pub max_connections: usize,
    /// Seconds from the TCP accept within which a connection must finish its TLS handshake
    /// (when TLS is on) and send the HTTP/2 connection preface; else it is closed.
    pub handshake_timeout_s: f64,
    /// Seconds a unary call may take from its arrival to its reply (the client's own gRPC
    /// deadline applies when it is shorter); then it is answered DEADLINE_EXCEEDED.
    pub request_timeout_s: f64,
}

impl Default for TransportConfig {
    fn default() -> Self {
        Self {
            max_concurrent_streams: 128,
            http2_keepalive_interval_s: 30.0,
            http2_keepalive_timeout_s: 10.0,
            tcp_keepalive_s: 60.0,
            max_connections: 1024,
            handshake_timeout_s: 10.0,
            request_timeout_s: 60.0,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SchedulerConfig {
    /// Most rows (scenes × samples) in one batch.
    pub max_batch_size: usize,
    /// Most rows decoding at once per lane: its pool, all in one planner call per step.
    pub max_inflight_rows: usize,
    /// "continuous": new requests join between the decode steps of running ones;
    /// "wave": a lane admits a new batch only when the previous one has finished.
    pub batching: BatchingMode,
    /// Milliseconds a batch waits for more requests, only while it is not full (Triton's meaning).
    /// 0 by default: in continuous mode later requests join the pool between calls anyway, so
    /// waiting costs an idle lane's first request this long and buys nothing but a shared
    /// encoder call. Wave mode may want a few milliseconds.
    pub max_queue_delay_ms: u64,
    /// Queued requests beyond which new ones get RESOURCE_EXHAUSTED at once.
    pub max_queue_size: usize,
    /// Queued rows (scenes × samples) beyond which new requests get RESOURCE_EXHAUSTED at once:
    /// a request of 16 samples weighs 16. At least `limits.max_num_samples`.
    pub max_queue_rows: usize,
    /// Concurrent executor lanes, each with its own ONNX Runtime sessions and thread. 2 by
    /// default, of 1 intra-op thread each: on 2 cores, two lanes that each keep a core busy
    /// serve more than one lane whose operators are split over both (the planner's operators
    /// are small, and every split costs a hand-off; `docs/PERFORMANCE.md`).
    pub lanes: usize,
    /// ONNX Runtime intra-op threads per lane.
    pub intra_threads: usize,
    /// Let ONNX Runtime's threads spin while idle (faster hand-off, burns CPU).
    pub spinning: bool,
    /// ONNX Runtime's CPU memory arena. Off by default: the arena keeps what the largest
    /// batches needed and never gives it back (about 96 MiB more at idle, and the RSS stays
    /// high after a burst); the system allocator costs no measurable throughput here.
    pub cpu_mem_arena: bool,
    /// Pass a windowed planner graph (its `attention_mask` width dynamic) only the cache columns
    /// up to the call's last new position, so early calls do not attend over the unwritten rest
    /// of the cache. The tokens are the same either way; off passes the whole capacity, as for
    /// a graph without the window (`docs/DECODING.md`, "The attention window").
    pub attention_window: bool,
    /// Seconds one engine call (encode, a decode step, finish) may run before the lane watchdog
    /// declares its lane hung, answers its requests UNAVAILABLE and replaces it.
    pub call_timeout_s: f64,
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
    /// PlanStream sessions open at once, over every connection; one more is refused with
    /// RESOURCE_EXHAUSTED.
    pub max_stream_sessions: usize,
    /// PlanStream sessions one connection (the peer's ip:port) may hold open at once; one more
    /// is refused with RESOURCE_EXHAUSTED.
    pub max_stream_sessions_per_connection: usize,
    /// Seconds a PlanStream session may wait for its next tick; then it is closed with
    /// DEADLINE_EXCEEDED and its history freed.
    pub stream_idle_timeout_s: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LogConfig {
    /// "text" or "json" (flag --log-format); the level comes from RUST_LOG (default info).
    pub format: String,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TlsConfig {
    /// PEM certificate chain of the gRPC port; with `key`, the API serves TLS only (empty: plaintext).
    pub cert: PathBuf,
    /// PEM private key of `cert`.
    pub key: PathBuf,
    /// PEM CA bundle; when set, clients must present a certificate it signed (mutual TLS).
    pub client_ca: PathBuf,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AuthConfig {
    /// File holding the bearer token (surrounding whitespace ignored); when set, every RPC except
    /// grpc.health.v1 needs `authorization: Bearer <token>` (empty: no authentication).
    pub token_file: PathBuf,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DrainConfig {
    /// Seconds that SIGTERM waits for accepted requests to finish before exiting anyway.
    pub timeout_s: u64,
}

impl Default for DrainConfig {
    fn default() -> Self {
        Self { timeout_s: 30 }
    }
}

/// The shipped default model: `models/dap-small` under the working directory, else under the
/// source tree the binary was built from.
pub fn default_model_dir() -> PathBuf {
    let rel = Path::new("models").join("dap-small");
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
            precision: Precision::Fp32,
            scheduler: SchedulerConfig::default(),
            limits: Limits::default(),
            log: LogConfig::default(),
            post_tune: PostTuneConfig::default(),
            candidates: CandidateConfig::default(),
            tls: TlsConfig::default(),
            auth: AuthConfig::default(),
            drain: DrainConfig::default(),
            transport: TransportConfig::default(),
        }
    }
}

/// The ONNX Runtime settings of each lane's sessions.
impl From<&SchedulerConfig> for SessionOptions {
    fn from(c: &SchedulerConfig) -> Self {
        Self {
            intra_threads: c.intra_threads,
            spinning: c.spinning,
            cpu_mem_arena: c.cpu_mem_arena,
            attention_window: c.attention_window,
        }
    }
}

impl Default for SchedulerConfig {
    fn default() -> Self {
        Self {
            max_batch_size: 16,
            max_inflight_rows: 32,
            batching: BatchingMode::Continuous,
            max_queue_delay_ms: 0,
            max_queue_size: 256,
            max_queue_rows: 1024,
            lanes: 2,
            intra_threads: 1,
            spinning: false,
            cpu_mem_arena: false,
            attention_window: true,
            call_timeout_s: 30.0,
        }
    }
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_num_samples: 16,
            max_message_bytes: 4 << 20,
            max_stream_sessions: 1024,
            max_stream_sessions_per_connection: 64,
            stream_idle_timeout_s: 60.0,
        }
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
        let Some(p) = file else { return Ok(Self::default()) };
        let text = std::fs::read_to_string(p).map_err(|e| format!("{}: cannot read: {e}", p.display()))?;
        let table: toml::Table =
            toml::from_str(&text).map_err(|e| format!("{}: {}", p.display(), e.to_string().trim()))?;
        let mut layer = Layer::new(&Self::default())?;
        let mut leaves = Vec::new();
        flatten("", &toml::Value::Table(table), &mut leaves);
        for (key, value) in leaves {
            layer.set(&key, value).map_err(|e| format!("{}: {e}", p.display()))?;
        }
        layer.finish().map_err(|e| format!("{}: {e}", p.display()))
    }

    /// `self` overridden by the process environment (see [`Config::apply_env_vars`]).
    pub fn apply_env(self) -> Result<Self, String> {
        self.apply_env_vars(std::env::vars())
    }

    /// `self` overridden by the variables named [`env_name`] of a key. Values are read as the
    /// key's type (strings verbatim). A `DAP_` variable with `__` that names no key is refused;
    /// other `DAP_` variables (DAP_CONFIG, DAP_CACHE, ...) are not configuration keys.
    pub fn apply_env_vars(self, vars: impl IntoIterator<Item = (String, String)>) -> Result<Self, String> {
        let mut layer = Layer::new(&self)?;
        let by_env: std::collections::BTreeMap<String, String> =
            keys().into_iter().map(|(k, _)| (env_name(&k), k)).collect();
        let mut vars: Vec<_> = vars.into_iter().filter(|(n, _)| n.starts_with(ENV_PREFIX)).collect();
        vars.sort();
        for (name, raw) in vars {
            let Some(key) = by_env.get(&name) else {
                if name.contains("__") {
                    let key = name[ENV_PREFIX.len()..].to_lowercase().replace("__", ".");
                    return Err(format!("{name}: unknown configuration key {key:?}"));
                }
                continue;
            };
            let old = layer.get(key).cloned().ok_or_else(|| format!("{key}: no such key"))?;
            let value = parse_as(&old, &raw).map_err(|e| format!("{key} (from {name}): {e}"))?;
            layer.set(key, value).map_err(|e| format!("{e} (from {name})"))?;
        }
        layer.finish()
    }

    /// Refuses invalid values, naming the key.
    pub fn validate(&self) -> Result<(), String> {
        let addr = |k: &str, v: &str| {
            v.parse::<std::net::SocketAddr>()
                .map(|_| ())
                .map_err(|e| format!("{k}: expected host:port, got {v:?} ({e})"))
        };
        addr("addr", &self.addr)?;
        addr("metrics_addr", &self.metrics_addr)?;
        let s = &self.scheduler;
        let pos = |k: &str, v: usize| if v == 0 { Err(format!("{k}: must be at least 1")) } else { Ok(()) };
        pos("scheduler.max_batch_size", s.max_batch_size)?;
        pos("scheduler.max_queue_size", s.max_queue_size)?;
        if s.max_queue_rows < self.limits.max_num_samples as usize {
            return Err(format!(
                "scheduler.max_queue_rows: {} is below limits.max_num_samples {} (a request of that many samples could never be queued)",
                s.max_queue_rows, self.limits.max_num_samples
            ));
        }
        if s.max_inflight_rows < s.max_batch_size {
            return Err(format!(
                "scheduler.max_inflight_rows: {} is below scheduler.max_batch_size {}",
                s.max_inflight_rows, s.max_batch_size
            ));
        }
        pos("scheduler.lanes", s.lanes)?;
        pos("scheduler.intra_threads", s.intra_threads)?;
        let ct = s.call_timeout_s;
        if !(ct.is_finite() && (0.1..=3600.0).contains(&ct)) {
            return Err(format!("scheduler.call_timeout_s: expected seconds in [0.1, 3600], got {ct}"));
        }
        if self.limits.max_num_samples == 0 {
            return Err("limits.max_num_samples: must be at least 1".into());
        }
        if self.limits.max_num_samples as usize > s.max_batch_size {
            return Err(format!(
                "limits.max_num_samples: {} exceeds scheduler.max_batch_size {} (candidates of one request share a batch)",
                self.limits.max_num_samples, s.max_batch_size
            ));
        }
        let t = &self.transport;
        if t.max_concurrent_streams == 0 {
            return Err("transport.max_concurrent_streams: must be at least 1".into());
        }
        if !(1..=1_000_000).contains(&t.max_connections) {
            return Err(format!("transport.max_connections: expected 1..=1000000, got {}", t.max_connections));
        }
        for (k, v) in [
            ("transport.http2_keepalive_interval_s", t.http2_keepalive_interval_s),
            ("transport.http2_keepalive_timeout_s", t.http2_keepalive_timeout_s),
            ("transport.tcp_keepalive_s", t.tcp_keepalive_s),
            ("transport.handshake_timeout_s", t.handshake_timeout_s),
            ("transport.request_timeout_s", t.request_timeout_s),
        ] {
            if !(v.is_finite() && v > 0.0 && v <= 86_400.0) {
                return Err(format!("{k}: expected seconds in (0, 86400], got {v}"));
            }
        }
        let l = &self.limits;
        if !(1..=1_000_000).contains(&l.max_stream_sessions) {
            return Err(format!("limits.max_stream_sessions: expected 1..=1000000, got {}", l.max_stream_sessions));
        }
        let per = l.max_stream_sessions_per_connection;
        if !(1..=1_000_000).contains(&per) {
            return Err(format!("limits.max_stream_sessions_per_connection: expected 1..=1000000, got {per}"));
        }
        // Bounded above too: Duration::from_secs_f64 panics on a value that overflows it.
        let idle = l.stream_idle_timeout_s;
        if !(idle.is_finite() && idle > 0.0 && idle <= 86_400.0) {
            return Err(format!("limits.stream_idle_timeout_s: expected seconds in (0, 86400], got {idle}"));
        }
        if self.limits.max_message_bytes < 1024 {
            return Err("limits.max_message_bytes: must be at least 1024".into());
        }
        if self.log.format != "text" && self.log.format != "json" {
            return Err(format!("log.format: expected \"text\" or \"json\", got {:?}", self.log.format));
        }
        let set = |p: &Path| !p.as_os_str().is_empty();
        let t = &self.tls;
        if set(&t.cert) != set(&t.key) {
            return Err("tls.cert, tls.key: set both (TLS) or neither (plaintext)".into());
        }
        if set(&t.client_ca) && !set(&t.cert) {
            return Err("tls.client_ca: mutual TLS needs tls.cert and tls.key".into());
        }
        for (k, p) in [
            ("tls.cert", &t.cert),
            ("tls.key", &t.key),
            ("tls.client_ca", &t.client_ca),
            ("auth.token_file", &self.auth.token_file),
        ] {
            if set(p) && !p.is_file() {
                return Err(format!("{k}: {} is not a readable file", p.display()));
            }
        }
        if self.drain.timeout_s == 0 {
            return Err("drain.timeout_s: must be at least 1".into());
        }
        self.candidates.validate()?;
        self.post_tune.validate()
    }
}

/// Prefix of the configuration's environment variables.
pub const ENV_PREFIX: &str = "DAP_";

/// The environment variable of a dotted key: `scheduler.max_batch_size` is
/// `DAP_SCHEDULER__MAX_BATCH_SIZE`, `addr` is `DAP_ADDR`.
pub fn env_name(key: &str) -> String {
    format!("{ENV_PREFIX}{}", key.replace('.', "__").to_uppercase())
}

/// Every key (dotted) with its default value, in declaration order.
pub fn keys() -> Vec<(String, toml::Value)> {
    let mut out = Vec::new();
    if let Ok(v) = toml::Value::try_from(Config::default()) {
        flatten("", &v, &mut out);
    }
    out
}

fn flatten(prefix: &str, v: &toml::Value, out: &mut Vec<(String, toml::Value)>) {
    match v {
        toml::Value::Table(t) => {
            for (k, v) in t {
                let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                flatten(&key, v, out);
            }
        }
        leaf => out.push((prefix.to_string(), leaf.clone())),
    }
}

/// A configuration as a TOML tree, overridden key by key with type checks, so that every error
/// names its key.
struct Layer {
    root: toml::Value,
    set: Vec<(String, toml::Value)>,
}

impl Layer {
    fn new(c: &Config) -> Result<Self, String> {
        let root = toml::Value::try_from(c).map_err(|e| format!("configuration: {e}"))?;
        Ok(Self { root, set: Vec::new() })
    }

    fn get(&self, key: &str) -> Option<&toml::Value> {
        key.split('.').try_fold(&self.root, |v, k| v.as_table()?.get(k))
    }

    fn set(&mut self, key: &str, value: toml::Value) -> Result<(), String> {
        let slot = key
            .split('.')
            .try_fold(&mut self.root, |v, k| v.as_table_mut()?.get_mut(k))
            .filter(|v| !v.is_table())
            .ok_or_else(|| format!("{key}: unknown configuration key"))?;
        let value = match (&*slot, value) {
            // `max_lat_accel_mps2 = 2` means 2.0.
            (toml::Value::Float(_), toml::Value::Integer(i)) => toml::Value::Float(i as f64),
            (old, new) if old.same_type(&new) => new,
            (old, new) => return Err(format!("{key}: expected {}, got {} {new}", old.type_str(), new.type_str())),
        };
        *slot = value.clone();
        self.set.push((key.to_string(), value));
        Ok(())
    }

    /// The typed configuration; a value its field refuses (a negative count, an unknown mode)
    /// is reported with its key.
    fn finish(self) -> Result<Config, String> {
        self.root.clone().try_into::<Config>().map_err(|e| {
            // Which key the refusal comes from: each set value alone on the defaults.
            for (key, value) in &self.set {
                let Ok(mut alone) = Layer::new(&Config::default()) else { break };
                let _ = alone.set(key, value.clone());
                if let Err(e) = alone.root.try_into::<Config>() {
                    return format!("{key}: {}", e.to_string().trim());
                }
            }
            e.to_string().trim().to_string()
        })
    }
}

/// Reads an environment value as the type of the key's current value.
fn parse_as(old: &toml::Value, raw: &str) -> Result<toml::Value, String> {
    use toml::Value as V;
    let t = raw.trim();
    Ok(match old {
        V::String(_) => V::String(raw.to_string()),
        V::Integer(_) => V::Integer(t.parse().map_err(|_| format!("expected an integer, got {raw:?}"))?),
        V::Float(_) => V::Float(t.parse().map_err(|_| format!("expected a number, got {raw:?}"))?),
        V::Boolean(_) => match t {
            "true" | "1" => V::Boolean(true),
            "false" | "0" => V::Boolean(false),
            _ => return Err(format!("expected true or false, got {raw:?}")),
        },
        _ => toml::from_str::<toml::Table>(&format!("v = {t}"))
            .ok()
            .and_then(|mut tb| tb.remove("v"))
            .ok_or_else(|| format!("expected a TOML {}, got {raw:?}", old.type_str()))?,
    })
}

#[cfg(test)]
mod tests;
