//! Fuzz target: `dap::fuzzing::action_tokens` (its invariants are documented there).
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| dap::fuzzing::action_tokens(data));
