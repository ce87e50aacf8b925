//! Plan calls spread over every address of every `--server` by tower's power-of-two-choices
//! balancer, with the number of in-flight requests as each endpoint's load. The endpoints come
//! from a discovery change stream: the addresses resolved at the start, then the ones a periodic
//! re-resolution adds and removes (`client::resolve`). An endpoint whose call failed at the
//! transport level or with UNAVAILABLE sits out a growing cool-down, so that the retry goes to
//! another one; retries with backoff on UNAVAILABLE and RESOURCE_EXHAUSTED, a deadline per
//! attempt.
use std::collections::{BTreeMap, HashMap};
use std::convert::Infallible;
use std::future::Future;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use tokio::sync::mpsc;
use tonic::codegen::http;
use tonic::transport::Channel;
use tonic::{Code, Status};
use tower::balance::p2c::Balance;
use tower::buffer::Buffer;
use tower::discover::Change;
use tower::load::{CompleteOnResponse, PendingRequests};
use tower::util::BoxCloneService;
use tower::{Service, ServiceExt};

use crate::client::connect::{Authed, Connector};
use crate::client::resolve::{Resolved, Resolver};
use crate::proto::planner_client::PlannerClient;
use crate::proto::{PlanRequest, PlanResponse};

type Req = http::Request<tonic::body::Body>;
type BoxError = Box<dyn std::error::Error + Send + Sync>;
/// The cool-down after one failure; it doubles with each further failure in a row.
const COOL_FIRST: Duration = Duration::from_millis(250);
/// The longest cool-down: a dead endpoint that stays listed costs one attempt this often.
const COOL_MAX: Duration = Duration::from_secs(5);

/// Which endpoint (`ip:port`) served a reply: an extension of the HTTP response, which tonic
/// hands on in `Response::extensions`.
#[derive(Clone, Debug)]
pub struct Served(pub Arc<str>);

/// Failed attempts per endpoint, shared by every endpoint the run has had.
type FailureCounts = Arc<Mutex<BTreeMap<String, u64>>>;

/// A channel to one address that is not ready while it cools down after a failed call (a dead
/// server answers fast and would otherwise look like the least loaded endpoint, and the retry
/// of the failed call should go elsewhere).
pub struct Cooling {
    inner: Channel,
    /// Failures in a row.
    failures: Arc<AtomicU32>,
    until: Arc<Mutex<Option<Instant>>>,
    label: Arc<str>,
    counts: FailureCounts,
    sleep: Option<Pin<Box<tokio::time::Sleep>>>,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

impl Service<Req> for Cooling {
    type Response = http::Response<tonic::body::Body>;
    type Error = BoxError;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, BoxError>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), BoxError>> {
        let until = *lock(&self.until);
        match until {
            Some(u) if Instant::now() < u => {
                let deadline = tokio::time::Instant::from_std(u);
                let sleep = match &mut self.sleep {
                    Some(s) if s.deadline() == deadline => s,
                    slot => slot.insert(Box::pin(tokio::time::sleep_until(deadline))),
                };
                if sleep.as_mut().poll(cx).is_pending() {
                    return Poll::Pending;
                }
            }
            _ => {}
        }
        self.sleep = None;
        self.inner.poll_ready(cx).map_err(|e| -> BoxError { Box::new(e) })
    }

    fn call(&mut self, req: Req) -> Self::Future {
        let fut = self.inner.call(req);
        let (failures, until, label, counts) =
            (self.failures.clone(), self.until.clone(), self.label.clone(), self.counts.clone());
        Box::pin(async move {
            let out = fut.await;
            // A trailers-only reply carries its status in the headers.
            let unavailable = |r: &http::Response<_>| r.headers().get("grpc-status").is_some_and(|v| v == "14");
            if out.as_ref().map_or(true, unavailable) {
                let n = failures.fetch_add(1, Ordering::Relaxed).min(16);
                *lock(&until) = Some(Instant::now() + COOL_FIRST.saturating_mul(1 << n).min(COOL_MAX));
                *lock(&counts).entry(label.to_string()).or_default() += 1;
            } else {
                failures.store(0, Ordering::Relaxed);
                *lock(&until) = None;
            }
            let mut r = out?;
            r.extensions_mut().insert(Served(label));
            Ok(r)
        })
    }
}

type Endpoint = PendingRequests<Cooling>;

/// The discovery change stream the balancer reads: endpoints in and out, by address.
pub struct Changes(mpsc::UnboundedReceiver<Change<SocketAddr, Endpoint>>);

impl tokio_stream::Stream for Changes {
    type Item = Result<Change<SocketAddr, Endpoint>, Infallible>;

    fn poll_next(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        self.0.poll_recv(cx).map(|c| c.map(Ok))
    }
}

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
    failures: FailureCounts,
}

/// One answered plan: the reply, the client-side latency of the successful attempt, attempts,
/// the endpoint that served it.
pub struct Answer {
    pub response: PlanResponse,
    pub latency_s: f64,
    pub attempts: u32,
    pub endpoint: Option<Arc<str>>,
}

/// Whether a failure is worth another attempt: the server is away or shedding load. A
/// transport failure surfaces as UNAVAILABLE, or UNKNOWN when it comes from the balancer.
fn retryable(s: &Status) -> bool {
    matches!(s.code(), Code::Unavailable | Code::ResourceExhausted | Code::DeadlineExceeded)
        || (s.code() == Code::Unknown && s.metadata().get("grpc-status").is_none())
}

/// The endpoints handed to the balancer, and what adds and removes them.
struct Endpoints {
    resolver: Resolver,
    conn: Connector,
    counts: FailureCounts,
    tx: mpsc::UnboundedSender<Change<SocketAddr, Endpoint>>,
    /// The addresses in the balancer.
    live: HashMap<SocketAddr, usize>,
}

impl Endpoints {
    /// Inserts the addresses of `now` not yet balanced over and removes those no longer in it
    /// (calls in flight on a removed endpoint finish); `announce`: say so on stderr. An endpoint
    /// that cannot be built is skipped and its error returned (the first one).
    fn apply(&mut self, now: &[Resolved], announce: bool) -> Result<(), String> {
        let mut first_err = None;
        for r in now {
            if self.live.contains_key(&r.addr) {
                continue;
            }
            let t = &self.resolver.targets[r.target];
            let e = match self.conn.endpoint_at(t, r.addr) {
                Ok(e) => e,
                Err(e) => {
                    first_err.get_or_insert(format!("--server {e}"));
                    continue;
                }
            };
            let svc = Cooling {
                inner: e.connect_lazy(),
                failures: Arc::default(),
                until: Arc::default(),
                label: r.addr.to_string().into(),
                counts: self.counts.clone(),
                sleep: None,
            };
            if self.tx.send(Change::Insert(r.addr, PendingRequests::new(svc, CompleteOnResponse::default()))).is_err() {
                return Ok(()); // the balancer is gone: the run is over
            }
            self.live.insert(r.addr, r.target);
            if announce {
                eprintln!("dap-cli: endpoint {} of {} added", r.addr, t.url);
            }
        }
        let gone: Vec<(SocketAddr, usize)> =
            self.live.iter().filter(|(a, _)| !now.iter().any(|r| r.addr == **a)).map(|(a, t)| (*a, *t)).collect();
        for (addr, target) in gone {
            self.live.remove(&addr);
            let _ = self.tx.send(Change::Remove(addr));
            if announce {
                eprintln!("dap-cli: endpoint {addr} of {} removed", self.resolver.targets[target].url);
            }
        }
        first_err.map_or(Ok(()), Err)
    }

    /// Resolves again every `every` until the balancer is gone; a failed resolution keeps the
    /// endpoints there are (and is reported once).
    async fn refresh(mut self, every: Duration) {
        let mut last_err: Option<String> = None;
        loop {
            tokio::select! {
                _ = self.tx.closed() => return,
                _ = tokio::time::sleep(every) => {}
            }
            let err = match self.resolver.resolve().await {
                Ok(now) => self.apply(&now, true).err(),
                Err(e) => Some(format!("re-resolving the servers: {e}; keeping the {} endpoints", self.live.len())),
            };
            if let Some(e) = &err {
                if last_err.as_ref() != Some(e) {
                    eprintln!("warning: {e}");
                }
            }
            last_err = err;
        }
    }
}

impl Planner {
    /// Balances over the addresses `initial` (what `resolver` resolved to), connecting with
    /// `conn`'s TLS settings and sending its bearer token; with `every`, a background task
    /// resolves again that often and adds and removes endpoints (when some server is a name).
    pub fn new(
        resolver: Resolver,
        initial: &[Resolved],
        every: Option<Duration>,
        conn: &Connector,
        policy: RetryPolicy,
        buffer: usize,
    ) -> Result<Planner, String> {
        let (tx, rx) = mpsc::unbounded_channel();
        let failures = FailureCounts::default();
        let mut set = Endpoints { resolver, conn: conn.clone(), counts: failures.clone(), tx, live: HashMap::new() };
        set.apply(initial, false)?;
        if set.live.is_empty() {
            return Err("no server address to connect to".into());
        }
        if let Some(every) = every.filter(|_| set.resolver.has_names()) {
            tokio::spawn(set.refresh(every));
        }
        let balance: Balance<Changes, Req> = Balance::new(Changes(rx));
        let balanced = BoxCloneService::new(Buffer::new(balance, buffer.max(1)).map_err(ClientError));
        let client = PlannerClient::new(conn.authed(balanced));
        Ok(Planner { client, policy, conn: Arc::new(conn.clone()), failures })
    }

    /// Over every address `urls` resolve to now (DNS), without re-resolving.
    pub async fn connect(
        urls: &[String],
        conn: &Connector,
        policy: RetryPolicy,
        buffer: usize,
    ) -> Result<Planner, String> {
        let resolver = Resolver::new(urls, None)?;
        let initial = resolver.resolve().await?;
        Planner::new(resolver, &initial, None, conn, policy, buffer)
    }

    /// Failed attempts (transport failures and UNAVAILABLE) so far, by endpoint.
    pub fn failed_attempts(&self) -> BTreeMap<String, u64> {
        lock(&self.failures).clone()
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
                    let endpoint = resp.extensions().get::<Served>().map(|s| s.0.clone());
                    return Ok(Answer { response: resp.into_inner(), latency_s, attempts: attempt, endpoint });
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
