//! Fuzz target: `dap::fuzzing::plan_request` (its invariants are documented there).
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| dap::fuzzing::plan_request(data));
