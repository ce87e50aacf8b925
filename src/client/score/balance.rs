//! Plan calls spread over every endpoint by tower's power-of-two-choices balancer, with the
//! number of in-flight requests as each endpoint's load; retries with backoff on UNAVAILABLE
//! and RESOURCE_EXHAUSTED, a deadline per attempt.
use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use tonic::codegen::http;
use tonic::transport::Channel;
use tonic::{Code, Status};
use tower::balance::p2c::Balance;
use tower::buffer::Buffer;
use tower::discover::ServiceList;
use tower::load::{CompleteOnResponse, PendingRequests};
use tower::util::BoxCloneService;
use tower::{Service, ServiceExt};

use crate::client::connect::{Authed, Connector};
use crate::proto::planner_client::PlannerClient;
use crate::proto::{PlanRequest, PlanResponse};

type Req = http::Request<tonic::body::Body>;
type BoxError = Box<dyn std::error::Error + Send + Sync>;
/// Consecutive transport failures after which an endpoint leaves the balancer.
const EJECT_AFTER: u32 = 3;

/// A channel that fails `poll_ready` once its calls failed at the transport level
/// `EJECT_AFTER` times in a row, so the balancer drops it (a dead server answers fast and
/// would otherwise look like the least loaded endpoint).
#[derive(Clone)]
pub struct Ejecting {
    inner: Channel,
    failures: Arc<AtomicU32>,
    url: Arc<str>,
}

impl Service<Req> for Ejecting {
    type Response = http::Response<tonic::body::Body>;
    type Error = BoxError;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, BoxError>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), BoxError>> {
        if self.failures.load(Ordering::Relaxed) >= EJECT_AFTER {
            return Poll::Ready(Err(format!("{}: ejected after {EJECT_AFTER} transport failures", self.url).into()));
        }
        self.inner.poll_ready(cx).map_err(|e| -> BoxError { Box::new(e) })
    }

    fn call(&mut self, req: Req) -> Self::Future {
        let (fut, failures) = (self.inner.call(req), self.failures.clone());
        Box::pin(async move {
            match fut.await {
                Ok(r) => {
                    failures.store(0, Ordering::Relaxed);
                    Ok(r)
                }
                Err(e) => {
                    failures.fetch_add(1, Ordering::Relaxed);
                    Err(e.into())
                }
            }
        })
    }
}

type Endpoints = ServiceList<Vec<PendingRequests<Ejecting>>>;
/// Type-erased (the balancer's and buffer's future types are too deep for `tokio::spawn`'s
/// `Send` inference).
type Balanced = BoxCloneService<Req, http::Response<tonic::body::Body>, ClientError>;

/// A client-side failure (transport, buffer, balancer) as a concrete error type: tonic's
/// generated client needs `Into<StdError>` and a `Box<dyn Error>` there trips `Send` inference.
#[derive(Debug)]
pub struct ClientError(BoxError);

impl std::fmt::Display for ClientError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.0.fmt(f)
    }
}

impl std::error::Error for ClientError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        self.0.source()
    }
}

/// Retry and deadline settings.
#[derive(Debug, Clone, Copy)]
pub struct RetryPolicy {
    pub attempts: u32,
    pub first_backoff: Duration,
    pub max_backoff: Duration,
    pub deadline: Duration,
}

/// A cloneable client over every endpoint.
#[derive(Clone)]
pub struct Planner {
    client: PlannerClient<Authed<Balanced>>,
    policy: RetryPolicy,
    conn: Arc<Connector>,
}

/// One answered plan: the reply, the client-side latency of the successful attempt, attempts.
pub struct Answer {
    pub response: PlanResponse,
    pub latency_s: f64,
    pub attempts: u32,
}

/// Whether a failure is worth another attempt: the server is away or shedding load. A
/// transport failure surfaces as UNAVAILABLE, or UNKNOWN when it comes from the balancer.
fn retryable(s: &Status) -> bool {
    matches!(s.code(), Code::Unavailable | Code::ResourceExhausted | Code::DeadlineExceeded)
        || (s.code() == Code::Unknown && s.metadata().get("grpc-status").is_none())
}

impl Planner {
    /// Every endpoint connects with `conn`'s TLS settings and sends its bearer token.
    pub fn new(urls: &[String], conn: &Connector, policy: RetryPolicy, buffer: usize) -> Result<Planner, String> {
        let mut endpoints = Vec::with_capacity(urls.len());
        for u in urls {
            let e = conn.endpoint(u).map_err(|e| format!("--server {e}"))?;
            let svc = Ejecting { inner: e.connect_lazy(), failures: Arc::default(), url: u.as_str().into() };
            endpoints.push(PendingRequests::new(svc, CompleteOnResponse::default()));
        }
        if endpoints.is_empty() {
            return Err("no --server given".into());
        }
        let balance: Balance<Endpoints, Req> = Balance::new(ServiceList::new(endpoints));
        let balanced = BoxCloneService::new(Buffer::new(balance, buffer.max(1)).map_err(ClientError));
        Ok(Planner { client: PlannerClient::new(conn.authed(balanced)), policy, conn: Arc::new(conn.clone()) })
    }

    /// A failed plan in words (`Connector::explain`).
    pub fn explain(&self, s: &Status) -> String {
        self.conn.explain(s)
    }

    /// Plans `req`, retrying retryable failures with exponential backoff.
    /// (Boxed: `Send` is checked here, where the service type is known.)
    pub fn plan(&mut self, req: PlanRequest) -> Pin<Box<dyn Future<Output = Result<Answer, Status>> + Send + '_>> {
        Box::pin(self.plan_inner(req))
    }

    async fn plan_inner(&mut self, req: PlanRequest) -> Result<Answer, Status> {
        let p = self.policy;
        let mut backoff = p.first_backoff;
        let mut attempt = 0;
        loop {
            attempt += 1;
            let mut r = tonic::Request::new(req.clone());
            r.set_timeout(p.deadline);
            let t0 = Instant::now();
            let out = match tokio::time::timeout(p.deadline, self.client.plan(r)).await {
                Ok(out) => out,
                Err(_) => Err(Status::deadline_exceeded(format!("no answer in {:?}", p.deadline))),
            };
            match out {
                Ok(resp) => {
                    let latency_s = t0.elapsed().as_secs_f64();
                    return Ok(Answer { response: resp.into_inner(), latency_s, attempts: attempt });
                }
                Err(s) if retryable(&s) && attempt < p.attempts => {
                    tokio::time::sleep(backoff).await;
                    backoff = (backoff * 2).min(p.max_backoff);
                }
                Err(s) => return Err(s),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn retries_only_what_may_succeed_later() {
        assert!(retryable(&Status::unavailable("down")));
        assert!(retryable(&Status::resource_exhausted("queue full")));
        assert!(!retryable(&Status::invalid_argument("bad raster")));
        assert!(!retryable(&Status::internal("bug")));
        assert!(!retryable(&Status::not_found("no model")));
    }
}
