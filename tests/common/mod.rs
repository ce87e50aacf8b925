//! Shared helpers of the integration tests: the real server binary on loopback, the fixtures.
#![allow(dead_code)]
pub mod http;
pub mod pki;
pub mod prometheus;
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use dap::scene::json::{SceneJson, SceneListJson};
use tonic::transport::Channel;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn model_dir() -> PathBuf {
    root().join("models/dap-fixture")
}

pub fn fixtures() -> SceneListJson {
    fixtures_in(&root().join("tests/fixtures"))
}

/// The parity scenes (`parity.json`) of a fixture folder.
pub fn fixtures_in(dir: &Path) -> SceneListJson {
    let p = dir.join("parity.json");
    let text = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// Every model whose parity with the PyTorch reference is checked, with its fixture folder:
/// the small fixture model, the shipped default model and dap-v2 (both trained on simulator scenes).
pub fn parity_sets() -> Vec<(PathBuf, PathBuf)> {
    vec![
        (model_dir(), root().join("tests/fixtures")),
        (root().join("models/dap-small"), root().join("tests/fixtures/dap-small")),
        (root().join("models/dap-v2"), root().join("tests/fixtures/dap-v2")),
    ]
}

/// A port that was free a moment ago, for a process that cannot report the port it bound
/// (Prometheus). Another process can take it before it is used: the server is given port 0 and
/// its ready file instead.
pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).map(|a| a.port()).expect("free port")
}

/// A server command not yet spawned: it binds port 0 for both listeners and writes the ports it
/// got to a ready file in a directory of its own, so that two servers never race for a port.
pub struct Pending {
    dir: TempDir,
}

impl Pending {
    pub fn new() -> Self {
        Self { dir: TempDir::new("ready") }
    }

    pub fn ready_file(&self) -> PathBuf {
        self.dir.path().join("ready.json")
    }

    /// Waits (60 s at most) for the ready file of `child` and returns its (addr, metrics_addr).
    pub async fn addresses(&self, child: &mut Child) -> (String, String) {
        let p = self.ready_file();
        let t0 = Instant::now();
        loop {
            if let Ok(Some(status)) = child.try_wait() {
                panic!("dap-server exited early: {status}");
            }
            if let Ok(text) = std::fs::read_to_string(&p) {
                let v: serde_json::Value =
                    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}: {text}", p.display()));
                let field =
                    |k: &str| v[k].as_str().unwrap_or_else(|| panic!("{}: no {k}: {text}", p.display())).to_string();
                return (field("addr"), field("metrics_addr"));
            }
            assert!(t0.elapsed() < Duration::from_secs(60), "dap-server wrote no {} in 60 s", p.display());
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// Waits for the ready file of `child`, then until its health says SERVING.
    pub async fn serving(self, mut child: Child) -> Server {
        let (addr, metrics_addr) = self.addresses(&mut child).await;
        wait_serving(Server { child, addr, metrics_addr }).await
    }
}

/// The dap-server binary, killed on drop.
pub struct Server {
    pub child: Child,
    pub addr: String,
    pub metrics_addr: String,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Server {
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    pub async fn channel(&self) -> Channel {
        Channel::from_shared(self.url()).expect("url").connect().await.expect("connect")
    }
}

/// Runs the server on `dir` until it exits (at most 60 s: a server still running then is a test
/// failure) and returns (exit success, stderr): for models and configs the server must refuse.
pub fn run_until_exit(dir: &Path) -> (bool, String) {
    let (mut cmd, _pending) = server_command(dir, &[]);
    let mut child = cmd.stdout(Stdio::null()).stderr(Stdio::piped()).spawn().expect("spawn");
    let t0 = Instant::now();
    loop {
        if let Some(status) = child.try_wait().expect("wait") {
            let out = child.wait_with_output().expect("output");
            return (status.success(), String::from_utf8_lossy(&out.stderr).into_owned());
        }
        if t0.elapsed() > Duration::from_secs(60) {
            let _ = child.kill();
            panic!("dap-server kept running on {}", dir.display());
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

pub fn server_command(model: &Path, extra: &[&str]) -> (Command, Pending) {
    server_command_with(Path::new(env!("CARGO_BIN_EXE_dap-server")), model, extra)
}

/// As `server_command`, for another build of the server binary.
pub fn server_command_with(bin: &Path, model: &Path, extra: &[&str]) -> (Command, Pending) {
    let pending = Pending::new();
    let mut cmd = Command::new(bin);
    cmd.args(["--addr", "127.0.0.1:0", "--metrics-addr", "127.0.0.1:0", "--ready-file"])
        .arg(pending.ready_file())
        .arg("--model-dir")
        .arg(model)
        .args(extra)
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null());
    (cmd, pending)
}

/// Starts the server and waits until health says SERVING.
pub async fn start(model: &Path, extra: &[&str]) -> Server {
    let (mut cmd, pending) = server_command(model, extra);
    let child = cmd.stdout(Stdio::null()).stderr(Stdio::inherit()).spawn().expect("spawn dap-server");
    pending.serving(child).await
}

/// Waits until a spawned server's health says SERVING.
pub async fn wait_serving(mut server: Server) -> Server {
    let t0 = Instant::now();
    loop {
        if let Ok(Some(status)) = server.child.try_wait() {
            panic!("dap-server exited early: {status}");
        }
        if let Ok(ch) = Channel::from_shared(server.url()).expect("url").connect().await {
            let mut h = HealthClient::new(ch);
            if let Ok(r) = h.check(HealthCheckRequest { service: "dap.v1.Planner".into() }).await {
                if r.into_inner().status == 1 {
                    return server;
                }
            }
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "dap-server did not become SERVING in 60 s");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

pub fn scene_request(s: &SceneJson) -> dap::proto::PlanRequest {
    s.to_request(None).expect("fixture scene")
}

/// A fresh directory under the system temp dir, removed on drop.
pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new(tag: &str) -> Self {
        static N: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let p = std::env::temp_dir().join(format!("dap-{tag}-{}-{n}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        Self(p)
    }

    pub fn path(&self) -> &Path {
        &self.0
    }
}

/// The real server on the fixture model, with the TOML configuration `body` written into `dir`.
pub async fn start_configured(dir: &TempDir, body: &str) -> Server {
    let p = dir.path().join("dap.toml");
    std::fs::write(&p, body).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    start(&model_dir(), &["--config", p.to_str().expect("utf-8")]).await
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// One row at a time: one lane, one row per batch (and one candidate per request), so that
/// concurrent requests queue.
pub fn one_row_per_batch(cmd: &mut Command) -> &mut Command {
    cmd.env("DAP_SCHEDULER__LANES", "1")
        .env("DAP_SCHEDULER__MAX_BATCH_SIZE", "1")
        .env("DAP_SCHEDULER__MAX_INFLIGHT_ROWS", "1")
        .env("DAP_LIMITS__MAX_NUM_SAMPLES", "1")
}

pub type PlanTask = tokio::task::JoinHandle<Result<tonic::Response<dap::proto::PlanResponse>, tonic::Status>>;

/// Sends `n` Plan requests at once over `ch`, the fixture scenes in turn; the counter counts
/// the replies as they come.
pub fn spawn_plans(ch: &Channel, n: usize) -> (std::sync::Arc<std::sync::atomic::AtomicUsize>, Vec<PlanTask>) {
    use std::sync::atomic::{AtomicUsize, Ordering};
    let scenes = fixtures().scenes;
    let done = std::sync::Arc::new(AtomicUsize::new(0));
    let tasks = (0..n)
        .map(|i| {
            let req = scene_request(&scenes[i % scenes.len()]);
            let (mut client, done) = (dap::proto::planner_client::PlannerClient::new(ch.clone()), done.clone());
            tokio::spawn(async move {
                let r = client.plan(req).await;
                done.fetch_add(1, Ordering::SeqCst);
                r
            })
        })
        .collect();
    (done, tasks)
}

/// Waits until `count` reaches `at_least` (60 s at most).
pub async fn wait_count(count: &std::sync::atomic::AtomicUsize, at_least: usize) {
    let t0 = Instant::now();
    while count.load(std::sync::atomic::Ordering::SeqCst) < at_least {
        assert!(t0.elapsed() < Duration::from_secs(60), "fewer than {at_least} replies in 60 s");
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
}

/// A memory figure of `/proc/PID/status` (e.g. "VmRSS", "VmHWM"), in MiB.
pub fn proc_mib(pid: u32, key: &str) -> f64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).expect("/proc status");
    status
        .lines()
        .find_map(|l| l.strip_prefix(key).and_then(|v| v.strip_prefix(':')))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map(|kb| kb / 1024.0)
        .unwrap_or_else(|| panic!("{key}: not in /proc/{pid}/status"))
}

/// The pose at time `t` (s) of a drive along an arc (radius 120 m at 12 m/s), in an odometry
/// frame that is not the ego frame: what a simulator's PlanStream session sends.
pub fn odom_pose_at(t: f64) -> dap::proto::Pose2D {
    let (r, v) = (120.0, 12.0);
    let th = v * t / r;
    let (x, y) = (r * th.sin(), r * (1.0 - th.cos()));
    let (c, s) = (0.7f64.cos(), 0.7f64.sin());
    dap::proto::Pose2D { x: 100.0 + c * x - s * y, y: -50.0 + s * x + c * y, yaw: 0.7 + th }
}

/// An ego state of that drive: `pose` at time `t`, at its 12 m/s.
pub fn drive_state(t: f64, pose: dap::proto::Pose2D) -> dap::proto::EgoState {
    dap::proto::EgoState { pose: Some(pose), t, speed: 12.0, acceleration: 0.0 }
}
