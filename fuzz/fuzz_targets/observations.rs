//! Fuzz target: `harness::observations` (`fuzz/harness.rs`, where its invariants are documented).
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    harness::observations(data);
});
