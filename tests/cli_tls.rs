//! `dap-cli` against a secured server (the real binaries on loopback, certificates from
//! `common::pki`): with the CA and the token every subcommand works, from flags or from the
//! DAP_CLI_* variables; without the token, with a wrong one, without a CA, with a CA that did not
//! sign the server, with the wrong name or with a missing or bad CA file it exits non-zero with a
//! message that says so, and never prints the token. Mutual TLS, and a self-signed server
//! certificate given as its own CA (what deploy/k8s/score-job.yaml does).
mod common;
use std::path::Path;
use std::process::{Command, Output, Stdio};

use common::pki::{start_tls, Pki, TOKEN};
use common::{root, Server, TempDir};

const VARS: [&str; 5] =
    ["DAP_CLI_TLS_CA", "DAP_CLI_TLS_DOMAIN", "DAP_CLI_TLS_CERT", "DAP_CLI_TLS_KEY", "DAP_CLI_TOKEN_FILE"];

/// `dap-cli ARGS` with none of the DAP_CLI_* variables but `env`.
fn cli(args: &[&str], env: &[(&str, &Path)]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_dap-cli"));
    for v in VARS {
        c.env_remove(v);
    }
    c.args(args).envs(env.iter().copied()).stdin(Stdio::null());
    c.output().expect("run dap-cli")
}

fn text(o: &Output) -> (String, String) {
    (String::from_utf8_lossy(&o.stdout).into_owned(), String::from_utf8_lossy(&o.stderr).into_owned())
}

/// Exit 0; the standard output.
fn ok(o: Output) -> String {
    let (out, err) = text(&o);
    assert!(o.status.success(), "dap-cli failed ({}): {err}", o.status);
    out
}

/// A non-zero exit with every one of `want` in the standard error, and no token there.
fn fails(o: Output, want: &[&str]) -> String {
    let (out, err) = text(&o);
    assert!(!o.status.success(), "dap-cli succeeded: {out}");
    assert_eq!(o.status.code(), Some(1), "{err}");
    for w in want {
        assert!(err.contains(w), "{w:?} not in: {err}");
    }
    assert!(!err.contains(TOKEN) && !out.contains(TOKEN), "the token was printed: {err}");
    err
}

fn p(path: &Path) -> &str {
    path.to_str().expect("utf-8 path")
}

fn scene() -> String {
    root().join("tests/fixtures/parity.json#0").display().to_string()
}

/// The TLS URL of `s` as `https://` (the certificate names 127.0.0.1).
fn https(s: &Server) -> String {
    format!("https://{}", s.addr)
}

/// A server with TLS and the token (no mutual TLS).
async fn secured() -> (Pki, Server) {
    let pki = Pki::new();
    let server = start_tls(&pki, false, true).await;
    (pki, server)
}

#[tokio::test]
async fn cli_reaches_a_tls_server_with_the_token_and_explains_each_refusal() {
    let (pki, server) = secured().await;
    let url = https(&server);
    let (ca, token) = (pki.path("ca.pem"), pki.path("token"));
    let good = ["--tls-ca", p(&ca), "--token-file", p(&token)];
    let run = |cmd: &[&str], extra: &[&str]| cli(&[cmd, &["--server", url.as_str()], extra].concat(), &[]);

    // The CA and the token: info, plan and health work.
    let info = ok(run(&["info"], &good));
    assert!(info.contains("dap-fixture"), "{info}");
    let plan = ok(run(&["plan", "--scene", &scene()], &good));
    assert!(plan.contains("action tokens"), "{plan}");
    assert_eq!(ok(run(&["health"], &good)).trim(), "SERVING");
    // http:// with --tls-ca dials TLS too; the options may come from the environment, and
    // --tls-domain picks the name to verify (the certificate names localhost).
    let plain_url = server.url();
    let env = [("DAP_CLI_TLS_CA", ca.as_path()), ("DAP_CLI_TOKEN_FILE", token.as_path())];
    let info = ok(cli(&["info", "--server", &plain_url, "--tls-domain", "localhost"], &env));
    assert!(info.contains("dap-fixture"), "{info}");

    // No token, a wrong token, an empty token file: refused, and said so.
    fails(run(&["info"], &["--tls-ca", p(&ca)]), &["requires a bearer token", "--token-file"]);
    let wrong = pki.path("wrong-token");
    std::fs::write(&wrong, "not-the-token\n").expect("write");
    let err = fails(
        run(&["plan", "--scene", &scene()], &["--tls-ca", p(&ca), "--token-file", p(&wrong)]),
        &["refused the bearer token", p(&wrong)],
    );
    assert!(!err.contains("not-the-token"), "the wrong token was printed: {err}");
    let empty = pki.path("empty-token");
    std::fs::write(&empty, " \n").expect("write");
    fails(run(&["info"], &["--tls-ca", p(&ca), "--token-file", p(&empty)]), &[p(&empty), "empty"]);
    let missing = pki.path("no-such-token");
    fails(run(&["info"], &["--tls-ca", p(&ca), "--token-file", p(&missing)]), &[p(&missing), "cannot read"]);

    // No CA: https:// needs one. A CA that did not sign the server, or the wrong name: the
    // handshake fails, and says so.
    fails(run(&["info"], &["--token-file", p(&token)]), &["--tls-ca"]);
    let other = Pki::new();
    let err = fails(
        run(&["info"], &["--tls-ca", p(&other.path("ca.pem")), "--token-file", p(&token)]),
        &["TLS handshake failed", "--tls-ca"],
    );
    assert!(err.contains("certificate"), "{err}");
    fails(
        run(&["info"], &["--tls-domain", "elsewhere.example", "--tls-ca", p(&ca), "--token-file", p(&token)]),
        &["TLS handshake failed", "--tls-domain"],
    );
    // A plaintext client gets an error, not an answer.
    fails(cli(&["info", "--server", &plain_url, "--token-file", p(&token)], &[]), &[&plain_url]);

    // A missing CA file, one without a certificate, one with a broken certificate: named.
    let gone = pki.path("no-such-ca.pem");
    fails(run(&["info"], &["--tls-ca", p(&gone), "--token-file", p(&token)]), &[p(&gone), "cannot read"]);
    let junk = pki.path("junk.pem");
    std::fs::write(&junk, "hello\n").expect("write");
    fails(run(&["info"], &["--tls-ca", p(&junk), "--token-file", p(&token)]), &[p(&junk), "no PEM certificate"]);
    let broken = pki.path("broken.pem");
    std::fs::write(&broken, "-----BEGIN CERTIFICATE-----\n@@@@\n-----END CERTIFICATE-----\n").expect("write");
    fails(run(&["info"], &["--tls-ca", p(&broken), "--token-file", p(&token)]), &[p(&broken), "bad PEM"]);
}

#[tokio::test]
async fn cli_score_and_bench_use_tls_and_the_token_on_every_server() {
    let (pki, server) = secured().await;
    let url = https(&server);
    let (ca, token) = (pki.path("ca.pem"), pki.path("token"));
    let shard = root().join("tests/fixtures/scenes/sample.dapscene").display().to_string();
    // Two --server URLs (the same server under two names): both connections need the options.
    let localhost = format!("https://localhost:{}", server.addr.rsplit(':').next().expect("port"));
    let score = |out: &Path, extra: &[&str]| {
        let args = [
            &["score", "--server", &url, "--server", &localhost, "--scenes", &shard, "--quiet", "--attempts", "2"][..],
            &["--out", p(out)],
            extra,
        ]
        .concat();
        cli(&args, &[])
    };
    let out = TempDir::new("cli-tls-score");
    ok(score(out.path(), &["--tls-ca", p(&ca), "--token-file", p(&token)]));
    let report = std::fs::read_to_string(out.path().join("report.json")).expect("report.json");
    let report: serde_json::Value = serde_json::from_str(&report).expect("report.json is JSON");
    assert_eq!(report["scored"], 8, "{report}");
    assert_eq!(report["failed"], 0, "{report}");

    // Without the token, or with a CA that did not sign the servers, score stops before the
    // first scene (not after retrying each one to its deadline), saying why.
    let out = TempDir::new("cli-tls-score-no-token");
    let err = fails(score(out.path(), &["--tls-ca", p(&ca)]), &["requires a bearer token", &url, &localhost]);
    assert!(!out.path().join("report.json").exists(), "{err}");
    let other = Pki::new();
    let t0 = std::time::Instant::now();
    fails(
        score(out.path(), &["--tls-ca", p(&other.path("ca.pem")), "--token-file", p(&token)]),
        &["TLS handshake failed", &url, &localhost],
    );
    assert!(t0.elapsed() < std::time::Duration::from_secs(25), "took {:?}", t0.elapsed());

    // render plans over the same connection as score.
    let png = out.path().join("scene.png");
    let args = ["render", "--server", &url, "--scene", &format!("{shard}#6"), "--out", p(&png)];
    ok(cli(&[&args[..], &["--tls-ca", p(&ca), "--token-file", p(&token)]].concat(), &[]));
    assert!(std::fs::metadata(&png).is_ok_and(|m| m.len() > 0), "no PNG");
    fails(cli(&[&args[..], &["--tls-ca", p(&ca)]].concat(), &[]), &["requires a bearer token"]);

    let bench = cli(
        &["bench", "--server", &url, "--scenes", p(&root().join("tests/fixtures/parity.json")), "--requests", "4"],
        &[("DAP_CLI_TLS_CA", ca.as_path()), ("DAP_CLI_TOKEN_FILE", token.as_path())],
    );
    assert!(ok(bench).contains("4 requests (0 errors)"));
    fails(
        cli(
            &["bench", "--server", &url, "--scenes", p(&root().join("tests/fixtures/parity.json"))],
            &[("DAP_CLI_TLS_CA", ca.as_path())],
        ),
        &["requires a bearer token"],
    );
}

#[tokio::test]
async fn cli_mutual_tls_and_a_self_signed_certificate_as_its_own_ca() {
    let pki = Pki::new();
    let server = start_tls(&pki, true, false).await;
    let url = https(&server);
    let ca = pki.path("ca.pem");
    let (cert, key) = (pki.path("client.pem"), pki.path("client.key"));
    let info =
        ok(cli(&["info", "--server", &url, "--tls-ca", p(&ca), "--tls-cert", p(&cert), "--tls-key", p(&key)], &[]));
    assert!(info.contains("dap-fixture"), "{info}");
    // Without a client certificate the server refuses the connection.
    fails(cli(&["info", "--server", &url, "--tls-ca", p(&ca)], &[]), &[&url]);
    // A certificate without its key is a usage error; a key file that holds no key is named.
    let o = cli(&["info", "--server", &url, "--tls-ca", p(&ca), "--tls-cert", p(&cert)], &[]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o).1);
    fails(
        cli(&["info", "--server", &url, "--tls-ca", p(&ca), "--tls-cert", p(&cert), "--tls-key", p(&cert)], &[]),
        &["--tls-key", p(&cert)],
    );

    // The Kubernetes score Job verifies a self-signed server with the certificate itself.
    let own = Pki::self_signed();
    let server = start_tls(&own, false, true).await;
    let (crt, token) = (own.path("server.pem"), own.path("token"));
    let info = ok(cli(&["info", "--server", &https(&server), "--tls-ca", p(&crt), "--token-file", p(&token)], &[]));
    assert!(info.contains("dap-fixture"), "{info}");
}
