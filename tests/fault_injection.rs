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
    let bin = fault_server_binary()?;
    let (mut cmd, addr, metrics_addr) = server_command_with(&bin, &model_dir(), &[]);
    one_row_per_batch(&mut cmd).env("DAP_SCHEDULER__LANES", "1");
    let child = cmd.stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).spawn().expect("spawn");
    Some(wait_serving(Server { child, addr, metrics_addr }).await)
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
    for kind in ["ort-error", "panic", "nan", "sleep-5000"] {
        let t0 = Instant::now();
        let r = c.plan(with_fault(&good(), kind)).await.unwrap_or_else(|e| panic!("{kind}: {e}"));
        assert_eq!(r.into_inner().scene_id, format!("fault:{kind}"));
        assert!(t0.elapsed() < Duration::from_secs(4), "{kind}: slow");
    }
}
