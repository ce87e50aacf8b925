//! Fuzz target: `harness::engine_input` (`fuzz/harness.rs`, where its invariants are documented).
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    harness::engine_input(data);
});
