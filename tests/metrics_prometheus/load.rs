//! Closed-loop load over real gRPC, with a tally of what the responses said: codes, the sums
//! of their Timing fields, the batches they ran in.
use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

use dap::proto::planner_client::PlannerClient;
use dap::proto::{PlanRequest, PlanResponse, SamplingOptions};
use tokio::sync::Mutex;
use tonic::transport::Channel;

const REQUEST_ID: &str = "x-request-id";

/// What the load saw.
#[derive(Debug, Default, Clone)]
pub struct Tally {
    /// Responses by gRPC code name (dap::service::status::label).
    pub codes: BTreeMap<String, u64>,
    /// Sums over OK responses of Timing's fields; `decode` is decode_s - prefill_s.
    pub queue_s: f64,
    pub encode_s: f64,
    pub prefill_s: f64,
    pub decode_s: f64,
    pub post_tune_s: f64,
    pub total_s: f64,
    /// Trajectories returned (best plus candidates), over OK responses.
    pub trajectories: u64,
    /// Per batch id: (its rows, Timing.forward_calls): the rows of its OK responses (num_samples
    /// each), and the planner calls its responses reported.
    pub batches: BTreeMap<u64, (u32, u32)>,
    /// Largest batch a single-sample request ran in: batching across scenes.
    pub max_batch_single: u32,
    /// Client-side latencies of OK responses, seconds.
    pub client_s: Vec<f64>,
    /// Replies whose x-request-id was not the one sent, or whose Timing broke an invariant.
    pub problems: Vec<String>,
}

impl Tally {
    pub fn count(&self, code: &str) -> u64 {
        self.codes.get(code).copied().unwrap_or(0)
    }

    pub fn total(&self) -> u64 {
        self.codes.values().sum()
    }

    pub fn merge(&mut self, o: Tally) {
        for (k, v) in o.codes {
            *self.codes.entry(k).or_default() += v;
        }
        self.queue_s += o.queue_s;
        self.encode_s += o.encode_s;
        self.prefill_s += o.prefill_s;
        self.decode_s += o.decode_s;
        self.post_tune_s += o.post_tune_s;
        self.total_s += o.total_s;
        self.trajectories += o.trajectories;
        // A batch's rows come from several clients' responses: their counts add up.
        for (id, (rows, calls)) in o.batches {
            self.batches.entry(id).or_insert((0, calls)).0 += rows;
        }
        self.max_batch_single = self.max_batch_single.max(o.max_batch_single);
        self.client_s.extend(o.client_s);
        self.problems.extend(o.problems);
    }

    fn ok(&mut self, id: &str, rows: u32, r: &PlanResponse, client_s: f64) {
        let single = rows == 1;
        let Some(t) = r.timing else {
            self.problems.push(format!("{id}: no timing"));
            return;
        };
        let parts = t.queue_s + t.encode_s + t.decode_s + t.post_tune_s;
        let fields = [t.queue_s, t.encode_s, t.prefill_s, t.decode_s, t.post_tune_s, t.total_s, t.runtime_s];
        if fields.iter().any(|v| !v.is_finite() || *v < 0.0) {
            self.problems.push(format!("{id}: timing not finite and non-negative: {t:?}"));
        }
        // decode_s counts this batch's planner calls only, so the parts fit in the total.
        if t.prefill_s > t.decode_s || parts > t.total_s + 1e-6 || t.total_s > client_s + 1e-6 || t.batch_id == 0 {
            self.problems.push(format!("{id}: inconsistent timing {t:?} (parts {parts}, client {client_s})"));
        }
        self.queue_s += t.queue_s;
        self.encode_s += t.encode_s;
        self.prefill_s += t.prefill_s;
        self.decode_s += (t.decode_s - t.prefill_s).max(0.0);
        self.post_tune_s += t.post_tune_s;
        self.total_s += t.total_s;
        self.trajectories += 1 + r.candidates.len() as u64;
        self.batches.entry(t.batch_id).or_insert((0, t.forward_calls)).0 += rows;
        if single {
            self.max_batch_single = self.max_batch_single.max(t.batch_size);
        }
        self.client_s.push(client_s);
    }
}

/// Sends one Plan tagged with `id` and tallies the reply.
pub async fn plan(c: &mut PlannerClient<Channel>, req: PlanRequest, id: &str, tally: &mut Tally) {
    let rows = req.sampling.as_ref().map_or(1, |s| s.num_samples.max(1));
    let mut r = tonic::Request::new(req);
    r.metadata_mut().insert(REQUEST_ID, id.parse().expect("ascii id"));
    let t0 = Instant::now();
    let res = c.plan(r).await;
    let el = t0.elapsed().as_secs_f64();
    let (code, md) = match &res {
        Ok(resp) => (tonic::Code::Ok, resp.metadata().clone()),
        Err(st) => (st.code(), st.metadata().clone()),
    };
    *tally.codes.entry(dap::service::status::label(code).to_string()).or_default() += 1;
    if md.get(REQUEST_ID).and_then(|v| v.to_str().ok()) != Some(id) {
        tally.problems.push(format!("{id}: reply carries x-request-id {:?}", md.get(REQUEST_ID)));
    }
    if let Ok(resp) = res {
        tally.ok(id, rows, resp.get_ref(), el);
    }
}

/// The i-th request of a client: the fixture scenes in turn; every 4th asks for 2 samples
/// (so the BEV decoder runs, to score the candidates), staggered across the clients so that
/// some ask in the first round already, however few requests a slow machine completes.
pub fn request(scenes: &[PlanRequest], client: usize, i: usize) -> PlanRequest {
    let mut r = scenes[(client + i) % scenes.len()].clone();
    if (client + i) % 4 == 3 {
        r.sampling = Some(SamplingOptions {
            temperature: 1.0,
            top_k: 0,
            top_p: 0.0,
            seed: (client * 1000 + i) as u64,
            num_samples: 2,
            ..Default::default()
        });
    }
    r
}

/// `clients` closed-loop clients for `duration`.
pub async fn run(ch: Channel, scenes: Arc<Vec<PlanRequest>>, clients: usize, duration: Duration) -> Tally {
    let total = Arc::new(Mutex::new(Tally::default()));
    let t0 = Instant::now();
    let mut tasks = Vec::new();
    for k in 0..clients {
        let (ch, scenes, total) = (ch.clone(), scenes.clone(), total.clone());
        tasks.push(tokio::spawn(async move {
            let mut c = PlannerClient::new(ch);
            let mut tally = Tally::default();
            let mut i = 0;
            while t0.elapsed() < duration {
                plan(&mut c, request(&scenes, k, i), &format!("load-{k}-{i}"), &mut tally).await;
                i += 1;
            }
            total.lock().await.merge(tally);
        }));
    }
    for t in tasks {
        t.await.expect("load client");
    }
    let t = std::mem::take(&mut *total.lock().await);
    t
}

/// `n` single-sample requests at once: more than the queue holds.
pub async fn burst(ch: Channel, scenes: Arc<Vec<PlanRequest>>, n: usize, tag: usize) -> Tally {
    let mut tasks = Vec::new();
    for k in 0..n {
        let (ch, scenes) = (ch.clone(), scenes.clone());
        tasks.push(tokio::spawn(async move {
            let mut tally = Tally::default();
            let req = scenes[k % scenes.len()].clone();
            plan(&mut PlannerClient::new(ch), req, &format!("burst-{tag}-{k}"), &mut tally).await;
            tally
        }));
    }
    let mut total = Tally::default();
    for t in tasks {
        total.merge(t.await.expect("burst client"));
    }
    total
}
