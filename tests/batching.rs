//! Batching across scenes, batch invariance, overload and deadlines, on the real server.
mod common;

use std::time::Duration;

use common::*;
use dap::proto::planner_client::PlannerClient;
use dap::proto::{PlanRequest, PlanResponse, SamplingOptions};
use tonic::Code;

fn tokens(r: &PlanResponse) -> (Vec<u32>, Vec<Vec<u32>>, Vec<Vec<u32>>) {
    let a = r.trajectory.as_ref().map(|t| t.action_tokens.clone()).unwrap_or_default();
    let v = r.bev_forecast.iter().map(|f| f.tokens.clone()).collect();
    let c = r.candidates.iter().map(|c| c.action_tokens.clone()).collect();
    (a, v, c)
}

/// 64 requests over the fixture scenes: greedy, seeded sampling, and K = 3 candidates.
fn requests() -> Vec<PlanRequest> {
    let fx = fixtures();
    (0..64)
        .map(|i| {
            let mut r = scene_request(&fx.scenes[i % fx.scenes.len()]);
            r.scene_id = format!("{}-{i}", r.scene_id);
            r.return_bev_forecast = true;
            r.sampling = match i % 3 {
                0 => None,
                1 => Some(SamplingOptions {
                    temperature: 1.0,
                    top_k: 20,
                    top_p: 0.95,
                    seed: 100 + i as u64,
                    num_samples: 1,
                    ..Default::default()
                }),
                _ => Some(SamplingOptions {
                    temperature: 0.8,
                    top_k: 0,
                    top_p: 0.0,
                    seed: 7 + i as u64,
                    num_samples: 3,
                    ..Default::default()
                }),
            };
            r
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn concurrent_requests_batch_and_match_their_solo_runs() {
    let server = start(&model_dir(), &[]).await;
    let ch = server.channel().await;
    let reqs = requests();
    // Solo: one at a time, each in a batch of its own.
    let mut c = PlannerClient::new(ch.clone());
    let mut solo = Vec::new();
    for r in &reqs {
        let resp = c.plan(r.clone()).await.expect("solo").into_inner();
        solo.push(tokens(&resp));
    }
    // Then all of them, each arriving at a random time over 0.6 s (a fixed-seed LCG), so that
    // requests join while others are decoding and share calls with rows at other steps.
    let mut lcg = 0x2545_f491_4f6c_dd1du64;
    let mut tasks = Vec::new();
    for r in reqs.iter().cloned() {
        lcg = lcg.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
        let delay = Duration::from_millis((lcg >> 33) % 600);
        let ch = ch.clone();
        tasks.push(tokio::spawn(async move {
            tokio::time::sleep(delay).await;
            PlannerClient::new(ch).plan(r).await.map(|r| r.into_inner())
        }));
    }
    let (mut max_rows, mut mixed) = (0, 0);
    let mut ids = std::collections::HashSet::new();
    for (i, t) in tasks.into_iter().enumerate() {
        let resp = t.await.expect("join").expect("concurrent plan");
        let timing = resp.timing.expect("timing");
        max_rows = max_rows.max(timing.batch_size);
        mixed += u32::from(timing.mixed_step_calls > 0);
        ids.insert(timing.batch_id);
        assert_eq!(tokens(&resp), solo[i], "{}: tokens differ from its solo run", reqs[i].scene_id);
    }
    assert!(max_rows > 1, "no call of more than 1 row (max {max_rows})");
    assert!(ids.len() > 1 && ids.len() < 64, "{} batches for 64 requests", ids.len());
    // The point of the test: rows at different steps shared calls, and still matched.
    assert!(mixed > 0, "no plan shared a call with rows at another step");
    let metrics = scrape(&server.metrics_addr);
    let mixed_calls = metrics
        .lines()
        .find_map(|l| l.strip_prefix("dap_planner_mixed_calls_total "))
        .and_then(|v| v.trim().parse::<f64>().ok())
        .unwrap_or(0.0);
    assert!(mixed_calls > 0.0, "dap_planner_mixed_calls_total is {mixed_calls}");
    eprintln!(
        "64 requests at random times: {} batches, calls of up to {max_rows} rows, {mixed} plans in \
         {mixed_calls} mixed-step calls",
        ids.len()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn full_queue_answers_resource_exhausted_and_keeps_serving() {
    let dir = TempDir::new("batching-q");
    let server = start_configured(
        &dir,
        "[scheduler]\nmax_batch_size = 1\nmax_inflight_rows = 1\nmax_queue_size = 2\n[limits]\nmax_num_samples = 1\n",
    )
    .await;
    let ch = server.channel().await;
    let good = scene_request(&fixtures().scenes[0]);
    let mut tasks = Vec::new();
    for _ in 0..24 {
        let (ch, r) = (ch.clone(), good.clone());
        tasks.push(tokio::spawn(async move { PlannerClient::new(ch).plan(r).await.map(|_| ()) }));
    }
    let (mut ok, mut exhausted) = (0, 0);
    for t in tasks {
        match t.await.expect("join") {
            Ok(()) => ok += 1,
            Err(e) if e.code() == Code::ResourceExhausted => exhausted += 1,
            Err(e) => panic!("unexpected {e:?}"),
        }
    }
    assert!(exhausted > 0 && ok > 0, "ok {ok}, exhausted {exhausted}");
    let r = PlannerClient::new(ch).plan(good).await.expect("served after overload");
    assert_eq!(r.into_inner().trajectory.map(|t| t.points.len()), Some(8));
}

/// Sends `n` copies of `req` at once; counts the plans and the RESOURCE_EXHAUSTED answers (whose
/// messages it keeps); any other answer fails the test.
async fn burst(ch: &tonic::transport::Channel, req: &PlanRequest, n: usize) -> (usize, Vec<String>) {
    let tasks: Vec<_> = (0..n)
        .map(|_| {
            let (ch, r) = (ch.clone(), req.clone());
            tokio::spawn(async move { PlannerClient::new(ch).plan(r).await.map(|_| ()) })
        })
        .collect();
    let (mut ok, mut exhausted) = (0, Vec::new());
    for t in tasks {
        match t.await.expect("join") {
            Ok(()) => ok += 1,
            Err(e) if e.code() == Code::ResourceExhausted => exhausted.push(e.message().to_string()),
            Err(e) => panic!("unexpected {e:?}"),
        }
    }
    (ok, exhausted)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn admission_weighs_requests_by_their_rows() {
    // Room for 64 requests but only 16 queued rows; one batch of 16 rows at a time.
    let dir = TempDir::new("batching-rows");
    let server = start_configured(
        &dir,
        "[scheduler]\nbatching = \"wave\"\nmax_batch_size = 16\nmax_inflight_rows = 16\nmax_queue_size = 64\n\
         max_queue_rows = 16\n[limits]\nmax_num_samples = 16\n",
    )
    .await;
    let ch = server.channel().await;
    let one = scene_request(&fixtures().scenes[0]);
    // Eight requests of one row each never fill 16 queued rows: all are planned.
    let (ok, exhausted) = burst(&ch, &one, 8).await;
    assert_eq!((ok, exhausted.len()), (8, 0), "single-row burst: {exhausted:?}");
    // Eight requests of 16 rows each: while one is planned, one more fits the queue, the others
    // are refused at once, naming the rows, though the request count is far below its cap.
    let mut sixteen = one.clone();
    sixteen.sampling = Some(SamplingOptions { temperature: 1.0, num_samples: 16, seed: 7, ..Default::default() });
    let (ok, exhausted) = burst(&ch, &sixteen, 8).await;
    assert!(ok >= 1 && !exhausted.is_empty(), "16-row burst: {ok} planned, {} refused", exhausted.len());
    for m in &exhausted {
        assert!(m.contains("this request has 16 rows") && m.contains("16 rows)"), "{m}");
    }
    // Nothing stays stuck: the queue serves again.
    let (ok, _) = burst(&ch, &sixteen, 1).await;
    assert_eq!(ok, 1, "a 16-row request after the burst");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn short_deadlines_expire_and_free_capacity() {
    let dir = TempDir::new("batching-d");
    let server = start_configured(
        &dir,
        "[scheduler]\nmax_batch_size = 1\nmax_inflight_rows = 1\nmax_queue_size = 64\n[limits]\nmax_num_samples = 1\n",
    )
    .await;
    let ch = server.channel().await;
    let good = scene_request(&fixtures().scenes[1]);
    let mut tasks = Vec::new();
    for i in 0..16 {
        let (ch, mut r) = (ch.clone(), good.clone());
        let deadline = i % 2 == 1;
        r.scene_id = format!("d{i}");
        tasks.push(tokio::spawn(async move {
            let mut req = tonic::Request::new(r);
            if deadline {
                // The header alone, as any gRPC client sends it; tonic's client would also
                // enforce it locally and could answer CANCELLED itself before the reply lands.
                req.metadata_mut().insert("grpc-timeout", tonic::metadata::MetadataValue::from_static("50m"));
            }
            (deadline, PlannerClient::new(ch).plan(req).await.map(|r| r.into_inner()))
        }));
    }
    let (mut expired, mut served) = (0, 0);
    for t in tasks {
        match t.await.expect("join") {
            (true, Err(e)) => {
                // The server answers DEADLINE_EXCEEDED shortly before the deadline; on a loaded
                // machine tonic's client-side timer can still fire first and report CANCELLED
                // "Timeout expired" locally. Anything else is a bug.
                let local = e.code() == Code::Cancelled && e.message() == "Timeout expired";
                assert!(e.code() == Code::DeadlineExceeded || local, "{e:?}");
                expired += 1;
            }
            (_, Ok(r)) => {
                assert_eq!(r.trajectory.map(|t| t.points.len()), Some(8));
                served += 1;
            }
            (false, Err(e)) => panic!("a request without a deadline failed: {e:?}"),
        }
    }
    // 16 plans of ~30 ms in one lane of one row: most 50 ms requests cannot make it, and every
    // request without a deadline is served.
    assert!(expired >= 4, "only {expired} expired");
    assert!(served >= 8, "served {served}");
    // Every expired request was dropped by the server and counted: as a deadline when the
    // server answered, as cancelled when the client gave up first.
    let metrics = scrape(&server.metrics_addr);
    let count = |reason: &str| -> f64 {
        let key = format!("dap_rejected_total{{reason=\"{reason}\"}} ");
        metrics.lines().find_map(|l| l.strip_prefix(&key)).and_then(|v| v.trim().parse().ok()).unwrap_or(0.0)
    };
    let dropped = count("deadline") + count("cancelled");
    assert!(dropped >= expired as f64, "server counted {dropped} dropped for {expired} expired");
    assert!(count("deadline") >= 1.0, "no DEADLINE_EXCEEDED answered by the server");
}

/// The server's /metrics text (`common::http`).
fn scrape(addr: &str) -> String {
    let (code, text) = http::get(addr, "/metrics").expect("GET /metrics");
    assert_eq!(code, 200, "GET /metrics");
    text
}
