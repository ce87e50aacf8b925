//! Replays the committed fuzz corpus (`fuzz/corpus-regression/<target>/`) through the same entry
//! functions as the fuzz targets (`fuzz/harness.rs`): no panic, no non-finite output, and every
//! seed reaches the check it is named for ([`EXPECTED`]).
use std::panic::{catch_unwind, AssertUnwindSafe};

#[path = "../fuzz/harness.rs"]
mod harness;

/// (target, seed file, an outcome the entry function must report for it: an error's field or a
/// label, see the entry functions in `fuzz/harness.rs`; ending in `*`, a prefix of one).
/// `(none)`: no outcome at all.
/// Every seed has a row and every row a seed.
const EXPECTED: &[(&str, &str, &str)] = &[
    ("plan_request", "command-unknown", "command"),
    ("plan_request", "ego-inf-speed", "ego_history[1].speed"),
    ("plan_request", "ego-nan-pose", "ego_history[0].pose*"),
    ("plan_request", "empty", "ok"),
    ("plan_request", "garbage", "decode"),
    ("plan_request", "model-unknown", "not_found"),
    ("plan_request", "num-samples-million", "sampling.num_samples"),
    ("plan_request", "num-samples-zero", "ok"),
    ("plan_request", "raster-huge-dims", "bev_history[0]"),
    ("plan_request", "sampling-inf-top-p", "sampling.top_p"),
    ("plan_request", "sampling-nan-temperature", "sampling.temperature"),
    ("plan_request", "truncated-length", "decode"),
    ("action_tokens", "all-ff", "points_checked"),
    ("action_tokens", "empty", "(none)"),
    ("action_tokens", "nan-poses", "non_finite_pose"),
    ("action_tokens", "random-0", "points_checked"),
    ("action_tokens", "random-1", "points_checked"),
    ("action_tokens", "random-2", "non_finite_pose"),
    ("post_tune", "all-ff", "tuned"),
    ("post_tune", "empty", "no_map"),
    ("post_tune", "nan-heavy", "non_finite_pose"),
    ("post_tune", "random-0", "nan_pixel"),
    ("post_tune", "random-1", "nan_pixel"),
    ("post_tune", "random-2", "nan_pixel"),
    ("scene_file", "bad-crc", "record: checksum mismatch*"),
    ("scene_file", "bad-version", "file: format_version 2 *"),
    ("scene_file", "empty", "no_input"),
    ("scene_file", "header-missing-field", "record: header: missing field `ego_history`*"),
    ("scene_file", "header-only", "(none)"),
    ("scene_file", "huge-lengths", "record: header 4294967295 + blob 4294967295 *"),
    ("scene_file", "magic-only", "file: not a scene shard*"),
    ("scene_file", "one-record", "ok"),
    ("scene_file", "short-blob", "record: header 3025 + blob 21252 bytes, but 3089 *"),
    ("scene_file", "truncated-record", "record: header 3025 + blob 21252 bytes, but 2020 *"),
    ("stream_tick", "accept-agent-class", "accept: observations[0].agents[0].class"),
    ("stream_tick", "accept-count-mismatch", "accept: ego_history"),
    ("stream_tick", "accept-ego-size", "accept: ego_size.length_m"),
    ("stream_tick", "accept-ego-speed", "accept: ego_history[0].speed"),
    ("stream_tick", "accept-raster-shape", "accept: bev_history[0]"),
    ("stream_tick", "accept-time-not-after", "accept: ego_history[0].t"),
    ("stream_tick", "accept-too-many-agents", "accept: observations[0].agents"),
    ("stream_tick", "build-not-covered", "build: failed_precondition"),
    ("stream_tick", "empty", "accept: ego_history[0].pose"),
    ("stream_tick", "validate-ok", "validate: ok"),
    ("stream_tick", "validate-time", "validate: ego_history[0].t"),
    ("codec", "empty", "ok"),
    ("codec", "not-a-request", "request"),
    ("codec", "too-many-ego-states", "wire_count"),
    ("observations", "agent-nan-yaw", "observations[0].agents[0].yaw"),
    ("observations", "drawn", "ok"),
    ("observations", "ego-size", "ego_size.length_m"),
    ("observations", "empty", "observations"),
    ("observations", "frame-pose", "ego_history[0].pose.y"),
    ("observations", "short-centerline", "observations[0].lanes[0].centerline"),
    ("observations", "too-many-agents", "observations[0].agents"),
    ("observations", "too-many-lanes", "observations[0].lanes"),
    ("observations", "unknown-boundary", "observations[0].lanes[0].right_boundary"),
    ("engine_input", "accepted", "ok"),
    ("engine_input", "command-unknown", "command"),
    ("engine_input", "ego-pose", "ego_history[0].pose"),
    ("engine_input", "ego-speed", "ego_history[0].speed"),
    ("engine_input", "ego-time", "ego_history[0].t"),
    ("engine_input", "empty", "ego_history"),
    ("engine_input", "model-unknown", "not_found"),
    ("engine_input", "raster-count", "bev_history"),
    ("engine_input", "raster-shape", "bev_history[1]"),
    ("engine_input", "sampling-num-samples", "sampling.num_samples"),
    ("engine_input", "sampling-top-p", "sampling.top_p"),
    ("engine_input", "scene-id", "scene_id"),
];

#[test]
fn fuzz_regression_corpus_passes_every_target_and_reaches_its_checks() {
    let mut failures = Vec::new();
    let mut seen = Vec::new();
    for (name, entry) in harness::TARGETS {
        let files = harness::corpus(name);
        for f in &files {
            let seed = f.file_name().and_then(|s| s.to_str()).unwrap_or_default().to_string();
            let bytes = std::fs::read(f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
            let outcomes = match catch_unwind(AssertUnwindSafe(|| entry(&bytes))) {
                Ok(o) => o,
                Err(p) => {
                    failures.push(format!("{}: {}", f.display(), harness::panic_message(&*p)));
                    continue;
                }
            };
            let Some(&(_, _, want)) = EXPECTED.iter().find(|(t, s, _)| *t == name && *s == seed) else {
                failures.push(format!("{name}/{seed}: no row in EXPECTED (outcomes {outcomes:?})"));
                continue;
            };
            seen.push((name, seed.clone()));
            let reached = match (want, want.strip_suffix('*')) {
                ("(none)", _) => outcomes.is_empty(),
                (_, Some(prefix)) => outcomes.iter().any(|o| o.starts_with(prefix)),
                _ => outcomes.iter().any(|o| o == want),
            };
            if !reached {
                failures.push(format!("{name}/{seed}: expected to reach `{want}`, got {outcomes:?}"));
            }
        }
        eprintln!("fuzz regression: {name}: {} inputs", files.len());
    }
    for (t, s, _) in EXPECTED {
        if !seen.iter().any(|(n, f)| n == t && f == s) {
            failures.push(format!("{t}/{s}: in EXPECTED but not in the corpus (or it panicked)"));
        }
    }
    assert!(failures.is_empty(), "{} corpus checks failed:\n{}", failures.len(), failures.join("\n"));
}
