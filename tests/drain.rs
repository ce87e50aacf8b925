//! SIGTERM drain on the real server: the Planner's health goes NOT_SERVING, new connections are
//! refused, every request accepted before the signal (queued or decoding) gets its plan, and the
//! process exits 0; a drain cut short by drain.timeout_s exits non-zero.
mod common;
use std::sync::atomic::Ordering;
use std::time::Duration;

use common::{one_row_per_batch, spawn_plans, wait_count, wait_serving};
use tonic::transport::Channel;
use tonic_health::pb::{health_client::HealthClient, HealthCheckRequest};

#[tokio::test]
async fn sigterm_finishes_every_accepted_request() {
    // One row per batch, so that most requests wait in the queue when the signal comes.
    let (mut cmd, addr, metrics_addr) = common::server_command(&common::model_dir(), &[]);
    one_row_per_batch(&mut cmd).env("DAP_DRAIN__TIMEOUT_S", "60");
    let child = cmd.stdout(std::process::Stdio::null()).spawn().expect("spawn dap-server");
    let mut server = wait_serving(common::Server { child, addr, metrics_addr }).await;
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

    // Health says NOT_SERVING to the watcher; then the watcher leaves (it would hold the drain).
    let status = tokio::time::timeout(Duration::from_secs(10), watch.message()).await.unwrap().unwrap().unwrap().status;
    assert_eq!(status, 2, "health after SIGTERM");
    drop(watch);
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
    let (mut cmd, addr, metrics_addr) = common::server_command(&common::model_dir(), &[]);
    one_row_per_batch(&mut cmd).env("DAP_DRAIN__TIMEOUT_S", "1");
    let child = cmd.stdout(std::process::Stdio::null()).stderr(std::process::Stdio::piped()).spawn().expect("spawn");
    let mut server = wait_serving(common::Server { child, addr, metrics_addr }).await;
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
