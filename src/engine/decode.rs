//! Autoregressive decoding in cohorts: exactly 2T planner calls per plan, whatever M is,
//! reusing the KV cache (docs/DECODING.md).
//!
//! A cohort is a set of rows that entered together, so every row in it sits at the same step
//! with the same past length: one planner call serves them all with no padding. This is what
//! keeps a row's tokens bitwise independent of its batch neighbours: ONNX Runtime gives the
//! same logits for a row whatever the batch size at equal past length, but padding the past
//! to a longer length changes the softmax reduction and with it the rounding (measured:
//! ~2e-6). The scheduler interleaves cohorts call by call, so new requests join between the
//! decode steps of running ones (continuous batching at step granularity) and finished ones
//! leave. The K candidates of one scene share its prefill call; their cache is fanned out once.
use super::error::EngineError;
use super::graphs::{Graph, Graphs, PlannerInputs};
use super::layout::{block_mask, Layout, Tokens};
use super::sample::{log_prob, ActionRule, Sampler};
use crate::tokens::ActionTokenizer;

/// Teacher-forced tokens: the decoder feeds these instead of its own samples.
#[derive(Debug, Clone)]
pub struct Forced {
    pub bev: Vec<Vec<u32>>,
    pub actions: Vec<u32>,
}

#[derive(Debug, Clone, Default)]
pub struct RowOut {
    /// [T][M] codebook indices.
    pub bev: Vec<Vec<u32>>,
    pub actions: Vec<u32>,
    /// Σ log p(A_s) of the chosen action tokens under the model.
    pub log_prob: f64,
    /// f32[T, M, K] over the BEV range, when recorded.
    pub bev_logits: Vec<f32>,
    /// f32[T, A] over the action range, when recorded.
    pub action_logits: Vec<f32>,
}

pub struct Row {
    /// Index of the scene (within the cohort) this row is a candidate of.
    pub scene: usize,
    pub sampler: Sampler,
    pub forced: Option<Forced>,
    pub record_logits: bool,
    pub out: RowOut,
    /// The next call (a) input of this row: A_{s-1}.
    pending: Tokens,
}

impl Row {
    pub fn new(scene: usize, sampler: Sampler, forced: Option<Forced>, record_logits: bool) -> Self {
        Self { scene, sampler, forced, record_logits, out: RowOut::default(), pending: Tokens::default() }
    }
}

#[derive(Debug, Clone, Copy, Default)]
pub struct DecodeStats {
    pub forward_calls: u32,
    /// Seconds inside the planner graph.
    pub runtime_s: f64,
    /// Seconds of the first call, which carries the whole prefix.
    pub prefill_s: f64,
    /// Largest number of rows in one call.
    pub max_rows: u32,
}

/// Cache geometry: [L, B, h, P, d].
#[derive(Debug, Clone, Copy)]
pub struct KvDims {
    pub layers: usize,
    pub heads: usize,
    pub head_dim: usize,
}

/// From a [L, B_in, h, len, d] cache, builds [L, rows.len(), h, keep, d] whose row i is input
/// row rows[i] cut to its first `keep` positions: drops query positions, fans out candidates
/// and compacts away rows that left, in one copy.
fn regather(src: &[f32], kv: KvDims, b_in: usize, len: usize, keep: usize, rows: &[usize]) -> Vec<f32> {
    let (h, d) = (kv.heads, kv.head_dim);
    let mut out = Vec::with_capacity(kv.layers * rows.len() * h * keep * d);
    for l in 0..kv.layers {
        for &r in rows {
            for head in 0..h {
                let start = ((l * b_in + r) * h + head) * len * d;
                out.extend_from_slice(&src[start..start + keep * d]);
            }
        }
    }
    out
}

pub struct Cohort {
    pub rows: Vec<Row>,
    /// Prefix of each scene; consumed by the first call.
    prefixes: Vec<Tokens>,
    /// Next future step to decode (1 … T); T + 1 when done.
    step: usize,
    /// Whether call (b) is next.
    phase_b: bool,
    past: usize,
    pk: Vec<f32>,
    pv: Vec<f32>,
    /// Rows in the cache now: scenes before the first call, rows after it.
    cache_rows: usize,
    pub stats: DecodeStats,
}

impl Cohort {
    /// `prefixes[i]` is scene i's prefix; each row names its scene.
    pub fn new(prefixes: Vec<Tokens>, rows: Vec<Row>) -> Self {
        Self {
            rows,
            prefixes,
            step: 1,
            phase_b: false,
            past: 0,
            pk: Vec::new(),
            pv: Vec::new(),
            cache_rows: 0,
            stats: DecodeStats::default(),
        }
    }

    pub fn done(&self, lay: &Layout) -> bool {
        self.step > lay.t || self.rows.is_empty()
    }

    /// Removes the rows for which `keep(row)` is false, compacting the cache.
    pub fn retain(&mut self, kv: KvDims, mut keep: impl FnMut(&Row) -> bool) {
        let flags: Vec<bool> = self.rows.iter().map(&mut keep).collect();
        if flags.iter().all(|k| *k) {
            return;
        }
        if self.cache_rows == self.rows.len() && self.past > 0 {
            let kept: Vec<usize> = (0..flags.len()).filter(|i| flags[*i]).collect();
            self.pk = regather(&self.pk, kv, self.cache_rows, self.past, self.past, &kept);
            self.pv = regather(&self.pv, kv, self.cache_rows, self.past, self.past, &kept);
            self.cache_rows = kept.len();
        }
        let mut i = 0;
        self.rows.retain(|_| {
            i += 1;
            flags[i - 1]
        });
    }

    fn call(
        &mut self,
        graphs: &mut Graphs,
        kv: KvDims,
        v_size: usize,
        new: &[&Tokens],
        n_logits: usize,
    ) -> Result<Vec<f32>, EngineError> {
        let b = new.len();
        let s = new.first().map_or(0, |t| t.len());
        let mask1 = block_mask(self.past, new[0]);
        let mut inp = PlannerInputs {
            batch: b,
            seq: s,
            input_ids: Vec::with_capacity(b * s),
            step_ids: Vec::with_capacity(b * s),
            slot_ids: Vec::with_capacity(b * s),
            type_ids: Vec::with_capacity(b * s),
            mask: Vec::with_capacity(b * mask1.len()),
            logit_index: Vec::with_capacity(b * n_logits),
            n_logits,
        };
        for t in new {
            if t.len() != s {
                return Err(EngineError::Input(format!("rows disagree on the layout: {} vs {s} positions", t.len())));
            }
            inp.input_ids.extend_from_slice(&t.ids);
            inp.step_ids.extend_from_slice(&t.steps);
            inp.slot_ids.extend_from_slice(&t.slots);
            inp.type_ids.extend_from_slice(&t.types);
            inp.mask.extend_from_slice(&mask1);
            inp.logit_index.extend((s - n_logits..s).map(|i| i as i64));
        }
        let (pk, pv) = (std::mem::take(&mut self.pk), std::mem::take(&mut self.pv));
        let out = graphs.plan_step(inp, pk, pv, [kv.layers, b, kv.heads, self.past, kv.head_dim])?;
        let cache = kv.layers * b * kv.heads * (self.past + s) * kv.head_dim;
        if out.logits.len() != b * n_logits * v_size
            || out.present_key.len() != cache
            || out.present_value.len() != cache
        {
            return Err(EngineError::output(
                Graph::Planner,
                format!(
                    "returned {} logits and {} cache values, expected {} and {cache}",
                    out.logits.len(),
                    out.present_key.len(),
                    b * n_logits * v_size
                ),
            ));
        }
        self.stats.forward_calls += 1;
        self.stats.runtime_s += out.seconds;
        self.stats.max_rows = self.stats.max_rows.max(b as u32);
        if self.step == 1 && !self.phase_b {
            self.stats.prefill_s = out.seconds;
        }
        self.pk = out.present_key;
        self.pv = out.present_value;
        self.cache_rows = b;
        self.past += s;
        Ok(out.logits)
    }

    /// Runs the next planner call for every row of the cohort. Greedy rows pick their action
    /// tokens by `rule` (the model's) unless their request chose one; `tok` is the model's grid.
    pub fn advance(
        &mut self,
        graphs: &mut Graphs,
        lay: &Layout,
        kv: KvDims,
        tok: &ActionTokenizer,
        rule: ActionRule,
    ) -> Result<(), EngineError> {
        if self.done(lay) {
            return Ok(());
        }
        let (m, v, s) = (lay.m, lay.vocab, self.step);
        if !self.phase_b {
            // (a) [A_{s-1} | prefix, Q_1 … Q_M] → V_s, all M in parallel. The first call runs
            // once per scene; its candidates fan out from its cache.
            let first = s == 1;
            let inputs: Vec<Tokens> = if first {
                std::mem::take(&mut self.prefixes)
            } else {
                self.rows.iter().map(|r| r.pending.clone()).collect()
            };
            let new: Vec<Tokens> = inputs
                .into_iter()
                .map(|mut t| {
                    lay.push_query_block(&mut t, s);
                    t
                })
                .collect();
            let refs: Vec<&Tokens> = new.iter().collect();
            let logits = self.call(graphs, kv, v.size, &refs, m)?;
            // Drop the Q positions from the cache: no real token ever attends to them.
            let len = self.past;
            let keep = len - m;
            let src_rows: Vec<usize> =
                if first { self.rows.iter().map(|r| r.scene).collect() } else { (0..self.rows.len()).collect() };
            self.pk = regather(&self.pk, kv, self.cache_rows, len, keep, &src_rows);
            self.pv = regather(&self.pv, kv, self.cache_rows, len, keep, &src_rows);
            self.cache_rows = src_rows.len();
            self.past = keep;
            for (i, row) in self.rows.iter_mut().enumerate() {
                let src = src_rows[i];
                let mut codes = Vec::with_capacity(m);
                for j in 0..m {
                    let off = (src * m + j) * v.size + v.bev_start;
                    let l = &logits[off..off + v.n_codes];
                    if row.record_logits {
                        row.out.bev_logits.extend_from_slice(l);
                    }
                    let picked = match &row.forced {
                        Some(f) => f.bev.get(s - 1).and_then(|b| b.get(j)).copied().unwrap_or(0),
                        None => row.sampler.pick(l) as u32,
                    };
                    codes.push(picked);
                }
                row.pending = lay.bev_block(s, &codes);
                row.out.bev.push(codes);
            }
            self.phase_b = true;
        } else {
            // (b) [V_s] → A_s.
            let new: Vec<Tokens> = self.rows.iter().map(|r| r.pending.clone()).collect();
            let refs: Vec<&Tokens> = new.iter().collect();
            let logits = self.call(graphs, kv, v.size, &refs, 1)?;
            for (i, row) in self.rows.iter_mut().enumerate() {
                let off = i * v.size + v.action_start;
                let l = &logits[off..off + v.n_actions];
                if row.record_logits {
                    row.out.action_logits.extend_from_slice(l);
                }
                let a = match &row.forced {
                    Some(f) => f.actions.get(s - 1).copied().unwrap_or(0),
                    None if row.sampler.is_greedy() && row.sampler.action_rule(rule) == ActionRule::Expected => {
                        tok.expected_token(l).ok_or_else(|| {
                            let n = tok.num_tokens();
                            let msg =
                                format!("the action logits of step {s} are not {n} finite values (got {})", l.len());
                            EngineError::output(Graph::Planner, msg)
                        })?
                    }
                    None => row.sampler.pick(l) as u32,
                };
                row.out.log_prob += log_prob(l, a as usize);
                row.out.actions.push(a);
                row.pending = lay.action(s, a);
            }
            self.phase_b = false;
            self.step += 1;
        }
        Ok(())
    }
}
