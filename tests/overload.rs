//! Overload on loopback, bounded in time: the real server's capacity is measured closed-loop,
//! then 10× that rate is offered open-loop for 30 s. The server must stay up, reject only with
//! RESOURCE_EXHAUSTED, keep the accepted requests' p99 within what its bounded queue implies,
//! give its memory back and serve at half its capacity again within 1 s of the accepted backlog
//! and one batch being served once the load stops.
mod common;

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::*;
use dap::proto::planner_client::PlannerClient;
use dap::proto::PlanRequest;
use tonic::transport::Channel;
use tonic::Code;

const QUEUE: usize = 16;
const INFLIGHT: usize = 16;
const CLIENT_TIMEOUT: Duration = Duration::from_secs(10);
const OVERLOAD: Duration = Duration::from_secs(30);
/// How long a closed-loop client waits after a RESOURCE_EXHAUSTED before it sends again.
/// `dap-cli score` backs off 50 ms first, doubling; clients that resend at once, in a tight
/// loop, spend the 2 cores this test shares with the server on rejections (measured: 6,612
/// rejections in 1.7 s from 16 such clients, which slowed the backlog's drain, and the
/// recovery, several-fold on a slower machine).
const REJECT_BACKOFF: Duration = Duration::from_millis(20);
/// How far above its baseline the server's RSS may stay once the load is gone. Measured with
/// every thread on one malloc arena (src/memory.rs): +0.9 to +1.3 MiB in 4 runs. With glibc's
/// default arenas it was −5 to +20 MiB, and +32.4 MiB once on a slower machine: a thread
/// arena's free top chunk is not trimmed; a bound of 16 MiB fails on that.
const RSS_RETURN_MIB: u64 = 16;

/// VmRSS of a process, in bytes.
fn rss(pid: u32) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    let kb = s
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok());
    kb.expect("VmRSS in /proc/<pid>/status") * 1024
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn mib(b: u64) -> f64 {
    b as f64 / (1 << 20) as f64
}

/// What a reply says; a client-side timeout ("Timeout expired") counts as a deadline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Reply {
    Ok,
    Rejected,
    Deadline,
    Other(Code),
}

async fn plan(ch: Channel, req: PlanRequest) -> (f64, Reply) {
    let mut r = tonic::Request::new(req);
    r.set_timeout(CLIENT_TIMEOUT);
    let t0 = Instant::now();
    let reply = match PlannerClient::new(ch).plan(r).await {
        Ok(_) => Reply::Ok,
        Err(e) if e.code() == Code::ResourceExhausted => Reply::Rejected,
        Err(e) if e.code() == Code::DeadlineExceeded => Reply::Deadline,
        Err(e) if e.code() == Code::Cancelled && e.message().contains("Timeout expired") => Reply::Deadline,
        Err(e) => Reply::Other(e.code()),
    };
    (t0.elapsed().as_secs_f64(), reply)
}

/// `clients` closed loops for `dur`; the completion times (s from the start) and latencies of
/// the successful requests, and the time and kind of every other reply. After a rejection a
/// client waits [`REJECT_BACKOFF`] before it sends again.
async fn closed_loop(
    chs: &[Channel],
    reqs: &[PlanRequest],
    clients: usize,
    dur: Duration,
) -> (Vec<(f64, f64)>, Vec<(f64, Reply)>) {
    let t0 = Instant::now();
    let tasks: Vec<_> = (0..clients)
        .map(|i| {
            let (ch, reqs) = (chs[i % chs.len()].clone(), reqs.to_vec());
            tokio::spawn(async move {
                let (mut ok, mut other, mut n) = (Vec::new(), Vec::new(), i);
                while t0.elapsed() < dur {
                    let (lat, reply) = plan(ch.clone(), reqs[n % reqs.len()].clone()).await;
                    n += 1;
                    match reply {
                        Reply::Ok => ok.push((t0.elapsed().as_secs_f64(), lat)),
                        r => {
                            other.push((t0.elapsed().as_secs_f64(), r));
                            if r == Reply::Rejected {
                                tokio::time::sleep(REJECT_BACKOFF).await;
                            }
                        }
                    }
                }
                (ok, other)
            })
        })
        .collect();
    let (mut ok, mut other) = (Vec::new(), Vec::new());
    for t in tasks {
        let (o, e) = t.await.expect("client task");
        ok.extend(o);
        other.extend(e);
    }
    (ok, other)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ten_times_capacity_is_shed_with_resource_exhausted_and_the_server_recovers() {
    let (mut cmd, pending) = server_command(&model_dir(), &[]);
    cmd.env("DAP_SCHEDULER__MAX_QUEUE_SIZE", QUEUE.to_string())
        .env("DAP_SCHEDULER__MAX_INFLIGHT_ROWS", INFLIGHT.to_string())
        .env("DAP_SCHEDULER__MAX_BATCH_SIZE", "16");
    let child = cmd.stdout(std::process::Stdio::null()).stderr(std::process::Stdio::inherit()).spawn().expect("spawn");
    let mut server = pending.serving(child).await;
    let pid = server.child.id();
    let mut chs = Vec::new();
    for _ in 0..4 {
        chs.push(server.channel().await);
    }
    let reqs: Vec<PlanRequest> = fixtures().scenes.iter().map(scene_request).collect();

    // Warm up with more clients than the queue and the rows in flight hold, so that the
    // largest batches have run (ONNX Runtime's arena keeps what the largest shapes took),
    // then the baseline memory.
    let _ = closed_loop(&chs, &reqs, 2 * (QUEUE + INFLIGHT), Duration::from_secs(2)).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let rss_before = rss(pid);

    // Capacity: closed loop with as many clients as a batch has rows.
    let cap_dur = Duration::from_secs(3);
    let (ok, other) = closed_loop(&chs, &reqs, 16, cap_dur).await;
    assert!(other.is_empty(), "closed-loop phase saw errors {other:?}");
    let capacity = ok.len() as f64 / cap_dur.as_secs_f64();
    let mut closed: Vec<f64> = ok.iter().map(|o| o.1).collect();
    closed.sort_by(f64::total_cmp);
    let service_s = 1.0 / capacity;
    assert!(capacity > 1.0, "capacity {capacity:.1} req/s");

    // 10× capacity, open loop: requests are sent on schedule whatever the replies do.
    let rate = 10.0 * capacity;
    let results: Arc<Mutex<Vec<(f64, Reply)>>> = Arc::default();
    let peak = Arc::new(std::sync::atomic::AtomicU64::new(rss_before));
    let sampler = {
        let peak = peak.clone();
        tokio::spawn(async move {
            loop {
                peak.fetch_max(rss(pid), std::sync::atomic::Ordering::Relaxed);
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        })
    };
    let t0 = Instant::now();
    let mut tasks = Vec::new();
    let mut sent = 0usize;
    while t0.elapsed() < OVERLOAD {
        let due = t0 + Duration::from_secs_f64(sent as f64 / rate);
        tokio::time::sleep_until(due.into()).await;
        let (ch, req, results) = (chs[sent % chs.len()].clone(), reqs[sent % reqs.len()].clone(), results.clone());
        tasks.push(tokio::spawn(async move {
            let r = plan(ch, req).await;
            results.lock().unwrap_or_else(|p| p.into_inner()).push(r);
        }));
        sent += 1;
    }
    let offered = sent as f64 / t0.elapsed().as_secs_f64();

    // Recovery: closed loop again from the moment the load stops; the first 0.5 s window at
    // half the capacity or better must start within 1 s. Until the backlog the server had
    // accepted is served, these clients are rejected too.
    // A recovering client's first reply comes one batch after it is admitted, so the bound
    // below is 1 s past the accepted backlog's drain plus one batch (the closed-loop p50).
    // The loop runs long enough for every window the bound allows to be complete.
    let drain = (QUEUE + INFLIGHT) as f64 * service_s;
    let batch_s = quantile(&closed, 0.5);
    let rec_bound = 1.0 + drain + batch_s;
    let after_dur = (rec_bound + 0.5).max(3.0);
    let (after, after_other) = closed_loop(&chs, &reqs, 16, Duration::from_secs_f64(after_dur)).await;
    for t in tasks {
        t.await.expect("open-loop task");
    }
    let times: Vec<f64> = after.iter().map(|o| o.0).collect();
    let recovered_at = (0..)
        .map(|i| i as f64 * 0.05)
        .take_while(|w| w + 0.5 <= after_dur + 1e-9)
        .find(|w| times.iter().filter(|t| **t >= *w && **t < *w + 0.5).count() as f64 >= 0.5 * capacity * 0.5);

    tokio::time::sleep(Duration::from_secs(2)).await;
    sampler.abort();
    let rss_after = rss(pid);
    let rss_peak = peak.load(std::sync::atomic::Ordering::Relaxed).max(rss_after);

    let results = results.lock().unwrap_or_else(|p| p.into_inner()).clone();
    let mut accepted: Vec<f64> = results.iter().filter(|r| r.1 == Reply::Ok).map(|r| r.0).collect();
    accepted.sort_by(f64::total_cmp);
    let rejected = results.iter().filter(|r| r.1 == Reply::Rejected).count();
    let late = results.iter().filter(|r| r.1 == Reply::Deadline).count();
    let unexpected: Vec<Reply> = results.iter().map(|r| r.1).filter(|r| matches!(r, Reply::Other(_))).collect();
    let (p50, p99) = (quantile(&accepted, 0.5), quantile(&accepted, 0.99));
    // A request accepted at the back of a full queue waits for the queue and the rows in flight
    // ahead of it, each served at the measured per-request time; then its own batch. Margin 2×.
    let bound = 2.0 * ((QUEUE + INFLIGHT) as f64 * service_s + quantile(&closed, 0.99));
    eprintln!(
        "overload: capacity {capacity:.1} req/s (closed loop, 16 clients, p50 {:.1} ms, p99 {:.1} ms, service {:.1} ms/req)",
        quantile(&closed, 0.5) * 1e3,
        quantile(&closed, 0.99) * 1e3,
        service_s * 1e3
    );
    eprintln!(
        "overload: offered {offered:.1} req/s for {} s ({sent} requests, {:.1}x capacity): accepted {} ({:.1} req/s), rejected RESOURCE_EXHAUSTED {rejected}, deadline {late}, other {}",
        OVERLOAD.as_secs(),
        offered / capacity,
        accepted.len(),
        accepted.len() as f64 / OVERLOAD.as_secs_f64(),
        unexpected.len()
    );
    eprintln!("overload: accepted p50 {:.1} ms, p99 {:.1} ms (bound {:.1} ms)", p50 * 1e3, p99 * 1e3, bound * 1e3);
    eprintln!(
        "overload: RSS before {:.1} MiB, peak {:.1} MiB, after {:.1} MiB; recovered at {recovered_at:?} s after the load stopped (bound {rec_bound:.2} s; {} ok, {} rejected while the backlog drained, the last at {:.2} s)",
        mib(rss_before),
        mib(rss_peak),
        mib(rss_after),
        after.len(),
        after_other.len(),
        after_other.iter().map(|o| o.0).fold(0.0, f64::max)
    );

    assert!(server.child.try_wait().expect("wait").is_none(), "the server exited under load");
    assert!(
        offered >= 5.0 * capacity,
        "the client offered only {offered:.1} req/s against a capacity of {capacity:.1}"
    );
    assert!(unexpected.is_empty(), "replies other than OK, RESOURCE_EXHAUSTED and deadlines: {unexpected:?}");
    assert_eq!(late, 0, "accepted requests ran past the {CLIENT_TIMEOUT:?} client deadline");
    assert!(rejected > 0, "10x capacity was not shed");
    assert!(!accepted.is_empty(), "nothing was served under overload");
    assert!(p99 <= bound, "accepted p99 {p99:.3} s exceeds the queue bound {bound:.3} s");
    let rec = recovered_at.unwrap_or(f64::INFINITY);
    // Within 1 s once the backlog the server had accepted (queue + rows in flight) is served
    // and one batch has run: at a low capacity the backlog alone takes longer than 1 s, and a
    // batch of 16 close to 1 s.
    assert!(
        rec <= rec_bound,
        "throughput did not recover within 1 s after the {drain:.2} s backlog and a {batch_s:.2} s batch (at {rec} s)"
    );
    let bad_after: Vec<_> = after_other.iter().filter(|o| o.1 != Reply::Rejected || o.0 > rec + 0.5).collect();
    assert!(bad_after.is_empty(), "after the load: replies other than OK, or rejections after recovery: {bad_after:?}");
    // Bounded memory: the queue caps what is held, and it is given back afterwards.
    assert!(rss_peak <= rss_before + (256 << 20), "RSS grew from {} to {} MiB", mib(rss_before), mib(rss_peak));
    // Given back once the load is gone: ONNX Runtime's arena is off by default (it would keep
    // the largest batches' memory) and the lanes trim the heap when idle, so the RSS returns to
    // within RSS_RETURN_MIB of its baseline (docs/RELIABILITY.md, "Overload").
    assert!(rss_after <= rss_peak, "RSS kept growing after the load: {} MiB", mib(rss_after));
    assert!(
        rss_after <= rss_before + (RSS_RETURN_MIB << 20),
        "RSS did not return near its baseline: {:.1} MiB before, {:.1} MiB after (allowed +{RSS_RETURN_MIB} MiB)",
        mib(rss_before),
        mib(rss_after)
    );
    let mut c = PlannerClient::new(server.channel().await);
    c.plan(reqs[0].clone()).await.expect("a plan after the overload");
}
