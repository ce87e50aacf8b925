//! Batched autoregressive decoding: exactly 2T planner calls per plan, whatever M is, reusing
//! the KV cache (DESIGN.md, "Decoding"). All rows share the layout, so one call serves the
//! whole batch and every row has the same past length.
use super::graphs::{Graphs, PlannerInputs};
use super::layout::{block_mask, Layout, Tokens};
use super::sample::{log_prob, Sampler};

/// Teacher-forced tokens: the decoder feeds these instead of its own samples.
#[derive(Debug, Clone)]
pub struct Forced {
    pub bev: Vec<Vec<u32>>,
    pub actions: Vec<u32>,
}

pub struct Row<'a> {
    pub prefix: Tokens,
    pub sampler: Sampler,
    pub forced: Option<&'a Forced>,
    pub record_logits: bool,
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

#[derive(Debug, Clone, Copy, Default)]
pub struct DecodeStats {
    pub forward_calls: u32,
    pub runtime_s: f64,
    /// Seconds of the first call, which carries the whole prefix.
    pub prefill_s: f64,
}

/// Cache geometry: [L, B, h, P, d].
#[derive(Debug, Clone, Copy)]
pub struct KvDims {
    pub layers: usize,
    pub heads: usize,
    pub head_dim: usize,
}

/// Keeps the first `keep` of `len` positions on the P axis of a [L, B, h, len, d] cache.
fn truncate_positions(present: Vec<f32>, outer: usize, len: usize, keep: usize, d: usize) -> Vec<f32> {
    if keep == len {
        return present;
    }
    let mut out = Vec::with_capacity(outer * keep * d);
    for o in 0..outer {
        let start = o * len * d;
        out.extend_from_slice(&present[start..start + keep * d]);
    }
    out
}

pub fn decode(graphs: &mut Graphs, lay: &Layout, kv: KvDims, rows: &mut [Row<'_>]) -> Result<(Vec<RowOut>, DecodeStats), String> {
    let b = rows.len();
    let (t_steps, m) = (lay.t, lay.m);
    let v = lay.vocab;
    let outer = kv.layers * b * kv.heads;
    let mut past = 0usize;
    let mut pk: Vec<f32> = Vec::new();
    let mut pv: Vec<f32> = Vec::new();
    let mut stats = DecodeStats::default();
    let mut outs: Vec<RowOut> = (0..b).map(|_| RowOut::default()).collect();
    // Call (a) of step 1 carries the prefix; later ones carry A_{s-1}.
    let mut pending: Vec<Tokens> = rows.iter().map(|r| r.prefix.clone()).collect();

    let mut call = |new: &[Tokens], n_logits: usize, pk: Vec<f32>, pv: Vec<f32>, past: usize| {
        let s = new[0].len();
        let mask1 = block_mask(past, &new[0]);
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
                return Err(format!("rows disagree on the layout: {} vs {s} positions", t.len()));
            }
            inp.input_ids.extend_from_slice(&t.ids);
            inp.step_ids.extend_from_slice(&t.steps);
            inp.slot_ids.extend_from_slice(&t.slots);
            inp.type_ids.extend_from_slice(&t.types);
            inp.mask.extend_from_slice(&mask1);
            inp.logit_index.extend((s - n_logits..s).map(|i| i as i64));
        }
        let out = graphs.plan_step(inp, pk, pv, [kv.layers, b, kv.heads, past, kv.head_dim])?;
        let want = b * n_logits * v.size;
        if out.logits.len() != want || out.present_key.len() != outer * (past + s) * kv.head_dim {
            return Err(format!("planner returned {} logits and {} cache values, expected {want} and {}",
                out.logits.len(), out.present_key.len(), outer * (past + s) * kv.head_dim));
        }
        Ok(out)
    };

    for s in 1..=t_steps {
        // (a) [A_{s-1} | prefix, Q_1 … Q_M] → V_s, all M in parallel.
        let new: Vec<Tokens> = pending
            .iter()
            .map(|p| {
                let mut t = p.clone();
                lay.push_query_block(&mut t, s);
                t
            })
            .collect();
        let s_len = new[0].len();
        let out = call(&new, m, std::mem::take(&mut pk), std::mem::take(&mut pv), past)?;
        stats.forward_calls += 1;
        stats.runtime_s += out.seconds;
        if s == 1 {
            stats.prefill_s = out.seconds;
        }
        // Drop the Q positions from the cache: no real token ever attends to them.
        let keep = past + s_len - m;
        pk = truncate_positions(out.present_key, outer, past + s_len, keep, kv.head_dim);
        pv = truncate_positions(out.present_value, outer, past + s_len, keep, kv.head_dim);
        past = keep;
        let mut blocks = Vec::with_capacity(b);
        for (r, row) in rows.iter_mut().enumerate() {
            let mut codes = Vec::with_capacity(m);
            for j in 0..m {
                let off = (r * m + j) * v.size + v.bev_start;
                let logits = &out.logits[off..off + v.n_codes];
                if row.record_logits {
                    outs[r].bev_logits.extend_from_slice(logits);
                }
                let picked = match row.forced {
                    Some(f) => f.bev.get(s - 1).and_then(|b| b.get(j)).copied().unwrap_or(0),
                    None => row.sampler.pick(logits) as u32,
                };
                codes.push(picked);
            }
            blocks.push(lay.bev_block(s, &codes));
            outs[r].bev.push(codes);
        }
        // (b) [V_s] → A_s.
        let s_len = blocks[0].len();
        let out = call(&blocks, 1, std::mem::take(&mut pk), std::mem::take(&mut pv), past)?;
        stats.forward_calls += 1;
        stats.runtime_s += out.seconds;
        pk = out.present_key;
        pv = out.present_value;
        past += s_len;
        for (r, row) in rows.iter_mut().enumerate() {
            let off = r * v.size + v.action_start;
            let logits = &out.logits[off..off + v.n_actions];
            if row.record_logits {
                outs[r].action_logits.extend_from_slice(logits);
            }
            let a = match row.forced {
                Some(f) => f.actions.get(s - 1).copied().unwrap_or(0),
                None => row.sampler.pick(logits) as u32,
            };
            outs[r].log_prob += log_prob(logits, a as usize);
            outs[r].actions.push(a);
            pending[r] = lay.action(s, a);
        }
    }
    Ok((outs, stats))
}
