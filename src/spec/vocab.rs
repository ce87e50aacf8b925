//! The unified vocabulary (paper §3.1b): disjoint id ranges for command, BEV code and action
//! tokens, then the query and pad tokens; and the κ–a bins of the action tokens. Read from the
//! manifest, never hard-coded.
use serde::Deserialize;

/// Token types, the type-embedding index of each position (as in `dap_train.model.vocab`).
pub const TYPE_COMMAND: i64 = 0;
pub const TYPE_BEV: i64 = 1;
pub const TYPE_ACTION: i64 = 2;
pub const TYPE_QUERY: i64 = 3;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Vocab {
    pub size: usize,
    pub command_start: usize,
    pub n_commands: usize,
    pub bev_start: usize,
    pub n_codes: usize,
    pub action_start: usize,
    pub n_actions: usize,
    pub query: usize,
    pub pad: usize,
}

impl Vocab {
    /// Checks that the ranges are disjoint, in order and inside the vocabulary.
    pub fn check(&self) -> Result<(), String> {
        let ranges = [
            ("command", self.command_start, self.n_commands),
            ("bev", self.bev_start, self.n_codes),
            ("action", self.action_start, self.n_actions),
            ("query", self.query, 1),
            ("pad", self.pad, 1),
        ];
        let mut end = 0;
        for (name, start, n) in ranges {
            if start < end || n == 0 {
                return Err(format!("vocab.{name}: range {start}+{n} overlaps or is empty"));
            }
            end = start + n;
        }
        if end > self.size {
            return Err(format!("vocab.size: {} is smaller than the ranges ({end})", self.size));
        }
        Ok(())
    }
}

/// The manifest's `vocab`: each range as [start, count].
#[derive(Debug, Clone, Deserialize)]
pub struct VocabSpec {
    pub size: usize,
    pub command: [usize; 2],
    pub bev: [usize; 2],
    pub action: [usize; 2],
    pub query: usize,
    pub pad: usize,
}

impl From<&VocabSpec> for Vocab {
    fn from(v: &VocabSpec) -> Self {
        Self {
            size: v.size,
            command_start: v.command[0],
            n_commands: v.command[1],
            bev_start: v.bev[0],
            n_codes: v.bev[1],
            action_start: v.action[0],
            n_actions: v.action[1],
            query: v.query,
            pad: v.pad,
        }
    }
}

/// The manifest's `actions`: the curvature bins (edges and centres) and the acceleration grid
/// of the κ–a tokens (paper Eq. 2–3).
#[derive(Debug, Clone, Deserialize)]
pub struct ActionSpec {
    pub kappa_edges: Vec<f64>,
    pub kappa_centers: Vec<f64>,
    pub accel_centers: Vec<f64>,
    pub accel_min: f64,
    pub accel_step: f64,
    pub eps_speed: f64,
}

impl ActionSpec {
    /// Err naming what is wrong with the bins.
    pub fn check(&self) -> Result<(), String> {
        if self.kappa_centers.is_empty() || self.kappa_edges.len() != self.kappa_centers.len() + 1 {
            return Err("actions: kappa_edges must have one more entry than kappa_centers".into());
        }
        if self.kappa_edges.windows(2).any(|w| !(w[0] < w[1])) {
            return Err("actions.kappa_edges: must be strictly increasing".into());
        }
        if self.accel_centers.is_empty() || !(self.accel_step > 0.0) || !(self.eps_speed > 0.0) {
            return Err("actions: accel_centers, accel_step and eps_speed must be set".into());
        }
        Ok(())
    }

    /// Tokens of the κ–a grid.
    pub fn num_tokens(&self) -> usize {
        self.kappa_centers.len() * self.accel_centers.len()
    }
}
