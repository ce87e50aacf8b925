//! The unified vocabulary (paper §3.1b): disjoint id ranges for command, BEV code and action
//! tokens, then the query and pad tokens. Read from the manifest, never hard-coded.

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
