//! Autoregressive decoding over a per-lane pool of rows: one planner call per lane step for
//! every row in flight, whatever its step, phase or past length (docs/DECODING.md).
//!
//! Each row owns one slot of a fixed-capacity KV cache (`KvCache`, CAP positions) and writes
//! its new positions at its own `write_index`; every call gives every row S = M + 1 new
//! positions: a prefill chunk, a call (a) `[A_{s-1}, Q_1…Q_M]` or a call (b) `[V_s, PAD]`.
//! The attention of every row reduces over the call's window of the cache (for a windowed graph
//! the positions up to the last new one of any row, otherwise all CAP) under a mask that the
//! server builds, and the columns past a row's own positions are masked, so a row's arithmetic
//! is the same whatever shares its call and wherever it sits in it: its tokens are bitwise those
//! of its solo run (`tests/batching.rs`). Rows join the
//! pool between calls and leave when done; the K candidates of a scene share its prefill and
//! its first call (a), then fan out by copying the leader's cache slot.
use super::error::EngineError;
use super::fault::Fault;
use super::graphs::{Graph, Graphs, KvCache, PlannerInputs};
use super::layout::{Layout, Tokens};
#[cfg(test)]
use super::sample::SamplingParams;
use super::sample::{log_prob, ActionRule, Sampler};
use crate::spec::{TYPE_ACTION, TYPE_BEV, TYPE_QUERY};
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

/// Where a row is in its plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    /// Prefill chunk j of H: `prefix[j·W .. (j+1)·W]`.
    Prefill(usize),
    /// Call (a) of the current step.
    A,
    /// Call (b) of the current step.
    B,
    Done,
}

pub struct Row {
    /// The admitted batch this row belongs to (`Pool::admit`).
    pub group: u64,
    /// Index of the scene (within its batch) this row is a candidate of.
    pub scene: usize,
    /// Which candidate of its scene (0 … K−1).
    pub candidate: usize,
    pub sampler: Sampler,
    pub forced: Option<Forced>,
    pub record_logits: bool,
    /// The scene's ego state as the planner's `ego_state` input takes it (F values; empty for a
    /// planner without it). Fed on every call of the row.
    pub ego: Vec<f32>,
    pub out: RowOut,
    /// Next future step to decode (1 … T).
    step: usize,
    phase: Phase,
    /// Cache position of the next call's first new position.
    pos: usize,
    /// The scene's prefix while prefilling; afterwards the tokens carried into the next call:
    /// A_{s-1} before call (a), V_s before call (b).
    pending: Tokens,
    /// Candidates 1 … K−1 of the scene, waiting for this leader's first call (a).
    followers: Vec<Row>,
}

impl Row {
    pub fn new(
        group: u64,
        scene: usize,
        candidate: usize,
        sampler: Sampler,
        forced: Option<Forced>,
        record_logits: bool,
    ) -> Self {
        Self {
            group,
            scene,
            candidate,
            sampler,
            forced,
            record_logits,
            ego: Vec::new(),
            out: RowOut::default(),
            step: 1,
            phase: Phase::Prefill(0),
            pos: 0,
            pending: Tokens::default(),
            followers: Vec::new(),
        }
    }

    /// The row with the scene's `ego_state` values.
    pub fn with_ego(mut self, ego: Vec<f32>) -> Self {
        self.ego = ego;
        self
    }

    /// The step and phase, for telling calls of mixed steps apart.
    fn stage(&self) -> (usize, Phase) {
        (self.step, self.phase)
    }
}

/// What one batch's rows went through.
#[derive(Debug, Clone, Copy, Default)]
pub struct DecodeStats {
    /// Planner calls that carried at least one of its rows.
    pub forward_calls: u32,
    /// Seconds inside the planner graph over those calls.
    pub runtime_s: f64,
    /// Seconds of the calls that carried its prefill chunks.
    pub prefill_s: f64,
    /// Largest number of rows in one of those calls.
    pub max_rows: u32,
    /// Those calls that also carried rows at another step or phase.
    pub mixed_calls: u32,
}

/// One finished planner call, as the lane reports it.
#[derive(Debug, Clone, Copy, Default)]
pub struct CallReport {
    pub rows: usize,
    /// Whether its rows were at more than one (step, phase).
    pub mixed: bool,
    pub seconds: f64,
}

/// Cache geometry.
#[derive(Debug, Clone, Copy)]
pub struct KvDims {
    pub layers: usize,
    pub heads: usize,
    pub head_dim: usize,
    /// CAP: positions per row.
    pub capacity: usize,
}

/// The rows in flight on one lane and their cache slots: row i is in slot i.
pub struct Pool {
    rows: Vec<Row>,
    cache: KvCache,
    /// Per admitted batch: its stats, its fault, and its finished rows.
    groups: Vec<Group>,
}

struct Group {
    id: u64,
    stats: DecodeStats,
    fault: Option<Fault>,
    /// Rows in the pool or waiting as followers.
    live: usize,
    finished: Vec<Row>,
}

impl Pool {
    pub fn new(kv: KvDims) -> Self {
        Self {
            rows: Vec::new(),
            cache: KvCache::new(kv.layers, kv.heads, kv.capacity, kv.head_dim),
            groups: Vec::new(),
        }
    }

    /// Rows decoding now, followers included.
    pub fn rows_in_flight(&self) -> usize {
        self.groups.iter().map(|g| g.live).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// Admits batch `group`: one leader row per scene (its prefix, candidates 1… as followers).
    /// `rows[i]` are scene i's candidates, in order.
    pub fn admit(&mut self, group: u64, prefixes: Vec<Tokens>, rows: Vec<Vec<Row>>, fault: Option<Fault>) {
        let mut live = 0;
        for (prefix, mut cands) in prefixes.into_iter().zip(rows) {
            if cands.is_empty() {
                continue;
            }
            live += cands.len();
            let mut leader = cands.remove(0);
            leader.pending = prefix;
            leader.followers = cands;
            self.rows.push(leader);
        }
        self.groups.push(Group { id: group, stats: DecodeStats::default(), fault, live, finished: Vec::new() });
    }

    /// Removes the rows of `group` for which `keep` is false (callers gone), followers included.
    pub fn retain(&mut self, group: u64, mut keep: impl FnMut(&Row) -> bool) {
        let mut i = 0;
        while i < self.rows.len() {
            if self.rows[i].group != group {
                i += 1;
                continue;
            }
            let before = self.rows[i].followers.len();
            self.rows[i].followers.retain(&mut keep);
            let dropped = before - self.rows[i].followers.len();
            if let Some(g) = self.groups.iter_mut().find(|g| g.id == group) {
                g.live -= dropped;
            }
            if keep(&self.rows[i]) {
                i += 1;
                continue;
            }
            let row = self.remove(i);
            // Its followers need its cache: they go with it.
            if let Some(g) = self.groups.iter_mut().find(|g| g.id == group) {
                g.live -= 1 + row.followers.len();
            }
        }
        if let Some(g) = self.groups.iter_mut().find(|g| g.id == group) {
            g.finished.retain(&mut keep);
        }
    }

    /// Drops a whole batch (failed or abandoned); returns nothing of it.
    pub fn evict(&mut self, group: u64) {
        self.retain(group, |_| false);
        self.groups.retain(|g| g.id != group);
    }

    /// The batches whose every row is done.
    pub fn done_groups(&self) -> Vec<u64> {
        self.groups.iter().filter(|g| g.live == 0).map(|g| g.id).collect()
    }

    /// Takes a done batch's rows (sorted by scene, then candidate) and its stats.
    pub fn take(&mut self, group: u64) -> Option<(Vec<Row>, DecodeStats)> {
        let i = self.groups.iter().position(|g| g.id == group && g.live == 0)?;
        let g = self.groups.swap_remove(i);
        let mut rows = g.finished;
        rows.sort_by_key(|r| (r.scene, r.candidate));
        Some((rows, g.stats))
    }

    /// Groups with rows in the pool now: those a failed call fails.
    pub fn groups_in_flight(&self) -> Vec<u64> {
        let mut ids: Vec<u64> = self.rows.iter().map(|r| r.group).collect();
        ids.sort_unstable();
        ids.dedup();
        ids
    }

    /// Row i leaves the pool; the last row moves into its slot.
    fn remove(&mut self, i: usize) -> Row {
        let last = self.rows.len() - 1;
        if i != last {
            self.cache.copy_row(last, i, self.cache.capacity);
        }
        self.rows.swap_remove(i)
    }

    /// The fault the next call applies: the first that any batch in it asks for.
    pub fn fault(&self) -> Option<Fault> {
        let ids = self.groups_in_flight();
        self.groups.iter().filter(|g| ids.contains(&g.id)).find_map(|g| g.fault)
    }

    /// One planner call for every row in the pool. Greedy rows pick their action tokens by
    /// `rule` (the model's) unless their request chose one; `tok` is the model's grid. On an
    /// error the pool is left as before the call, its cache cleared: the caller fails the
    /// batches of `groups_in_flight` and evicts them.
    pub fn step(
        &mut self,
        graphs: &mut Graphs,
        lay: &Layout,
        tok: &ActionTokenizer,
        rule: ActionRule,
    ) -> Result<CallReport, EngineError> {
        if self.rows.is_empty() {
            return Ok(CallReport::default());
        }
        let b = self.rows.len();
        let (m, v) = (lay.m, lay.vocab);
        let w = m + 1;
        let cap = self.cache.capacity;
        self.cache.reserve_rows(b);
        // The mask's width: the columns up to the last new position of any row, for a graph with
        // the attention window; the whole capacity otherwise. Columns past a row's own new
        // positions are masked either way, so a row's tokens do not depend on its neighbours.
        let kv =
            if graphs.kv_window { self.rows.iter().map(|r| (r.pos + w).min(cap)).max().unwrap_or(cap) } else { cap };
        let mut inp = PlannerInputs {
            batch: b,
            seq: w,
            input_ids: Vec::with_capacity(b * w),
            step_ids: Vec::with_capacity(b * w),
            slot_ids: Vec::with_capacity(b * w),
            type_ids: Vec::with_capacity(b * w),
            kv,
            mask: Vec::with_capacity(b * w * kv),
            write_index: Vec::with_capacity(b),
            logit_index: Vec::new(),
            ego_state: Vec::with_capacity(b * graphs.ego_features),
        };
        // Per row: where its logits start in the output.
        let mut logit_at = Vec::with_capacity(b);
        for (i, row) in self.rows.iter().enumerate() {
            let (new, pad) = call_tokens(lay, row)?;
            if new.len() != w || row.pos + w > cap {
                return Err(EngineError::Input(format!(
                    "row of {} positions at {} does not fit the layout (S = {w}, capacity {cap})",
                    new.len(),
                    row.pos
                )));
            }
            inp.input_ids.extend_from_slice(&new.ids);
            inp.step_ids.extend_from_slice(&new.steps);
            inp.slot_ids.extend_from_slice(&new.slots);
            inp.type_ids.extend_from_slice(&new.types);
            push_row_mask(&mut inp.mask, row.pos, &new, pad, kv);
            inp.write_index.push(row.pos as i64);
            // Every call, every phase: the graph reads it at the command position only.
            inp.ego_state.extend_from_slice(&row.ego);
            logit_at.push(inp.logit_index.len());
            let base = (i * w) as i64;
            match row.phase {
                Phase::A => inp.logit_index.extend((1..=m).map(|j| base + j as i64)),
                Phase::B => inp.logit_index.push(base + m as i64 - 1),
                Phase::Prefill(_) | Phase::Done => {}
            }
        }
        let n_logits = inp.logit_index.len();
        let stages: Vec<(usize, Phase)> = self.rows.iter().map(Row::stage).collect();
        let mixed = stages.iter().any(|s| *s != stages[0]);
        let (logits, seconds) = match graphs.plan_call(inp, &mut self.cache) {
            Ok(r) => r,
            Err(e) => {
                self.cache.clear();
                return Err(e);
            }
        };
        if logits.len() != n_logits * v.size {
            self.cache.clear();
            return Err(EngineError::output(
                Graph::Planner,
                format!("returned {} logits, expected {} × {}", logits.len(), n_logits, v.size),
            ));
        }
        // Stats: every batch with a row in this call.
        for g in &mut self.groups {
            let mine: Vec<&Row> = self.rows.iter().filter(|r| r.group == g.id).collect();
            if mine.is_empty() {
                continue;
            }
            g.stats.forward_calls += 1;
            g.stats.runtime_s += seconds;
            g.stats.max_rows = g.stats.max_rows.max(b as u32);
            if mine.iter().any(|r| matches!(r.phase, Phase::Prefill(_))) {
                g.stats.prefill_s += seconds;
            }
            if mixed {
                g.stats.mixed_calls += 1;
            }
        }
        // Advance every row; errors past this point leave the cache consistent.
        let mut fanned = Vec::new();
        let mut failed = None;
        for (i, row) in self.rows.iter_mut().enumerate() {
            let at = logit_at[i];
            let res = match row.phase {
                Phase::Prefill(j) => {
                    let h = lay.h;
                    row.pos += w;
                    if j + 1 < h {
                        row.phase = Phase::Prefill(j + 1);
                    } else {
                        // The prefix's last token, A_0, opens step 1's call (a).
                        let last = row.pending.len() - 1;
                        row.pending = slice_tokens(&row.pending, last, last + 1);
                        row.phase = Phase::A;
                    }
                    Ok(())
                }
                Phase::A => {
                    let l = &logits[at * v.size..(at + m) * v.size];
                    if !row.followers.is_empty() {
                        // The candidates fan out from here: same cache, same logits, own samplers.
                        for f in std::mem::take(&mut row.followers) {
                            fanned.push((i, f));
                        }
                    }
                    pick_bev(lay, row, l);
                    Ok(())
                }
                Phase::B => pick_action(lay, row, &logits[at * v.size..(at + 1) * v.size], tok, rule),
                Phase::Done => Ok(()),
            };
            if let Err(e) = res {
                failed = Some(e);
                break;
            }
        }
        if let Some(e) = failed {
            return Err(e);
        }
        // Followers take their leader's logits of this call (a) and a copy of its cache.
        for (leader, mut f) in fanned {
            let slot = self.rows.len();
            self.cache.reserve_rows(slot + 1);
            // Positions up to and including A_0; the query block is overwritten by call (b).
            let (pos, step) = (self.rows[leader].pos, self.rows[leader].step);
            self.cache.copy_row(leader, slot, pos);
            let at = logit_at[leader];
            f.step = step;
            f.phase = Phase::A;
            f.pos = pos - 1;
            pick_bev(lay, &mut f, &logits[at * v.size..(at + m) * v.size]);
            self.rows.push(f);
        }
        // Finished rows leave their slots.
        let mut i = 0;
        while i < self.rows.len() {
            if self.rows[i].phase != Phase::Done {
                i += 1;
                continue;
            }
            let row = self.remove(i);
            if let Some(g) = self.groups.iter_mut().find(|g| g.id == row.group) {
                g.live -= 1;
                g.finished.push(row);
            }
        }
        Ok(CallReport { rows: b, mixed, seconds })
    }
}

/// The tokens of a row's next call, and whether the last one is the PAD of a call (b).
fn call_tokens(lay: &Layout, row: &Row) -> Result<(Tokens, bool), EngineError> {
    let w = lay.m + 1;
    Ok(match row.phase {
        Phase::Prefill(j) => (slice_tokens(&row.pending, j * w, (j + 1) * w), false),
        Phase::A => {
            let mut t = row.pending.clone();
            lay.push_query_block(&mut t, row.step);
            (t, false)
        }
        Phase::B => {
            let mut t = row.pending.clone();
            t.push(lay.vocab.pad, lay.future_step(row.step), 0, TYPE_ACTION);
            (t, true)
        }
        Phase::Done => return Err(EngineError::Input("a finished row was left in the pool".into())),
    })
}

fn slice_tokens(t: &Tokens, from: usize, to: usize) -> Tokens {
    let to = to.min(t.len());
    let from = from.min(to);
    Tokens {
        ids: t.ids[from..to].to_vec(),
        steps: t.steps[from..to].to_vec(),
        slots: t.slots[from..to].to_vec(),
        types: t.types[from..to].to_vec(),
    }
}

/// Appends a row's mask bool[S, width] (true = attend; `width` ≥ pos + S: the capacity, or the
/// call's attention window) for `new` positions written at `pos`:
/// every cached position before `pos` (all real tokens), then the block rules among the new
/// ones (docs/DECODING.md): a query sees the earlier real tokens and its step's queries; no
/// real token sees a query; a BEV block is bidirectional within its step; the rest is causal.
/// A trailing PAD (`pad`) is seen by nobody else and sees causally, so its keys stay finite.
pub fn push_row_mask(mask: &mut Vec<bool>, pos: usize, new: &Tokens, pad: bool, width: usize) {
    let s = new.len();
    for r in 0..s {
        let start = mask.len();
        mask.resize(start + width, false);
        let row = &mut mask[start..start + width];
        row[..pos].iter_mut().for_each(|x| *x = true);
        let (tr, sr) = (new.types[r], new.steps[r]);
        let r_pad = pad && r == s - 1;
        for c in 0..s {
            let c_pad = pad && c == s - 1;
            let (tc, sc) = (new.types[c], new.steps[c]);
            row[pos + c] = if r_pad {
                c <= r
            } else if c_pad {
                false
            } else if tc == TYPE_QUERY {
                tr == TYPE_QUERY && sr == sc
            } else if tr == TYPE_QUERY {
                c < r
            } else {
                c <= r || (tr == TYPE_BEV && tc == TYPE_BEV && sr == sc)
            };
        }
    }
}

/// Call (a) done: V_s picked from the M query logits `l` (f32[M, V]); call (b) is next,
/// writing V_s over the query block.
fn pick_bev(lay: &Layout, row: &mut Row, l: &[f32]) {
    let (m, v, s) = (lay.m, lay.vocab, row.step);
    let mut codes = Vec::with_capacity(m);
    for j in 0..m {
        let off = j * v.size + v.bev_start;
        let l = &l[off..off + v.n_codes];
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
    row.pos += 1;
    row.phase = Phase::B;
}

/// Call (b) done: A_s picked from the last V position's logits `l` (f32[V]).
fn pick_action(
    lay: &Layout,
    row: &mut Row,
    l: &[f32],
    tok: &ActionTokenizer,
    rule: ActionRule,
) -> Result<(), EngineError> {
    let (v, s) = (lay.vocab, row.step);
    let l = &l[v.action_start..v.action_start + v.n_actions];
    if row.record_logits {
        row.out.action_logits.extend_from_slice(l);
    }
    let a = match &row.forced {
        Some(f) => f.actions.get(s - 1).copied().unwrap_or(0),
        None if row.sampler.is_greedy() && row.sampler.action_rule(rule) == ActionRule::Expected => {
            tok.expected_token(l).ok_or_else(|| {
                let n = tok.num_tokens();
                let msg = format!("the action logits of step {s} are not {n} finite values (got {})", l.len());
                EngineError::output(Graph::Planner, msg)
            })?
        }
        None => row.sampler.pick(l) as u32,
    };
    row.out.log_prob += log_prob(l, a as usize);
    row.out.actions.push(a);
    row.pending = lay.action(s, a);
    row.pos += lay.m;
    if s >= lay.t {
        row.phase = Phase::Done;
    } else {
        row.step += 1;
        row.phase = Phase::A;
    }
    Ok(())
}

#[cfg(test)]
mod tests;
