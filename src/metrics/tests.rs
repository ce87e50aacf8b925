//! The /metrics text parses as the Prometheus text format; every dap_ metric has HELP and
//! TYPE, counters end in _total, durations are in seconds, histograms are well formed.
use std::collections::{BTreeMap, BTreeSet};

use prometheus_parse::{LineInfo, Scrape, Value};

use super::*;

/// A registry with every metric observed at least once.
fn exercised() -> Metrics {
    let m = Metrics::new().unwrap();
    m.request_duration.with_label_values(&["Plan", "OK"]).observe(0.03);
    m.request_duration.with_label_values(&["Plan", "INVALID_ARGUMENT"]).observe(0.0002);
    m.requests.with_label_values(&["Plan", "OK"]).inc();
    m.queue_wait.observe(0.002);
    m.observe_plan(&EngineTiming {
        encode_s: 0.002,
        prefill_s: 0.003,
        decode_s: 0.02,
        post_tune_s: 4e-5,
        ..Default::default()
    });
    m.forward_duration.with_label_values(&["planner"]).observe(0.0015);
    m.forward_duration.with_label_values(&["bev_encoder"]).observe(0.001);
    m.batch_size.observe(8.0);
    for rows in [3, 16] {
        m.observe_call(rows, rows == 16);
    }
    m.tokens_decoded.inc_by(264);
    m.queue_depth.set(3);
    m.queue_capacity.set(256);
    m.inflight.set(4);
    m.set_model("dap-fixture", "1", "fp32");
    m
}

fn metric_name(line: &str) -> &str {
    line.split(['{', ' ']).next().unwrap_or("")
}

/// The family a sample line belongs to (histogram series carry a suffix).
fn family<'a>(sample: &'a str, types: &BTreeMap<String, String>) -> &'a str {
    for suffix in ["_bucket", "_sum", "_count"] {
        if let Some(base) = sample.strip_suffix(suffix) {
            if types.get(base).map(String::as_str) == Some("histogram") {
                return base;
            }
        }
    }
    sample
}

#[test]
fn metrics_text_parses_and_follows_the_conventions() {
    let text = exercised().render();
    // 1. A Prometheus text-format parser reads every line: none is left unrecognised.
    for line in text.lines() {
        assert!(!matches!(LineInfo::parse(line), LineInfo::Ignored), "not Prometheus text format: {line:?}");
    }
    let scrape = Scrape::parse(text.lines().map(|l| Ok(l.to_string()))).unwrap();
    assert!(!scrape.samples.is_empty());

    // 2. HELP then TYPE, before the family's first sample, for every dap_ family.
    let (mut help, mut types) = (BTreeSet::new(), BTreeMap::new());
    let mut sampled = BTreeSet::new();
    for line in text.lines() {
        if let Some(rest) = line.strip_prefix("# HELP ") {
            let name = metric_name(rest).to_string();
            assert!(rest.len() > name.len() + 1, "{name}: empty HELP");
            assert!(help.insert(name), "duplicate HELP: {line}");
        } else if let Some(rest) = line.strip_prefix("# TYPE ") {
            let mut it = rest.split(' ');
            let (name, ty) = (it.next().unwrap().to_string(), it.next().unwrap_or("").to_string());
            assert!(help.contains(&name), "{name}: TYPE before (or without) HELP");
            assert!(["counter", "gauge", "histogram", "summary", "untyped"].contains(&ty.as_str()), "{line}");
            types.insert(name, ty);
        } else if !line.starts_with('#') && !line.is_empty() {
            let fam = family(metric_name(line), &types).to_string();
            assert!(types.contains_key(&fam), "{fam}: sample before its HELP/TYPE");
            sampled.insert(fam);
        }
    }
    for fam in &sampled {
        assert!(fam.starts_with("dap_"), "{fam}: every metric of this service is prefixed dap_");
    }

    // 3. Naming: counters end in _total (and only counters), durations are in seconds.
    for (name, ty) in &types {
        assert_eq!(
            ty == "counter",
            name.ends_with("_total"),
            "{name} ({ty}): counters, and only counters, end in _total"
        );
        if name.contains("duration") || name.contains("wait") {
            assert!(name.ends_with("_seconds"), "{name}: durations are in base units (seconds)");
        }
    }

    // 4. The names docs/OBSERVABILITY.md lists, with their types and labels.
    let want = [
        ("dap_request_duration_seconds", "histogram", &["method", "code"][..]),
        ("dap_queue_wait_seconds", "histogram", &[]),
        ("dap_stage_duration_seconds", "histogram", &["stage"]),
        ("dap_forward_duration_seconds", "histogram", &["graph"]),
        ("dap_batch_size", "histogram", &[]),
        ("dap_queue_depth", "gauge", &[]),
        ("dap_queue_capacity", "gauge", &[]),
        ("dap_inflight_requests", "gauge", &[]),
        ("dap_open_sessions", "gauge", &[]),
        ("dap_requests_total", "counter", &["method", "code"]),
        ("dap_rejected_total", "counter", &["reason"]),
        ("dap_model_info", "gauge", &["name", "version", "precision"]),
        ("dap_tokens_decoded_total", "counter", &[]),
        ("dap_forward_calls_total", "counter", &[]),
        ("dap_planner_call_rows", "histogram", &[]),
        ("dap_planner_mixed_calls_total", "counter", &[]),
        ("dap_open_connections", "gauge", &[]),
        ("dap_connections_refused_total", "counter", &["reason"]),
        ("dap_model_reloads_total", "counter", &["outcome"]),
        ("dap_lane_restarts_total", "counter", &["reason"]),
        ("dap_lanes_ready", "gauge", &[]),
        ("dap_lanes_abandoned", "gauge", &[]),
        ("dap_post_tune_guarded_total", "counter", &["guard"]),
    ];
    for (name, ty, labels) in want {
        assert_eq!(types.get(name).map(String::as_str), Some(ty), "{name}: missing or of the wrong type");
        let series: Vec<_> = scrape.samples.iter().filter(|s| s.metric == name).collect();
        assert!(!series.is_empty(), "{name}: no samples");
        for s in series {
            for l in labels {
                assert!(s.labels.get(l).is_some(), "{name}: sample without label {l}");
            }
        }
    }
    assert_eq!(types.len(), want.len(), "unexpected families: {:?}", types.keys());

    // 5. Every rejection reason is exported from the start, and every stage once observed.
    let reasons: BTreeSet<_> = scrape
        .samples
        .iter()
        .filter(|s| s.metric == "dap_rejected_total")
        .filter_map(|s| s.labels.get("reason"))
        .collect();
    assert_eq!(reasons, REJECT_REASONS.into_iter().collect());
    let stages: BTreeSet<_> = scrape
        .samples
        .iter()
        .filter(|s| s.metric == "dap_stage_duration_seconds_count")
        .filter_map(|s| s.labels.get("stage"))
        .collect();
    assert_eq!(stages, STAGES.into_iter().collect());
}

#[test]
fn histograms_are_cumulative_and_span_microseconds_to_seconds() {
    let text = exercised().render();
    let scrape = Scrape::parse(text.lines().map(|l| Ok(l.to_string()))).unwrap();
    let mut checked = 0;
    for s in &scrape.samples {
        let Value::Histogram(buckets) = &s.value else { continue };
        checked += 1;
        let bounds: Vec<f64> = buckets.iter().map(|b| b.less_than).collect();
        assert!(bounds.windows(2).all(|w| w[0] < w[1]), "{}: bucket bounds not increasing", s.metric);
        assert_eq!(bounds.last().copied(), Some(f64::INFINITY), "{}: no +Inf bucket", s.metric);
        assert!(buckets.windows(2).all(|w| w[0].count <= w[1].count), "{}: buckets not cumulative", s.metric);
        let count =
            scrape.samples.iter().find(|c| c.metric == format!("{}_count", s.metric) && c.labels == s.labels).map(
                |c| match c.value {
                    Value::Untyped(v) | Value::Counter(v) | Value::Gauge(v) => v,
                    _ => f64::NAN,
                },
            );
        assert_eq!(count, buckets.last().map(|b| b.count), "{}: +Inf bucket differs from _count", s.metric);
        if s.metric.ends_with("_seconds") {
            assert!(bounds[0] <= 1e-4 && bounds[bounds.len() - 2] >= 5.0, "{}: buckets {bounds:?}", s.metric);
        }
    }
    assert!(checked >= 5, "only {checked} histogram series");
}

#[test]
fn a_plan_is_observed_with_the_values_of_its_timing() {
    let m = Metrics::new().unwrap();
    let t = EngineTiming { encode_s: 0.002, prefill_s: 0.003, decode_s: 0.02, post_tune_s: 4e-5, ..Default::default() };
    m.observe_plan(&t);
    m.observe_plan(&t);
    let sum = |stage: &str| m.stage_duration.with_label_values(&[stage]).get_sample_sum();
    let count = |stage: &str| m.stage_duration.with_label_values(&[stage]).get_sample_count();
    assert!((sum("encode") - 0.004).abs() < 1e-12);
    assert!((sum("prefill") - 0.006).abs() < 1e-12);
    assert!((sum("decode") - 0.034).abs() < 1e-12, "decode is the time after prefill");
    assert!((sum("post_tune") - 8e-5).abs() < 1e-12);
    assert!(STAGES.iter().all(|s| count(s) == 2));
}

#[test]
fn the_guards_are_counted_per_plan_by_guard() {
    let m = Metrics::new().unwrap();
    let n = |g: &str| m.guarded.with_label_values(&[g]).get();
    assert_eq!((n("lead"), n("road")), (0, 0));
    m.observe_guards(Guarded { lead: true, road: false });
    m.observe_guards(Guarded { lead: true, road: true });
    m.observe_guards(Guarded::default());
    assert_eq!((n("lead"), n("road")), (2, 1));
}
