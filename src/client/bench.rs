//! `dap-cli bench`: closed-loop load from a scene list; latency percentiles as the client saw
//! them and the server's own split (ONNX Runtime time against everything else).
use std::sync::Arc;
use std::time::Instant;

use tokio::sync::Mutex;

use crate::proto::planner_client::PlannerClient;
use crate::proto::PlanRequest;

#[derive(Default)]
struct Samples {
    client_s: Vec<f64>,
    total_s: Vec<f64>,
    runtime_s: Vec<f64>,
    queue_s: Vec<f64>,
    batch: Vec<f64>,
}

pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn sorted(mut v: Vec<f64>) -> Vec<f64> {
    v.sort_by(f64::total_cmp);
    v
}

pub async fn run(server: &str, scenes: &str, requests: usize, concurrency: usize, warmup: usize) -> Result<(), String> {
    let reqs: Vec<PlanRequest> = crate::client::read_requests(scenes)?;
    if reqs.is_empty() {
        return Err(format!("{scenes}: no scenes"));
    }
    let ch = tonic::transport::Channel::from_shared(server.to_string())
        .map_err(|e| format!("{server}: {e}"))?
        .connect()
        .await
        .map_err(|e| format!("{server}: {e}"))?;
    let mut c = PlannerClient::new(ch.clone());
    for i in 0..warmup {
        c.plan(reqs[i % reqs.len()].clone()).await.map_err(|e| format!("warm-up: {}", e.message()))?;
    }
    let samples = Arc::new(Mutex::new(Samples::default()));
    let next = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let reqs = Arc::new(reqs);
    let t0 = Instant::now();
    let mut tasks = Vec::new();
    for _ in 0..concurrency.max(1) {
        let (ch, samples, next, reqs) = (ch.clone(), samples.clone(), next.clone(), reqs.clone());
        tasks.push(tokio::spawn(async move {
            let mut c = PlannerClient::new(ch);
            loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                if i >= requests {
                    return Ok::<(), String>(());
                }
                let t = Instant::now();
                let r = c.plan(reqs[i % reqs.len()].clone()).await.map_err(|e| e.message().to_string())?.into_inner();
                let el = t.elapsed().as_secs_f64();
                let tm = r.timing.unwrap_or_default();
                let mut s = samples.lock().await;
                s.client_s.push(el);
                s.total_s.push(tm.total_s);
                s.runtime_s.push(tm.runtime_s);
                s.queue_s.push(tm.queue_s);
                s.batch.push(tm.batch_size as f64);
            }
        }));
    }
    for t in tasks {
        t.await.map_err(|e| e.to_string())??;
    }
    let wall = t0.elapsed().as_secs_f64();
    let s = std::mem::take(&mut *samples.lock().await);
    let n = s.client_s.len() as f64;
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let client = sorted(s.client_s.clone());
    let total = sorted(s.total_s.clone());
    let rt = sorted(s.runtime_s.clone());
    println!("requests {} · concurrency {} · {:.1} plans/s", n, concurrency, n / wall);
    println!(
        "client latency ms: p50 {:.2}  p90 {:.2}  p99 {:.2}  max {:.2}",
        percentile(&client, 0.5) * 1e3,
        percentile(&client, 0.9) * 1e3,
        percentile(&client, 0.99) * 1e3,
        client.last().copied().unwrap_or(f64::NAN) * 1e3
    );
    let (p50_total, p50_rt) = (percentile(&total, 0.5), percentile(&rt, 0.5));
    println!(
        "server ms (p50): total {:.2} · ONNX Runtime {:.2} ({:.0}%) · rest {:.2} · queue {:.2} (mean) · batch {:.2} (mean)",
        p50_total * 1e3,
        p50_rt * 1e3,
        100.0 * p50_rt / p50_total,
        (p50_total - p50_rt) * 1e3,
        mean(&s.queue_s) * 1e3,
        mean(&s.batch)
    );
    Ok(())
}
