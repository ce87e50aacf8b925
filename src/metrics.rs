//! Prometheus metrics, in base units, with the names of DESIGN.md.
use prometheus::{
    Encoder, Histogram, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge, IntGaugeVec, Opts, Registry,
    TextEncoder,
};

/// Sub-millisecond to seconds.
const LATENCY_BUCKETS: &[f64] =
    &[0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0];
const BATCH_BUCKETS: &[f64] = &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0];

pub struct Metrics {
    pub registry: Registry,
    pub request_duration: HistogramVec,
    pub queue_wait: Histogram,
    pub stage_duration: HistogramVec,
    pub forward_duration: HistogramVec,
    pub batch_size: Histogram,
    pub queue_depth: IntGauge,
    pub inflight: IntGauge,
    pub requests: IntCounterVec,
    pub rejected: IntCounterVec,
    pub model_info: IntGaugeVec,
    pub tokens_decoded: IntCounter,
    pub forward_calls: IntCounter,
}

fn hist(name: &str, help: &str, buckets: &[f64]) -> HistogramOpts {
    HistogramOpts::new(name, help).buckets(buckets.to_vec())
}

impl Metrics {
    pub fn new() -> Result<Self, prometheus::Error> {
        let m = Self {
            registry: Registry::new(),
            request_duration: HistogramVec::new(
                hist("dap_request_duration_seconds", "gRPC request duration", LATENCY_BUCKETS),
                &["method", "code"],
            )?,
            queue_wait: Histogram::with_opts(hist("dap_queue_wait_seconds", "Time queued before a batch", LATENCY_BUCKETS))?,
            stage_duration: HistogramVec::new(
                hist("dap_stage_duration_seconds", "Duration of a plan's stages", LATENCY_BUCKETS),
                &["stage"],
            )?,
            forward_duration: HistogramVec::new(
                hist("dap_forward_duration_seconds", "ONNX Runtime call duration", LATENCY_BUCKETS),
                &["graph"],
            )?,
            batch_size: Histogram::with_opts(hist("dap_batch_size", "Rows per batch", BATCH_BUCKETS))?,
            queue_depth: IntGauge::new("dap_queue_depth", "Requests waiting in the queue")?,
            inflight: IntGauge::new("dap_inflight_requests", "Requests being handled")?,
            requests: IntCounterVec::new(Opts::new("dap_requests_total", "Requests by method and code"), &["method", "code"])?,
            rejected: IntCounterVec::new(Opts::new("dap_rejected_total", "Rejected requests by reason"), &["reason"])?,
            model_info: IntGaugeVec::new(Opts::new("dap_model_info", "The loaded model"), &["name", "version"])?,
            tokens_decoded: IntCounter::new("dap_tokens_decoded_total", "BEV and action tokens decoded")?,
            forward_calls: IntCounter::new("dap_forward_calls_total", "Planner graph calls")?,
        };
        let r = &m.registry;
        r.register(Box::new(m.request_duration.clone()))?;
        r.register(Box::new(m.queue_wait.clone()))?;
        r.register(Box::new(m.stage_duration.clone()))?;
        r.register(Box::new(m.forward_duration.clone()))?;
        r.register(Box::new(m.batch_size.clone()))?;
        r.register(Box::new(m.queue_depth.clone()))?;
        r.register(Box::new(m.inflight.clone()))?;
        r.register(Box::new(m.requests.clone()))?;
        r.register(Box::new(m.rejected.clone()))?;
        r.register(Box::new(m.model_info.clone()))?;
        r.register(Box::new(m.tokens_decoded.clone()))?;
        r.register(Box::new(m.forward_calls.clone()))?;
        Ok(m)
    }

    pub fn render(&self) -> String {
        let mut buf = Vec::new();
        if let Err(e) = TextEncoder::new().encode(&self.registry.gather(), &mut buf) {
            tracing::warn!(error = %e, "cannot encode metrics");
        }
        String::from_utf8(buf).unwrap_or_default()
    }
}

/// Serves `GET /metrics` on its own listener.
pub async fn serve(listener: tokio::net::TcpListener, metrics: std::sync::Arc<Metrics>) -> std::io::Result<()> {
    use axum::{routing::get, Router};
    let app = Router::new().route(
        "/metrics",
        get(move || {
            let m = metrics.clone();
            async move { ([("content-type", "text/plain; version=0.0.4")], m.render()) }
        }),
    );
    axum::serve(listener, app).await
}
