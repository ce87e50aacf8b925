//! Fuzz target: `dap::fuzzing::post_tune` (its invariants are documented there).
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| dap::fuzzing::post_tune(data));
