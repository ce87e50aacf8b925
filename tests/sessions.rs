//! PlanStream sessions at any tick rate that survive a refused tick (docs/STREAMING.md): a
//! 10 Hz session replanning at 2 Hz gives the plans of 2 Hz unary requests; a tick refused for
//! bad input, overload or its deadline is answered in band and the session's next plans equal
//! an uninterrupted session's; the per-connection and per-server caps refuse a new session with
//! RESOURCE_EXHAUSTED naming the cap while the open ones keep working.
mod common;

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use common::*;
use dap::proto::planner_client::PlannerClient;
use dap::proto::{Agent, BevRaster, PlanRequest, PlanResponse, Pose2D, SamplingOptions, SceneObservation};
use tokio::sync::mpsc;

const H: usize = 4;
const DT: f64 = 0.5;
/// Ticks per model step of the 10 Hz drive.
const SUB: usize = 5;
const TICK: f64 = DT / SUB as f64;

/// Frame k (t = k·TICK) of the drive (`common::odom_pose_at`).
fn odom_pose(k: usize) -> Pose2D {
    common::odom_pose_at(k as f64 * TICK)
}

use common::drive_state as ego;

/// The drive's rasters: the fixture scenes' frames in turn, a different one for each tick.
fn rasters(n: usize) -> Vec<BevRaster> {
    let fx = fixtures();
    let s = fx.scenes.len();
    (0..n).map(|k| scene_request(&fx.scenes[k % s]).bev_history[(k / s) % H].clone()).collect()
}

fn template() -> PlanRequest {
    PlanRequest {
        scene_id: "session".into(),
        command: 2,
        return_bev_forecast: true,
        sampling: Some(SamplingOptions { temperature: 0.7, seed: 42, ..Default::default() }),
        ..Default::default()
    }
}

/// The unary request of drive frames `ks` (oldest first), in the ego frame of the last.
fn unary(ks: &[usize], rs: &[BevRaster]) -> PlanRequest {
    let k0 = ks[ks.len() - 1];
    let p0 = odom_pose(k0);
    let (cs, sn) = (p0.yaw.cos(), p0.yaw.sin());
    let mut r = template();
    r.ego_history = ks
        .iter()
        .map(|&j| {
            let p = odom_pose(j);
            let (dx, dy) = (p.x - p0.x, p.y - p0.y);
            ego(
                (j as f64 - k0 as f64) * TICK,
                Pose2D { x: cs * dx + sn * dy, y: -sn * dx + cs * dy, yaw: p.yaw - p0.yaw },
            )
        })
        .collect();
    r.bev_history = ks.iter().map(|&j| rs[j].clone()).collect();
    r
}

/// The stream tick of drive frame k, in the odometry frame.
fn tick(k: usize, rs: &[BevRaster]) -> PlanRequest {
    let mut m = template();
    m.ego_history = vec![ego(k as f64 * TICK, odom_pose(k))];
    m.bev_history = vec![rs[k].clone()];
    m
}

type Key = (Vec<u32>, Vec<Vec<u32>>, Vec<(f64, f64, f64)>);

fn key(r: &PlanResponse) -> Key {
    let t = r.trajectory.clone().unwrap_or_default();
    let pts = t.points.iter().map(|p| p.pose.map(|q| (q.x, q.y, q.yaw)).unwrap_or_default()).collect();
    (t.action_tokens, r.bev_forecast.iter().map(|f| f.tokens.clone()).collect(), pts)
}

fn assert_same(a: &PlanResponse, b: &PlanResponse, what: &str) {
    let (a, b) = (key(a), key(b));
    assert!(!a.0.is_empty(), "{what}: no plan");
    assert_eq!(a.0, b.0, "{what}: action tokens");
    assert_eq!(a.1, b.1, "{what}: BEV tokens");
    assert_eq!(a.2.len(), b.2.len(), "{what}: points");
    for (p, q) in a.2.iter().zip(&b.2) {
        assert!((p.0 - q.0).abs() < 1e-9 && (p.1 - q.1).abs() < 1e-9 && (p.2 - q.2).abs() < 1e-9, "{what}: poses");
    }
}

/// An open session: ticks in through a channel, replies out one at a time.
struct Stream {
    tx: mpsc::Sender<PlanRequest>,
    rx: tonic::Streaming<PlanResponse>,
}

impl Stream {
    async fn open(ch: &tonic::transport::Channel) -> Result<Self, tonic::Status> {
        let (tx, rx) = mpsc::channel::<PlanRequest>(4);
        let r = PlannerClient::new(ch.clone()).plan_stream(tokio_stream::wrappers::ReceiverStream::new(rx)).await?;
        Ok(Self { tx, rx: r.into_inner() })
    }

    async fn send(&mut self, m: PlanRequest) -> PlanResponse {
        self.tx.send(m).await.expect("send tick");
        self.rx.message().await.expect("reply").expect("stream open")
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ten_hz_session_replanning_at_2_hz_matches_unary_plans() {
    let server = start(&model_dir(), &[]).await;
    let ch = server.channel().await;
    let n = 8 * SUB;
    let rs = rasters(n);
    let mut c = PlannerClient::new(ch.clone());
    let mut s = Stream::open(&ch).await.expect("session");
    let mut planned = 0;
    for k in 0..n {
        let mut m = tick(k, &rs);
        m.skip_plan = k % SUB != 0;
        let r = s.send(m).await;
        if k % SUB != 0 {
            assert!(r.trajectory.is_none() && r.error.is_none(), "tick {k}: recorded only: {r:?}");
            continue;
        }
        if k < (H - 1) * SUB {
            // Started from single ticks: the ring does not yet span (H−1)·dt.
            let e = r.error.expect("history not yet covered");
            assert_eq!(e.code, tonic::Code::FailedPrecondition as u32, "tick {k}: {e:?}");
            assert!(e.message.contains("history not yet covered"), "tick {k}: {e:?}");
            assert!(r.trajectory.is_none());
            continue;
        }
        assert!(r.error.is_none(), "tick {k}: {:?}", r.error);
        let ks: Vec<usize> = (0..H).map(|j| k - (H - 1 - j) * SUB).collect();
        let want = c.plan(unary(&ks, &rs)).await.expect("unary plan").into_inner();
        assert_same(&r, &want, &format!("tick {k}"));
        // The first plan encodes its H frames; later ones reuse the codes of the 3 before.
        let encoded = r.timing.as_ref().map(|t| t.frames_encoded);
        assert_eq!(encoded, Some(if k == (H - 1) * SUB { H as u32 } else { 1 }), "tick {k}: frames encoded");
        planned += 1;
    }
    assert_eq!(planned, 5, "replanning ticks");
}

/// The 2 Hz ticks of the drive: a full history first, then one frame per tick.
fn two_hz_ticks(rs: &[BevRaster], n: usize) -> Vec<PlanRequest> {
    let mut first = template();
    first.ego_history = (0..H).map(|j| ego((j * SUB) as f64 * TICK, odom_pose(j * SUB))).collect();
    first.bev_history = (0..H).map(|j| rs[j * SUB].clone()).collect();
    std::iter::once(first).chain((H..n).map(|j| tick(j * SUB, rs))).collect()
}

/// An uninterrupted session's replies to `ticks`.
async fn reference(ch: &tonic::transport::Channel, ticks: &[PlanRequest]) -> Vec<PlanResponse> {
    let mut s = Stream::open(ch).await.expect("session");
    let mut out = Vec::new();
    for m in ticks {
        let r = s.send(m.clone()).await;
        assert!(r.error.is_none(), "reference: {:?}", r.error);
        out.push(r);
    }
    out
}

/// Bad inputs of a tick: the field the in-band error must name, and how to spoil the tick.
/// (Structured observations will add e.g. a NaN agent here.)
fn bad_ticks() -> Vec<(&'static str, fn(&mut PlanRequest))> {
    vec![
        ("ego_history[0].speed", |m| m.ego_history[0].speed = f64::NAN),
        ("ego_history[0].pose.x", |m| {
            if let Some(p) = m.ego_history[0].pose.as_mut() {
                p.x = f64::NAN
            }
        }),
        ("bev_history[0]", |m| m.bev_history[0].data.truncate(7)),
        // The tick's frame as a structured observation, with an agent at x = NaN.
        ("observations[0].agents[0].x", |m| {
            m.bev_history.clear();
            let agent = Agent { x: f64::NAN, length: 4.5, width: 2.0, ..Default::default() };
            m.observations = vec![SceneObservation { agents: vec![agent], lanes: Vec::new() }];
        }),
    ]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_tick_with_bad_input_is_refused_in_band_and_the_session_goes_on() {
    let server = start(&model_dir(), &[]).await;
    let ch = server.channel().await;
    let rs = rasters(9 * SUB);
    let ticks = two_hz_ticks(&rs, 9);
    let want = reference(&ch, &ticks).await;
    for (field, spoil) in bad_ticks() {
        let mut s = Stream::open(&ch).await.expect("session");
        for (i, m) in ticks.iter().enumerate() {
            if i == 3 {
                let mut bad = m.clone();
                spoil(&mut bad);
                let r = s.send(bad).await;
                let e = r.error.expect("refused in band");
                assert_eq!(e.code, tonic::Code::InvalidArgument as u32, "{field}: {e:?}");
                assert_eq!(e.field, field, "{e:?}");
                assert!(e.message.starts_with(field), "{e:?}");
                assert!(r.trajectory.is_none());
            }
            assert_same(&s.send(m.clone()).await, &want[i], &format!("{field}: tick {i}"));
        }
    }
}

/// Concurrent unary plans on connections of their own until stopped; counts the refusals.
struct Flood {
    stop: Arc<AtomicBool>,
    refused: Arc<AtomicUsize>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
}

impl Flood {
    async fn start(server: &Server, clients: usize) -> Self {
        let (stop, refused) = (Arc::new(AtomicBool::new(false)), Arc::new(AtomicUsize::new(0)));
        let req = scene_request(&fixtures().scenes[0]);
        let mut tasks = Vec::new();
        for _ in 0..clients {
            let mut c = PlannerClient::new(server.channel().await);
            let (stop, refused, req) = (stop.clone(), refused.clone(), req.clone());
            tasks.push(tokio::spawn(async move {
                while !stop.load(Ordering::SeqCst) {
                    if let Err(e) = c.plan(req.clone()).await {
                        assert_eq!(e.code(), tonic::Code::ResourceExhausted, "flood: {e:?}");
                        refused.fetch_add(1, Ordering::SeqCst);
                    }
                }
            }));
        }
        Self { stop, refused, tasks }
    }

    async fn stop(self) {
        self.stop.store(true, Ordering::SeqCst);
        for t in self.tasks {
            t.await.expect("flood task");
        }
    }
}

/// A server whose lane plans one row at a time behind a queue of `queue` requests.
async fn small_server(queue: usize) -> Server {
    let (mut cmd, pending) = server_command(&model_dir(), &[]);
    one_row_per_batch(&mut cmd).env("DAP_SCHEDULER__MAX_QUEUE_SIZE", queue.to_string());
    let child = cmd.stdout(std::process::Stdio::null()).spawn().expect("spawn dap-server");
    pending.serving(child).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_tick_refused_by_a_full_queue_leaves_the_history_as_it_was() {
    let server = small_server(1).await;
    let ch = server.channel().await;
    let rs = rasters(9 * SUB);
    let ticks = two_hz_ticks(&rs, 9);
    let want = reference(&ch, &ticks).await;
    let mut s = Stream::open(&ch).await.expect("session");
    let mut overloaded = 0;
    for (i, m) in ticks.iter().enumerate() {
        if i >= 3 && overloaded == 0 {
            // Flood the one-request queue; the tick meets it full (tried again on later ticks
            // in the rare case it found the slot free and was planned).
            let flood = Flood::start(&server, 6).await;
            let t0 = std::time::Instant::now();
            while flood.refused.load(Ordering::SeqCst) < 3 {
                assert!(t0.elapsed() < Duration::from_secs(30), "the flood never filled the queue");
                tokio::time::sleep(Duration::from_millis(5)).await;
            }
            let r = s.send(m.clone()).await;
            flood.stop().await;
            match r.error {
                Some(e) => {
                    assert_eq!(e.code, tonic::Code::ResourceExhausted as u32, "tick {i}: {e:?}");
                    assert!(e.message.contains("queue full"), "{e:?}");
                    assert!(r.trajectory.is_none());
                    overloaded += 1;
                }
                None => {
                    assert_same(&r, &want[i], &format!("tick {i} under the flood"));
                    continue;
                }
            }
        }
        assert_same(&s.send(m.clone()).await, &want[i], &format!("tick {i}"));
    }
    assert_eq!(overloaded, 1, "a tick met the full queue");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_tick_past_its_deadline_is_refused_in_band_and_the_session_goes_on() {
    let server = small_server(64).await;
    let ch = server.channel().await;
    let rs = rasters(7 * SUB);
    let ticks = two_hz_ticks(&rs, 7);
    let want = reference(&ch, &ticks).await;
    let mut s = Stream::open(&ch).await.expect("session");
    for (i, m) in ticks.iter().enumerate() {
        if i == 3 {
            let flood = Flood::start(&server, 4).await;
            let mut late = m.clone();
            late.deadline_ms = 1;
            let r = s.send(late.clone()).await;
            // The unary call with the same budget gets the status itself.
            let mut u = unary(&(i..i + H).map(|j| j * SUB).collect::<Vec<_>>(), &rs);
            u.deadline_ms = 1;
            let unary_late = PlannerClient::new(ch.clone()).plan(u).await;
            flood.stop().await;
            let e = r.error.expect("refused in band");
            assert_eq!(e.code, tonic::Code::DeadlineExceeded as u32, "{e:?}");
            assert!(e.message.contains("deadline_ms = 1"), "{e:?}");
            assert!(r.trajectory.is_none());
            let ue = unary_late.expect_err("unary past its deadline_ms");
            assert_eq!(ue.code(), tonic::Code::DeadlineExceeded, "{ue:?}");
            assert!(ue.message().contains("deadline_ms = 1"), "{ue:?}");
        }
        assert_same(&s.send(m.clone()).await, &want[i], &format!("tick {i}"));
    }
}

fn open_sessions(server: &Server) -> f64 {
    let (code, body) = http::get(&server.metrics_addr, "/metrics").expect("scrape");
    assert_eq!(code, 200);
    let line = body.lines().find(|l| l.starts_with("dap_open_sessions ")).expect("dap_open_sessions");
    line["dap_open_sessions ".len()..].trim().parse().expect("a number")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn per_connection_and_per_server_caps_refuse_new_sessions_only() {
    let dir = TempDir::new("session-caps");
    let server =
        start_configured(&dir, "[limits]\nmax_stream_sessions = 3\nmax_stream_sessions_per_connection = 2\n").await;
    let first = scene_request(&fixtures().scenes[0]);
    let (a, b, c) = (server.channel().await, server.channel().await, server.channel().await);
    let mut a1 = Stream::open(&a).await.expect("a1");
    let _a2 = Stream::open(&a).await.expect("a2");
    let e = Stream::open(&a).await.err().expect("a third session on one connection");
    assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e:?}");
    assert!(e.message().contains("limits.max_stream_sessions_per_connection"), "{e:?}");
    let mut b1 = Stream::open(&b).await.expect("b1: another connection");
    let e = Stream::open(&c).await.err().expect("a fourth session on the server");
    assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e:?}");
    assert!(e.message().contains("limits.max_stream_sessions)"), "{e:?}");
    assert_eq!(open_sessions(&server), 3.0);
    // The open sessions keep working.
    for (name, s) in [("a1", &mut a1), ("b1", &mut b1)] {
        let r = s.send(first.clone()).await;
        assert!(r.error.is_none() && r.trajectory.is_some(), "{name}: {:?}", r.error);
    }
    // Closing one frees its place on its connection and on the server.
    drop(a1);
    let t0 = std::time::Instant::now();
    while open_sessions(&server) > 2.0 {
        assert!(t0.elapsed() < Duration::from_secs(5), "a closed session still counted");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let mut a3 = Stream::open(&a).await.expect("a session once one closed");
    assert!(a3.send(first).await.trajectory.is_some());
}
