//! The request queue and batch formation. A bounded queue feeds executor lanes, each a
//! dedicated OS thread (never a tokio worker) that owns its ONNX Runtime sessions. A lane takes
//! up to `max_batch_size` rows, waiting up to `max_queue_delay` only while a full batch cannot
//! be formed (Triton's dynamic batcher). A full queue answers RESOURCE_EXHAUSTED at once.
//! Expired and abandoned requests are dropped before they reach the engine.
use std::collections::VecDeque;
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

use crate::config::SchedulerConfig;
use crate::engine::graphs::SessionOptions;
use crate::engine::{Executor, Model, PlanInput, PlanOutput};
use crate::error::{ModelError, PlanError};
use crate::metrics::Metrics;
use crate::post_tune::PostTuneConfig;

/// What a lane hands back: the plan and the seconds it waited in the queue.
pub type PlanReply = Result<(PlanOutput, f64), PlanError>;

struct Job {
    input: PlanInput,
    enqueued: Instant,
    deadline: Option<Instant>,
    reply: oneshot::Sender<PlanReply>,
}

impl Job {
    fn rows(&self) -> usize {
        self.input.num_samples.max(1)
    }
}

struct Queue {
    jobs: VecDeque<Job>,
    closed: bool,
}

struct Shared {
    queue: Mutex<Queue>,
    next_batch_id: std::sync::atomic::AtomicU64,
    ready: Condvar,
    cfg: SchedulerConfig,
    metrics: Arc<Metrics>,
}

#[derive(Clone)]
pub struct Scheduler {
    shared: Arc<Shared>,
}

impl Scheduler {
    /// Opens one executor (its own sessions) per lane and starts the lane threads.
    pub fn start(
        model: Arc<Model>,
        env: &ort::environment::Environment,
        cfg: SchedulerConfig,
        post_tune: PostTuneConfig,
        metrics: Arc<Metrics>,
    ) -> Result<Self, ModelError> {
        let opt = SessionOptions { intra_threads: cfg.intra_threads, spinning: cfg.spinning };
        let mut executors = Vec::with_capacity(cfg.lanes);
        for _ in 0..cfg.lanes {
            let mut ex = Executor::open(&model, env, &opt)?;
            ex.graphs.metrics = Some(metrics.clone());
            executors.push(ex);
        }
        let shared = Arc::new(Shared {
            queue: Mutex::new(Queue { jobs: VecDeque::new(), closed: false }),
            next_batch_id: std::sync::atomic::AtomicU64::new(1),
            ready: Condvar::new(),
            cfg,
            metrics,
        });
        for (i, ex) in executors.into_iter().enumerate() {
            let (sh, m, pt) = (shared.clone(), model.clone(), post_tune.clone());
            std::thread::Builder::new()
                .name(format!("dap-lane-{i}"))
                .spawn(move || lane(sh, m, ex, pt))
                .map_err(|e| ModelError::file(&model.dir, format!("cannot start executor lane: {e}")))?;
        }
        Ok(Self { shared })
    }

    /// Queues one scene and waits for its plan.
    pub async fn submit(&self, input: PlanInput, deadline: Option<Instant>) -> PlanReply {
        let (tx, rx) = oneshot::channel();
        {
            let mut q = self.shared.queue.lock().map_err(|_| PlanError::Internal("scheduler lock poisoned".into()))?;
            if q.closed {
                return Err(PlanError::Unavailable("server is shutting down".into()));
            }
            if q.jobs.len() >= self.shared.cfg.max_queue_size {
                self.shared.metrics.rejected.with_label_values(&["overloaded"]).inc();
                return Err(PlanError::Overloaded(format!("queue full ({} requests)", q.jobs.len())));
            }
            q.jobs.push_back(Job { input, enqueued: Instant::now(), deadline, reply: tx });
            self.shared.metrics.queue_depth.set(q.jobs.len() as i64);
        }
        self.shared.ready.notify_one();
        let wait = async { rx.await.unwrap_or_else(|_| Err(PlanError::Internal("executor lane stopped".into()))) };
        match deadline {
            Some(d) => match tokio::time::timeout_at(d.into(), wait).await {
                Ok(r) => r,
                Err(_) => {
                    self.shared.metrics.rejected.with_label_values(&["deadline"]).inc();
                    Err(PlanError::DeadlineExceeded("while queued or planning".into()))
                }
            },
            None => wait.await,
        }
    }

    /// Stops accepting work; queued jobs are still served.
    pub fn close(&self) {
        if let Ok(mut q) = self.shared.queue.lock() {
            q.closed = true;
        }
        self.shared.ready.notify_all();
    }
}

/// Takes the next batch: blocks for a first job, then waits for more only while the batch is
/// not full and the oldest job has waited less than max_queue_delay.
fn next_batch(sh: &Shared) -> Option<Vec<Job>> {
    let max_rows = sh.cfg.max_batch_size;
    let delay = Duration::from_millis(sh.cfg.max_queue_delay_ms);
    let mut q = sh.queue.lock().ok()?;
    loop {
        drop_dead(&mut q.jobs, &sh.metrics);
        if !q.jobs.is_empty() {
            let rows: usize = q.jobs.iter().map(Job::rows).sum();
            let oldest = q.jobs.front().map(|j| j.enqueued.elapsed()).unwrap_or_default();
            if rows >= max_rows || oldest >= delay || q.closed {
                break;
            }
            let (g, _) = sh.ready.wait_timeout(q, delay - oldest).ok()?;
            q = g;
            continue;
        }
        if q.closed {
            return None;
        }
        q = sh.ready.wait(q).ok()?;
    }
    let mut batch = Vec::new();
    let mut rows = 0;
    while let Some(j) = q.jobs.front() {
        if !batch.is_empty() && rows + j.rows() > max_rows {
            break;
        }
        rows += j.rows();
        batch.extend(q.jobs.pop_front());
    }
    sh.metrics.queue_depth.set(q.jobs.len() as i64);
    Some(batch)
}

/// Removes jobs whose deadline passed or whose caller went away.
fn drop_dead(jobs: &mut VecDeque<Job>, metrics: &Metrics) {
    let now = Instant::now();
    jobs.retain(|j| {
        if j.reply.is_closed() {
            metrics.rejected.with_label_values(&["cancelled"]).inc();
            return false;
        }
        if j.deadline.is_some_and(|d| d <= now) {
            // The waiting caller answers DEADLINE_EXCEEDED itself (and counts it).
            return false;
        }
        true
    });
}

fn lane(sh: Arc<Shared>, model: Arc<Model>, mut ex: Executor, pt: PostTuneConfig) {
    while let Some(mut batch) = next_batch(&sh) {
        drop_dead_batch(&mut batch, &sh.metrics);
        if batch.is_empty() {
            continue;
        }
        let start = Instant::now();
        let batch_id = sh.next_batch_id.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let queue_s: Vec<f64> = batch.iter().map(|j| (start - j.enqueued).as_secs_f64()).collect();
        for q in &queue_s {
            sh.metrics.queue_wait.observe(*q);
        }
        let inputs: Vec<PlanInput> = batch.iter().map(|j| j.input.clone()).collect();
        let result = ex.plan(&model, &inputs, &pt);
        tracing::debug!(batch_id, scenes = inputs.len(), seconds = start.elapsed().as_secs_f64(), "batch done");
        match result {
            Ok(outs) => {
                if let Some(o) = outs.first() {
                    let t = &o.timing;
                    sh.metrics.batch_size.observe(t.batch_size as f64);
                    sh.metrics.stage_duration.with_label_values(&["encode"]).observe(t.encode_s);
                    sh.metrics.stage_duration.with_label_values(&["prefill"]).observe(t.prefill_s);
                    sh.metrics.stage_duration.with_label_values(&["decode"]).observe(t.decode_s - t.prefill_s);
                    sh.metrics.forward_calls.inc_by(t.forward_calls as u64);
                    let per_row = (model.layout.m + 1) * model.layout.t;
                    sh.metrics.tokens_decoded.inc_by((per_row as u64) * t.batch_size as u64);
                }
                for ((job, mut out), q) in batch.into_iter().zip(outs).zip(queue_s) {
                    out.timing.batch_id = batch_id;
                    sh.metrics.stage_duration.with_label_values(&["post_tune"]).observe(out.timing.post_tune_s);
                    let _ = job.reply.send(Ok((out, q)));
                }
            }
            Err(e) => {
                tracing::error!(error = %e, rows = batch.len(), "batch failed");
                for job in batch {
                    let _ = job.reply.send(Err(PlanError::Internal(e.clone())));
                }
            }
        }
    }
}

fn drop_dead_batch(batch: &mut Vec<Job>, metrics: &Metrics) {
    let mut q: VecDeque<Job> = batch.drain(..).collect();
    drop_dead(&mut q, metrics);
    batch.extend(q);
}
