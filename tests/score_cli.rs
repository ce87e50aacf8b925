//! `dap-cli score` end to end: two real servers, the real CLI binary, the sample shard.
mod common;
use std::collections::BTreeSet;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::{model_dir, root, start, Server, TempDir};

fn shard() -> String {
    root().join("tests/fixtures/scenes/sample.dapscene").display().to_string()
}

/// `dap_requests_total{method="Plan",code="OK"}` of one server.
fn plans_ok(s: &Server) -> f64 {
    let (code, body) = common::http::get(&s.metrics_addr, "/metrics").expect("scrape /metrics");
    assert_eq!(code, 200);
    body.lines()
        .filter(|l| l.starts_with("dap_requests_total{") && l.contains("method=\"Plan\"") && l.contains("code=\"OK\""))
        .filter_map(|l| l.rsplit(' ').next().and_then(|v| v.parse::<f64>().ok()))
        .sum()
}

fn score_cmd(servers: &[&Server], scenes: &[String], concurrency: usize, out: &Path) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_dap-cli"));
    c.arg("score");
    for s in servers {
        c.args(["--server", &s.url()]);
    }
    c.arg("--scenes").args(scenes).args(["--concurrency", &concurrency.to_string(), "--quiet", "--out"]).arg(out);
    c.stdin(Stdio::null()).stdout(Stdio::null()).stderr(Stdio::inherit());
    c
}

fn report(out: &Path) -> serde_json::Value {
    let p = out.join("report.json");
    let text = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).expect("report.json is JSON")
}

fn keys(r: &serde_json::Value) -> BTreeSet<String> {
    r["scenes"].as_array().expect("scenes").iter().map(|k| k.as_str().expect("key").to_string()).collect()
}

fn expected(path: &str, copies: usize) -> BTreeSet<String> {
    (0..copies)
        .flat_map(|c| (0..8).map(move |i| if c == 0 { format!("{path}#{i}") } else { format!("{path}#{i}~{c}") }))
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn score_balances_survives_a_dead_server_and_reports_bad_files() {
    let (a, mut b) = (start(&model_dir(), &[]).await, start(&model_dir(), &[]).await);
    let path = shard();

    // 1. Both endpoints serve; every scene is in the report, with every metric.
    let out = TempDir::new("score");
    let st = score_cmd(&[&a, &b], &[path.clone(), path.clone()], 4, out.path()).status().expect("run dap-cli");
    assert_eq!(st.code(), Some(0));
    let r = report(out.path());
    assert_eq!(keys(&r), expected(&path, 2));
    assert_eq!(r["scored"], 16);
    let (na, nb) = (plans_ok(&a), plans_ok(&b));
    assert!(na >= 1.0 && nb >= 1.0, "both servers get requests: {na} and {nb}");
    assert!(na + nb >= 16.0);
    let overall = &r["overall"];
    for m in ["l2_1s", "l2_4s", "l2_avg_4s", "ade", "fde", "ahe", "fhe", "comfort_rate"] {
        assert!(overall[m].as_f64().is_some_and(f64::is_finite), "{m}: {}", overall[m]);
    }
    assert_eq!(r["by_family"].as_object().map(|o| o.len()), Some(4), "four families");
    let csv = std::fs::read_to_string(out.path().join("scenes.csv")).expect("scenes.csv");
    assert_eq!(csv.lines().count(), 17, "header and one row per scene");

    // --resume: nothing left to plan, the report still counts every scene.
    let before = plans_ok(&a) + plans_ok(&b);
    let mut c = score_cmd(&[&a, &b], &[path.clone(), path.clone()], 4, out.path());
    assert_eq!(c.arg("--resume").status().expect("run dap-cli").code(), Some(0));
    assert_eq!(plans_ok(&a) + plans_ok(&b), before, "resume plans nothing again");
    assert_eq!(keys(&report(out.path())), expected(&path, 2));

    // 2. One server dies mid-run: every scene is still scored, by the other.
    let copies = 12;
    let out2 = TempDir::new("score-kill");
    let mut child = score_cmd(&[&a, &b], &vec![path.clone(); copies], 1, out2.path()).spawn().expect("spawn");
    let (b0, t0) = (plans_ok(&b), Instant::now());
    while plans_ok(&b) < b0 + 2.0 {
        assert!(t0.elapsed() < Duration::from_secs(60), "server b gets requests");
        assert!(child.try_wait().expect("wait").is_none(), "score ended before the kill");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    b.child.kill().expect("kill server b");
    let _ = b.child.wait();
    let st = child.wait().expect("wait dap-cli");
    let r = report(out2.path());
    assert_eq!(st.code(), Some(0), "failures: {}", r["failures"]);
    assert_eq!(keys(&r), expected(&path, copies));

    // 3. A truncated shard: exit 1, the failure names the file and record; the good file scores.
    let dir = TempDir::new("score-bad");
    let bytes = std::fs::read(&path).expect("read shard");
    let bad = dir.path().join("truncated.dapscene");
    std::fs::write(&bad, &bytes[..bytes.len() / 2]).expect("write truncated shard");
    let bad = bad.display().to_string();
    let out3 = TempDir::new("score-bad-out");
    let st = score_cmd(&[&a], &[bad.clone(), path.clone()], 2, out3.path()).status().expect("run dap-cli");
    assert_eq!(st.code(), Some(1));
    let r = report(out3.path());
    let failures = r["failures"].as_array().expect("failures");
    assert_eq!(failures.len(), 1, "{failures:?}");
    let err = failures[0]["error"].as_str().expect("error");
    assert!(err.contains("truncated.dapscene") && err.contains("record"), "{err}");
    let k = keys(&r);
    assert!(expected(&path, 1).is_subset(&k), "the good file's scenes are scored: {k:?}");
    assert!(k.iter().any(|k| k.starts_with(&bad)), "the records before the damage are scored");

    // A missing file: exit 1 and listed; a usage error: exit 2.
    let st = score_cmd(&[&a], &["/nonexistent.dapscene".into()], 1, out3.path()).status().expect("run");
    assert_eq!(st.code(), Some(1));
    assert!(report(out3.path())["failures"].to_string().contains("/nonexistent.dapscene"));
    let st =
        Command::new(env!("CARGO_BIN_EXE_dap-cli")).args(["score", "--scenes", &path]).stderr(Stdio::null()).status();
    assert_eq!(st.expect("run").code(), Some(2));
}

fn predictions(out: &Path) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(out.join("predictions.jsonl")).expect("predictions.jsonl");
    let mut rows: Vec<serde_json::Value> = text.lines().map(|l| serde_json::from_str(l).expect("json line")).collect();
    rows.sort_by(|a, b| a["key"].as_str().cmp(&b["key"].as_str()));
    rows
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn score_asks_for_the_action_rule_and_records_it() {
    // The fixture model's own rule is argmax: asking for argmax plans the same, asking for
    // expected plans differently on some scene, and each report says what was asked for.
    let s = start(&model_dir(), &[]).await;
    let path = shard();
    let mut runs = Vec::new();
    for rule in [None, Some("argmax"), Some("expected")] {
        let out = TempDir::new("score-rule");
        let mut c = score_cmd(&[&s], &[path.clone()], 2, out.path());
        if let Some(r) = rule {
            c.args(["--action-decode", r]);
        }
        assert_eq!(c.status().expect("run dap-cli").code(), Some(0));
        let r = report(out.path());
        assert_eq!(r["scored"], 8);
        let want = match rule {
            None => "ACTION_DECODE_MODEL_DEFAULT",
            Some("argmax") => "ACTION_DECODE_ARGMAX",
            _ => "ACTION_DECODE_EXPECTED",
        };
        assert_eq!(r["action_decode"], want);
        let md = std::fs::read_to_string(out.path().join("report.md")).expect("report.md");
        assert!(md.contains(want), "{md}");
        runs.push(predictions(out.path()));
    }
    assert_eq!(runs[0], runs[1], "the model's rule is argmax");
    assert_ne!(runs[0], runs[2], "the expected rule plans differently on some scene");
}
