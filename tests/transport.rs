//! The gRPC port under hostile connections (the real server on loopback, raw TCP where a real
//! client would behave): a stalled HTTP/2 preface, a partial frame after it, a TLS handshake
//! that never starts, connections past the cap, and 2,000 idle PlanStreams from one client.
mod common;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use common::{http, scene_request, TempDir};
use dap::proto::planner_client::PlannerClient;
use dap::proto::PlanRequest;

/// The client connection preface and an empty SETTINGS frame (RFC 9113 §3.4, §6.5).
const PREFACE: &[u8] = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n";
const EMPTY_SETTINGS: [u8; 9] = [0, 0, 0, 4, 0, 0, 0, 0, 0];

/// Seconds until the server closes `s` (EOF or reset), reading whatever it sends; None if it
/// is still open after `limit`.
fn closed_after(mut s: TcpStream, limit: Duration) -> Option<f64> {
    let t0 = Instant::now();
    s.set_read_timeout(Some(Duration::from_millis(200))).expect("read timeout");
    let mut buf = [0u8; 4096];
    while t0.elapsed() < limit {
        match s.read(&mut buf) {
            Ok(0) => return Some(t0.elapsed().as_secs_f64()),
            Ok(_) => {}
            Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {}
            Err(_) => return Some(t0.elapsed().as_secs_f64()),
        }
    }
    None
}

/// `name{reason="..."}`'s value on the server's /metrics.
fn metric(metrics_addr: &str, name: &str, reason: &str) -> f64 {
    let (_, body) = http::get(metrics_addr, "/metrics").expect("scrape /metrics");
    let key = format!("{name}{{reason=\"{reason}\"}} ");
    body.lines()
        .find_map(|l| l.strip_prefix(&key))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("{key}: not on /metrics"))
}

fn request() -> PlanRequest {
    scene_request(&common::fixtures().scenes[0])
}

async fn plan_ok(url: &str) -> f64 {
    let t0 = Instant::now();
    let mut c = PlannerClient::connect(url.to_string()).await.expect("connect");
    c.plan(request()).await.expect("plan");
    t0.elapsed().as_secs_f64()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stalled_handshakes_and_partial_frames_are_closed_within_the_configured_times() {
    let dir = TempDir::new("transport-stall");
    let s = common::start_configured(
        &dir,
        "[transport]\nhandshake_timeout_s = 1.0\nhttp2_keepalive_interval_s = 1.0\nhttp2_keepalive_timeout_s = 1.0\n",
    )
    .await;

    // Half a preface, then silence: closed by the handshake deadline (1 s).
    let mut a = TcpStream::connect(&s.addr).expect("connect");
    a.write_all(&PREFACE[..10]).expect("write");
    let t = closed_after(a, Duration::from_secs(10)).expect("a stalled preface must be closed");
    println!("half a preface: closed after {t:.2} s");
    assert!((0.8..5.0).contains(&t), "closed after {t:.2} s, expected about handshake_timeout_s = 1");
    assert_eq!(metric(&s.metrics_addr, "dap_connections_refused_total", "handshake_timeout"), 1.0);

    // Nothing at all: the same.
    let b = TcpStream::connect(&s.addr).expect("connect");
    let t = closed_after(b, Duration::from_secs(10)).expect("a silent connection must be closed");
    assert!((0.8..5.0).contains(&t), "silent: closed after {t:.2} s");

    // A full preface and SETTINGS, then 5 of a HEADERS frame's 9 header bytes: past the
    // preface, HTTP/2 keepalive closes it (ping every 1 s, unanswered for 1 s).
    let mut c = TcpStream::connect(&s.addr).expect("connect");
    c.write_all(PREFACE).and_then(|_| c.write_all(&EMPTY_SETTINGS)).expect("write");
    c.write_all(&[0, 0, 40, 1, 4]).expect("write");
    let t = closed_after(c, Duration::from_secs(15)).expect("a partial frame must be closed");
    println!("partial frame after the preface: closed after {t:.2} s");
    assert!(t < 8.0, "closed after {t:.2} s, expected within keepalive interval + timeout (2 s) and slack");
    assert_eq!(metric(&s.metrics_addr, "dap_connections_refused_total", "handshake_timeout"), 2.0);

    // The server still plans.
    plan_ok(&s.url()).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_tls_handshake_that_never_starts_is_closed() {
    let pki = common::pki::Pki::new();
    let file = pki.config(false, false);
    let mut text = std::fs::read_to_string(&file).expect("config");
    text = format!("[transport]\nhandshake_timeout_s = 1.0\n{text}");
    std::fs::write(&file, text).expect("write config");
    let s = common::pki::start_tls_with(&pki, &file).await;
    let mut a = TcpStream::connect(&s.addr).expect("connect");
    a.write_all(&[0x16, 0x03, 0x01]).expect("write");
    let t = closed_after(a, Duration::from_secs(10)).expect("a stalled TLS handshake must be closed");
    println!("stalled TLS handshake: closed after {t:.2} s");
    assert!((0.8..5.0).contains(&t), "closed after {t:.2} s");
    assert_eq!(metric(&s.metrics_addr, "dap_connections_refused_total", "handshake_timeout"), 1.0);
    // A real TLS client is still served.
    let ch = pki.channel(&s.addr, false).await.expect("tls connect");
    assert_eq!(common::pki::health(ch).await.expect("health"), 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_past_the_cap_are_closed_and_the_open_ones_served() {
    let dir = TempDir::new("transport-cap");
    let s = common::start_configured(&dir, "[transport]\nmax_connections = 3\nhandshake_timeout_s = 30.0\n").await;
    // start_configured's health check has closed its connection; wait until the slot is free.
    let open = |s: &common::Server| {
        let (_, body) = http::get(&s.metrics_addr, "/metrics").expect("scrape");
        body.lines().find_map(|l| l.strip_prefix("dap_open_connections ")).and_then(|v| v.trim().parse::<f64>().ok())
    };
    let t0 = Instant::now();
    while open(&s) != Some(0.0) {
        assert!(t0.elapsed() < Duration::from_secs(10), "connections did not close: {:?}", open(&s));
        std::thread::sleep(Duration::from_millis(50));
    }
    // One real client holds a connection; two raw ones hold theirs with a valid preface.
    let ch = s.channel().await;
    let mut held = Vec::new();
    for _ in 0..2 {
        let mut c = TcpStream::connect(&s.addr).expect("connect");
        c.write_all(PREFACE).and_then(|_| c.write_all(&EMPTY_SETTINGS)).expect("write");
        held.push(c);
    }
    while open(&s) != Some(3.0) {
        assert!(t0.elapsed() < Duration::from_secs(10), "3 connections not open: {:?}", open(&s));
        std::thread::sleep(Duration::from_millis(50));
    }
    // The fourth is closed at once.
    let d = TcpStream::connect(&s.addr).expect("connect");
    let t = closed_after(d, Duration::from_secs(5)).expect("a connection past the cap must be closed");
    assert!(t < 2.0, "closed after {t:.2} s");
    assert_eq!(metric(&s.metrics_addr, "dap_connections_refused_total", "limit"), 1.0);
    // The open one is still served.
    PlannerClient::new(ch.clone()).plan(request()).await.expect("plan on a connection under the cap");
    // Freed slots take new connections.
    drop(held);
    let t1 = Instant::now();
    while open(&s) != Some(1.0) {
        assert!(t1.elapsed() < Duration::from_secs(10), "slots not freed: {:?}", open(&s));
        std::thread::sleep(Duration::from_millis(50));
    }
    plan_ok(&s.url()).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_thousand_idle_streams_from_one_client_are_capped_and_plan_keeps_answering() {
    const STREAMS: usize = 2000;
    const CAP: usize = 500;
    let dir = TempDir::new("transport-streams");
    let s = common::start_configured(
        &dir,
        &format!(
            "[limits]\nmax_stream_sessions = {CAP}\nmax_stream_sessions_per_connection = {STREAMS}\n\
             stream_idle_timeout_s = 120.0\n[transport]\nmax_concurrent_streams = 4096\n"
        ),
    )
    .await;
    let pid = s.child.id();
    // The normal latency: the median of a few plans on an idle server.
    let mut base = Vec::new();
    for _ in 0..5 {
        base.push(plan_ok(&s.url()).await);
    }
    base.sort_by(f64::total_cmp);
    let base_p50 = base[2];
    let rss0 = common::proc_mib(pid, "VmRSS");

    // One client, one connection, 2,000 PlanStreams that never send a tick (the per-connection
    // cap, 64 by default, is lifted here so that the server-wide one is what refuses).
    let ch = s.channel().await;
    let mut held = Vec::new();
    let (mut ok, mut refused) = (0usize, 0usize);
    for _ in 0..STREAMS {
        let (tx, rx) = tokio::sync::mpsc::channel::<PlanRequest>(1);
        let mut c = PlannerClient::new(ch.clone());
        match c.plan_stream(tokio_stream::wrappers::ReceiverStream::new(rx)).await {
            Ok(r) => {
                ok += 1;
                held.push((tx, r.into_inner()));
            }
            Err(st) => {
                assert_eq!(st.code(), tonic::Code::ResourceExhausted, "{st:?}");
                assert!(st.message().contains("max_stream_sessions"), "the refusal names the cap: {}", st.message());
                refused += 1;
            }
        }
    }
    let rss1 = common::proc_mib(pid, "VmRSS");
    let mut during = Vec::new();
    for _ in 0..5 {
        during.push(plan_ok(&s.url()).await);
    }
    during.sort_by(f64::total_cmp);
    let during_p50 = during[2];
    println!(
        "{STREAMS} idle streams, cap {CAP}: {ok} open, {refused} refused; RSS {rss0:.1} -> {rss1:.1} MiB \
         ({:.1} kB per open stream); Plan p50 {:.1} ms idle, {:.1} ms with the streams open",
        (rss1 - rss0) * 1024.0 / ok.max(1) as f64,
        base_p50 * 1e3,
        during_p50 * 1e3
    );
    assert_eq!(ok, CAP, "exactly the cap is open");
    assert_eq!(refused, STREAMS - CAP);
    assert!(rss1 - rss0 < 256.0, "RSS grew by {:.1} MiB for {ok} idle streams", rss1 - rss0);
    // Generous: the machines are shared; what fails is a server that stalls behind the streams.
    assert!(
        during_p50 < 5.0 * base_p50 + 0.5,
        "Plan p50 {during_p50:.3} s with the streams open, {base_p50:.3} s idle"
    );
    drop(held);
}
