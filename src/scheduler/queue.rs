//! The bounded request queue shared by the lanes.
use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError};
use std::time::{Duration, Instant};

use tokio::sync::{oneshot, watch};

use super::PlanReply;
use crate::config::SchedulerConfig;
use crate::engine::PlanInput;
use crate::error::PlanError;
use crate::metrics::Metrics;

pub(super) struct Job {
    pub input: PlanInput,
    pub enqueued: Instant,
    pub deadline: Option<Instant>,
    pub reply: Reply,
}

/// A job's reply channel, shared by its lane and the lane's watchdog slot: whichever answers
/// first answers, so a hung lane's requests can be answered while its thread is stuck, and
/// whatever that thread sends when (if) it returns goes nowhere.
#[derive(Clone)]
pub(super) struct Reply(Arc<Mutex<Option<oneshot::Sender<PlanReply>>>>);

impl Reply {
    fn new(tx: oneshot::Sender<PlanReply>) -> Self {
        Self(Arc::new(Mutex::new(Some(tx))))
    }

    fn take(&self) -> Option<oneshot::Sender<PlanReply>> {
        self.0.lock().unwrap_or_else(PoisonError::into_inner).take()
    }

    /// Answers, unless it was answered already; true when a caller got it.
    pub fn send(&self, r: PlanReply) -> bool {
        self.take().is_some_and(|tx| tx.send(r).is_ok())
    }

    /// The caller went away (a reply already answered is not "gone": nobody is counted twice).
    pub fn is_closed(&self) -> bool {
        self.0.lock().unwrap_or_else(PoisonError::into_inner).as_ref().is_some_and(|tx| tx.is_closed())
    }

    /// Not answered yet.
    pub fn pending(&self) -> bool {
        self.0.lock().unwrap_or_else(PoisonError::into_inner).is_some()
    }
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

pub(super) struct Shared {
    queue: Mutex<Queue>,
    ready: Condvar,
    batch_ids: AtomicU64,
    /// Set when a batch is taken; cleared when an idle lane trims the heap (src/memory.rs).
    trim_pending: AtomicBool,
    /// Lanes waiting in `next_batch`, i.e. with nothing in flight; the heap is trimmed only
    /// when every lane is, so that no lane's running batch meets the trim.
    idle_lanes: AtomicUsize,
    /// Lanes running and taking work, published by the watchdog (src/scheduler/watchdog.rs).
    pub lanes_ready: watch::Sender<usize>,
    /// Set while no lane runs and none will be started (too many hung lanes abandoned): new
    /// requests are refused UNAVAILABLE rather than queued for nobody.
    pub no_lanes: AtomicBool,
    pub cfg: SchedulerConfig,
    pub metrics: Arc<Metrics>,
}

/// Counts a job dropped because its caller is gone: by deadline when it had expired (the
/// caller's own timer fired, or the client gave up at its deadline), else as cancelled.
pub(super) fn count_gone(j: &Job, now: Instant, metrics: &Metrics) {
    let reason = if j.deadline.is_some_and(|d| d <= now) { "deadline" } else { "cancelled" };
    metrics.rejected.with_label_values(&[reason]).inc();
}

/// Keeps a live job; drops one whose caller went away or whose deadline passed (answered
/// DEADLINE_EXCEEDED here, so no caller ever sees its reply channel just close). Every drop
/// is counted once, here.
pub(super) fn reap(j: Job, now: Instant, metrics: &Metrics) -> Option<Job> {
    let expired = j.deadline.is_some_and(|d| d <= now);
    if j.reply.is_closed() {
        count_gone(&j, now, metrics);
        return None;
    }
    if expired {
        metrics.rejected.with_label_values(&["deadline"]).inc();
        let _ = j.reply.send(Err(PlanError::DeadlineExceeded("while queued or planning".into())));
        return None;
    }
    Some(j)
}

impl Shared {
    pub fn new(cfg: SchedulerConfig, metrics: Arc<Metrics>) -> Self {
        Self {
            queue: Mutex::new(Queue { jobs: VecDeque::new(), closed: false }),
            ready: Condvar::new(),
            batch_ids: AtomicU64::new(1),
            trim_pending: AtomicBool::new(false),
            idle_lanes: AtomicUsize::new(0),
            lanes_ready: watch::channel(0).0,
            no_lanes: AtomicBool::new(false),
            cfg,
            metrics,
        }
    }

    /// The queue, poisoned or not: it is a list and a flag, whole at every point where a panic
    /// can strike, so a panic under its lock (a lane's; the lane's loop catches it) neither ends
    /// the other lanes nor refuses requests.
    fn lock(&self) -> MutexGuard<'_, Queue> {
        self.queue.lock().unwrap_or_else(PoisonError::into_inner)
    }

    pub fn next_batch_id(&self) -> u64 {
        self.batch_ids.fetch_add(1, Ordering::Relaxed)
    }

    pub fn push(&self, input: PlanInput, deadline: Option<Instant>) -> Result<oneshot::Receiver<PlanReply>, PlanError> {
        let (tx, rx) = oneshot::channel();
        {
            let mut q = self.lock();
            if q.closed {
                return Err(PlanError::Unavailable("server is shutting down".into()));
            }
            if self.no_lanes.load(Ordering::Relaxed) {
                return Err(PlanError::Unavailable(
                    "no executor lane is running (hung lanes were abandoned and none can be started); retry later or on another server".into(),
                ));
            }
            // Admission weighs a request by its rows (num_samples), which is what a lane and its
            // memory pay for, as well as counting requests.
            let job = Job { input, enqueued: Instant::now(), deadline, reply: Reply::new(tx) };
            let queued_rows: usize = q.jobs.iter().map(Job::rows).sum();
            let cfg = &self.cfg;
            if q.jobs.len() >= cfg.max_queue_size || queued_rows + job.rows() > cfg.max_queue_rows {
                self.metrics.rejected.with_label_values(&["overloaded"]).inc();
                return Err(PlanError::Overloaded(format!(
                    "queue full ({} requests, {queued_rows} rows queued; this request has {} rows; capacity {} requests, {} rows)",
                    q.jobs.len(),
                    job.rows(),
                    cfg.max_queue_size,
                    cfg.max_queue_rows
                )));
            }
            q.jobs.push_back(job);
            self.metrics.queue_depth.set(q.jobs.len() as i64);
        }
        self.ready.notify_one();
        Ok(rx)
    }

    pub fn close(&self) {
        self.lock().closed = true;
        self.ready.notify_all();
    }

    pub fn is_closed(&self) -> bool {
        self.lock().closed
    }

    /// Answers every queued request with `e` (nothing will serve them).
    pub fn fail_queued(&self, e: &PlanError) {
        let jobs = std::mem::take(&mut self.lock().jobs);
        self.metrics.queue_depth.set(0);
        for j in jobs {
            let _ = j.reply.send(Err(e.clone()));
        }
    }

    /// Poisons the queue lock, as a panic under it would: only the `lane-exit` fault calls it
    /// (`engine::fault::on_lane_exit`, which never calls it without the fault feature).
    pub fn poison(&self) {
        let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            let _q = self.queue.lock();
            panic!("injected panic under the queue lock");
        }));
    }

    fn drop_dead(&self, jobs: &mut VecDeque<Job>) {
        let now = Instant::now();
        *jobs = jobs.drain(..).filter_map(|j| reap(j, now, &self.metrics)).collect();
    }

    /// Pops jobs (oldest first) up to `cap` rows; a job larger than `cap` goes alone.
    fn take(&self, q: &mut Queue, cap: usize) -> Vec<Job> {
        let mut batch = Vec::new();
        let mut rows = 0;
        while let Some(j) = q.jobs.front() {
            if !batch.is_empty() && rows + j.rows() > cap {
                break;
            }
            rows += j.rows();
            batch.extend(q.jobs.pop_front());
        }
        self.metrics.queue_depth.set(q.jobs.len() as i64);
        batch
    }

    /// Blocks for a first job, then waits for more only while `cap` rows are not queued and the
    /// oldest job has waited less than max_queue_delay. None: closed and drained.
    pub fn next_batch(&self, cap: usize) -> Option<Vec<Job>> {
        // A lane calls this only with nothing in flight; it counts as idle until it returns.
        struct Idle<'a>(&'a AtomicUsize);
        impl Drop for Idle<'_> {
            fn drop(&mut self) {
                self.0.fetch_sub(1, Ordering::Relaxed);
            }
        }
        self.idle_lanes.fetch_add(1, Ordering::Relaxed);
        let _idle = Idle(&self.idle_lanes);
        let delay = Duration::from_millis(self.cfg.max_queue_delay_ms);
        let mut q = self.lock();
        loop {
            let mut jobs = std::mem::take(&mut q.jobs);
            self.drop_dead(&mut jobs);
            q.jobs = jobs;
            if !q.jobs.is_empty() {
                let rows: usize = q.jobs.iter().map(Job::rows).sum();
                let oldest = q.jobs.front().map(|j| j.enqueued.elapsed()).unwrap_or_default();
                if rows >= cap || oldest >= delay || q.closed {
                    break;
                }
                let (g, _) = self.ready.wait_timeout(q, delay - oldest).unwrap_or_else(PoisonError::into_inner);
                q = g;
                continue;
            }
            if q.closed {
                return None;
            }
            if self.trim_pending.load(Ordering::Relaxed) {
                // Work was served since the last trim: once the queue has stayed empty for
                // IDLE_TRIM with every lane idle, give the freed heap back (outside the lock),
                // then wait as usual.
                let (g, res) =
                    self.ready.wait_timeout(q, crate::memory::IDLE_TRIM).unwrap_or_else(PoisonError::into_inner);
                q = g;
                let all_idle = self.idle_lanes.load(Ordering::Relaxed) >= self.cfg.lanes;
                if res.timed_out() && q.jobs.is_empty() && all_idle && self.trim_pending.swap(false, Ordering::Relaxed)
                {
                    drop(q);
                    crate::memory::release_free_memory();
                    q = self.lock();
                }
                continue;
            }
            q = self.ready.wait(q).unwrap_or_else(PoisonError::into_inner);
        }
        self.trim_pending.store(true, Ordering::Relaxed);
        Some(self.take(&mut q, cap))
    }

    /// Whatever is queued now, up to `cap` rows, without waiting.
    pub fn try_take(&self, cap: usize) -> Vec<Job> {
        let mut q = self.lock();
        let mut jobs = std::mem::take(&mut q.jobs);
        self.drop_dead(&mut jobs);
        q.jobs = jobs;
        self.take(&mut q, cap)
    }
}
