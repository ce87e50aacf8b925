//! Fuzz target: `dap::fuzzing::scene_file` (its invariants are documented there).
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| dap::fuzzing::scene_file(data));
