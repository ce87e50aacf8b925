//! SIGTERM drain on the real server: the Planner's health goes NOT_SERVING, new connections are
//! refused, every request accepted before the signal (queued or decoding) gets its plan, and the
//! process exits 0; open PlanStream sessions answer the tick they are working on and end with
//! UNAVAILABLE (draining, reconnect), Health.Watch streams say NOT_SERVING and end, so that the
//! drain does not wait for drain.timeout_s; a drain cut short by drain.timeout_s exits non-zero.
mod common;
use std::sync::atomic::Ordering;
use std::time::Duration;

use common::{fixtures, one_row_per_batch, scene_request, spawn_plans, wait_count};
use dap::proto::{planner_client::PlannerClient, PlanRequest, PlanResponse};
use tokio::sync::mpsc;
use tonic::transport::Channel;
use tonic_health::pb::{health_client::HealthClient, HealthCheckRequest};

#[tokio::test]
async fn sigterm_finishes_every_accepted_request() {
    // One row per batch, so that most requests wait in the queue when the signal comes.
    let (mut cmd, pending) = common::server_command(&common::model_dir(), &[]);
    one_row_per_batch(&mut cmd).env("DAP_DRAIN__TIMEOUT_S", "60");
    let child = cmd.stdout(std::process::Stdio::null()).spawn().expect("spawn dap-server");
    let mut server = pending.serving(child).await;
    let ch = server.channel().await;

    let mut watch = HealthClient::new(ch.clone())
        .watch(HealthCheckRequest { service: "dap.v1.Planner".into() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(watch.message().await.unwrap().unwrap().status, 1);

    const N: usize = 24;
    let (done, tasks) = spawn_plans(&ch, N);
    // Mid-way: a few replies in, the rest queued or decoding.
    wait_count(&done, 3).await;
    let pid = server.child.id() as libc::pid_t;
    assert_eq!(unsafe { libc::kill(pid, libc::SIGTERM) }, 0);
    let at_signal = done.load(Ordering::SeqCst);

    // Health says NOT_SERVING to the watcher, then ends its stream (it would hold the drain).
    let status = tokio::time::timeout(Duration::from_secs(10), watch.message()).await.unwrap().unwrap().unwrap().status;
    assert_eq!(status, 2, "health after SIGTERM");
    let end = tokio::time::timeout(Duration::from_secs(10), watch.message()).await.expect("the watch stream ends");
    assert_eq!(end.map(|_| ()).unwrap_err().code(), tonic::Code::Unavailable, "the watch ends with UNAVAILABLE");
    // New connections are refused while the accepted requests drain.
    let mut refused = false;
    for _ in 0..100 {
        match Channel::from_shared(server.url()).unwrap().connect().await {
            Err(_) => {
                refused = true;
                break;
            }
            Ok(c) => {
                if HealthClient::new(c).check(HealthCheckRequest::default()).await.is_err() {
                    refused = true;
                    break;
                }
            }
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert!(refused, "a new connection was served after SIGTERM");
    let pending_when_refused = N - done.load(Ordering::SeqCst);

    for (i, t) in tasks.into_iter().enumerate() {
        let r = t.await.unwrap().unwrap_or_else(|e| panic!("request {i} accepted before SIGTERM failed: {e:?}"));
        assert!(r.into_inner().trajectory.is_some(), "request {i}: no plan");
    }
    let status = tokio::task::spawn_blocking(move || server.child.wait()).await.unwrap().unwrap();
    assert!(status.success(), "dap-server exit after drain: {status}");
    eprintln!("drain: {N} requests, {at_signal} answered at SIGTERM, {pending_when_refused} still pending when a new connection was refused; all answered, exit 0");
}

#[tokio::test]
async fn a_drain_that_times_out_exits_non_zero_and_says_so() {
    // One row per batch and far more queued work than drain.timeout_s = 1 s holds.
    let (mut cmd, pending) = common::server_command(&common::model_dir(), &[]);
    one_row_per_batch(&mut cmd).env("DAP_DRAIN__TIMEOUT_S", "1");
    let child = cmd.stdout(std::process::Stdio::null()).stderr(std::process::Stdio::piped()).spawn().expect("spawn");
    let mut server = pending.serving(child).await;
    let ch = server.channel().await;
    const N: usize = 200;
    let (done, tasks) = spawn_plans(&ch, N);
    wait_count(&done, 2).await;
    let t0 = std::time::Instant::now();
    assert_eq!(unsafe { libc::kill(server.child.id() as libc::pid_t, libc::SIGTERM) }, 0);
    let mut stderr = server.child.stderr.take().expect("stderr");
    let status = tokio::task::spawn_blocking(move || server.child.wait()).await.unwrap().unwrap();
    let waited = t0.elapsed().as_secs_f64();
    let mut text = String::new();
    std::io::Read::read_to_string(&mut stderr, &mut text).unwrap();
    let mut answered = 0;
    for t in tasks {
        answered += usize::from(matches!(t.await, Ok(Ok(_))));
    }
    eprintln!("timed-out drain: {answered} of {N} answered, exit {status} after {waited:.2} s");
    assert!(answered < N, "everything was answered within 1 s: the test proves nothing");
    assert!(!status.success(), "a timed-out drain must not exit 0: {status}");
    assert!(text.contains("drain timed out"), "stderr says why: {text}");
    assert!(waited < 10.0, "the drain timeout (1 s) bounds the exit: {waited:.2} s");
}

/// A PlanStream session: ticks in through `tx`, replies (then the closing status) out of `rx`.
async fn session(ch: &Channel) -> (mpsc::Sender<PlanRequest>, tonic::Streaming<PlanResponse>) {
    let (tx, rx) = mpsc::channel::<PlanRequest>(4);
    let r = PlannerClient::new(ch.clone()).plan_stream(tokio_stream::wrappers::ReceiverStream::new(rx)).await;
    (tx, r.expect("open a session").into_inner())
}

/// The fixture scenes as stream ticks: each a full history, so that every tick is planned.
fn scene_ticks() -> Vec<PlanRequest> {
    fixtures().scenes.iter().map(scene_request).collect()
}

/// Sends a tick and waits for its planned reply.
async fn planned(tx: &mpsc::Sender<PlanRequest>, rx: &mut tonic::Streaming<PlanResponse>, m: &PlanRequest) {
    tx.send(m.clone()).await.expect("send tick");
    let r = rx.message().await.expect("tick reply").expect("stream open");
    assert!(r.error.is_none() && r.trajectory.is_some(), "tick before SIGTERM: {r:?}");
}

/// Asserts that a stream's next item is its end with UNAVAILABLE saying the server drains.
async fn ends_draining(rx: &mut tonic::Streaming<PlanResponse>, what: &str) {
    let r = tokio::time::timeout(Duration::from_secs(10), rx.message()).await;
    let e = r.unwrap_or_else(|_| panic!("{what}: the stream did not end")).expect_err(what);
    assert_eq!(e.code(), tonic::Code::Unavailable, "{what}: {e:?}");
    assert!(e.message().contains("draining") && e.message().contains("reconnect"), "{what}: {e:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_under_load_answers_everything_and_ends_streams_with_unavailable() {
    let (mut cmd, pending) = common::server_command(&common::model_dir(), &[]);
    one_row_per_batch(&mut cmd).env("DAP_DRAIN__TIMEOUT_S", "60");
    let child = cmd.stdout(std::process::Stdio::null()).spawn().expect("spawn dap-server");
    let mut server = pending.serving(child).await;
    let ticks = scene_ticks();

    // Three connections, each with a session two ticks in and eight Plan requests at once.
    const C: usize = 3;
    const N: usize = 8;
    let mut conns = Vec::new();
    for _ in 0..C {
        let ch = server.channel().await;
        let (tx, mut rx) = session(&ch).await;
        for m in &ticks[..2] {
            planned(&tx, &mut rx, m).await;
        }
        conns.push((ch, tx, rx));
    }
    let mut watch = HealthClient::new(conns[0].0.clone())
        .watch(HealthCheckRequest { service: "dap.v1.Planner".into() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(watch.message().await.unwrap().unwrap().status, 1);
    // An idle session (one tick answered) that sends its next tick only after the signal.
    let (late_tx, mut late_rx) = session(&conns[1].0).await;
    planned(&late_tx, &mut late_rx, &ticks[0]).await;

    let mut unary = Vec::new();
    for (ch, tx, _) in &conns {
        unary.push(spawn_plans(ch, N));
        // Each session's third tick queues among its connection's Plan requests.
        tx.send(ticks[2].clone()).await.expect("send tick");
    }
    let done = || unary.iter().map(|(d, _)| d.load(Ordering::SeqCst)).sum::<usize>();
    let t_wait = std::time::Instant::now();
    while done() < 2 {
        assert!(t_wait.elapsed() < Duration::from_secs(60), "no Plan reply in 60 s");
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    let t0 = std::time::Instant::now();
    assert_eq!(unsafe { libc::kill(server.child.id() as libc::pid_t, libc::SIGTERM) }, 0);
    let at_signal = done();

    let status = tokio::time::timeout(Duration::from_secs(10), watch.message()).await.unwrap().unwrap().unwrap().status;
    assert_eq!(status, 2, "health after SIGTERM");
    let end = tokio::time::timeout(Duration::from_secs(10), watch.message()).await.expect("the watch stream ends");
    assert_eq!(end.map(|_| ()).unwrap_err().code(), tonic::Code::Unavailable, "the watch ends with UNAVAILABLE");

    // The tick each session was working on is answered with its plan; then the stream ends.
    for (i, (_, _, rx)) in conns.iter_mut().enumerate() {
        let r = tokio::time::timeout(Duration::from_secs(30), rx.message()).await;
        let r = r.expect("the tick in flight is answered").expect("tick reply").expect("a reply before the end");
        assert!(r.error.is_none() && r.trajectory.is_some(), "session {i}: the tick in flight at SIGTERM: {r:?}");
        ends_draining(rx, &format!("session {i}")).await;
    }
    // A tick sent after the signal is not planned: the session has ended with the status.
    let _ = late_tx.send(ticks[3].clone()).await;
    ends_draining(&mut late_rx, "the idle session").await;

    for (c, (_, tasks)) in unary.into_iter().enumerate() {
        for (i, t) in tasks.into_iter().enumerate() {
            let r = t.await.unwrap().unwrap_or_else(|e| panic!("connection {c} request {i} failed: {e:?}"));
            assert!(r.into_inner().trajectory.is_some(), "connection {c} request {i}: no plan");
        }
    }
    let after = C * N - at_signal;
    assert!(after > 0, "every Plan was answered before SIGTERM: the test proves nothing about the drain");
    let status = tokio::task::spawn_blocking(move || server.child.wait()).await.unwrap().unwrap();
    let waited = t0.elapsed().as_secs_f64();
    assert!(status.success(), "dap-server exit after drain: {status}");
    assert!(waited < 10.0, "the drain waited {waited:.2} s: streams held it (drain.timeout_s = 60 s)");
    eprintln!(
        "drain under load: {C} connections, {} Plan requests ({at_signal} answered before SIGTERM, {after} after), \
         {C} ticks in flight answered, {} sessions ended UNAVAILABLE, watch ended; exit 0 after {waited:.2} s",
        C * N,
        C + 1
    );
}
