//! Hot model reload: the Planner served through a switchable generation (a model, its
//! scheduler and lanes). A reload loads the model directory again and opens new lanes; new
//! requests go to the new generation while requests already accepted finish on the one they
//! started on; an open PlanStream session moves to the new generation at its next tick (its
//! frames kept, its cached codes dropped). A generation's lanes stop (after serving what they
//! hold) once no request or tick refers to it any more.
//!
//! The drain signal lives here too: [`Reloadable::drain`] ends every open PlanStream session
//! with UNAVAILABLE once its current tick is answered (`service::DRAINING`).
//!
//! Before it switches, a reload checks the new model against the serving contract of the one
//! serving ([`compatible`]: what clients build their requests from and read from the replies)
//! and plans probe scenes on the new lanes ([`probe`]); a model that fails either is refused and
//! the current one keeps serving.
use std::sync::{Arc, RwLock};

use tonic::{Request, Response, Status};

use crate::config::Limits;
use crate::engine::manifest::Manifest;
use crate::engine::Model;
use crate::proto::{
    planner_server::Planner, BevRaster, EgoState, GetModelInfoRequest, ModelInfo, PlanRequest, PlanResponse, Pose2D,
};
use crate::scheduler::Scheduler;
use crate::service::{validate, PlannerService};

/// Err naming every difference between the serving contracts of `old` and `new`: the history
/// and horizon (steps and step), the raster spec clients draw (channels, size, scale, ego pixel,
/// orientation) and the action vocabulary (curvature and acceleration bins) that the replies'
/// tokens index. A reload that changed any of them would break clients built against the
/// current model without telling them.
pub fn compatible(old: &Manifest, new: &Manifest) -> Result<(), String> {
    let mut diff = Vec::new();
    let mut cmp = |what: &str, a: String, b: String| {
        if a != b {
            diff.push(format!("{what} {a} -> {b}"));
        }
    };
    cmp("history_steps", old.history_steps.to_string(), new.history_steps.to_string());
    cmp("horizon_steps", old.horizon_steps.to_string(), new.horizon_steps.to_string());
    cmp("dt_s", old.dt_s.to_string(), new.dt_s.to_string());
    let (a, b) = (&old.raster, &new.raster);
    cmp("raster.channels", format!("{:?}", a.channels), format!("{:?}", b.channels));
    cmp("raster.size", format!("{}x{}", a.height, a.width), format!("{}x{}", b.height, b.width));
    cmp("raster.meters_per_pixel", a.meters_per_pixel.to_string(), b.meters_per_pixel.to_string());
    cmp("raster.ego_pixel", format!("({}, {})", a.ego_row, a.ego_col), format!("({}, {})", b.ego_row, b.ego_col));
    cmp("raster.orientation", a.orientation.clone(), b.orientation.clone());
    cmp(
        "actions.kappa_centers",
        format!("{:?}", old.actions.kappa_centers),
        format!("{:?}", new.actions.kappa_centers),
    );
    cmp(
        "actions.accel_centers",
        format!("{:?}", old.actions.accel_centers),
        format!("{:?}", new.actions.accel_centers),
    );
    if diff.is_empty() {
        Ok(())
    } else {
        Err(format!("not compatible with the model serving: {}", diff.join("; ")))
    }
}

/// Probe scenes for a model: a straight drive at 10 m/s and a standing start, over blank
/// rasters and over fully drivable ones.
pub fn probe_requests(m: &Manifest) -> Vec<PlanRequest> {
    let h = m.history_steps;
    let r = &m.raster;
    let mut out = Vec::new();
    for (k, (speed, fill)) in [(10.0, 0u8), (0.0, 255u8)].into_iter().enumerate() {
        let ego_history = (0..h)
            .map(|i| {
                let t = (i as f64 - (h - 1) as f64) * m.dt_s;
                EgoState { t, pose: Some(Pose2D { x: speed * t, y: 0.0, yaw: 0.0 }), speed, acceleration: 0.0 }
            })
            .collect();
        let bev_history = (0..h)
            .map(|_| BevRaster {
                channels: r.num_channels() as u32,
                height: r.height,
                width: r.width,
                data: vec![fill; r.bytes()],
            })
            .collect();
        out.push(PlanRequest { scene_id: format!("reload-probe-{k}"), ego_history, bev_history, ..Default::default() });
    }
    out
}

/// Plans the probe scenes on `scheduler` (the new model's lanes) within `timeout`: each must
/// validate and come back with a full-horizon trajectory (the engine refuses non-finite ones).
pub async fn probe(
    model: &Model,
    scheduler: &Scheduler,
    limits: &Limits,
    timeout: std::time::Duration,
) -> Result<(), String> {
    let t = model.manifest.horizon_steps;
    for req in probe_requests(&model.manifest) {
        let input = validate::validate(&req, model, limits).map_err(|e| format!("probe {}: {e}", req.scene_id))?;
        let deadline = std::time::Instant::now() + timeout;
        let (out, _) =
            scheduler.submit(input, Some(deadline)).await.map_err(|e| format!("probe {}: {e}", req.scene_id))?;
        let n = out.candidates.first().map_or(0, |c| c.points.len());
        if n != t {
            return Err(format!("probe {}: expected a trajectory of {t} points, got {n}", req.scene_id));
        }
    }
    Ok(())
}

/// One model and its lanes; closes the lanes when the last request using it is done.
pub struct Generation(pub PlannerService);

impl Drop for Generation {
    fn drop(&mut self) {
        self.0.scheduler.close();
    }
}

impl AsRef<PlannerService> for Generation {
    fn as_ref(&self) -> &PlannerService {
        &self.0
    }
}

/// The Planner over the current generation, and the drain signal of its streams; clones share
/// both.
#[derive(Clone)]
pub struct Reloadable {
    current: Arc<RwLock<Arc<Generation>>>,
    drain: Arc<tokio::sync::watch::Sender<bool>>,
}

impl Reloadable {
    pub fn new(svc: PlannerService) -> Self {
        let drain = Arc::new(tokio::sync::watch::channel(false).0);
        Self { current: Arc::new(RwLock::new(Arc::new(Generation(svc)))), drain }
    }

    pub fn current(&self) -> Arc<Generation> {
        self.current.read().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// Sends new requests, and the next tick of every open session, to `svc`; the previous
    /// generation drains on its own.
    pub fn switch(&self, svc: PlannerService) {
        let new = Arc::new(Generation(svc));
        let old = std::mem::replace(&mut *self.current.write().unwrap_or_else(|e| e.into_inner()), new);
        drop(old);
    }

    /// Starts the drain of the streams: each open PlanStream session answers the tick it is
    /// working on, then ends with UNAVAILABLE; so do sessions opened later.
    pub fn drain(&self) {
        self.drain.send_replace(true);
    }

    /// Turns true when [`Self::drain`] is called (for other streams that must end then).
    pub fn draining(&self) -> tokio::sync::watch::Receiver<bool> {
        self.drain.subscribe()
    }
}

#[tonic::async_trait]
impl Planner for Reloadable {
    type PlanStreamStream = <PlannerService as Planner>::PlanStreamStream;

    async fn plan_stream(
        &self,
        request: Request<tonic::Streaming<PlanRequest>>,
    ) -> Result<Response<Self::PlanStreamStream>, Status> {
        let this = self.clone();
        let current = Box::new(move || -> crate::service::Serving { this.current() });
        self.current().0.open_stream(request, current, self.draining())
    }

    async fn plan(&self, request: Request<PlanRequest>) -> Result<Response<PlanResponse>, Status> {
        let g = self.current();
        g.0.plan(request).await
    }

    async fn get_model_info(&self, request: Request<GetModelInfoRequest>) -> Result<Response<ModelInfo>, Status> {
        let g = self.current();
        g.0.get_model_info(request).await
    }
}
