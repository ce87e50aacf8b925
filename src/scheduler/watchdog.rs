//! The lane watchdog: one thread per scheduler that watches its lanes and replaces a failed one.
//!
//! Each lane publishes a heartbeat in its [`Slot`]: the instant its current engine call
//! (encode, one decode step, finish) began, or nothing while it is between calls, and the replies
//! of the requests it holds. The watchdog notices
//! - a lane thread that ended while the scheduler is open (`exited`, whatever the reason; a
//!   poisoned queue lock ends no lane: the queue is read through it), and
//! - a lane whose current call has run past `scheduler.call_timeout_s` (`hung`): a thread cannot
//!   be killed, so it is abandoned; it leaves as soon as its call returns, and whatever it
//!   would answer goes nowhere (its replies were taken).
//!
//! Either way it logs an error naming the lane and why, counts `dap_lane_restarts_total{reason}`,
//! answers the requests the lane held UNAVAILABLE (the queued ones, and those that arrive
//! meanwhile, poisoned lock or not, stay queued for the replacement), and opens a new lane (new
//! ONNX Runtime sessions) after a backoff that starts at [`FIRST_BACKOFF`] and doubles to
//! [`MAX_BACKOFF`] for each restart of the same lane, back to the start once a lane has run
//! [`HEALTHY`] without failing. At most [`ABANDONED_PER_LANE`] × `scheduler.lanes` abandoned
//! threads may exist: past that no lane is started until one returns, and while no lane runs the
//! queue is answered UNAVAILABLE and new requests refused. `lanes_ready` (a `tokio::sync::watch`) tells the server how many lanes
//! take work, for its health status.
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::queue::{Job, Reply, Shared};
use super::Finishing;
use crate::engine::graphs::SessionOptions;
use crate::engine::{Executor, Model};
use crate::error::{ModelError, PlanError};

/// The wait before the first restart of a lane.
pub const FIRST_BACKOFF: Duration = Duration::from_millis(500);
/// The longest wait between two restarts of one lane.
pub const MAX_BACKOFF: Duration = Duration::from_secs(30);
/// A lane that ran this long without failing resets its backoff.
pub const HEALTHY: Duration = Duration::from_secs(30);
/// Abandoned (hung) lane threads allowed per configured lane before no more are started.
pub const ABANDONED_PER_LANE: usize = 2;

/// One lane's heartbeat and the requests it holds.
pub(super) struct Slot {
    pub index: usize,
    epoch: Instant,
    /// Milliseconds since `epoch` + 1 at which the current engine call began; 0 between calls.
    busy_since: AtomicU64,
    abandoned: AtomicBool,
    held: Mutex<Vec<Reply>>,
}

impl Slot {
    pub fn new(index: usize) -> Self {
        Self {
            index,
            epoch: Instant::now(),
            busy_since: AtomicU64::new(0),
            abandoned: AtomicBool::new(false),
            held: Mutex::new(Vec::new()),
        }
    }

    /// Runs one engine call under the heartbeat. `f` must not unwind (the lane's calls are
    /// wrapped in `catch_unwind`).
    pub fn busy<T>(&self, f: impl FnOnce() -> T) -> T {
        let ms = u64::try_from(self.epoch.elapsed().as_millis()).unwrap_or(u64::MAX - 1);
        self.busy_since.store(ms + 1, Ordering::Relaxed);
        let r = f();
        self.busy_since.store(0, Ordering::Relaxed);
        r
    }

    /// How long the current call has run; None between calls.
    fn busy_for(&self) -> Option<Duration> {
        let since = self.busy_since.load(Ordering::Relaxed);
        let now = u64::try_from(self.epoch.elapsed().as_millis()).unwrap_or(u64::MAX);
        (since > 0).then(|| Duration::from_millis(now.saturating_sub(since - 1)))
    }

    /// The lane was given up on: it must serve nothing more.
    pub fn is_abandoned(&self) -> bool {
        self.abandoned.load(Ordering::Relaxed)
    }

    /// Notes the replies of jobs the lane now holds (and forgets the answered ones).
    pub fn hold(&self, jobs: &[Job]) {
        let mut held = self.held.lock().unwrap_or_else(PoisonError::into_inner);
        held.retain(Reply::pending);
        held.extend(jobs.iter().map(|j| j.reply.clone()));
    }

    /// Answers every request the lane still holds with `e`; how many there were.
    fn release(&self, e: &PlanError) -> usize {
        let held = std::mem::take(&mut *self.held.lock().unwrap_or_else(PoisonError::into_inner));
        held.into_iter().filter(|r| r.send(Err(e.clone()))).count()
    }
}

/// What the watchdog needs to open a lane.
pub(super) struct Opener {
    pub model: Arc<Model>,
    pub env: &'static ort::environment::Environment,
    pub opt: SessionOptions,
    pub finishing: Finishing,
}

impl Opener {
    /// A new lane: its own sessions, its own thread.
    pub fn open(&self, sh: &Arc<Shared>, index: usize) -> Result<(Arc<Slot>, JoinHandle<()>), ModelError> {
        let mut ex = Executor::open(&self.model, self.env, &self.opt)?;
        ex.graphs.observer = Some(sh.metrics.clone());
        let slot = Arc::new(Slot::new(index));
        let t = super::spawn_lane(sh.clone(), self.model.clone(), ex, self.finishing.clone(), slot.clone())
            .map_err(|e| ModelError::file(&self.model.dir, format!("cannot start executor lane: {e}")))?;
        Ok((slot, t))
    }
}

/// A lane as the watchdog sees it.
pub(super) struct Watched {
    slot: Arc<Slot>,
    /// None while the lane is down.
    thread: Option<JoinHandle<()>>,
    started: Instant,
    backoff: Duration,
    /// When a down lane is started again.
    restart_at: Instant,
}

impl Watched {
    pub fn new(slot: Arc<Slot>, thread: JoinHandle<()>) -> Self {
        let now = Instant::now();
        Self { slot, thread: Some(thread), started: now, backoff: FIRST_BACKOFF, restart_at: now }
    }
}

/// The watchdog thread: runs until the scheduler is closed and its lanes are gone.
pub(super) fn run(sh: Arc<Shared>, opener: Opener, mut lanes: Vec<Watched>) {
    let timeout = Duration::from_secs_f64(sh.cfg.call_timeout_s);
    let tick = (timeout / 10).clamp(Duration::from_millis(10), Duration::from_millis(200));
    let max_abandoned = ABANDONED_PER_LANE * sh.cfg.lanes;
    let mut abandoned: Vec<JoinHandle<()>> = Vec::new();
    let m = sh.metrics.clone();
    let mut at_bound_logged = false;
    publish(&sh, &lanes);
    loop {
        let closed = sh.is_closed();
        let before = abandoned.len();
        abandoned.retain(|t| !t.is_finished());
        m.lanes_abandoned.sub((before - abandoned.len()) as i64);
        for w in &mut lanes {
            let i = w.slot.index;
            if let Some(t) = &w.thread {
                if t.is_finished() {
                    let why = match w.thread.take().map(JoinHandle::join) {
                        Some(Err(p)) => format!("its thread panicked: {}", super::panic_message(&*p)),
                        _ => "its thread ended".to_string(),
                    };
                    m.lanes_ready.dec();
                    // A lane ends on its own when the queue is closed and drained; ended while it
                    // is open, it failed.
                    if !closed {
                        fail_lane(&sh, w, "exited", &why);
                    }
                } else if let Some(busy) = w.slot.busy_for().filter(|b| *b > timeout) {
                    w.slot.abandoned.store(true, Ordering::Relaxed);
                    abandoned.extend(w.thread.take());
                    m.lanes_ready.dec();
                    m.lanes_abandoned.inc();
                    let why = format!(
                        "an engine call has run {:.1} s, past scheduler.call_timeout_s = {} s",
                        busy.as_secs_f64(),
                        sh.cfg.call_timeout_s
                    );
                    fail_lane(&sh, w, "hung", &why);
                } else if w.started.elapsed() >= HEALTHY {
                    w.backoff = FIRST_BACKOFF;
                }
            } else if !closed && Instant::now() >= w.restart_at {
                if abandoned.len() >= max_abandoned {
                    if !at_bound_logged {
                        tracing::error!(
                            lane = i,
                            abandoned = abandoned.len(),
                            "executor lane not restarted: too many hung lanes are abandoned; waiting for one to return"
                        );
                        at_bound_logged = true;
                    }
                    continue;
                }
                at_bound_logged = false;
                match opener.open(&sh, i) {
                    Ok((slot, t)) => {
                        tracing::info!(lane = i, "executor lane replaced");
                        m.lanes_ready.inc();
                        let backoff = (w.backoff * 2).min(MAX_BACKOFF);
                        *w = Watched { backoff, ..Watched::new(slot, t) };
                    }
                    Err(e) => {
                        tracing::error!(lane = i, error = %e, "cannot open a new executor lane; will retry");
                        w.restart_at = Instant::now() + w.backoff;
                        w.backoff = (w.backoff * 2).min(MAX_BACKOFF);
                    }
                }
            }
        }
        let ready = publish(&sh, &lanes);
        // No lane runs and none will start: what is queued would wait for nobody.
        let stuck = ready == 0 && !closed && abandoned.len() >= max_abandoned;
        sh.no_lanes.store(stuck, Ordering::Relaxed);
        if stuck {
            sh.fail_queued(&PlanError::Unavailable(
                "no executor lane is running (hung lanes were abandoned and none can be started); retry later or on another server".into(),
            ));
        }
        if closed && lanes.iter().all(|w| w.thread.is_none()) {
            m.lanes_abandoned.sub(abandoned.len() as i64);
            return;
        }
        std::thread::sleep(tick);
    }
}

/// Logs and counts a failed lane, answers what it held, and schedules its replacement.
fn fail_lane(sh: &Shared, w: &mut Watched, reason: &str, why: &str) {
    let i = w.slot.index;
    sh.metrics.lane_restarts.with_label_values(&[reason]).inc();
    let e = PlanError::Unavailable(format!("executor lane {i} was restarted ({reason}: {why}); retry the request"));
    let answered = w.slot.release(&e);
    tracing::error!(
        lane = i,
        reason,
        why,
        requests_failed = answered,
        restart_in_s = w.backoff.as_secs_f64(),
        "executor lane failed; replacing it"
    );
    w.restart_at = Instant::now() + w.backoff;
}

/// Publishes how many lanes take work; returns it.
fn publish(sh: &Shared, lanes: &[Watched]) -> usize {
    let ready = lanes.iter().filter(|w| w.thread.is_some()).count();
    sh.lanes_ready.send_if_modified(|n| std::mem::replace(n, ready) != ready);
    ready
}
