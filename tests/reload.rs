//! Hot model reload on SIGHUP: new requests go to the reloaded model, requests already accepted
//! finish on the old one, none is lost; open PlanStream sessions move to the new model at their
//! next tick, their history kept and their frames encoded again, and plan as a fresh session on
//! the new model does; a model that fails to load, or that breaks the serving contract, leaves
//! the current one serving.
mod common;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use common::{fixtures, one_row_per_batch, scene_request, spawn_plans, wait_count, TempDir};
use dap::proto::{
    planner_client::PlannerClient, BevRaster, EgoState, GetModelInfoRequest, PlanRequest, PlanResponse, Pose2D,
};
use tokio::sync::mpsc;

fn set_version(dir: &std::path::Path, version: &str) {
    let p = dir.join("manifest.json");
    let mut m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    m["version"] = serde_json::Value::String(version.into());
    std::fs::write(&p, serde_json::to_string_pretty(&m).unwrap()).unwrap();
}

/// The `version` of the manifest in `dir`.
fn manifest_version(dir: &std::path::Path) -> String {
    let p = dir.join("manifest.json");
    let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    m["version"].as_str().unwrap_or_default().to_string()
}

async fn version(client: &mut PlannerClient<tonic::transport::Channel>) -> String {
    client.get_model_info(GetModelInfoRequest::default()).await.unwrap().into_inner().version
}

/// A copy of the fixture model in `dir`, to be changed under the running server.
fn model_copy(dir: &TempDir) -> std::path::PathBuf {
    let model = dir.path().join("model");
    std::fs::create_dir_all(&model).unwrap();
    for e in std::fs::read_dir(common::model_dir()).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), model.join(e.file_name())).unwrap();
    }
    model
}

/// The server on `model`, one row per batch (so that concurrent requests queue).
async fn start_one_row(model: &std::path::Path) -> common::Server {
    let (mut cmd, pending) = common::server_command(model, &[]);
    one_row_per_batch(&mut cmd);
    let child = cmd.stdout(std::process::Stdio::null()).spawn().expect("spawn dap-server");
    pending.serving(child).await
}

#[tokio::test]
async fn sighup_switches_models_without_losing_requests() {
    let dir = TempDir::new("reload");
    let model = model_copy(&dir);
    let server = start_one_row(&model).await;
    let ch = server.channel().await;
    let mut info = PlannerClient::new(ch.clone());
    let before = version(&mut info).await;
    let scenes = fixtures().scenes;

    const N: usize = 16;
    let (done, tasks) = spawn_plans(&ch, N);
    wait_count(&done, 2).await;
    set_version(&model, "reloaded");
    let pid = server.child.id() as libc::pid_t;
    assert_eq!(unsafe { libc::kill(pid, libc::SIGHUP) }, 0);
    let t0 = Instant::now();
    while version(&mut info).await != "reloaded" {
        assert!(t0.elapsed() < Duration::from_secs(30), "the reloaded model never answered");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let pending_at_switch = N - done.load(Ordering::SeqCst);
    for (i, t) in tasks.into_iter().enumerate() {
        let r = t.await.unwrap().unwrap_or_else(|e| panic!("request {i} lost across the reload: {e:?}"));
        assert!(r.into_inner().trajectory.is_some());
    }
    // New requests are served by the new generation.
    let r = PlannerClient::new(ch.clone()).plan(scene_request(&scenes[0])).await.unwrap().into_inner();
    assert!(r.trajectory.is_some());

    assert!(
        pending_at_switch > 0,
        "no request was still in flight when the new model answered, so the test proved nothing about the switch"
    );
    assert_eq!(reloads(&server.metrics_addr, "ok"), 1.0);

    // A broken model directory: the reload fails, the current model keeps serving.
    std::fs::write(model.join("manifest.json"), "{ not json").unwrap();
    assert_eq!(unsafe { libc::kill(pid, libc::SIGHUP) }, 0);
    wait_reloads(&server.metrics_addr, "load_failed", 1.0).await;
    assert_eq!(version(&mut info).await, "reloaded");
    assert!(PlannerClient::new(ch.clone()).plan(scene_request(&scenes[1])).await.is_ok());

    // A model that loads but breaks the serving contract (dap-small's action bins differ from the
    // fixture model's): refused, naming the difference, and the current model keeps serving.
    for e in std::fs::read_dir(common::root().join("models/dap-small")).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_file() {
            std::fs::copy(e.path(), model.join(e.file_name())).unwrap();
        }
    }
    assert_eq!(unsafe { libc::kill(pid, libc::SIGHUP) }, 0);
    wait_reloads(&server.metrics_addr, "incompatible", 1.0).await;
    assert_eq!(version(&mut info).await, "reloaded");
    let info_now = info.get_model_info(GetModelInfoRequest::default()).await.unwrap().into_inner();
    assert_eq!(info_now.name, "dap-fixture", "the fixture model still serves");
    assert!(PlannerClient::new(ch).plan(scene_request(&scenes[1])).await.is_ok());
    assert_eq!(reloads(&server.metrics_addr, "ok"), 1.0);
    eprintln!(
        "reload: {before} -> reloaded with {pending_at_switch} of {N} requests still pending at the switch; none lost"
    );
}

/// `dap_model_reloads_total{outcome}` on the server's /metrics.
fn reloads(metrics_addr: &str, outcome: &str) -> f64 {
    let (_, body) = common::http::get(metrics_addr, "/metrics").expect("scrape /metrics");
    let key = format!("dap_model_reloads_total{{outcome=\"{outcome}\"}} ");
    body.lines().find_map(|l| l.strip_prefix(&key)).and_then(|v| v.trim().parse().ok()).expect("reload counter")
}

async fn wait_reloads(metrics_addr: &str, outcome: &str, want: f64) {
    let t0 = Instant::now();
    while reloads(metrics_addr, outcome) < want {
        assert!(t0.elapsed() < Duration::from_secs(60), "no reload counted as {outcome}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

const H: usize = 4;
const DT: f64 = 0.5;

/// Tick k of a straight 10 m/s drive, one frame per model step (`first`: the full history of
/// frames 0..H instead), over the fixture scenes' rasters in turn.
fn drive_tick(k: usize, rs: &[BevRaster]) -> PlanRequest {
    let frame = |j: usize| {
        let t = j as f64 * DT;
        (
            EgoState { t, pose: Some(Pose2D { x: 10.0 * t, y: 0.0, yaw: 0.0 }), speed: 10.0, acceleration: 0.0 },
            rs[j].clone(),
        )
    };
    let js: Vec<usize> = if k == 0 { (0..H).collect() } else { vec![k + H - 1] };
    let (ego_history, bev_history) = js.into_iter().map(frame).unzip();
    PlanRequest { scene_id: "moved".into(), command: 2, ego_history, bev_history, ..Default::default() }
}

/// A session: ticks in through `tx`, replies out of `rx`.
struct Session {
    tx: mpsc::Sender<PlanRequest>,
    rx: tonic::Streaming<PlanResponse>,
}

impl Session {
    async fn open(ch: &tonic::transport::Channel) -> Self {
        let (tx, rx) = mpsc::channel::<PlanRequest>(4);
        let r = PlannerClient::new(ch.clone()).plan_stream(tokio_stream::wrappers::ReceiverStream::new(rx)).await;
        Self { tx, rx: r.expect("open a session").into_inner() }
    }

    /// Tick k's planned reply.
    async fn tick(&mut self, k: usize, rs: &[BevRaster]) -> PlanResponse {
        self.tx.send(drive_tick(k, rs)).await.expect("send tick");
        let r = self.rx.message().await.unwrap_or_else(|e| panic!("tick {k}: {e:?}")).expect("stream open");
        assert!(r.error.is_none() && r.trajectory.is_some(), "tick {k}: {r:?}");
        r
    }
}

fn plan_of(r: &PlanResponse) -> (Vec<u32>, Vec<(f64, f64, f64)>) {
    let t = r.trajectory.clone().unwrap_or_default();
    (t.action_tokens, t.points.iter().filter_map(|p| p.pose.as_ref()).map(|q| (q.x, q.y, q.yaw)).collect())
}

/// The threads of process `pid` (Linux).
fn threads(pid: u32) -> usize {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).expect("/proc/<pid>/status");
    s.lines().find_map(|l| l.strip_prefix("Threads:")).and_then(|v| v.trim().parse().ok()).expect("Threads:")
}

fn encoded(r: &PlanResponse) -> u32 {
    r.timing.as_ref().map_or(0, |t| t.frames_encoded)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sighup_under_load_moves_open_sessions_to_the_new_model() {
    let dir = TempDir::new("reload-streams");
    let model = model_copy(&dir);
    let initial = manifest_version(&model);
    let server = start_one_row(&model).await;
    let fx = fixtures().scenes;
    let rs: Vec<BevRaster> =
        (0..H + 8).map(|j| scene_request(&fx[j % fx.len()]).bev_history[(j / fx.len()) % H].clone()).collect();

    // Three connections, each with a session three ticks in on the old model.
    const C: usize = 3;
    const N: usize = 8;
    const BEFORE: usize = 3;
    const AFTER: usize = 4;
    let mut conns = Vec::new();
    for _ in 0..C {
        let ch = server.channel().await;
        let mut s = Session::open(&ch).await;
        for k in 0..BEFORE {
            let r = s.tick(k, &rs).await;
            assert_eq!(r.model_version, initial, "tick {k} before the reload");
            assert_eq!(encoded(&r), if k == 0 { H as u32 } else { 1 }, "tick {k}: the session's codes are reused");
        }
        conns.push((ch, s));
    }
    let old = version(&mut PlannerClient::new(conns[0].0.clone())).await;
    assert_eq!(old, initial);
    let pid = server.child.id();
    let threads_before = threads(pid);
    let unary: Vec<_> = conns.iter().map(|(ch, _)| spawn_plans(ch, N)).collect();
    let done = || unary.iter().map(|(d, _)| d.load(Ordering::SeqCst)).sum::<usize>();
    let t0 = Instant::now();
    while done() < 2 {
        assert!(t0.elapsed() < Duration::from_secs(60), "no Plan reply in 60 s");
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    set_version(&model, "reloaded");
    assert_eq!(unsafe { libc::kill(server.child.id() as libc::pid_t, libc::SIGHUP) }, 0);
    let mut info = PlannerClient::new(conns[0].0.clone());
    while version(&mut info).await != "reloaded" {
        assert!(t0.elapsed() < Duration::from_secs(60), "the reloaded model never answered");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let pending_at_switch = C * N - done();

    // Each session's next ticks: the new model, every frame encoded again by its encoder at the
    // first of them, then one per tick; plans as a fresh session's on the new model.
    let mut fresh = Session::open(&conns[0].0).await;
    let mut want = Vec::new();
    for k in 0..BEFORE + AFTER {
        want.push(fresh.tick(k, &rs).await);
    }
    for (c, (_, s)) in conns.iter_mut().enumerate() {
        for k in BEFORE..BEFORE + AFTER {
            let r = s.tick(k, &rs).await;
            assert_eq!(r.model_version, "reloaded", "session {c} tick {k}: served by the old model");
            assert_eq!(encoded(&r), if k == BEFORE { H as u32 } else { 1 }, "session {c} tick {k}: frames encoded");
            let (a, b) = (plan_of(&r), plan_of(&want[k]));
            assert_eq!(a.0, b.0, "session {c} tick {k}: action tokens differ from a fresh session's");
            assert_eq!(a.1.len(), b.1.len(), "session {c} tick {k}: points");
            for (p, q) in a.1.iter().zip(&b.1) {
                let close = (p.0 - q.0).abs() < 1e-9 && (p.1 - q.1).abs() < 1e-9 && (p.2 - q.2).abs() < 1e-9;
                assert!(close, "session {c} tick {k}: poses differ from a fresh session's");
            }
        }
    }
    for (c, (_, tasks)) in unary.into_iter().enumerate() {
        for (i, t) in tasks.into_iter().enumerate() {
            let r = t.await.unwrap().unwrap_or_else(|e| panic!("connection {c} request {i} lost: {e:?}"));
            assert!(r.into_inner().trajectory.is_some(), "connection {c} request {i}: no plan");
        }
    }
    assert!(pending_at_switch > 0, "no Plan request was in flight at the switch: the test proves nothing");
    assert_eq!(reloads(&server.metrics_addr, "ok"), 1.0);
    // The old generation's lanes (threads) stop: the sessions, still open, do not hold it.
    let t1 = Instant::now();
    let mut now = threads(pid);
    while now > threads_before {
        assert!(
            t1.elapsed() < Duration::from_secs(30),
            "{now} threads 30 s after the switch, {threads_before} before it: the old model is still loaded"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
        now = threads(pid);
    }
    eprintln!(
        "reload under load: {C} connections, {pending_at_switch} of {} Plan requests pending at the switch, none lost; \
         {C} sessions moved to the new model ({AFTER} ticks each equal to a fresh session's); \
         {threads_before} threads before the reload, {now} after {:.2} s",
        C * N,
        t1.elapsed().as_secs_f64()
    );
}
