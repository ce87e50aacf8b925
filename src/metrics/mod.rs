//! Prometheus metrics, in base units, served on their own port. docs/OBSERVABILITY.md is their
//! reference: names, labels and buckets.
//!
//! Per-request metrics (request duration, queue wait, the four stages) are observed once per
//! answered plan, with the very values that plan's `Timing` reports, so the histograms are the
//! distribution of what the responses say. Per-batch metrics (batch size, forward calls) are
//! observed once per batch, and `dap_forward_duration_seconds` once per ONNX Runtime call.
use prometheus::{
    Encoder, Histogram, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge, IntGaugeVec, Opts, Registry,
    TextEncoder,
};

use crate::engine::graphs::{CallObserver, Graph};
use crate::engine::EngineTiming;
use crate::post_tune::Guarded;

/// Durations, 10 µs to 10 s: a post-tune solve takes tens of microseconds, one planner call a
/// millisecond or more, a plan under load a few hundred milliseconds. Coarse (×2 to ×2.5) below
/// a millisecond and above a second, finer (×1.25 to ×1.7) where plans and their stages fall,
/// so that histogram_quantile interpolates within narrow buckets there.
pub const LATENCY_BUCKETS: &[f64] = &[
    0.00001, 0.000025, 0.00005, 0.0001, 0.00025, 0.0005, 0.001, 0.0015, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.015, 0.02,
    0.03, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.75, 1.0, 1.5, 2.5, 5.0, 10.0,
];
/// Rows per batch: fine where batches usually are, then doubling.
pub const BATCH_BUCKETS: &[f64] = &[1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 24.0, 32.0, 48.0, 64.0, 128.0];

/// The `stage` label values of `dap_stage_duration_seconds`.
pub const STAGES: [&str; 4] = ["encode", "prefill", "decode", "post_tune"];
/// The `reason` label values of `dap_rejected_total`.
pub const REJECT_REASONS: [&str; 4] = ["overloaded", "deadline", "cancelled", "invalid"];
/// The `reason` label values of `dap_connections_refused_total`: over `transport.max_connections`,
/// no handshake within `transport.handshake_timeout_s`, a failed TLS handshake.
pub const REFUSE_REASONS: [&str; 3] = ["limit", "handshake_timeout", "tls"];
/// The `outcome` label values of `dap_model_reloads_total`.
pub const RELOAD_OUTCOMES: [&str; 4] = ["ok", "load_failed", "incompatible", "probe_failed"];
/// The `reason` label values of `dap_lane_restarts_total`: the lane thread ended while the
/// scheduler was open, or one engine call ran past `scheduler.call_timeout_s`.
pub const LANE_RESTART_REASONS: [&str; 2] = ["exited", "hung"];
/// Labels of `dap_post_tune_guarded_total`: the lead guard and the road guard.
pub const GUARDS: [&str; 2] = ["lead", "road"];

pub struct Metrics {
    pub registry: Registry,
    pub request_duration: HistogramVec,
    pub queue_wait: Histogram,
    pub stage_duration: HistogramVec,
    pub forward_duration: HistogramVec,
    pub batch_size: Histogram,
    pub queue_depth: IntGauge,
    pub queue_capacity: IntGauge,
    pub inflight: IntGauge,
    pub open_sessions: IntGauge,
    pub requests: IntCounterVec,
    pub rejected: IntCounterVec,
    pub model_info: IntGaugeVec,
    pub tokens_decoded: IntCounter,
    pub forward_calls: IntCounter,
    pub call_rows: Histogram,
    pub mixed_calls: IntCounter,
    pub open_connections: IntGauge,
    pub connections_refused: IntCounterVec,
    pub reloads: IntCounterVec,
    pub lane_restarts: IntCounterVec,
    pub lanes_ready: IntGauge,
    pub lanes_abandoned: IntGauge,
    pub guarded: IntCounterVec,
}

fn hist(name: &str, help: &str, buckets: &[f64]) -> HistogramOpts {
    HistogramOpts::new(name, help).buckets(buckets.to_vec())
}

impl Metrics {
    pub fn new() -> Result<Self, prometheus::Error> {
        let m = Self {
            registry: Registry::new(),
            request_duration: HistogramVec::new(
                hist("dap_request_duration_seconds", "gRPC request duration, by method and gRPC code", LATENCY_BUCKETS),
                &["method", "code"],
            )?,
            queue_wait: Histogram::with_opts(hist(
                "dap_queue_wait_seconds",
                "Time a plan waited in the queue before its batch was admitted (Timing.queue_s)",
                LATENCY_BUCKETS,
            ))?,
            stage_duration: HistogramVec::new(
                hist(
                    "dap_stage_duration_seconds",
                    "Duration of a plan's stages: encode, prefill, decode (after prefill), post_tune; one observation per plan",
                    LATENCY_BUCKETS,
                ),
                &["stage"],
            )?,
            forward_duration: HistogramVec::new(
                hist("dap_forward_duration_seconds", "Duration of one ONNX Runtime call, by graph", LATENCY_BUCKETS),
                &["graph"],
            )?,
            batch_size: Histogram::with_opts(hist("dap_batch_size", "Rows (scenes x samples) per batch", BATCH_BUCKETS))?,
            queue_depth: IntGauge::new("dap_queue_depth", "Requests waiting in the queue")?,
            queue_capacity: IntGauge::new("dap_queue_capacity", "Queue size beyond which requests are rejected as overloaded")?,
            inflight: IntGauge::new("dap_inflight_requests", "Requests being handled (queued or planning)")?,
            open_sessions: IntGauge::new("dap_open_sessions", "PlanStream sessions open (over every connection)")?,
            requests: IntCounterVec::new(
                Opts::new("dap_requests_total", "Finished gRPC requests, by method and gRPC code"),
                &["method", "code"],
            )?,
            rejected: IntCounterVec::new(
                Opts::new("dap_rejected_total", "Rejected requests, by reason: overloaded, deadline, cancelled, invalid"),
                &["reason"],
            )?,
            model_info: IntGaugeVec::new(
                Opts::new("dap_model_info", "The loaded model (1 while loaded), and the precision of its planner graph"),
                &["name", "version", "precision"],
            )?,
            tokens_decoded: IntCounter::new("dap_tokens_decoded_total", "BEV and action tokens decoded")?,
            forward_calls: IntCounter::new("dap_forward_calls_total", "Planner graph calls")?,
            call_rows: Histogram::with_opts(hist(
                "dap_planner_call_rows",
                "Rows in one planner call: every row in flight on the lane, whatever its step",
                BATCH_BUCKETS,
            ))?,
            mixed_calls: IntCounter::new(
                "dap_planner_mixed_calls_total",
                "Planner calls whose rows were at more than one step or phase (requests that joined others mid-decode)",
            )?,
            open_connections: IntGauge::new("dap_open_connections", "Open connections on the gRPC port")?,
            connections_refused: IntCounterVec::new(
                Opts::new(
                    "dap_connections_refused_total",
                    "Connections closed before HTTP/2, by reason: limit, handshake_timeout, tls",
                ),
                &["reason"],
            )?,
            reloads: IntCounterVec::new(
                Opts::new(
                    "dap_model_reloads_total",
                    "Model reloads (SIGHUP), by outcome: ok, load_failed, incompatible, probe_failed",
                ),
                &["outcome"],
            )?,
            lane_restarts: IntCounterVec::new(
                Opts::new(
                    "dap_lane_restarts_total",
                    "Executor lanes the watchdog replaced, by reason: exited, hung",
                ),
                &["reason"],
            )?,
            lanes_ready: IntGauge::new("dap_lanes_ready", "Executor lanes running and taking work")?,
            lanes_abandoned: IntGauge::new(
                "dap_lanes_abandoned",
                "Hung executor lanes replaced whose thread has not returned yet",
            )?,
            guarded: IntCounterVec::new(
                Opts::new(
                    "dap_post_tune_guarded_total",
                    "Plans whose returned trajectory a post-tuning guard held back, by guard: lead, road",
                ),
                &["guard"],
            )?,
        };
        let r = &m.registry;
        r.register(Box::new(m.request_duration.clone()))?;
        r.register(Box::new(m.queue_wait.clone()))?;
        r.register(Box::new(m.stage_duration.clone()))?;
        r.register(Box::new(m.forward_duration.clone()))?;
        r.register(Box::new(m.batch_size.clone()))?;
        r.register(Box::new(m.queue_depth.clone()))?;
        r.register(Box::new(m.queue_capacity.clone()))?;
        r.register(Box::new(m.inflight.clone()))?;
        r.register(Box::new(m.open_sessions.clone()))?;
        r.register(Box::new(m.requests.clone()))?;
        r.register(Box::new(m.rejected.clone()))?;
        r.register(Box::new(m.model_info.clone()))?;
        r.register(Box::new(m.tokens_decoded.clone()))?;
        r.register(Box::new(m.forward_calls.clone()))?;
        r.register(Box::new(m.call_rows.clone()))?;
        r.register(Box::new(m.mixed_calls.clone()))?;
        r.register(Box::new(m.open_connections.clone()))?;
        r.register(Box::new(m.connections_refused.clone()))?;
        r.register(Box::new(m.reloads.clone()))?;
        r.register(Box::new(m.lane_restarts.clone()))?;
        r.register(Box::new(m.lanes_ready.clone()))?;
        r.register(Box::new(m.lanes_abandoned.clone()))?;
        r.register(Box::new(m.guarded.clone()))?;
        // Counters that exist from the start read 0, not "no data", so rates and ratios over
        // them are defined before the first rejection.
        for reason in REJECT_REASONS {
            let _ = m.rejected.with_label_values(&[reason]);
        }
        for reason in REFUSE_REASONS {
            let _ = m.connections_refused.with_label_values(&[reason]);
        }
        for outcome in RELOAD_OUTCOMES {
            let _ = m.reloads.with_label_values(&[outcome]);
        }
        for reason in LANE_RESTART_REASONS {
            let _ = m.lane_restarts.with_label_values(&[reason]);
        }
        for guard in GUARDS {
            let _ = m.guarded.with_label_values(&[guard]);
        }
        let _ = m.requests.with_label_values(&["Plan", "OK"]);
        Ok(m)
    }

    /// Records one answered plan, with the values its `Timing` reports. The decode stage is
    /// the decoding after the prefill call (`Timing.decode_s - Timing.prefill_s`).
    pub fn observe_plan(&self, t: &EngineTiming) {
        let s = &self.stage_duration;
        s.with_label_values(&[STAGES[0]]).observe(t.encode_s);
        s.with_label_values(&[STAGES[1]]).observe(t.prefill_s);
        s.with_label_values(&[STAGES[2]]).observe((t.decode_s - t.prefill_s).max(0.0));
        s.with_label_values(&[STAGES[3]]).observe(t.post_tune_s);
    }

    /// Records which guards held back the trajectory of one answered plan (its best candidate).
    pub fn observe_guards(&self, g: Guarded) {
        for (on, guard) in [(g.lead, GUARDS[0]), (g.road, GUARDS[1])] {
            if on {
                self.guarded.with_label_values(&[guard]).inc();
            }
        }
    }

    /// Records one planner call: its rows, and whether they were at mixed steps.
    pub fn observe_call(&self, rows: usize, mixed: bool) {
        self.forward_calls.inc();
        self.call_rows.observe(rows as f64);
        if mixed {
            self.mixed_calls.inc();
        }
    }

    /// Marks `name`/`version` as the loaded model, running its planner at `precision`.
    pub fn set_model(&self, name: &str, version: &str, precision: &str) {
        self.model_info.reset();
        self.model_info.with_label_values(&[name, version, precision]).set(1);
    }

    /// The Prometheus text exposition format (version 0.0.4).
    pub fn render(&self) -> String {
        let mut buf = Vec::new();
        if let Err(e) = TextEncoder::new().encode(&self.registry.gather(), &mut buf) {
            tracing::warn!(error = %e, "cannot encode metrics");
        }
        String::from_utf8(buf).unwrap_or_default()
    }
}

/// `dap_forward_duration_seconds{graph}`: one observation per ONNX Runtime call.
impl CallObserver for Metrics {
    fn graph_call(&self, graph: Graph, seconds: f64) {
        self.forward_duration.with_label_values(&[graph.name()]).observe(seconds);
    }
}

/// Serves `GET /metrics` on its own listener.
pub async fn serve(listener: tokio::net::TcpListener, metrics: std::sync::Arc<Metrics>) -> std::io::Result<()> {
    use axum::{routing::get, Router};
    let app = Router::new().route(
        "/metrics",
        get(move || {
            let m = metrics.clone();
            async move { ([("content-type", prometheus::TEXT_FORMAT)], m.render()) }
        }),
    );
    axum::serve(listener, app).await
}

#[cfg(test)]
mod tests;
