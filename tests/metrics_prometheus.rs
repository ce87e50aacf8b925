//! The observability stack against a real Prometheus (Debian's `prometheus` package; the test
//! fails, it does not skip, when it is missing): promtool accepts deploy/observability; a real
//! Prometheus scrapes the real dap-server every second while a short load runs; the metrics
//! agree with the responses' Timing; and every PromQL expression of the Grafana dashboard, the
//! recording rules and the checks of the issue return finite data through the HTTP API.
mod common;
#[path = "metrics_prometheus/dashboard.rs"]
mod dashboard;
#[path = "metrics_prometheus/load.rs"]
mod load;
#[path = "metrics_prometheus/scrape.rs"]
mod scrape;

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use common::prometheus::{promtool, Prometheus, Sample};
use common::*;
use dap::proto::planner_client::PlannerClient;
use dap::proto::GetModelInfoRequest;
use load::Tally;
use scrape::Scrape;

const JOB: &str = "dap-planner";
/// The window that replaces Grafana's $__rate_interval: the whole load fits in it.
const WINDOW: &str = "30s";

fn deploy() -> PathBuf {
    root().join("deploy/observability")
}

#[test]
fn promtool_accepts_the_deploy_files() {
    let d = deploy();
    for cfg in ["prometheus.yml", "prometheus-k8s.yml"] {
        let out = promtool(&d, &["check", "config", cfg], None);
        assert!(out.contains("SUCCESS") && out.contains("2 rule files found"), "{cfg}:\n{out}");
    }
    let out = promtool(&d, &["check", "rules", "rules/recording.yml", "rules/alerts.yml"], None);
    assert_eq!(out.matches("SUCCESS").count(), 2, "{out}");
    // The alerts fire on synthetic series and stay quiet on healthy ones.
    let out = promtool(&d.join("rules"), &["test", "rules", "tests.yml"], None);
    assert!(out.contains("SUCCESS"), "{out}");
}

fn prometheus_config(target: &str) -> String {
    let rules = deploy().join("rules");
    format!(
        "global:\n  scrape_interval: 1s\n  scrape_timeout: 1s\n  evaluation_interval: 1s\n\
         rule_files:\n  - {}\n  - {}\n\
         scrape_configs:\n  - job_name: {JOB}\n    static_configs:\n      - targets: [\"{target}\"]\n",
        rules.join("recording.yml").display(),
        rules.join("alerts.yml").display()
    )
}

fn finite(s: &[Sample]) -> bool {
    !s.is_empty() && s.iter().all(|x| x.value.is_finite())
}

/// One value of an instant query at `t` that must be a single finite sample.
fn one(p: &Prometheus, expr: &str, t: f64) -> f64 {
    let s = p.query(expr, Some(t)).unwrap_or_else(|e| panic!("{e}"));
    assert!(s.len() == 1 && finite(&s), "{expr}: expected one finite sample, got {s:?}");
    s[0].value
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 + 1e-9 * a.abs().max(b.abs())
}

/// The server's own /metrics agree with what the responses said.
fn check_against_responses(text: &str, t: &Tally, tokens_per_trajectory: u64) {
    let s = Scrape::parse(text);
    let ok = t.count("OK") as f64;
    let plan_ok = [("method", "Plan"), ("code", "OK")];
    assert_eq!(s.get("dap_requests_total", &plan_ok), ok);
    assert_eq!(s.get("dap_request_duration_seconds_count", &plan_ok), ok);
    assert!(s.get("dap_request_duration_seconds_sum", &plan_ok) >= t.total_s, "request duration covers Timing.total_s");
    for (code, reason) in [("INVALID_ARGUMENT", "invalid"), ("RESOURCE_EXHAUSTED", "overloaded")] {
        assert_eq!(s.get("dap_requests_total", &[("method", "Plan"), ("code", code)]), t.count(code) as f64);
        assert_eq!(s.get("dap_rejected_total", &[("reason", reason)]), t.count(code) as f64, "{reason}");
    }
    assert_eq!(s.get("dap_queue_wait_seconds_count", &[]), ok);
    assert!(close(s.get("dap_queue_wait_seconds_sum", &[]), t.queue_s), "queue wait sum vs Σ Timing.queue_s");
    for (stage, sum) in
        [("encode", t.encode_s), ("prefill", t.prefill_s), ("decode", t.decode_s), ("post_tune", t.post_tune_s)]
    {
        assert_eq!(s.get("dap_stage_duration_seconds_count", &[("stage", stage)]), ok, "{stage}");
        let got = s.get("dap_stage_duration_seconds_sum", &[("stage", stage)]);
        assert!(close(got, sum), "stage {stage}: metric sum {got} vs Σ Timing {sum}");
    }
    let batches = t.batches.len() as f64;
    assert_eq!(s.get("dap_batch_size_count", &[]), batches, "one observation per batch");
    assert_eq!(s.get("dap_batch_size_sum", &[]), t.batches.values().map(|b| f64::from(b.0)).sum::<f64>());
    // Planner calls are shared by every batch in flight: one count per call, each batch's share
    // at most all of them, together at least all of them.
    let calls = s.get("dap_forward_calls_total", &[]);
    assert_eq!(s.get("dap_planner_call_rows_count", &[]), calls, "one dap_planner_call_rows observation per call");
    let per_batch = t.batches.values().map(|b| f64::from(b.1));
    assert!(per_batch.clone().all(|c| c <= calls), "a batch reports more calls than the server made ({calls})");
    assert!(per_batch.sum::<f64>() >= calls, "the batches' calls do not cover the server's {calls}");
    assert_eq!(s.get("dap_tokens_decoded_total", &[]), (t.trajectories * tokens_per_trajectory) as f64);
    assert_eq!(s.get("dap_inflight_requests", &[]), 0.0);
    assert_eq!(s.get("dap_queue_depth", &[]), 0.0);
    assert_eq!(s.get("dap_queue_capacity", &[]), 8.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_real_prometheus_scrapes_the_server_under_load_and_every_dashboard_query_returns_data() {
    let t_start = Instant::now();
    let dash_path = deploy().join("grafana/dashboards/dap-planner.json");
    let dash: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&dash_path).expect("dashboard")).expect("dashboard JSON");

    // A small queue, so that a burst is shed as "overloaded".
    let dir = TempDir::new("obs-server");
    let cfg = dir.path().join("server.toml");
    std::fs::write(
        &cfg,
        "[scheduler]\nmax_batch_size = 8\nmax_inflight_rows = 16\nmax_queue_size = 8\n[limits]\nmax_num_samples = 4\n",
    )
    .unwrap();
    let server = start(&model_dir(), &["--config", cfg.to_str().unwrap()]).await;
    let prom = Prometheus::start(&prometheus_config(&server.metrics_addr));
    prom.wait_for(&format!("up{{job=\"{JOB}\"}} == 1"), Duration::from_secs(20), |s| s.len() == 1);

    let ch = server.channel().await;
    let info = PlannerClient::new(ch.clone()).get_model_info(GetModelInfoRequest {}).await.unwrap().into_inner();
    let tokens_per_trajectory = u64::from((info.bev_tokens_per_step + 1) * info.horizon_steps);
    let scenes: Arc<Vec<_>> = Arc::new(fixtures().scenes.iter().map(scene_request).collect());

    // 8 closed-loop clients for 5 s; meanwhile one invalid request and a burst past the queue.
    let t_load = Instant::now();
    let load = tokio::spawn(load::run(ch.clone(), scenes.clone(), 8, Duration::from_secs(5)));
    tokio::time::sleep(Duration::from_millis(800)).await;
    let mut tally = Tally::default();
    let mut bad = scenes[0].clone();
    bad.bev_history.pop();
    load::plan(&mut PlannerClient::new(ch.clone()), bad, "invalid-1", &mut tally).await;
    assert_eq!(tally.count("INVALID_ARGUMENT"), 1, "{tally:?}");
    for k in 0..5 {
        tokio::time::sleep(Duration::from_millis(400)).await;
        tally.merge(load::burst(ch.clone(), scenes.clone(), 48, k).await);
        if tally.count("RESOURCE_EXHAUSTED") > 0 {
            break;
        }
    }
    // A little GetModelInfo traffic too, so its series move within the rate windows.
    let mut c = PlannerClient::new(ch.clone());
    while !load.is_finished() {
        c.get_model_info(GetModelInfoRequest {}).await.unwrap();
        tokio::time::sleep(Duration::from_millis(500)).await;
    }
    tally.merge(load.await.unwrap());
    let load_s = t_load.elapsed().as_secs_f64();
    assert!(tally.problems.is_empty(), "{:#?}", &tally.problems[..tally.problems.len().min(10)]);
    assert!(tally.count("RESOURCE_EXHAUSTED") > 0, "the burst never filled the queue: {:?}", tally.codes);
    assert!(tally.count("OK") > 20, "{:?}", tally.codes);
    let unexpected: Vec<_> = tally
        .codes
        .keys()
        .filter(|c| !["OK", "INVALID_ARGUMENT", "RESOURCE_EXHAUSTED"].contains(&c.as_str()))
        .collect();
    assert!(unexpected.is_empty(), "unexpected codes {:?}", tally.codes);
    assert!(tally.max_batch_single > 1, "no single-sample plan shared a batch: no batching across scenes");

    // The server's own /metrics: the Prometheus parser accepts it, and it agrees with Timing.
    let (code, text) = http::get(&server.metrics_addr, "/metrics").expect("GET /metrics");
    assert_eq!(code, 200);
    promtool(&root(), &["check", "metrics"], Some(&text));
    check_against_responses(&text, &tally, tokens_per_trajectory);

    // Prometheus has scraped the final state: its count equals the client's, exactly.
    let total = tally.total() as f64;
    prom.wait_for(&format!("sum(dap_requests_total{{job=\"{JOB}\",method=\"Plan\"}})"), Duration::from_secs(10), |s| {
        s.len() == 1 && s[0].value == total
    });
    prom.wait_for(
        &format!("job_method:dap_request_duration_seconds:p99_5m{{job=\"{JOB}\",method=\"Plan\"}}"),
        Duration::from_secs(10),
        finite,
    );
    let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs_f64();

    // The checks.
    let sel = format!("job=\"{JOB}\"");
    let p99 = one(&prom, &format!("histogram_quantile(0.99, sum by (le) (rate(dap_request_duration_seconds_bucket{{{sel},method=\"Plan\",code=\"OK\"}}[{WINDOW}])))"), t);
    let p50 = one(&prom, &format!("histogram_quantile(0.50, sum by (le) (rate(dap_request_duration_seconds_bucket{{{sel},method=\"Plan\",code=\"OK\"}}[{WINDOW}])))"), t);
    let rate = one(&prom, &format!("sum(rate(dap_requests_total{{{sel},method=\"Plan\"}}[{WINDOW}]))"), t);
    assert!(p99 > 0.0 && p99 >= p50 && rate > 0.0, "p99 {p99}, p50 {p50}, rate {rate}");
    // The rate while loaded (the 30 s window also averages in the idle time around the load).
    let peak = one(
        &prom,
        &format!("max_over_time(sum(rate(dap_requests_total{{{sel},method=\"Plan\",code=\"OK\"}}[3s]))[{WINDOW}:1s])"),
        t,
    );
    let multi = one(
        &prom,
        &format!("sum(dap_batch_size_count{{{sel}}}) - sum(dap_batch_size_bucket{{{sel},le=~\"1|1.0\"}})"),
        t,
    );
    let batches = one(&prom, &format!("sum(dap_batch_size_count{{{sel}}})"), t);
    let mean_batch = one(&prom, &format!("sum(dap_batch_size_sum{{{sel}}}) / sum(dap_batch_size_count{{{sel}}})"), t);
    assert!(multi > 0.0, "dap_batch_size shows no batch of more than 1 row");
    let mut rejected = Vec::new();
    for (reason, code) in [("invalid", "INVALID_ARGUMENT"), ("overloaded", "RESOURCE_EXHAUSTED")] {
        let v = one(&prom, &format!("dap_rejected_total{{{sel},reason=\"{reason}\"}}"), t);
        assert_eq!(v, tally.count(code) as f64, "dap_rejected_total{{reason=\"{reason}\"}}");
        // Exported at 0 before the first rejection, so the increase is visible too.
        let inc = one(&prom, &format!("increase(dap_rejected_total{{{sel},reason=\"{reason}\"}}[1m])"), t);
        assert!(inc > 0.0, "{reason}: increase {inc}");
        rejected.push(format!("{reason} {v}"));
    }

    // Every dashboard expression, and the selectors of its variables.
    let queries = dashboard::queries(&dash);
    assert!(queries.len() >= 15, "only {} dashboard queries", queries.len());
    for needle in [
        "dap_stage_duration_seconds",
        "dap_requests_total",
        "dap_batch_size_bucket",
        "dap_queue_depth",
        "dap_rejected_total",
        "dap_forward_duration_seconds",
    ] {
        assert!(queries.iter().any(|q| q.expr.contains(needle)), "no panel queries {needle}");
    }
    assert!(
        queries.iter().any(|q| q.kind == "heatmap" && q.expr.contains("dap_batch_size_bucket")),
        "no batch-size heatmap"
    );
    let mut failures = Vec::new();
    for q in &queries {
        let expr = dashboard::substitute(&q.expr, WINDOW);
        match prom.query(&expr, Some(t)) {
            Ok(s) if finite(&s) => {}
            other => failures.push(format!("panel {:?}: {expr}\n    -> {other:?}", q.panel)),
        }
    }
    for (var, selector, label) in dashboard::variable_selectors(&dash) {
        let s = prom.query(&selector, Some(t)).unwrap_or_else(|e| panic!("{e}"));
        if s.is_empty() || s.iter().any(|x| !x.labels.contains_key(&label)) {
            failures.push(format!("variable {var}: {selector} has no {label}: {s:?}"));
        }
    }
    // Every recording rule returns finite data; every rule group evaluates without error.
    let groups = prom.api("/api/v1/rules").expect("rules");
    let mut rules = 0;
    for g in groups["groups"].as_array().into_iter().flatten() {
        for r in g["rules"].as_array().into_iter().flatten() {
            rules += 1;
            if r["health"] != "ok" {
                failures.push(format!("rule {}: health {} {}", r["name"], r["health"], r["lastError"]));
            }
            if r["type"] == "recording" {
                let name = r["name"].as_str().unwrap_or("");
                match prom.query(&format!("{name}{{{sel}}}"), Some(t)) {
                    Ok(s) if finite(&s) => {}
                    other => failures.push(format!("recording rule {name} -> {other:?}")),
                }
            }
        }
    }
    assert!(rules >= 24, "only {rules} rules loaded");
    assert!(failures.is_empty(), "{} queries without finite data:\n{}", failures.len(), failures.join("\n"));

    let stage_p99 = prom.query(&format!("job_stage:dap_stage_duration_seconds:p99_5m{{{sel}}}"), Some(t)).unwrap();
    let graph_p99 = prom.query(&format!("job_graph:dap_forward_duration_seconds:p99_5m{{{sel}}}"), Some(t)).unwrap();
    let ms = |s: &[Sample], l: &str| {
        s.iter().map(|x| format!("{} {:.3} ms", x.labels[l], x.value * 1e3)).collect::<Vec<_>>().join(", ")
    };
    let mut client = tally.client_s.clone();
    client.sort_by(f64::total_cmp);
    eprintln!(
        "prometheus: {} requests ({:?}) in {load_s:.1} s; p50 {:.1} ms, p99 {:.1} ms, {rate:.1} requests/s over {WINDOW}, \
         {peak:.1} plans/s at the peak (3 s rate); \
         client p99 {:.1} ms; {batches} batches, mean {mean_batch:.2} rows, {multi} with more than 1; \
         largest single-sample batch {}; rejected: {}; stage p99: {}; forward p99: {}; \
         {} dashboard queries, {rules} rules, all with data; test took {:.1} s",
        tally.total(),
        tally.codes,
        p50 * 1e3,
        p99 * 1e3,
        dap::client::bench::percentile(&client, 0.99) * 1e3,
        tally.max_batch_single,
        rejected.join(", "),
        ms(&stage_p99, "stage"),
        ms(&graph_p99, "graph"),
        queries.len(),
        t_start.elapsed().as_secs_f64()
    );
}
