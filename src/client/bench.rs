//! `dap-cli bench`: load over real gRPC, either N closed-loop clients or open-loop Poisson
//! arrivals. Reports latency percentiles as the client saw them, throughput, mean batch size
//! and ONNX Runtime's share of the server-side latency.
use std::sync::Arc;
use std::time::{Duration, Instant};

use rand_chacha::ChaCha8Rng;
use rand_core::{RngCore, SeedableRng};
use serde::Serialize;
use tokio::sync::Mutex;

use crate::client::connect::{Authed, Connector};
use crate::proto::planner_client::PlannerClient;
use crate::proto::PlanRequest;

#[derive(Debug, Clone, Copy)]
pub enum Load {
    Closed { clients: usize },
    Poisson { rate: f64, seed: u64 },
}

#[derive(Debug, Default, Serialize)]
pub struct Summary {
    pub load: String,
    pub requests: usize,
    pub errors: usize,
    pub wall_s: f64,
    pub plans_per_s: f64,
    pub latency_ms: Percentiles,
    pub server_total_ms_p50: f64,
    pub runtime_ms_p50: f64,
    /// Mean over requests of ONNX Runtime seconds / client latency.
    pub runtime_fraction_of_latency: f64,
    pub mean_batch_size: f64,
    pub mean_queue_ms: f64,
}

#[derive(Debug, Default, Serialize)]
pub struct Percentiles {
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub max: f64,
}

impl Summary {
    pub fn text(&self) -> String {
        let l = &self.latency_ms;
        format!(
            "{} · {} requests ({} errors) · {:.1} plans/s\nclient latency ms: p50 {:.2}  p90 {:.2}  p99 {:.2}  max {:.2}\nserver ms (p50): total {:.2} · ONNX Runtime {:.2} · ONNX Runtime / latency {:.0}% (mean) · batch {:.2} (mean) · queue {:.2} ms (mean)",
            self.load, self.requests, self.errors, self.plans_per_s, l.p50, l.p90, l.p99, l.max,
            self.server_total_ms_p50, self.runtime_ms_p50, 100.0 * self.runtime_fraction_of_latency,
            self.mean_batch_size, self.mean_queue_ms
        )
    }
}

#[derive(Default)]
struct Samples {
    client_s: Vec<f64>,
    total_s: Vec<f64>,
    runtime_s: Vec<f64>,
    fraction: Vec<f64>,
    queue_s: Vec<f64>,
    batch: Vec<f64>,
    errors: usize,
    /// The first failure, reported when no request succeeded.
    first_error: Option<tonic::Status>,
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

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

type Client = PlannerClient<Authed<tonic::transport::Channel>>;

async fn one(c: &mut Client, req: PlanRequest, samples: &Mutex<Samples>) {
    let t = Instant::now();
    let r = c.plan(req).await;
    let el = t.elapsed().as_secs_f64();
    let mut s = samples.lock().await;
    match r {
        Ok(r) => {
            let tm = r.into_inner().timing.unwrap_or_default();
            s.client_s.push(el);
            s.total_s.push(tm.total_s);
            s.runtime_s.push(tm.runtime_s);
            s.fraction.push(tm.runtime_s / el.max(1e-9));
            s.queue_s.push(tm.queue_s);
            s.batch.push(tm.batch_size as f64);
        }
        Err(e) => {
            s.errors += 1;
            tracing::warn!(code = ?e.code(), "{}", e.message());
            s.first_error.get_or_insert(e);
        }
    }
}

/// `sampling`, when given, replaces every request's sampling options; `conn`: TLS and the token.
pub async fn run(
    server: &str,
    conn: &Connector,
    scenes: &str,
    requests: usize,
    load: Load,
    warmup: usize,
    sampling: Option<crate::proto::SamplingOptions>,
) -> Result<Summary, String> {
    let mut reqs: Vec<PlanRequest> = crate::client::read_requests(scenes)?;
    if let Some(s) = sampling {
        reqs.iter_mut().for_each(|r| r.sampling = Some(s));
    }
    if reqs.is_empty() {
        return Err(format!("{scenes}: no scenes"));
    }
    let ch = conn.authed(conn.channel(server).await?);
    let mut c = PlannerClient::new(ch.clone());
    for i in 0..warmup {
        c.plan(reqs[i % reqs.len()].clone()).await.map_err(|e| format!("{server}: warm-up: {}", conn.explain(&e)))?;
    }
    let samples = Arc::new(Mutex::new(Samples::default()));
    let reqs = Arc::new(reqs);
    let t0 = Instant::now();
    let mut tasks = Vec::new();
    let label = match load {
        Load::Closed { clients } => {
            let next = Arc::new(std::sync::atomic::AtomicUsize::new(0));
            for _ in 0..clients {
                let (ch, samples, next, reqs) = (ch.clone(), samples.clone(), next.clone(), reqs.clone());
                tasks.push(tokio::spawn(async move {
                    let mut c = PlannerClient::new(ch);
                    loop {
                        let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        if i >= requests {
                            return;
                        }
                        one(&mut c, reqs[i % reqs.len()].clone(), &samples).await;
                    }
                }));
            }
            format!("closed loop, {clients} clients")
        }
        Load::Poisson { rate, seed } => {
            // Exponential inter-arrival times; each arrival is its own task (open loop).
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut at = 0.0f64;
            for i in 0..requests {
                let u = ((rng.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64;
                at += -u.ln() / rate;
                let (ch, samples, reqs) = (ch.clone(), samples.clone(), reqs.clone());
                let when = t0 + Duration::from_secs_f64(at);
                tasks.push(tokio::spawn(async move {
                    tokio::time::sleep_until(when.into()).await;
                    let mut c = PlannerClient::new(ch);
                    one(&mut c, reqs[i % reqs.len()].clone(), &samples).await;
                }));
            }
            format!("open loop, Poisson {rate:.1} req/s")
        }
    };
    for t in tasks {
        t.await.map_err(|e| e.to_string())?;
    }
    let wall = t0.elapsed().as_secs_f64();
    let s = std::mem::take(&mut *samples.lock().await);
    if let (true, Some(e)) = (s.client_s.is_empty(), &s.first_error) {
        return Err(format!("{server}: every request failed ({}), the first: {}", s.errors, conn.explain(e)));
    }
    let client = sorted(s.client_s.clone());
    let ms = |q| percentile(&client, q) * 1e3;
    Ok(Summary {
        load: label,
        requests: s.client_s.len(),
        errors: s.errors,
        wall_s: wall,
        plans_per_s: s.client_s.len() as f64 / wall,
        latency_ms: Percentiles {
            p50: ms(0.5),
            p90: ms(0.9),
            p99: ms(0.99),
            max: client.last().copied().unwrap_or(f64::NAN) * 1e3,
        },
        server_total_ms_p50: percentile(&sorted(s.total_s), 0.5) * 1e3,
        runtime_ms_p50: percentile(&sorted(s.runtime_s), 0.5) * 1e3,
        runtime_fraction_of_latency: mean(&s.fraction),
        mean_batch_size: mean(&s.batch),
        mean_queue_ms: mean(&s.queue_s) * 1e3,
    })
}
