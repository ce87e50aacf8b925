//! `dap-cli score` end to end: two real servers, the real CLI binary, the sample shard.
mod common;
use std::collections::BTreeSet;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::pki::Pki;
use common::{model_dir, root, start, wait_serving, Server, TempDir};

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
    score_urls(&servers.iter().map(|s| s.url()).collect::<Vec<_>>(), scenes, concurrency, out)
}

fn score_urls(urls: &[String], scenes: &[String], concurrency: usize, out: &Path) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_dap-cli"));
    c.arg("score");
    for u in urls {
        c.args(["--server", u]);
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

// ---- One name, every replica behind it (a headless Service): servers on 127.0.0.2 and
// 127.0.0.3 at one port (Linux routes all of 127.0.0.0/8 to loopback), the name mapped to
// them by --hosts-file.

/// The real server listening on `ip:port` (its /metrics on 127.0.0.1, at the port it chose),
/// bound but not yet waited for. Every batch waits `delay_ms` for more requests, so that a run
/// lasts long enough to change the set of servers midway.
async fn spawn_at(ip: &str, port: u16, delay_ms: u64, extra: &[&str]) -> Server {
    let pending = common::Pending::new();
    let addr = format!("{ip}:{port}");
    let mut child = Command::new(env!("CARGO_BIN_EXE_dap-server"))
        .args(["--addr", &addr, "--metrics-addr", "127.0.0.1:0", "--ready-file"])
        .arg(pending.ready_file())
        .arg("--model-dir")
        .arg(model_dir())
        .args(extra)
        .env("RUST_LOG", "warn")
        .env("DAP_SCHEDULER__MAX_QUEUE_DELAY_MS", delay_ms.to_string())
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .spawn()
        .expect("spawn dap-server");
    let (addr, metrics_addr) = pending.addresses(&mut child).await;
    Server { child, addr, metrics_addr }
}

/// The port of a server's `ip:port` address.
fn port_of(s: &Server) -> u16 {
    s.addr.rsplit(':').next().and_then(|p| p.parse().ok()).unwrap_or_else(|| panic!("no port in {}", s.addr))
}

/// Plaintext servers on 127.0.0.2 and 127.0.0.3 at one port, SERVING: the first binds port 0,
/// the second the port the first reported (no port is picked in advance).
async fn replicas(delay_ms: u64) -> (u16, Server, Server) {
    let a = wait_serving(spawn_at("127.0.0.2", 0, delay_ms, &[]).await).await;
    let port = port_of(&a);
    let b = wait_serving(spawn_at("127.0.0.3", port, delay_ms, &[]).await).await;
    (port, a, b)
}

/// Writes the hosts file in one step (a rename), so that a re-resolution never reads half of it.
fn write_hosts(path: &Path, name: &str, ips: &[&str]) {
    let text: String = ips.iter().map(|ip| format!("{ip} {name}  # replica\n")).collect();
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, format!("# test replicas\n{text}")).expect("write hosts");
    std::fs::rename(&tmp, path).expect("rename hosts");
}

/// `score` of `url` with `hosts` as the hosts file.
fn score_name(url: &str, hosts: &Path, copies: usize, concurrency: usize, out: &Path) -> Command {
    let mut c = score_urls(&[url.to_string()], &vec![shard(); copies], concurrency, out);
    c.arg("--hosts-file").arg(hosts);
    c
}

/// report.json's plan count of endpoint `addr`.
fn served(r: &serde_json::Value, addr: &str) -> f64 {
    r["endpoints"][addr]["plans"].as_f64().unwrap_or(0.0)
}

/// Waits (60 s at most) until `cond`, while `child` runs.
async fn wait_for(child: &mut std::process::Child, what: &str, cond: impl Fn() -> bool) {
    let t0 = Instant::now();
    while !cond() {
        assert!(t0.elapsed() < Duration::from_secs(60), "{what}: not in 60 s");
        assert!(child.try_wait().expect("wait").is_none(), "score ended before {what}");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

/// Every key once in scenes.csv, and the set the run should have.
fn assert_scored_once(out: &Path, copies: usize) {
    let csv = std::fs::read_to_string(out.join("scenes.csv")).expect("scenes.csv");
    let rows: Vec<&str> = csv.lines().skip(1).map(|l| l.split(',').next().unwrap_or("")).collect();
    let unique: BTreeSet<String> = rows.iter().map(|k| k.to_string()).collect();
    assert_eq!(rows.len(), unique.len(), "a scene was scored twice");
    assert_eq!(unique, expected(&shard(), copies));
    assert_eq!(keys(&report(out)), expected(&shard(), copies));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn score_spreads_over_every_address_of_a_name_and_survives_one_dying() {
    let (port, a, mut b) = replicas(20).await;
    let dir = TempDir::new("score-name");
    let hosts = dir.path().join("hosts");
    write_hosts(&hosts, "replicas.test", &["127.0.0.2", "127.0.0.3"]);
    let url = format!("http://replicas.test:{port}");

    // 1. Both replicas serve, and the report's per-endpoint counts are theirs.
    let out = TempDir::new("score-name-out");
    assert_eq!(score_name(&url, &hosts, 2, 4, out.path()).status().expect("run dap-cli").code(), Some(0));
    let r = report(out.path());
    assert_eq!(r["scored"], 16);
    let (na, nb) = (plans_ok(&a), plans_ok(&b));
    assert!(na > 0.0 && nb > 0.0, "every replica serves: {na} and {nb}");
    assert_eq!((served(&r, &a.addr), served(&r, &b.addr)), (na, nb), "{}", r["endpoints"]);

    // 2. One replica dies mid-run: every scene is scored once, by the other.
    let copies = 6;
    let out2 = TempDir::new("score-name-kill");
    let mut child = score_name(&url, &hosts, copies, 2, out2.path()).spawn().expect("spawn");
    let (a0, b0) = (plans_ok(&a), plans_ok(&b));
    wait_for(&mut child, "both replicas serving", || plans_ok(&a) >= a0 + 2.0 && plans_ok(&b) >= b0 + 2.0).await;
    b.child.kill().expect("kill replica b");
    let _ = b.child.wait();
    let st = child.wait().expect("wait dap-cli");
    let r = report(out2.path());
    assert_eq!(st.code(), Some(0), "failures: {}", r["failures"]);
    assert_scored_once(out2.path(), copies);
    assert_eq!(served(&r, &a.addr) + served(&r, &b.addr), 8.0 * copies as f64, "{}", r["endpoints"]);
    assert!(served(&r, &b.addr) >= 1.0, "b served before it died: {}", r["endpoints"]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn score_re_resolves_adding_and_removing_the_hosts_file_addresses() {
    // 100 ms a batch, at most 2 in flight: 64 scenes last at least 3 s.
    let (port, a, b) = replicas(100).await;
    let dir = TempDir::new("score-resolve");
    let hosts = dir.path().join("hosts");
    write_hosts(&hosts, "replicas.test", &["127.0.0.2"]);
    let (copies, out) = (8, TempDir::new("score-resolve-out"));
    let mut c = score_name(&format!("http://replicas.test:{port}"), &hosts, copies, 2, out.path());
    let mut child = c.args(["--resolve-interval-s", "0.2"]).spawn().expect("spawn");
    wait_for(&mut child, "a serving", || plans_ok(&a) >= 3.0).await;
    assert_eq!(plans_ok(&b), 0.0, "b is not listed yet");
    write_hosts(&hosts, "replicas.test", &["127.0.0.2", "127.0.0.3"]);
    wait_for(&mut child, "b added", || plans_ok(&b) >= 2.0).await;
    write_hosts(&hosts, "replicas.test", &["127.0.0.3"]);
    tokio::time::sleep(Duration::from_millis(1000)).await;
    let a_mark = plans_ok(&a);
    assert!(child.try_wait().expect("wait").is_none(), "score ended before a was removed");
    let st = child.wait().expect("wait dap-cli");
    let r = report(out.path());
    assert_eq!(st.code(), Some(0), "failures: {}", r["failures"]);
    assert_scored_once(out.path(), copies);
    assert_eq!(plans_ok(&a), a_mark, "nothing went to a once it left the hosts file");
    assert!(plans_ok(&b) > 2.0, "b took over");
    assert_eq!((served(&r, &a.addr), served(&r, &b.addr)), (plans_ok(&a), plans_ok(&b)), "{}", r["endpoints"]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn score_over_a_name_keeps_tls_sni_and_the_token_on_every_address() {
    // The certificate names localhost and 127.0.0.1 only: 127.0.0.2 and 127.0.0.3 pass only if
    // the client verifies (and sends as SNI) the URL's host name, not the address it dials.
    let pki = Pki::new();
    let config = pki.config(false, true).display().to_string();
    // The first replica binds port 0; the second takes the port the first reported.
    let mut port = 0;
    let mut servers = Vec::new();
    for ip in ["127.0.0.2", "127.0.0.3"] {
        let mut s = spawn_at(ip, port, 2, &["--config", &config]).await;
        port = port_of(&s);
        let t0 = Instant::now();
        loop {
            assert!(s.child.try_wait().expect("wait").is_none(), "dap-server exited early");
            if let Ok(ch) = pki.channel(&s.addr, false).await {
                if matches!(common::pki::health(ch).await, Ok(1)) {
                    break;
                }
            }
            assert!(t0.elapsed() < Duration::from_secs(60), "no TLS server on {ip}");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        servers.push(s);
    }
    let hosts = pki.path("hosts");
    write_hosts(&hosts, "localhost", &["127.0.0.2", "127.0.0.3"]);
    let out = TempDir::new("score-name-tls");
    let mut c = score_name(&format!("https://localhost:{port}"), &hosts, 2, 4, out.path());
    c.arg("--tls-ca").arg(pki.path("ca.pem")).arg("--token-file").arg(pki.path("token"));
    assert_eq!(c.status().expect("run dap-cli").code(), Some(0), "the run's stderr is above");
    let r = report(out.path());
    assert_eq!((r["scored"].as_u64(), r["failed"].as_u64()), (Some(16), Some(0)), "{}", r["failures"]);
    for s in &servers {
        assert!(plans_ok(s) > 0.0, "{} served no plan", s.addr);
    }
}

#[test]
fn a_malformed_hosts_file_is_named_with_its_line() {
    let dir = TempDir::new("score-bad-hosts");
    let hosts = dir.path().join("hosts");
    std::fs::write(&hosts, "# replicas\n127.0.0.2 replicas.test\nreplica-3 replicas.test\n").expect("write");
    for via_env in [false, true] {
        let mut c = Command::new(env!("CARGO_BIN_EXE_dap-cli"));
        c.args(["score", "--server", "http://replicas.test:1", "--scenes", &shard(), "--quiet", "--out"]);
        c.arg(dir.path().join("out"));
        if via_env {
            c.env("DAP_CLI_HOSTS_FILE", &hosts);
        } else {
            c.arg("--hosts-file").arg(&hosts);
        }
        let o = c.stdin(Stdio::null()).output().expect("run dap-cli");
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{err}");
        let want = format!("{}: line 3", hosts.display());
        assert!(err.contains(&want) && err.contains("replica-3") && err.contains("not an IP address"), "{err}");
    }
    let o = Command::new(env!("CARGO_BIN_EXE_dap-cli"))
        .args(["score", "--server", "http://replicas.test:1", "--scenes", &shard(), "--resolve-interval-s=-1"])
        .arg("--out")
        .arg(dir.path().join("out"))
        .output()
        .expect("run dap-cli");
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("--resolve-interval-s: expected 0 or a positive number, got -1"), "{err}");
}
