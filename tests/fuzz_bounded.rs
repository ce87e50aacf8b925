//! A bounded fuzz run in the normal test run, on stable Rust: each target's entry function
//! (`fuzz/harness.rs`) on a fixed number of inputs that a seeded PRNG (ChaCha8) makes from the
//! committed seeds (`fuzz/corpus-regression/<target>/`) by byte flips, random bytes, truncations,
//! insertions and splices of two seeds. Count-bounded (the same inputs every run), a few seconds
//! per target in a release build. `DAP_FUZZ_ITERS` sets the count per target (default 20,000);
//! `DAP_FUZZ_SEED` the PRNG seed. The long, coverage-guided runs are `bench/fuzz.sh`
//! (libFuzzer, nightly).
use std::collections::BTreeSet;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;

use rand_chacha::ChaCha8Rng;
use rand_core::{RngCore, SeedableRng};

#[path = "../fuzz/harness.rs"]
mod harness;

fn seeds(target: &str) -> Vec<Vec<u8>> {
    let read = |f: &PathBuf| std::fs::read(f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
    harness::corpus(target).iter().map(read).collect()
}

fn below(rng: &mut ChaCha8Rng, n: usize) -> usize {
    if n == 0 {
        0
    } else {
        (rng.next_u64() % n as u64) as usize
    }
}

/// One mutant of a seed: 1 to 4 edits.
fn mutate(rng: &mut ChaCha8Rng, seeds: &[Vec<u8>]) -> Vec<u8> {
    let mut b = seeds[below(rng, seeds.len())].clone();
    for _ in 0..=below(rng, 4) {
        match below(rng, 6) {
            0 if !b.is_empty() => {
                let i = below(rng, b.len());
                b[i] ^= 1 << below(rng, 8);
            }
            1 if !b.is_empty() => {
                let i = below(rng, b.len());
                b[i] = rng.next_u32() as u8;
            }
            2 => b.truncate(below(rng, b.len() + 1)),
            3 => {
                let at = below(rng, b.len() + 1);
                let n = 1 + below(rng, 16);
                let fill: Vec<u8> = (0..n).map(|_| rng.next_u32() as u8).collect();
                b.splice(at..at, fill);
            }
            4 => {
                let other = &seeds[below(rng, seeds.len())];
                let (at, from) = (below(rng, b.len() + 1), below(rng, other.len() + 1));
                b.truncate(at);
                b.extend_from_slice(&other[from..]);
            }
            _ => {
                let n = below(rng, 64);
                b.extend((0..n).map(|_| rng.next_u32() as u8));
            }
        }
    }
    b
}

fn env_u64(name: &str, default: u64) -> u64 {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

#[test]
fn bounded_fuzz_run_breaks_no_invariant() {
    let iters = env_u64("DAP_FUZZ_ITERS", 20_000);
    let seed = env_u64("DAP_FUZZ_SEED", 0x0dab_f022);
    // Optional: write the first input that reaches each outcome not yet in the corpus here
    // (`<dir>/<target>/<n>`), to be named and committed as seeds.
    let save = std::env::var_os("DAP_FUZZ_SAVE_NEW").map(PathBuf::from);
    let mut failures = Vec::new();
    for (name, entry) in harness::TARGETS {
        let seeds = seeds(name);
        assert!(!seeds.is_empty(), "{name}: no seeds");
        let mut known: BTreeSet<String> = seeds.iter().flat_map(|s| entry(s)).collect();
        let before = known.len();
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ name.len() as u64);
        let start = std::time::Instant::now();
        for i in 0..iters {
            let input = mutate(&mut rng, &seeds);
            match catch_unwind(AssertUnwindSafe(|| entry(&input))) {
                Ok(outcomes) => {
                    for o in outcomes {
                        if known.insert(o.clone()) {
                            if let Some(dir) = &save {
                                let d = dir.join(name);
                                std::fs::create_dir_all(&d).unwrap_or_else(|e| panic!("{}: {e}", d.display()));
                                let f = d.join(format!("{i}"));
                                std::fs::write(&f, &input).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
                                eprintln!("{name}: {} reaches {o}", f.display());
                            }
                        }
                    }
                }
                Err(p) => {
                    let msg = harness::panic_message(&*p);
                    let hex: String = input.iter().map(|b| format!("{b:02x}")).collect();
                    failures.push(format!("{name} input {i} ({hex}): {msg}"));
                }
            }
        }
        eprintln!(
            "fuzz bounded: {name}: {iters} inputs in {:.2} s, {} outcomes ({} beyond the seeds')",
            start.elapsed().as_secs_f64(),
            known.len(),
            known.len() - before
        );
    }
    assert!(failures.is_empty(), "{} inputs broke an invariant:\n{}", failures.len(), failures.join("\n"));
}
