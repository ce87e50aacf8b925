//! Replays the committed fuzz corpus (`fuzz/corpus-regression/<target>/`) through the same entry
//! functions as the fuzz targets (`fuzz/harness.rs`): no panic, no non-finite output.
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;

#[path = "../fuzz/harness.rs"]
mod harness;

#[test]
fn fuzz_regression_corpus_passes_every_target() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus-regression");
    let mut failures = Vec::new();
    for (name, entry) in harness::TARGETS {
        let dir = root.join(name);
        let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
            .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_file())
            .collect();
        files.sort();
        assert!(!files.is_empty(), "{}: no corpus files", dir.display());
        for f in &files {
            let bytes = std::fs::read(f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
            match catch_unwind(AssertUnwindSafe(|| entry(&bytes))) {
                Ok(o) => eprintln!("OUT {}: {o:?}", f.display()),
                Err(p) => {
                    let msg =
                        p.downcast_ref::<String>().cloned().or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()));
                    failures.push(format!("{}: {}", f.display(), msg.unwrap_or_default()));
                }
            }
        }
        eprintln!("fuzz regression: {name}: {} inputs", files.len());
    }
    assert!(failures.is_empty(), "{} corpus inputs failed:\n{}", failures.len(), failures.join("\n"));
}
