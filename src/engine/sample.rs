//! Token sampling: greedy, temperature, top-k, top-p, each request with its own seeded ChaCha RNG,
//! so that its tokens do not depend on what it is batched with.
use rand_chacha::ChaCha8Rng;
use rand_core::{RngCore, SeedableRng};
use serde::Deserialize;

/// How a greedy plan picks each action token (the manifest's `decoding.action`; a request may
/// override it). BEV codes are always the argmax when greedy; sampled plans sample both.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActionRule {
    /// The most likely token. A manifest without `decoding` means this.
    #[default]
    Argmax,
    /// The token of the mean (κ, a) under the step's distribution (ActionTokenizer::expected_token).
    Expected,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SamplingParams {
    /// 0: greedy.
    pub temperature: f32,
    /// 0: no cut.
    pub top_k: u32,
    /// 0 or 1: no cut.
    pub top_p: f32,
    pub seed: u64,
    /// The greedy action rule; None: the model's (its manifest's `decoding.action`).
    pub action_rule: Option<ActionRule>,
}

impl SamplingParams {
    pub fn greedy() -> Self {
        Self { temperature: 0.0, top_k: 0, top_p: 0.0, seed: 0, action_rule: None }
    }
}

pub struct Sampler {
    params: SamplingParams,
    rng: ChaCha8Rng,
    scratch: Vec<(f32, usize)>,
}

/// log softmax(logits)[i], in f64.
pub fn log_prob(logits: &[f32], i: usize) -> f64 {
    let max = logits.iter().fold(f32::NEG_INFINITY, |m, x| m.max(*x)) as f64;
    let sum: f64 = logits.iter().map(|x| (*x as f64 - max).exp()).sum();
    logits.get(i).map_or(f64::NEG_INFINITY, |x| *x as f64 - max - sum.ln())
}

/// First index of the largest value (ties resolve like numpy's argmax).
pub fn argmax(logits: &[f32]) -> usize {
    let mut best = 0;
    for (i, x) in logits.iter().enumerate() {
        if *x > logits[best] {
            best = i;
        }
    }
    best
}

impl Sampler {
    pub fn new(params: SamplingParams) -> Self {
        Self { params, rng: ChaCha8Rng::seed_from_u64(params.seed), scratch: Vec::new() }
    }

    pub fn is_greedy(&self) -> bool {
        self.params.temperature <= 0.0
    }

    /// The action rule of a greedy pick, `model`'s unless the request chose one.
    pub fn action_rule(&self, model: ActionRule) -> ActionRule {
        self.params.action_rule.unwrap_or(model)
    }

    fn uniform(&mut self) -> f64 {
        (self.rng.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Picks an index into `logits`.
    pub fn pick(&mut self, logits: &[f32]) -> usize {
        if self.is_greedy() || logits.len() < 2 {
            return argmax(logits);
        }
        let t = self.params.temperature as f64;
        let mut cand = std::mem::take(&mut self.scratch);
        cand.clear();
        cand.extend(logits.iter().copied().enumerate().map(|(i, x)| (x, i)));
        // Descending by logit, index order for ties: deterministic.
        cand.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        let k = self.params.top_k as usize;
        if k > 0 && k < cand.len() {
            cand.truncate(k);
        }
        let max = cand[0].0 as f64;
        let mut probs: Vec<f64> = cand.iter().map(|(x, _)| ((*x as f64 - max) / t).exp()).collect();
        let total: f64 = probs.iter().sum();
        let p = self.params.top_p as f64;
        let mut keep = probs.len();
        if p > 0.0 && p < 1.0 {
            let mut acc = 0.0;
            for (j, q) in probs.iter().enumerate() {
                acc += q / total;
                if acc >= p {
                    keep = j + 1;
                    break;
                }
            }
        }
        probs.truncate(keep);
        let total: f64 = probs.iter().sum();
        let u = self.uniform() * total;
        let mut acc = 0.0;
        let mut chosen = cand[keep - 1].1;
        for (j, q) in probs.iter().enumerate() {
            acc += q;
            if u < acc {
                chosen = cand[j].1;
                break;
            }
        }
        self.scratch = cand;
        chosen
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn greedy_takes_first_max() {
        let mut s = Sampler::new(SamplingParams::greedy());
        assert_eq!(s.pick(&[0.0, 2.0, 2.0, 1.0]), 1);
    }

    #[test]
    fn top_k_one_is_greedy() {
        let mut s = Sampler::new(SamplingParams { temperature: 1.0, top_k: 1, top_p: 0.0, seed: 3, action_rule: None });
        for _ in 0..20 {
            assert_eq!(s.pick(&[0.0, 1.0, 5.0, 4.9]), 2);
        }
    }

    #[test]
    fn top_p_restricts_support() {
        let mut s = Sampler::new(SamplingParams { temperature: 1.0, top_k: 0, top_p: 0.5, seed: 9, action_rule: None });
        // Index 0 holds > 50% of the mass, so the nucleus is {0}.
        for _ in 0..50 {
            assert_eq!(s.pick(&[5.0, 1.0, 1.0, 1.0]), 0);
        }
    }

    #[test]
    fn seeded_sampling_repeats_and_varies() {
        let logits: Vec<f32> = (0..50).map(|i| (i as f32 * 0.37).sin()).collect();
        let draw = |seed| {
            let mut s =
                Sampler::new(SamplingParams { temperature: 1.0, top_k: 0, top_p: 0.0, seed, action_rule: None });
            (0..30).map(|_| s.pick(&logits)).collect::<Vec<_>>()
        };
        assert_eq!(draw(1), draw(1));
        assert_ne!(draw(1), draw(2));
    }

    #[test]
    fn log_prob_normalises() {
        let l = [1.0f32, 2.0, 3.0];
        let s: f64 = (0..3).map(|i| log_prob(&l, i).exp()).sum();
        assert!((s - 1.0).abs() < 1e-12);
    }
}
