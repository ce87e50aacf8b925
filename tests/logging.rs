//! Structured logs of the real server: JSON by flag or by config, the level from RUST_LOG, and
//! the `plan` span with scene_id, request_id and batch_id on the events of a request.
mod common;

use std::io::{BufRead, BufReader};
use std::process::Stdio;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::*;
use dap::proto::planner_client::PlannerClient;
use serde_json::Value;

/// A server whose stderr is collected line by line (drained continuously, so it never blocks).
struct Logged {
    server: Option<Server>,
    lines: Arc<Mutex<Vec<String>>>,
    reader: Option<std::thread::JoinHandle<()>>,
}

impl Logged {
    async fn start(extra: &[&str], rust_log: &str) -> Self {
        let (mut cmd, pending) = server_command(&model_dir(), extra);
        let mut child = cmd
            .env("RUST_LOG", rust_log)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn dap-server");
        let stderr = child.stderr.take().expect("stderr");
        let lines = Arc::new(Mutex::new(Vec::new()));
        let sink = lines.clone();
        let reader = std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                sink.lock().unwrap().push(line);
            }
        });
        let server = pending.serving(child).await;
        Self { server: Some(server), lines, reader: Some(reader) }
    }

    fn server(&self) -> &Server {
        self.server.as_ref().expect("running")
    }

    /// Stops the server and returns everything it wrote to stderr.
    fn stop(mut self) -> Vec<String> {
        drop(self.server.take());
        if let Some(r) = self.reader.take() {
            let _ = r.join();
        }
        let lines = self.lines.lock().unwrap().clone();
        lines
    }
}

/// Waits until the collected log has a line satisfying `f` (events are written asynchronously).
fn wait_line(lines: &Arc<Mutex<Vec<String>>>, f: impl Fn(&str) -> bool) {
    let t0 = Instant::now();
    while !lines.lock().unwrap().iter().any(|l| f(l)) {
        assert!(t0.elapsed() < Duration::from_secs(10), "no such log line in {:?}", lines.lock().unwrap());
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn json_lines(lines: &[String]) -> Vec<Value> {
    lines
        .iter()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str::<Value>(l).unwrap_or_else(|e| panic!("not a JSON log line ({e}): {l}")))
        .collect()
}

fn message(v: &Value) -> &str {
    v["fields"]["message"].as_str().unwrap_or("")
}

#[tokio::test]
async fn json_logs_carry_the_request_span() {
    let logged = Logged::start(&["--log-format", "json"], "info,dap=debug,ort=warn").await;
    let mut c = PlannerClient::new(logged.server().channel().await);
    let fx = fixtures();
    let scene = scene_request(&fx.scenes[1]);
    let mut req = tonic::Request::new(scene.clone());
    req.metadata_mut().insert("x-request-id", "log-test-1".parse().unwrap());
    let resp = c.plan(req).await.expect("plan");
    assert_eq!(resp.metadata().get("x-request-id").and_then(|v| v.to_str().ok()), Some("log-test-1"));
    let batch_id = resp.into_inner().timing.expect("timing").batch_id;
    assert!(batch_id > 0);
    // An invalid request, without an id: the server makes one and returns it.
    let mut bad = scene.clone();
    bad.ego_history.clear();
    let st = c.plan(bad).await.expect_err("invalid");
    assert_eq!(st.code(), tonic::Code::InvalidArgument);
    let made =
        st.metadata().get("x-request-id").and_then(|v| v.to_str().ok()).expect("x-request-id on errors").to_string();
    wait_line(&logged.lines, |l| l.contains("plan refused"));
    let lines = logged.stop();

    let events = json_lines(&lines);
    for e in &events {
        for key in ["timestamp", "level", "target", "fields"] {
            assert!(e.get(key).is_some(), "{key} missing in {e}");
        }
    }
    assert!(events.iter().any(|e| message(e) == "model loaded" && e["level"] == "INFO"), "{lines:#?}");
    let done =
        events.iter().find(|e| message(e) == "plan done").unwrap_or_else(|| panic!("no plan done event: {lines:#?}"));
    assert_eq!(done["level"], "DEBUG");
    let span = &done["span"];
    assert_eq!(span["name"], "plan");
    assert_eq!(span["request_id"], "log-test-1");
    assert_eq!(span["scene_id"], scene.scene_id.as_str());
    assert_eq!(span["batch_id"].as_u64(), Some(batch_id), "batch id recorded in the span: {done}");
    assert!(done["fields"]["total_s"].as_f64().is_some_and(|t| t > 0.0), "{done}");
    let refused = events.iter().find(|e| message(e) == "plan refused").expect("plan refused event");
    assert_eq!(refused["span"]["request_id"], made.as_str());
    assert!(refused["span"].get("batch_id").is_none(), "never batched: {refused}");
    assert!(refused["fields"]["error"].as_str().is_some_and(|e| e.contains("ego_history")), "{refused}");
}

#[tokio::test]
async fn the_config_file_selects_json_and_rust_log_the_level() {
    let dir = TempDir::new("log-config");
    let cfg = dir.path().join("server.toml");
    std::fs::write(&cfg, "[log]\nformat = \"json\"\n").unwrap();
    let logged = Logged::start(&["--config", cfg.to_str().unwrap()], "info").await;
    let mut c = PlannerClient::new(logged.server().channel().await);
    c.plan(scene_request(&fixtures().scenes[0])).await.expect("plan");
    wait_line(&logged.lines, |l| l.contains("serving"));
    let lines = logged.stop();
    let events = json_lines(&lines);
    assert!(events.iter().any(|e| message(e) == "serving"), "{lines:#?}");
    // RUST_LOG=info: the per-request debug events are filtered out.
    assert!(events.iter().all(|e| e["level"] != "DEBUG" && message(e) != "plan done"), "{lines:#?}");
}

#[tokio::test]
async fn text_is_the_default_format() {
    let logged = Logged::start(&[], "info").await;
    wait_line(&logged.lines, |l| l.contains("serving"));
    let lines = logged.stop();
    let serving = lines.iter().find(|l| l.contains("serving")).expect("serving line");
    assert!(serde_json::from_str::<Value>(serving).is_err(), "text, not JSON: {serving}");
    assert!(serving.contains("INFO"), "{serving}");
}
