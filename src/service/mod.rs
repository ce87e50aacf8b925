//! gRPC handlers: convert, validate, call the scheduler, convert back. The work lives below.
pub mod auth;
pub mod codec;
pub mod session;
pub mod status;
pub mod tls;
pub mod transport;
pub mod validate;
pub mod wire;

use std::sync::Arc;
use std::time::{Duration, Instant};

use tonic::{Request, Response, Status};
use tracing::Instrument;

use crate::config::Limits;
use crate::engine::sample::ActionRule;
use crate::engine::{Candidate, Model, PlanOutput};
use crate::error::PlanError;
use crate::metrics::Metrics;
use crate::proto::{
    planner_server::Planner, ActionDecode, BevForecast, BevRaster, GetModelInfoRequest, ModelInfo, PlanRequest,
    PlanResponse, Pose2D, RasterSpec, Timing, Trajectory, TrajectoryPoint, VehicleSize,
};
use crate::scheduler::Scheduler;
use crate::telemetry;
use crate::tokens::KinematicPoint;

#[derive(Clone)]
pub struct PlannerService {
    pub model: Arc<Model>,
    pub scheduler: Scheduler,
    pub metrics: Arc<Metrics>,
    pub limits: Limits,
    /// The open PlanStream sessions, capped per server and per connection; shared by every
    /// model generation of a server, so a reload does not reset the counts.
    pub sessions: Arc<session::Registry>,
}

impl AsRef<PlannerService> for PlannerService {
    fn as_ref(&self) -> &PlannerService {
        self
    }
}

/// The service a PlanStream tick is planned by, kept alive while the tick runs (for a
/// reloadable server, its model generation).
pub type Serving = Arc<dyn AsRef<PlannerService> + Send + Sync>;

/// The status message that ends open streams when the server drains (with UNAVAILABLE).
pub const DRAINING: &str =
    "the server is draining (shutting down): reconnect to another replica and open a new session";

/// Resolves once `drain` says true; never when its sender is gone without saying so.
pub async fn drained(drain: &mut tokio::sync::watch::Receiver<bool>) {
    if drain.wait_for(|d| *d).await.is_err() {
        std::future::pending::<()>().await;
    }
}

/// Parses a `grpc-timeout` header value ("<digits><unit>", unit one of H M S m u n).
pub fn parse_grpc_timeout(v: &str) -> Option<Duration> {
    if v.len() < 2 || v.len() > 9 {
        return None;
    }
    let (num, unit) = v.split_at(v.len() - 1);
    let n: u64 = num.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n.checked_mul(3600)?),
        "M" => Duration::from_secs(n.checked_mul(60)?),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

/// When a request's own `deadline_ms` (from its arrival at `start`; 0: none) or the call's
/// deadline, whichever is first, passes.
pub fn deadline(start: Instant, deadline_ms: u32, call: Option<Instant>) -> Option<Instant> {
    let own = (deadline_ms > 0).then(|| start + Duration::from_millis(deadline_ms as u64));
    match (own, call) {
        (Some(a), Some(b)) => Some(a.min(b)),
        (a, b) => a.or(b),
    }
}

fn point(t: f64, p: &KinematicPoint) -> TrajectoryPoint {
    TrajectoryPoint {
        t,
        pose: Some(Pose2D { x: p.x, y: p.y, yaw: p.yaw }),
        speed: p.speed,
        curvature: p.curvature,
        acceleration: p.acceleration,
    }
}

fn trajectory(dt: f64, pts: &[KinematicPoint], c: &Candidate) -> Trajectory {
    Trajectory {
        points: pts.iter().enumerate().map(|(i, p)| point((i + 1) as f64 * dt, p)).collect(),
        action_tokens: c.action_tokens.clone(),
        log_prob: c.log_prob,
        score: c.score,
        predicted_collisions: c.predicted_collisions,
    }
}

impl PlannerService {
    fn response(
        &self,
        req: &PlanRequest,
        out: PlanOutput,
        queue_s: f64,
        total_s: f64,
    ) -> Result<PlanResponse, PlanError> {
        let m = &self.model.manifest;
        let dt = m.dt_s;
        let mut cands = out.candidates.into_iter();
        let best = cands.next().ok_or_else(|| PlanError::Internal("no candidate decoded".into()))?;
        let bev_forecast = if req.return_bev_forecast || req.decode_bev_forecast {
            let r = &m.raster;
            let frame = best.bev_probs.len() / best.bev_tokens.len().max(1);
            let raster = |i: usize| {
                let p = best.bev_probs.get(i * frame..(i + 1) * frame).filter(|p| !p.is_empty())?;
                let data = p.iter().map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8).collect();
                Some(BevRaster { channels: r.num_channels() as u32, height: r.height, width: r.width, data })
            };
            let steps = best.bev_tokens.iter().enumerate();
            steps.map(|(i, t)| BevForecast { step: (i + 1) as u32, tokens: t.clone(), raster: raster(i) }).collect()
        } else {
            Vec::new()
        };
        let t = out.timing;
        Ok(PlanResponse {
            scene_id: req.scene_id.clone(),
            trajectory: Some(trajectory(dt, &best.points, &best)),
            raw_trajectory: Some(trajectory(dt, &best.raw, &best)),
            candidates: cands.map(|c| trajectory(dt, &c.points, &c)).collect(),
            bev_forecast,
            timing: Some(Timing {
                queue_s,
                encode_s: t.encode_s,
                decode_s: t.decode_s,
                post_tune_s: t.post_tune_s,
                total_s,
                forward_calls: t.forward_calls,
                batch_size: t.batch_size,
                runtime_s: t.runtime_s,
                batch_id: t.batch_id,
                frames_encoded: t.frames_encoded,
                prefill_s: t.prefill_s,
                mixed_step_calls: t.mixed_step_calls,
            }),
            model: m.name.clone(),
            model_version: m.version.clone(),
            error: None,
        })
    }

    /// Records the request metrics and maps the error, in one place for every method.
    fn record<T>(&self, method: &str, start: Instant, r: Result<T, PlanError>) -> Result<T, Status> {
        match r {
            Ok(v) => {
                self.count(method, start, tonic::Code::Ok);
                Ok(v)
            }
            Err(e) => Err(self.refuse(method, start, &e)),
        }
    }

    /// The status of a failed call, counted in the request metrics.
    fn refuse(&self, method: &str, start: Instant, e: &PlanError) -> Status {
        let code = status::code(e);
        self.count(method, start, code);
        if code == tonic::Code::InvalidArgument || code == tonic::Code::NotFound {
            self.metrics.rejected.with_label_values(&["invalid"]).inc();
        }
        status::to_status(e)
    }

    fn count(&self, method: &str, start: Instant, code: tonic::Code) {
        let label = status::label(code);
        self.metrics.requests.with_label_values(&[method, label]).inc();
        self.metrics.request_duration.with_label_values(&[method, label]).observe(start.elapsed().as_secs_f64());
    }

    fn finish<T>(&self, method: &str, start: Instant, r: Result<T, PlanError>) -> Result<Response<T>, Status> {
        self.record(method, start, r).map(Response::new)
    }

    /// A reply without a plan: a recorded tick, or (with `error`) a refused one.
    fn bare_reply(&self, scene_id: String) -> PlanResponse {
        let m = &self.model.manifest;
        PlanResponse { scene_id, model: m.name.clone(), model_version: m.version.clone(), ..Default::default() }
    }

    /// Validates a request's input, then queues it unless its deadline has already passed
    /// (the work is dropped before it is encoded); a DEADLINE_EXCEEDED names `deadline_ms`
    /// when the request set one.
    async fn run_plan(
        &self,
        req: &PlanRequest,
        known_codes: Vec<Vec<i64>>,
        deadline: Option<Instant>,
    ) -> Result<(PlanOutput, f64), PlanError> {
        let mut input = validate::validate(req, &self.model, &self.limits)?;
        input.known_codes = known_codes;
        let own = |e: PlanError| match e {
            PlanError::DeadlineExceeded(m) if req.deadline_ms > 0 => {
                PlanError::DeadlineExceeded(format!("{m} (deadline_ms = {} from arrival)", req.deadline_ms))
            }
            e => e,
        };
        if deadline.is_some_and(|d| Instant::now() >= d) {
            return Err(own(PlanError::DeadlineExceeded("before the plan was queued".into())));
        }
        self.scheduler.submit(input, deadline).await.map_err(own)
    }

    /// Opens a PlanStream session (docs/STREAMING.md). Each tick is planned by the service
    /// `current` gives at that tick, held only while the tick runs: after a reload the session's
    /// next tick goes to the new model, its frames kept and their cached codes dropped (they
    /// belong to the old encoder), and nothing of the stream keeps the old model loaded. Once
    /// `drain` turns true the session finishes the tick it is working on (its reply is sent) and
    /// ends with UNAVAILABLE [`DRAINING`]; a tick that arrives after that is not planned.
    pub fn open_stream(
        &self,
        request: Request<tonic::Streaming<PlanRequest>>,
        current: Box<dyn Fn() -> Serving + Send + Sync>,
        mut drain: tokio::sync::watch::Receiver<bool>,
    ) -> Result<Response<<Self as Planner>::PlanStreamStream>, Status> {
        let permit = match self.sessions.open(request.remote_addr()) {
            Ok(p) => p,
            Err(e) => {
                self.metrics.rejected.with_label_values(&["overloaded"]).inc();
                return Err(self.refuse("PlanStream", Instant::now(), &e));
            }
        };
        let mut inbound = request.into_inner();
        let (tx, rx) = tokio::sync::mpsc::channel(2);
        let m = &self.model.manifest;
        let mut session = session::Session::new(m.history_steps, m.dt_s);
        // The model whose codes the session caches (a Weak: it does not keep the model loaded).
        let mut encoder = Arc::downgrade(&self.model);
        let idle = Duration::from_secs_f64(self.limits.stream_idle_timeout_s);
        tokio::spawn(async move {
            // Held as long as the session: its history and codes count against the cap.
            let _permit = permit;
            // One tick at a time: replies stay in order and the session sees each tick once.
            loop {
                let next = tokio::select! {
                    // `biased`: a drain wins over a tick that came with it.
                    biased;
                    _ = drained(&mut drain) => None,
                    r = tokio::time::timeout(idle, inbound.message()) => Some(r),
                };
                let g = current();
                let svc: &PlannerService = (*g).as_ref();
                let msg = match next {
                    None => {
                        svc.count("PlanStream", Instant::now(), tonic::Code::Unavailable);
                        let _ = tx.send(Err(Status::unavailable(DRAINING))).await;
                        break;
                    }
                    Some(Ok(Ok(Some(msg)))) => msg,
                    Some(Ok(Ok(None))) => break,
                    Some(Ok(Err(e))) => {
                        tracing::debug!(error = %e, "stream closed by the client");
                        break;
                    }
                    Some(Err(_)) => {
                        let e = PlanError::DeadlineExceeded(format!(
                            "(no tick for {} s, limits.stream_idle_timeout_s): the session is closed, open a new one",
                            idle.as_secs_f64()
                        ));
                        let _ = tx.send(Err(svc.refuse("PlanStream", Instant::now(), &e))).await;
                        break;
                    }
                };
                if encoder.as_ptr() != Arc::as_ptr(&svc.model) {
                    // Moved to a reloaded model: the same serving contract (reload::compatible),
                    // so the frames stay; the codes are the old encoder's.
                    session.forget_codes();
                    encoder = Arc::downgrade(&svc.model);
                }
                let start = Instant::now();
                let span =
                    tracing::info_span!("plan_stream_tick", scene_id = %validate::loggable_scene_id(&msg.scene_id));
                let scene_id = validate::loggable_scene_id(&msg.scene_id).to_string();
                let r = svc.stream_tick(&mut session, msg).instrument(span).await;
                // A refused tick is answered in band and the session goes on; only the
                // transport (the client's stream, the idle timeout) or a drain ends it.
                let reply = match r {
                    Ok(resp) => {
                        svc.count("PlanStream", start, tonic::Code::Ok);
                        resp
                    }
                    Err(e) => {
                        svc.refuse("PlanStream", start, &e);
                        PlanResponse { error: Some(status::tick_error(&e)), ..svc.bare_reply(scene_id) }
                    }
                };
                // The generation is let go before the reply waits for the client.
                drop(g);
                if tx.send(Ok(reply)).await.is_err() {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))))
    }

    /// One tick of a PlanStream session (docs/STREAMING.md). The tick's frame joins the history
    /// only if the tick is answered: planned, recorded (`skip_plan`), or not yet covered.
    async fn stream_tick(
        &self,
        session: &mut session::Session,
        mut msg: PlanRequest,
    ) -> Result<PlanResponse, PlanError> {
        let start = Instant::now();
        let deadline = deadline(start, msg.deadline_ms, None);
        let pending = session.accept(&mut msg, &self.model.manifest.raster)?;
        if msg.skip_plan {
            validate::scene_id(&msg.scene_id)?;
            session.commit(pending);
            return Ok(self.bare_reply(msg.scene_id));
        }
        let mut built = match session.build(&pending, &msg) {
            Ok(b) => b,
            Err(e @ PlanError::FailedPrecondition(_)) => {
                // A valid frame that only leaves the history short: it is kept.
                session.commit(pending);
                return Err(e);
            }
            Err(e) => return Err(e),
        };
        let known = std::mem::take(&mut built.known);
        let (out, queue_s) = self.run_plan(&built.request, known, deadline).await?;
        session.commit(pending);
        session.store_codes(&built, &out.history_codes);
        self.response(&built.request, out, queue_s, start.elapsed().as_secs_f64())
    }
}

struct InflightGuard<'a>(&'a Metrics);

impl<'a> InflightGuard<'a> {
    fn new(m: &'a Metrics) -> Self {
        m.inflight.inc();
        Self(m)
    }
}

impl Drop for InflightGuard<'_> {
    fn drop(&mut self) {
        self.0.inflight.dec();
    }
}

#[tonic::async_trait]
impl Planner for PlannerService {
    type PlanStreamStream =
        std::pin::Pin<Box<dyn tokio_stream::Stream<Item = Result<PlanResponse, Status>> + Send + 'static>>;

    async fn plan_stream(
        &self,
        request: Request<tonic::Streaming<PlanRequest>>,
    ) -> Result<Response<Self::PlanStreamStream>, Status> {
        // Served by this service alone, and never drained (the sender is gone at once).
        let svc: Serving = Arc::new(self.clone());
        self.open_stream(request, Box::new(move || svc.clone()), tokio::sync::watch::channel(false).1)
    }

    async fn plan(&self, request: Request<PlanRequest>) -> Result<Response<PlanResponse>, Status> {
        let start = Instant::now();
        // Decremented on drop, so a cancelled call (client gone) does not leak the gauge.
        let _inflight = InflightGuard::new(&self.metrics);
        let call_deadline = request
            .metadata()
            .get("grpc-timeout")
            .and_then(|v| v.to_str().ok())
            .and_then(parse_grpc_timeout)
            // Answer a little before the client's deadline, so that DEADLINE_EXCEEDED (ours)
            // reaches the client before tonic's own timers (server or client side) turn it into
            // CANCELLED "Timeout expired".
            .map(|d| start + d.saturating_sub((d / 5).min(Duration::from_millis(20))));
        let request_id = telemetry::request_id(request.metadata());
        let req = request.into_inner();
        let deadline = deadline(start, req.deadline_ms, call_deadline);
        let span = telemetry::plan_span(validate::loggable_scene_id(&req.scene_id), &request_id);
        let r = async {
            let (out, queue_s) = self.run_plan(&req, Vec::new(), deadline).await?;
            telemetry::record_batch(out.timing.batch_id);
            self.response(&req, out, queue_s, start.elapsed().as_secs_f64())
        }
        .instrument(span.clone())
        .await;
        span.in_scope(|| telemetry::log_plan(&r));
        telemetry::tag_reply(self.finish("Plan", start, r), &request_id)
    }

    async fn get_model_info(&self, _request: Request<GetModelInfoRequest>) -> Result<Response<ModelInfo>, Status> {
        let start = Instant::now();
        let m = &self.model.manifest;
        let r = &m.raster;
        let info = ModelInfo {
            name: m.name.clone(),
            version: m.version.clone(),
            history_steps: m.history_steps as u32,
            horizon_steps: m.horizon_steps as u32,
            step_seconds: m.dt_s,
            bev_tokens_per_step: m.bev_tokens_per_step as u32,
            codebook_size: m.codebook_size as u32,
            raster: Some(RasterSpec {
                channels: r.channels.clone(),
                height: r.height,
                width: r.width,
                meters_per_pixel: r.meters_per_pixel,
                ego_row: r.ego_row,
                ego_col: r.ego_col,
            }),
            curvature_bins: m.actions.kappa_centers.len() as u32,
            acceleration_bins: m.actions.accel_centers.len() as u32,
            parameters: m.model.parameters,
            flops_per_plan: m.model.flops_per_plan,
            layers: m.model.n_layers as u32,
            d_model: m.model.d_model as u32,
            experts: m.model.n_experts as u32,
            experts_top_k: m.model.expert_top_k as u32,
            vocab_size: m.vocab.size as u32,
            action_decode: match m.decoding.action {
                ActionRule::Argmax => ActionDecode::Argmax,
                ActionRule::Expected => ActionDecode::Expected,
            } as i32,
            precision: self.model.precision.name().to_string(),
            precisions: m.precisions().iter().map(|p| p.name().to_string()).collect(),
            ego_size: Some(VehicleSize { length_m: r.ego_length_m, width_m: r.ego_width_m }),
            ego_state_features: self
                .model
                .ego_state
                .as_ref()
                .map_or_else(Vec::new, |e| e.names().iter().map(|n| n.to_string()).collect()),
        };
        self.finish("GetModelInfo", start, Ok(info))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grpc_timeout_units() {
        assert_eq!(parse_grpc_timeout("100m"), Some(Duration::from_millis(100)));
        assert_eq!(parse_grpc_timeout("2S"), Some(Duration::from_secs(2)));
        assert_eq!(parse_grpc_timeout("5u"), Some(Duration::from_micros(5)));
        assert_eq!(parse_grpc_timeout("x"), None);
        assert_eq!(parse_grpc_timeout("10q"), None);
        assert_eq!(parse_grpc_timeout("1234567890S"), None);
    }
}
