//! The request queue and the executor lanes.
//!
//! A bounded queue (full → RESOURCE_EXHAUSTED at once, never blocking) feeds lanes, each a
//! dedicated OS thread (never a tokio worker) owning its ONNX Runtime sessions and its pool of
//! rows in flight (`engine::decode::Pool`). An idle lane takes up to `max_batch_size` rows,
//! waiting up to `max_queue_delay` only while a full batch cannot be formed (Triton's dynamic
//! batcher). Each lane step is one planner call over every row in its pool, whatever their
//! steps. In `continuous` mode a busy lane admits newly queued requests between calls (up to
//! `max_inflight_rows`), and they join the very next call; in `wave` mode it admits only when
//! idle. Requests whose deadline passed or whose caller went away are dropped from the queue
//! and from the pool, freeing their rows.
//!
//! A watchdog thread (`watchdog`) replaces a lane whose thread ended or whose engine call hung
//! past `scheduler.call_timeout_s`; `Scheduler::ready_lanes` tells how many lanes take work.
mod queue;
mod watchdog;

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::Arc;
use std::time::Instant;

use tokio::sync::watch;

use crate::config::{BatchingMode, SchedulerConfig};
use crate::engine::graphs::SessionOptions;
use crate::engine::{fault, CandidateConfig, EngineError, Executor, InFlight, Model, PlanInput, PlanOutput};
use crate::error::{ModelError, PlanError};
use crate::metrics::Metrics;
use crate::post_tune::PostTuneConfig;
use queue::{Job, Shared};
use watchdog::{Opener, Slot, Watched};

/// What a lane hands back: the plan and the seconds it waited in the queue.
pub type PlanReply = Result<(PlanOutput, f64), PlanError>;

#[derive(Clone)]
pub struct Scheduler {
    shared: Arc<Shared>,
}

/// Settings the lanes apply after decoding.
#[derive(Debug, Clone, Default)]
pub struct Finishing {
    pub post_tune: PostTuneConfig,
    pub candidates: CandidateConfig,
}

impl Scheduler {
    /// Opens one executor (its own sessions) per lane and starts the lane threads and their
    /// watchdog.
    pub fn start(
        model: Arc<Model>,
        env: &'static ort::environment::Environment,
        cfg: SchedulerConfig,
        finishing: Finishing,
        metrics: Arc<Metrics>,
    ) -> Result<Self, ModelError> {
        let opener = Opener { model: model.clone(), env, opt: SessionOptions::from(&cfg), finishing };
        let lanes = cfg.lanes;
        let shared = Arc::new(Shared::new(cfg, metrics));
        // On a failure the lanes already started find the queue closed and leave.
        let fail = |e: ModelError| {
            shared.close();
            e
        };
        let mut watched = Vec::with_capacity(lanes);
        for i in 0..lanes {
            let (slot, t) = opener.open(&shared, i).map_err(fail)?;
            watched.push(Watched::new(slot, t));
        }
        shared.metrics.lanes_ready.add(lanes as i64);
        shared.lanes_ready.send_replace(lanes);
        let sh = shared.clone();
        std::thread::Builder::new()
            .name("dap-lane-watchdog".into())
            .spawn(move || watchdog::run(sh, opener, watched))
            .map_err(|e| {
                shared.metrics.lanes_ready.sub(lanes as i64);
                fail(ModelError::file(&model.dir, format!("cannot start the lane watchdog: {e}")))
            })?;
        Ok(Self { shared })
    }

    /// How many lanes take work now, and every change of it (the watchdog publishes it).
    pub fn ready_lanes(&self) -> watch::Receiver<usize> {
        self.shared.lanes_ready.subscribe()
    }

    /// Queues one scene and waits for its plan.
    pub async fn submit(&self, input: PlanInput, deadline: Option<Instant>) -> PlanReply {
        let rx = self.shared.push(input, deadline)?;
        let wait = async { rx.await.unwrap_or_else(|_| Err(PlanError::Internal("executor lane stopped".into()))) };
        match deadline {
            Some(d) => match tokio::time::timeout_at(d.into(), wait).await {
                Ok(r) => r,
                // The lane counts it when it drops the job (scheduler::queue::reap).
                Err(_) => Err(PlanError::DeadlineExceeded("while queued or planning".into())),
            },
            None => wait.await,
        }
    }

    /// Stops accepting work; queued and running requests are still served.
    pub fn close(&self) {
        self.shared.close();
    }
}

/// Starts a lane thread over `ex`.
fn spawn_lane(
    sh: Arc<Shared>,
    model: Arc<Model>,
    ex: Executor,
    finishing: Finishing,
    slot: Arc<Slot>,
) -> std::io::Result<std::thread::JoinHandle<()>> {
    std::thread::Builder::new()
        .name(format!("dap-lane-{}", slot.index))
        .spawn(move || Lane { sh, model, ex, finishing, active: Vec::new(), slot, exiting: false }.run())
}

/// A batch decoding in the lane's pool and the callers of its scenes (None once a caller is
/// gone).
struct Running {
    batch: InFlight,
    jobs: Vec<Option<Job>>,
    admitted: Instant,
    batch_id: u64,
}

struct Lane {
    sh: Arc<Shared>,
    model: Arc<Model>,
    ex: Executor,
    finishing: Finishing,
    active: Vec<Running>,
    slot: Arc<Slot>,
    /// Set by the `lane-exit` fault: admit nothing more, end once the batches in flight are done.
    exiting: bool,
}

/// The message of a caught panic.
fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<&str>().map(|s| s.to_string()).or_else(|| p.downcast_ref::<String>().cloned()).unwrap_or_default()
}

/// What the callers of a failed batch are told: every engine error is the server's fault
/// (validation has already refused what the client got wrong). The one place where an
/// `EngineError` becomes a `PlanError`.
fn engine_failure(e: EngineError) -> PlanError {
    PlanError::Internal(e.to_string())
}

/// Runs engine code with a panic turned into an error: only the batch it hit fails, and the
/// lane, its sessions and the queue behind it keep serving.
fn contain<T>(what: &str, f: impl FnOnce() -> Result<T, EngineError>) -> Result<T, PlanError> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r.map_err(engine_failure),
        Err(p) => Err(PlanError::Internal(format!("{what} panicked: {}", panic_message(&*p)))),
    }
}

impl Lane {
    /// Serves until the queue is closed and drained. A panic outside the contained engine
    /// calls fails the batches in flight and restarts the loop; the queued requests stay queued.
    /// An abandoned lane (hung past `scheduler.call_timeout_s`) leaves as soon as its call
    /// returns.
    fn run(mut self) {
        loop {
            match catch_unwind(AssertUnwindSafe(|| self.serve())) {
                Ok(()) => return,
                Err(_) if self.slot.is_abandoned() => return,
                Err(p) => {
                    let e = PlanError::Internal(format!("executor lane panicked: {}", panic_message(&*p)));
                    tracing::error!(error = %e, "executor lane restarted");
                    for r in self.active.drain(..) {
                        self.ex.evict(r.batch_id);
                        fail(r.jobs, &e);
                    }
                }
            }
        }
    }

    fn serve(&mut self) {
        loop {
            if self.slot.is_abandoned() {
                return;
            }
            let in_flight = self.ex.rows_in_flight();
            let cfg = &self.sh.cfg;
            let may_admit = match cfg.batching {
                BatchingMode::Continuous => in_flight < cfg.max_inflight_rows,
                BatchingMode::Wave => self.active.is_empty(),
            };
            if self.exiting && self.active.is_empty() {
                return;
            }
            if may_admit && !self.exiting {
                let cap = cfg.max_batch_size.min(cfg.max_inflight_rows - in_flight).max(1);
                let jobs = if self.active.is_empty() { self.sh.next_batch(cap) } else { Some(self.sh.try_take(cap)) };
                match jobs {
                    None => return, // closed and drained
                    Some(jobs) if !jobs.is_empty() => self.admit(jobs),
                    Some(_) => {}
                }
            }
            if self.active.is_empty() {
                continue;
            }
            self.prune();
            self.step();
            self.exiting |= fault::on_lane_exit(|| self.sh.poison());
        }
    }

    fn admit(&mut self, jobs: Vec<Job>) {
        let admitted = Instant::now();
        for j in &jobs {
            self.sh.metrics.queue_wait.observe((admitted - j.enqueued).as_secs_f64());
        }
        let inputs: Vec<PlanInput> = jobs.iter().map(|j| j.input.clone()).collect();
        let batch_id = self.sh.next_batch_id();
        self.slot.hold(&jobs);
        let (ex, model) = (&mut self.ex, &self.model);
        let prepared = self.slot.busy(|| contain("engine (encode)", || ex.prepare(model, batch_id, inputs)));
        if self.slot.is_abandoned() {
            return;
        }
        match prepared {
            Ok(mut batch) => {
                self.sh.metrics.batch_size.observe(batch.rows as f64);
                self.ex.admit(batch_id, &mut batch);
                self.active.push(Running { batch, jobs: jobs.into_iter().map(Some).collect(), admitted, batch_id });
            }
            Err(e) => fail(jobs.into_iter().map(Some).collect(), &e),
        }
    }

    /// Drops the rows of callers that are gone or out of time.
    fn prune(&mut self) {
        let now = Instant::now();
        for r in &mut self.active {
            let mut alive = Vec::with_capacity(r.jobs.len());
            for slot in &mut r.jobs {
                *slot = slot.take().and_then(|j| queue::reap(j, now, &self.sh.metrics));
                alive.push(slot.is_some());
            }
            if alive.iter().all(|a| !*a) {
                self.ex.evict(r.batch_id);
            } else if alive.iter().any(|a| !*a) {
                self.ex.retain_scenes(r.batch_id, &alive);
            }
        }
        self.active.retain(|r| r.jobs.iter().any(Option::is_some));
    }

    /// One planner call for every row in the pool; the batches it finished reply and leave.
    fn step(&mut self) {
        let (ex, model) = (&mut self.ex, &self.model);
        let res = self.slot.busy(|| catch_unwind(AssertUnwindSafe(|| ex.step(model))));
        if self.slot.is_abandoned() {
            return;
        }
        let res = match res {
            Ok(r) => r,
            Err(p) => {
                // The pool's state is unknown after a panic: every batch in it fails.
                let e = PlanError::Internal(format!("engine (decode) panicked: {}", panic_message(&*p)));
                tracing::error!(error = %e, "planner call panicked");
                for r in self.active.drain(..) {
                    self.ex.evict(r.batch_id);
                    fail(r.jobs, &e);
                }
                return;
            }
        };
        let done = match res {
            Ok((report, done)) => {
                self.sh.metrics.observe_call(report.rows, report.mixed);
                done
            }
            Err(f) => {
                let e = engine_failure(f.error);
                for id in f.groups {
                    if let Some(i) = self.active.iter().position(|r| r.batch_id == id) {
                        let r = self.active.swap_remove(i);
                        tracing::error!(error = %e, batch_id = r.batch_id, "batch failed");
                        fail(r.jobs, &e);
                    }
                }
                return;
            }
        };
        for id in done {
            if let Some(i) = self.active.iter().position(|r| r.batch_id == id) {
                let r = self.active.swap_remove(i);
                self.complete(r);
            }
        }
    }

    fn complete(&mut self, r: Running) {
        let m = &self.sh.metrics;
        let started = r.admitted;
        let (batch_id, jobs) = (r.batch_id, r.jobs);
        let (ex, model, f) = (&mut self.ex, &self.model, &self.finishing);
        let finished = self
            .slot
            .busy(|| contain("engine (finish)", || ex.finish(model, batch_id, r.batch, &f.post_tune, &f.candidates)));
        if self.slot.is_abandoned() {
            return;
        }
        match finished {
            Ok(outs) => {
                let per_row = ((self.model.layout.m + 1) * self.model.layout.t) as u64;
                tracing::debug!(batch_id, scenes = jobs.len(), seconds = started.elapsed().as_secs_f64(), "batch done");
                for (job, mut out) in jobs.into_iter().zip(outs) {
                    let Some(job) = job else { continue };
                    m.tokens_decoded.inc_by(per_row * out.candidates.len() as u64);
                    m.observe_plan(&out.timing);
                    if let Some(best) = out.candidates.first() {
                        m.observe_guards(best.guarded);
                    }
                    out.timing.batch_id = batch_id;
                    let q = (started - job.enqueued).as_secs_f64();
                    if job.reply.is_closed() {
                        queue::count_gone(&job, Instant::now(), m);
                        continue;
                    }
                    let _ = job.reply.send(Ok((out, q)));
                }
            }
            Err(e) => {
                tracing::error!(error = %e, batch_id, "batch failed");
                fail(jobs, &e);
            }
        }
    }
}

fn fail(jobs: Vec<Option<Job>>, e: &PlanError) {
    for j in jobs.into_iter().flatten() {
        let _ = j.reply.send(Err(e.clone()));
    }
}
