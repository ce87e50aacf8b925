//! Hot model reload: the Planner served through a switchable generation (a model, its
//! scheduler and lanes). A reload loads the model directory again and opens new lanes; new
//! requests go to the new generation while requests already accepted, and open PlanStream
//! sessions, finish on the one they started on. A generation's lanes stop (after serving what
//! they hold) once no request refers to it any more.
use std::pin::Pin;
use std::sync::{Arc, RwLock};
use std::task::{Context, Poll};

use tokio_stream::Stream;
use tonic::{Request, Response, Status};

use crate::proto::{planner_server::Planner, GetModelInfoRequest, ModelInfo, PlanRequest, PlanResponse};
use crate::service::PlannerService;

/// One model and its lanes; closes the lanes when the last request using it is done.
pub struct Generation(pub PlannerService);

impl Drop for Generation {
    fn drop(&mut self) {
        self.0.scheduler.close();
    }
}

/// The Planner over the current generation; clones share it.
#[derive(Clone)]
pub struct Reloadable {
    current: Arc<RwLock<Arc<Generation>>>,
}

impl Reloadable {
    pub fn new(svc: PlannerService) -> Self {
        Self { current: Arc::new(RwLock::new(Arc::new(Generation(svc)))) }
    }

    pub fn current(&self) -> Arc<Generation> {
        self.current.read().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// Sends new requests to `svc`; the previous generation drains on its own.
    pub fn switch(&self, svc: PlannerService) {
        let new = Arc::new(Generation(svc));
        let old = std::mem::replace(&mut *self.current.write().unwrap_or_else(|e| e.into_inner()), new);
        drop(old);
    }
}

/// A reply stream that keeps its generation alive until the stream ends.
pub struct Held<S> {
    inner: S,
    _generation: Arc<Generation>,
}

impl<S: Stream + Unpin> Stream for Held<S> {
    type Item = S::Item;
    fn poll_next(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        Pin::new(&mut self.inner).poll_next(cx)
    }
}

#[tonic::async_trait]
impl Planner for Reloadable {
    type PlanStreamStream = Held<<PlannerService as Planner>::PlanStreamStream>;

    async fn plan_stream(
        &self,
        request: Request<tonic::Streaming<PlanRequest>>,
    ) -> Result<Response<Self::PlanStreamStream>, Status> {
        let g = self.current();
        let r = g.0.plan_stream(request).await?;
        Ok(r.map(|inner| Held { inner, _generation: g }))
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
