//! A real Prometheus server (Debian's `prometheus` package) on a free loopback port, with its
//! own configuration and storage in a temporary directory, killed on drop; and `promtool`.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use super::{free_port, http, TempDir};

/// `name` on PATH; panics (the test fails, it is not skipped) when it is not installed.
pub fn tool(name: &str) -> PathBuf {
    let path = std::env::var_os("PATH").unwrap_or_default();
    std::env::split_paths(&path).map(|d| d.join(name)).find(|p| p.is_file()).unwrap_or_else(|| {
        panic!(
            "`{name}` is not installed (not on PATH). These tests need a real Prometheus: install Debian's \
             `prometheus` package (it brings `prometheus` and `promtool`) with scripts/install-prometheus.sh, \
             which scripts/test.sh runs"
        )
    })
}

/// Runs promtool with `args` in `dir`, feeding it `stdin`; panics with its output on failure.
pub fn promtool(dir: &Path, args: &[&str], stdin: Option<&str>) -> String {
    use std::io::Write;
    let mut child = Command::new(tool("promtool"))
        .args(args)
        .current_dir(dir)
        .stdin(if stdin.is_some() { Stdio::piped() } else { Stdio::null() })
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn promtool");
    if let (Some(text), Some(mut pipe)) = (stdin, child.stdin.take()) {
        pipe.write_all(text.as_bytes()).expect("promtool stdin");
    }
    let out = child.wait_with_output().expect("promtool");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "promtool {} failed ({}):\n{text}", args.join(" "), out.status);
    text
}

/// One sample of an instant query.
#[derive(Debug, Clone)]
pub struct Sample {
    pub labels: BTreeMap<String, String>,
    pub value: f64,
}

pub struct Prometheus {
    child: Child,
    pub addr: String,
    dir: TempDir,
}

impl Drop for Prometheus {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Prometheus {
    /// Writes `config` into a new directory and starts Prometheus on it; waits until ready.
    pub fn start(config: &str) -> Self {
        let dir = TempDir::new("prometheus");
        let cfg = dir.path().join("prometheus.yml");
        std::fs::write(&cfg, config).expect("write prometheus.yml");
        let log = std::fs::File::create(dir.path().join("prometheus.log")).expect("prometheus.log");
        let addr = format!("127.0.0.1:{}", free_port());
        let child = Command::new(tool("prometheus"))
            .arg(format!("--config.file={}", cfg.display()))
            .arg(format!("--storage.tsdb.path={}", dir.path().join("data").display()))
            .arg(format!("--web.listen-address={addr}"))
            .arg("--log.level=warn")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::from(log))
            .spawn()
            .expect("spawn prometheus");
        let mut p = Self { child, addr, dir };
        let t0 = Instant::now();
        loop {
            if let Ok(Some(status)) = p.child.try_wait() {
                panic!("prometheus exited early ({status}):\n{}", p.log());
            }
            if matches!(http::get(&p.addr, "/-/ready"), Ok((200, _))) {
                return p;
            }
            assert!(t0.elapsed() < Duration::from_secs(30), "prometheus not ready in 30 s:\n{}", p.log());
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// Prometheus's own log, for failure messages.
    pub fn log(&self) -> String {
        std::fs::read_to_string(self.dir.path().join("prometheus.log")).unwrap_or_default()
    }

    /// GET an API path; the `data` member of a successful reply.
    pub fn api(&self, path_and_query: &str) -> Result<serde_json::Value, String> {
        let (code, body) = http::get(&self.addr, path_and_query).map_err(|e| format!("GET {path_and_query}: {e}"))?;
        let v: serde_json::Value =
            serde_json::from_str(&body).map_err(|e| format!("GET {path_and_query}: {e}: {body:.300}"))?;
        if code != 200 || v["status"] != "success" {
            return Err(format!("GET {path_and_query}: HTTP {code}: {} {}", v["errorType"], v["error"]));
        }
        Ok(v["data"].clone())
    }

    /// An instant query (at `time`, Unix seconds, else now): its samples (a scalar is one
    /// sample without labels). Values such as "NaN" and "+Inf" parse as such.
    pub fn query(&self, expr: &str, time: Option<f64>) -> Result<Vec<Sample>, String> {
        let mut q = format!("/api/v1/query?query={}", http::encode(expr));
        if let Some(t) = time {
            q.push_str(&format!("&time={t:.3}"));
        }
        let data = self.api(&q).map_err(|e| format!("{expr}: {e}"))?;
        let value = |v: &serde_json::Value| v[1].as_str().and_then(|s| s.parse::<f64>().ok()).unwrap_or(f64::NAN);
        match data["resultType"].as_str() {
            Some("vector") => Ok(data["result"]
                .as_array()
                .into_iter()
                .flatten()
                .map(|r| Sample {
                    labels: serde_json::from_value(r["metric"].clone()).unwrap_or_default(),
                    value: value(&r["value"]),
                })
                .collect()),
            Some("scalar") => Ok(vec![Sample { labels: BTreeMap::new(), value: value(&data["result"]) }]),
            other => Err(format!("{expr}: unexpected result type {other:?}")),
        }
    }

    /// Polls `expr` until `ok` holds for its samples; panics after `timeout`.
    pub fn wait_for(&self, expr: &str, timeout: Duration, ok: impl Fn(&[Sample]) -> bool) -> Vec<Sample> {
        let t0 = Instant::now();
        loop {
            let r = self.query(expr, None);
            if let Ok(s) = &r {
                if ok(s) {
                    return s.clone();
                }
            }
            assert!(t0.elapsed() < timeout, "{expr}: not as expected after {timeout:?}: {r:?}\n{}", self.log());
            std::thread::sleep(Duration::from_millis(200));
        }
    }
}
