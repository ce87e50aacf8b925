//! Sequence layout and block attention mask (docs/DECODING.md), the twin of
//! `training/dap_train/model/layout.py` and `planner.block_mask`.
//!
//! Prefix `[C, V_{-H+1}, A_{-H+1}, …, V_0, A_0]`; per future step s: call (a) `[A_{s-1}, Q_1…Q_M]`
//! (step 1: `[prefix, Q block]`), call (b) `[V_s]`. Step ids: history 0 … H-1, future H-1+s.
use crate::spec::Vocab;
use crate::spec::{TYPE_ACTION, TYPE_BEV, TYPE_COMMAND, TYPE_QUERY};

/// Parallel id/step/slot/type sequences of some positions.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Tokens {
    pub ids: Vec<i64>,
    pub steps: Vec<i64>,
    pub slots: Vec<i64>,
    pub types: Vec<i64>,
}

impl Tokens {
    pub fn len(&self) -> usize {
        self.ids.len()
    }
    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }
    pub fn push(&mut self, id: usize, step: usize, slot: usize, typ: i64) {
        self.ids.push(id as i64);
        self.steps.push(step as i64);
        self.slots.push(slot as i64);
        self.types.push(typ);
    }
    pub fn extend(&mut self, o: &Tokens) {
        self.ids.extend_from_slice(&o.ids);
        self.steps.extend_from_slice(&o.steps);
        self.slots.extend_from_slice(&o.slots);
        self.types.extend_from_slice(&o.types);
    }
}

#[derive(Debug, Clone, Copy)]
pub struct Layout {
    pub vocab: Vocab,
    pub h: usize,
    pub t: usize,
    pub m: usize,
}

impl Layout {
    pub fn future_step(&self, s: usize) -> usize {
        self.h - 1 + s
    }

    pub fn prefix(&self, command: usize, hist_codes: &[i64], hist_actions: &[u32]) -> Tokens {
        let mut t = Tokens::default();
        t.push(self.vocab.command_start + command, 0, 0, TYPE_COMMAND);
        for i in 0..self.h {
            for (m, c) in hist_codes[i * self.m..(i + 1) * self.m].iter().enumerate() {
                t.push(self.vocab.bev_start + *c as usize, i, m, TYPE_BEV);
            }
            t.push(self.vocab.action_start + hist_actions[i] as usize, i, 0, TYPE_ACTION);
        }
        t
    }

    pub fn push_query_block(&self, t: &mut Tokens, s: usize) {
        for m in 0..self.m {
            t.push(self.vocab.query, self.future_step(s), m, TYPE_QUERY);
        }
    }

    pub fn bev_block(&self, s: usize, codes: &[u32]) -> Tokens {
        let mut t = Tokens::default();
        for (m, c) in codes.iter().enumerate() {
            t.push(self.vocab.bev_start + *c as usize, self.future_step(s), m, TYPE_BEV);
        }
        t
    }

    pub fn action(&self, s: usize, a: u32) -> Tokens {
        let mut t = Tokens::default();
        t.push(self.vocab.action_start + a as usize, self.future_step(s), 0, TYPE_ACTION);
        t
    }

    pub fn prefix_len(&self) -> usize {
        1 + self.h * (self.m + 1)
    }
}

/// Mask bool[S, P+S] (true = attend) for `new` positions after `past` cached ones, which are all
/// real tokens (queries are dropped from the cache). A query block sees every earlier real token
/// and itself; no real token sees a query; a BEV block is bidirectional within its step.
pub fn block_mask(past: usize, new: &Tokens) -> Vec<bool> {
    let s = new.len();
    let w = past + s;
    let mut m = vec![false; s * w];
    for r in 0..s {
        let row = &mut m[r * w..(r + 1) * w];
        row[..past].iter_mut().for_each(|x| *x = true);
        let (tr, sr) = (new.types[r], new.steps[r]);
        for c in 0..s {
            let (tc, sc) = (new.types[c], new.steps[c]);
            row[past + c] = if tc == TYPE_QUERY {
                tr == TYPE_QUERY && sr == sc
            } else if tr == TYPE_QUERY {
                c < r
            } else {
                c <= r || (tr == TYPE_BEV && tc == TYPE_BEV && sr == sc)
            };
        }
    }
    m
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A tiny layout (H = T = M = 2, 20 tokens), shared by the engine's unit tests.
    pub(crate) fn layout() -> Layout {
        let vocab = Vocab {
            size: 20,
            command_start: 0,
            n_commands: 4,
            bev_start: 4,
            n_codes: 6,
            action_start: 10,
            n_actions: 8,
            query: 18,
            pad: 19,
        };
        Layout { vocab, h: 2, t: 2, m: 2 }
    }

    #[test]
    fn mask_rules() {
        let l = layout();
        let mut new = l.action(1, 3);
        l.push_query_block(&mut new, 2);
        let m = block_mask(4, &new);
        let w = 4 + 3;
        // A sees past and itself, not the queries.
        assert_eq!(&m[0..w], &[true, true, true, true, true, false, false]);
        // Each Q sees past, A and both Qs.
        assert!(m[w..2 * w].iter().all(|x| *x));
        assert!(m[2 * w..3 * w].iter().all(|x| *x));
        // A V block is bidirectional.
        let v = l.bev_block(2, &[1, 2]);
        let m = block_mask(3, &v);
        assert!(m.iter().all(|x| *x));
    }

    #[test]
    fn prefix_shape() {
        let l = layout();
        let p = l.prefix(2, &[0, 1, 2, 3], &[5, 6]);
        assert_eq!(p.len(), l.prefix_len());
        assert_eq!(p.ids[0], 2);
        assert_eq!(p.ids[3], 10 + 5);
        assert_eq!(p.types, vec![TYPE_COMMAND, TYPE_BEV, TYPE_BEV, TYPE_ACTION, TYPE_BEV, TYPE_BEV, TYPE_ACTION]);
    }
}
