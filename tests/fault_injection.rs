//! Engine faults, injected into a server built with the test-only `fault-injection` feature
//! (src/fault.rs) into its own target dir, so the release binary stays feature-free:
//!
//!     CARGO_TARGET_DIR=target/faults cargo build --release --locked --features fault-injection --bin dap-server
//!
//! scripts/test.sh builds it and sets DAP_REQUIRE_FAULT_TESTS=1, which turns a missing binary
//! into a failure; a plain `cargo test` without it skips these tests with a message.
//! A request with scene id `fault:[<graph>:]<kind>` asks for the fault in its batch's calls of
//! that graph (the planner by default; `bev_encoder`, `bev_decoder`).
mod common;

use std::path::PathBuf;
use std::time::{Duration, Instant};

use common::*;
use dap::proto::planner_client::PlannerClient;
use dap::proto::PlanRequest;
use tonic::Code;

fn fault_server_binary() -> Option<PathBuf> {
    let p = std::env::var_os("DAP_FAULT_SERVER")
        .map(PathBuf::from)
        .unwrap_or_else(|| root().join("target/faults/release/dap-server"));
    if p.is_file() {
        return Some(p);
    }
    let msg = format!("{} is missing: build it with `CARGO_TARGET_DIR=target/faults cargo build --release --locked --features fault-injection --bin dap-server`", p.display());
    assert!(std::env::var_os("DAP_REQUIRE_FAULT_TESTS").is_none(), "{msg}");
    eprintln!("SKIPPED: {msg}");
    None
}

/// The fault build, one lane, one row per batch: each request is its own batch, the others queue.
async fn start_faulty() -> Option<Server> {
    start_faulty_with(&[]).await
}

/// `start_faulty` with more environment (later settings win).
async fn start_faulty_with(env: &[(&str, &str)]) -> Option<Server> {
    let bin = fault_server_binary()?;
    let (mut cmd, pending) = server_command_with(&bin, &model_dir(), &[]);
    one_row_per_batch(&mut cmd).env("DAP_SCHEDULER__LANES", "1").envs(env.iter().copied());
    let child = cmd.stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).spawn().expect("spawn");
    Some(pending.serving(child).await)
}

fn with_fault(good: &PlanRequest, kind: &str) -> PlanRequest {
    let mut r = good.clone();
    r.scene_id = format!("fault:{kind}");
    if kind.starts_with("bev_decoder:") {
        // The decoder runs for the forecast that a plan returns on request.
        r.decode_bev_forecast = true;
    }
    r
}

fn good() -> PlanRequest {
    scene_request(&fixtures().scenes[0])
}

/// The faulty request first, then `n` good ones queued behind it: the faulty one gets INTERNAL
/// naming the fault; every good one is planned.
async fn fault_then_queued(server: &Server, kind: &str, n: usize, want: &str) {
    let ch = server.channel().await;
    let g = good();
    let faulty = {
        let (ch, r) = (ch.clone(), with_fault(&g, kind));
        tokio::spawn(async move { PlannerClient::new(ch).plan(r).await })
    };
    tokio::time::sleep(Duration::from_millis(20)).await;
    let queued: Vec<_> = (0..n)
        .map(|_| {
            let (ch, r) = (ch.clone(), g.clone());
            tokio::spawn(async move { PlannerClient::new(ch).plan(r).await })
        })
        .collect();
    let e = faulty.await.expect("join").expect_err("a faulty batch must fail");
    assert_eq!(e.code(), Code::Internal, "{kind}: {e:?}");
    assert!(e.message().contains(want), "{kind}: message {:?} should say {want:?}", e.message());
    for q in queued {
        let r = q
            .await
            .expect("join")
            .unwrap_or_else(|e| panic!("{kind}: a request queued behind the fault was lost: {e}"));
        let t = r.into_inner().trajectory.expect("trajectory");
        assert!(t.points.iter().all(|p| p.pose.as_ref().is_some_and(|q| q.x.is_finite() && q.y.is_finite())));
    }
    let ok = PlannerClient::new(ch).plan(g.clone()).await.unwrap_or_else(|e| panic!("after {kind}: {e}"));
    assert_eq!(ok.into_inner().scene_id, g.scene_id);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_onnx_runtime_error_fails_only_its_batch() {
    let Some(server) = start_faulty().await else { return };
    fault_then_queued(&server, "ort-error", 3, "injected ONNX Runtime error").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_panic_in_the_engine_is_contained_and_nothing_queued_is_lost() {
    let Some(mut server) = start_faulty().await else { return };
    for _ in 0..3 {
        fault_then_queued(&server, "panic", 3, "panicked").await;
    }
    assert!(server.child.try_wait().expect("wait").is_none(), "the server died");
    let mut h = tonic_health::pb::health_client::HealthClient::new(server.channel().await);
    let st = h.check(tonic_health::pb::HealthCheckRequest { service: "dap.v1.Planner".into() }).await.expect("health");
    assert_eq!(st.into_inner().status, 1, "SERVING after three engine panics");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_nan_in_the_model_output_is_caught_not_returned() {
    let Some(server) = start_faulty().await else { return };
    fault_then_queued(&server, "nan", 2, "non-finite").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn faults_in_the_bev_encoder_and_decoder_fail_only_their_batch() {
    let Some(mut server) = start_faulty().await else { return };
    for (kind, want) in [
        ("bev_encoder:ort-error", "bev_encoder: injected ONNX Runtime error"),
        ("bev_encoder:nan", "codes outside"),
        ("bev_encoder:panic", "panicked"),
        ("bev_decoder:ort-error", "bev_decoder: injected ONNX Runtime error"),
        ("bev_decoder:nan", "non-finite"),
        ("bev_decoder:panic", "panicked"),
    ] {
        fault_then_queued(&server, kind, 2, want).await;
    }
    assert!(server.child.try_wait().expect("wait").is_none(), "the server died");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_slow_call_does_not_break_the_deadlines_of_queued_requests() {
    let Some(server) = start_faulty().await else { return };
    let ch = server.channel().await;
    let g = good();
    // 16 planner calls of 150 ms: the slow plan holds the only lane for about 2.4 s.
    let slow = {
        let (ch, r) = (ch.clone(), with_fault(&g, "sleep-150"));
        tokio::spawn(async move { PlannerClient::new(ch).plan(r).await })
    };
    tokio::time::sleep(Duration::from_millis(100)).await;
    let deadline = Duration::from_millis(400);
    let timed: Vec<_> = (0..3)
        .map(|_| {
            let (ch, g) = (ch.clone(), g.clone());
            tokio::spawn(async move {
                let mut r = tonic::Request::new(g);
                r.set_timeout(deadline);
                let t0 = Instant::now();
                let res = PlannerClient::new(ch).plan(r).await;
                (res.map(|_| ()), t0.elapsed())
            })
        })
        .collect();
    // Queued without a deadline: served once the slow plan is done, not lost.
    let patient = {
        let (ch, g) = (ch.clone(), g.clone());
        tokio::spawn(async move { PlannerClient::new(ch).plan(g).await })
    };
    for t in timed {
        let (res, took) = t.await.expect("join");
        let e = res.expect_err("a queued request past its deadline");
        assert_eq!(e.code(), Code::DeadlineExceeded, "{e:?}");
        assert!(
            took < deadline + Duration::from_millis(250),
            "DEADLINE_EXCEEDED came after {took:?}, deadline {deadline:?}"
        );
    }
    slow.await.expect("join").expect("the slow plan still completes");
    patient.await.expect("join").expect("the request queued without a deadline");
    PlannerClient::new(ch).plan(g).await.expect("a plan after the slow call");
}

/// The release binary has no fault hooks: a `fault:` scene id is an ordinary scene id.
#[tokio::test]
async fn the_release_binary_ignores_fault_scene_ids() {
    let server = start(&model_dir(), &[]).await;
    let mut c = PlannerClient::new(server.channel().await);
    for kind in ["ort-error", "panic", "nan", "sleep-5000", "hang", "lane-exit"] {
        let t0 = Instant::now();
        let r = c.plan(with_fault(&good(), kind)).await.unwrap_or_else(|e| panic!("{kind}: {e}"));
        assert_eq!(r.into_inner().scene_id, format!("fault:{kind}"));
        assert!(t0.elapsed() < Duration::from_secs(4), "{kind}: slow");
    }
}

// The lane watchdog (src/scheduler/watchdog.rs): `scheduler.call_timeout_s` is 1 s here.
const CALL_TIMEOUT: (&str, &str) = ("DAP_SCHEDULER__CALL_TIMEOUT_S", "1");

/// The health status of `service`: 1 SERVING, 2 NOT_SERVING.
async fn health(server: &Server, service: &str) -> i32 {
    let mut h = tonic_health::pb::health_client::HealthClient::new(server.channel().await);
    let r = h.check(tonic_health::pb::HealthCheckRequest { service: service.into() }).await.expect("health");
    r.into_inner().status
}

/// Waits up to `within` for the Planner's health to be `status`; how long it took.
async fn wait_health(server: &Server, status: i32, within: Duration) -> Duration {
    let t0 = Instant::now();
    while health(server, "dap.v1.Planner").await != status {
        assert!(t0.elapsed() < within, "health not {status} within {within:?}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    t0.elapsed()
}

/// One series of the server's /metrics (`name` or `name{labels}`), 0 when absent.
fn metric(server: &Server, series: &str) -> f64 {
    let (code, text) = http::get(&server.metrics_addr, "/metrics").expect("GET /metrics");
    assert_eq!(code, 200);
    text.lines()
        .find_map(|l| l.strip_prefix(series).and_then(|v| v.strip_prefix(' ')))
        .map_or(0.0, |v| v.trim().parse().expect("a number"))
}

fn plan(ch: &tonic::transport::Channel, r: PlanRequest) -> PlanTask {
    let ch = ch.clone();
    tokio::spawn(async move { PlannerClient::new(ch).plan(r).await })
}

/// An UNAVAILABLE saying the lane was restarted.
fn assert_restarted(res: Result<tonic::Response<dap::proto::PlanResponse>, tonic::Status>, what: &str) {
    let e = res.expect_err(what);
    assert_eq!(e.code(), Code::Unavailable, "{what}: {e:?}");
    assert!(e.message().contains("was restarted") && e.message().contains("retry"), "{what}: {:?}", e.message());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_hung_call_makes_the_lane_replaced_and_health_follows() {
    let Some(server) = start_faulty_with(&[CALL_TIMEOUT]).await else { return };
    let ch = server.channel().await;
    let g = good();
    assert_eq!(metric(&server, "dap_lanes_ready"), 1.0);
    let t0 = Instant::now();
    let hung = plan(&ch, with_fault(&g, "hang-4000"));
    tokio::time::sleep(Duration::from_millis(100)).await;
    let queued: Vec<_> = (0..2).map(|_| plan(&ch, g.clone())).collect();
    // Abandoned after about 1 s: NOT_SERVING (both names) until the replacement is open.
    wait_health(&server, 2, Duration::from_secs(3)).await;
    assert_eq!(health(&server, "").await, 2, "\"\" follows the Planner");
    assert_eq!(metric(&server, "dap_lanes_ready"), 0.0);
    assert_restarted(hung.await.expect("join"), "the request in the hung lane");
    let took = t0.elapsed();
    assert!(took >= Duration::from_millis(900) && took < Duration::from_millis(2500), "UNAVAILABLE after {took:?}");
    // The queued requests were not in the lane: the replacement serves them.
    for q in queued {
        q.await.expect("join").expect("a request queued behind the hung one is served by the new lane");
    }
    wait_health(&server, 1, Duration::from_secs(5)).await;
    assert_eq!(health(&server, "").await, 1);
    PlannerClient::new(ch.clone()).plan(g.clone()).await.expect("a plan on the new lane");
    assert_eq!(metric(&server, "dap_lane_restarts_total{reason=\"hung\"}"), 1.0);
    assert_eq!(metric(&server, "dap_lanes_ready"), 1.0);
    assert_eq!(metric(&server, "dap_lanes_abandoned"), 1.0);
    // The hung call returns after 4 s: its thread leaves without answering or serving anything.
    let t1 = Instant::now();
    while metric(&server, "dap_lanes_abandoned") != 0.0 {
        assert!(t1.elapsed() < Duration::from_secs(8), "the abandoned lane never left");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    PlannerClient::new(ch).plan(g).await.expect("a plan after the abandoned lane returned");
    assert_eq!(metric(&server, "dap_lane_restarts_total{reason=\"hung\"}"), 1.0);
    assert_eq!(
        metric(&server, "dap_lane_restarts_total{reason=\"exited\"}"),
        0.0,
        "an abandoned lane's return is no failure"
    );
    assert_eq!(metric(&server, "dap_lanes_ready"), 1.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lane_restart_answers_every_row_of_its_batch() {
    // Four rows per batch, and time to gather them: the hung scene and three good ones share it.
    let batch = [
        CALL_TIMEOUT,
        ("DAP_SCHEDULER__MAX_BATCH_SIZE", "4"),
        ("DAP_SCHEDULER__MAX_INFLIGHT_ROWS", "4"),
        ("DAP_SCHEDULER__MAX_QUEUE_DELAY_MS", "300"),
    ];
    let Some(server) = start_faulty_with(&batch).await else { return };
    let ch = server.channel().await;
    let g = good();
    let t0 = Instant::now();
    let mut rows = vec![plan(&ch, with_fault(&g, "hang-3000"))];
    rows.extend((0..3).map(|_| plan(&ch, g.clone())));
    for (i, r) in rows.into_iter().enumerate() {
        let res = tokio::time::timeout(Duration::from_secs(5), r).await.expect("a row of the hung batch hangs");
        assert_restarted(res.expect("join"), &format!("row {i} of the hung batch"));
    }
    assert!(t0.elapsed() < Duration::from_millis(2500), "answered after {:?}", t0.elapsed());
    wait_health(&server, 1, Duration::from_secs(5)).await;
    PlannerClient::new(ch).plan(g).await.expect("a plan on the new lane");
    assert_eq!(metric(&server, "dap_lane_restarts_total{reason=\"hung\"}"), 1.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn past_the_abandoned_bound_requests_are_refused_until_a_lane_returns() {
    // One lane: at most two abandoned threads; the second hang leaves no lane to start.
    let Some(server) = start_faulty_with(&[CALL_TIMEOUT]).await else { return };
    let ch = server.channel().await;
    let g = good();
    let first = plan(&ch, with_fault(&g, "hang-6000"));
    assert_restarted(first.await.expect("join"), "the first hung request");
    wait_health(&server, 1, Duration::from_secs(5)).await;
    let second = plan(&ch, with_fault(&g, "hang-6000"));
    assert_restarted(second.await.expect("join"), "the second hung request");
    // No lane, none to start: health stays NOT_SERVING and a new request is refused at once.
    wait_health(&server, 2, Duration::from_secs(1)).await;
    tokio::time::sleep(Duration::from_millis(600)).await;
    assert_eq!(health(&server, "dap.v1.Planner").await, 2, "a lane started past the bound");
    let t0 = Instant::now();
    let e = PlannerClient::new(ch.clone()).plan(g.clone()).await.expect_err("no lane can serve it");
    assert_eq!(e.code(), Code::Unavailable, "{e:?}");
    assert!(e.message().contains("no executor lane"), "{:?}", e.message());
    assert!(t0.elapsed() < Duration::from_millis(500), "refused after {:?}", t0.elapsed());
    assert_eq!(metric(&server, "dap_lanes_abandoned"), 2.0);
    // The first hung call returns at 6 s: a lane starts again.
    wait_health(&server, 1, Duration::from_secs(8)).await;
    PlannerClient::new(ch).plan(g).await.expect("a plan once a lane could start");
    assert_eq!(metric(&server, "dap_lane_restarts_total{reason=\"hung\"}"), 2.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lane_that_keeps_exiting_is_restarted_with_backoff() {
    let Some(mut server) = start_faulty_with(&[CALL_TIMEOUT]).await else { return };
    let ch = server.channel().await;
    let g = good();
    // Each `lane-exit` plan is served, then its lane's queue lock is poisoned and the lane
    // ends: four of them end four lanes in turn, restarted after 0.5 s, 1 s, 2 s, 4 s.
    let t0 = Instant::now();
    let exits: Vec<_> = (0..4).map(|_| plan(&ch, with_fault(&g, "lane-exit"))).collect();
    tokio::time::sleep(Duration::from_millis(2500)).await;
    let early = metric(&server, "dap_lane_restarts_total{reason=\"exited\"}");
    assert!((1.0..=3.0).contains(&early), "{early} restarts in 2.5 s: no backoff");
    let mut last = Duration::ZERO;
    for (i, e) in exits.into_iter().enumerate() {
        let res = tokio::time::timeout(Duration::from_secs(15), e).await.expect("a lane-exit plan hangs");
        res.expect("join").unwrap_or_else(|e| panic!("lane-exit plan {i}: {e}"));
        last = last.max(t0.elapsed());
    }
    // Served one per lane, the lanes 0.5 + 1 + 2 s apart at least.
    assert!(last >= Duration::from_millis(3300), "four lanes in {last:?}: no backoff");
    // The fourth lane ends too, and a fifth starts 4 s later.
    let t1 = Instant::now();
    while metric(&server, "dap_lane_restarts_total{reason=\"exited\"}") < 4.0 {
        assert!(t1.elapsed() < Duration::from_secs(5), "the fourth lane did not end");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    wait_health(&server, 1, Duration::from_secs(10)).await;
    PlannerClient::new(ch).plan(g).await.expect("a plan on the lane started last");
    assert_eq!(metric(&server, "dap_lane_restarts_total{reason=\"exited\"}"), 4.0);
    assert!(server.child.try_wait().expect("wait").is_none(), "the server died");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_request_sent_while_a_failed_lane_is_replaced_is_queued_not_refused() {
    let Some(mut server) = start_faulty_with(&[CALL_TIMEOUT]).await else { return };
    let ch = server.channel().await;
    let g = good();
    // The `lane-exit` plan is answered just before its lane poisons the queue lock; a request
    // sent at once lands in the poisoned queue (the watchdog heals it on its next tick) and is
    // served by the replacement lane 0.5 s later.
    PlannerClient::new(ch.clone()).plan(with_fault(&g, "lane-exit")).await.expect("the lane-exit plan");
    let t0 = Instant::now();
    let reply = PlannerClient::new(ch.clone()).plan(g.clone()).await;
    reply.unwrap_or_else(|e| panic!("a request sent while the lane was replaced: {e}"));
    assert!(t0.elapsed() >= Duration::from_millis(400), "served after {:?}, before any replacement", t0.elapsed());
    assert_eq!(metric(&server, "dap_lane_restarts_total{reason=\"exited\"}"), 1.0);
    assert!(server.child.try_wait().expect("wait").is_none(), "the server died");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lane_that_fails_under_the_queue_lock_ends_alone() {
    let Some(server) = start_faulty_with(&[CALL_TIMEOUT, ("DAP_SCHEDULER__LANES", "2")]).await else { return };
    let ch = server.channel().await;
    let g = good();
    assert_eq!(metric(&server, "dap_lanes_ready"), 2.0);
    // The `lane-exit` plan's lane poisons the queue lock and ends; the requests sent at once
    // wake the other lane, which serves them through the poisoned lock instead of ending too.
    PlannerClient::new(ch.clone()).plan(with_fault(&g, "lane-exit")).await.expect("the lane-exit plan");
    let rows: Vec<_> = (0..4).map(|_| plan(&ch, g.clone())).collect();
    for (i, r) in rows.into_iter().enumerate() {
        let res = tokio::time::timeout(Duration::from_secs(10), r).await.expect("a plan hangs");
        res.expect("join").unwrap_or_else(|e| panic!("plan {i} after the lane failed: {e}"));
    }
    // The failed lane ends when the watchdog next looks, which may be after the plans above
    // were answered: wait for its restart, then for both lanes, then check that it was alone.
    let restarts = || metric(&server, "dap_lane_restarts_total{reason=\"exited\"}");
    let t0 = Instant::now();
    while restarts() < 1.0 || metric(&server, "dap_lanes_ready") < 2.0 {
        assert!(t0.elapsed() < Duration::from_secs(5), "the failed lane was not replaced");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_eq!(restarts(), 1.0, "another lane ended with it");
    assert_eq!(metric(&server, "dap_lanes_ready"), 2.0);
}
