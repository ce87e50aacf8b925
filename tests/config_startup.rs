//! dap-server's configuration layers at startup: file < environment < flags, and a bad value or
//! an unknown key in the file or the environment stops it with a non-zero exit naming the key.
mod common;
use std::process::{Command, Output};

use common::TempDir;

fn server(args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_dap-server"));
    cmd.args(args).arg("--print-config");
    for (k, _) in std::env::vars().filter(|(k, _)| k.starts_with("DAP_")) {
        cmd.env_remove(k);
    }
    cmd.envs(env.iter().copied()).output().expect("run dap-server")
}

fn refused(out: &Output, needles: &[&str]) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "expected exit 2, stderr: {err}");
    for n in needles {
        assert!(err.contains(n), "stderr lacks {n:?}: {err}");
    }
}

#[test]
fn layers_and_refusals() {
    let dir = TempDir::new("cfg");
    let file = dir.path().join("dap.toml");
    let f = file.to_str().unwrap();
    std::fs::write(&file, "addr = \"127.0.0.1:1111\"\n[scheduler]\nlanes = 2\nmax_queue_size = 10\n").unwrap();

    // File, then environment, then flags.
    let out = server(
        &["--config", f, "--addr", "127.0.0.1:3333"],
        &[("DAP_ADDR", "127.0.0.1:2222"), ("DAP_SCHEDULER__LANES", "3"), ("DAP_VENV", "/x")],
    );
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let cfg: toml::Table = toml::from_str(&String::from_utf8_lossy(&out.stdout)).unwrap();
    assert_eq!(cfg["addr"].as_str(), Some("127.0.0.1:3333"));
    assert_eq!(cfg["scheduler"]["lanes"].as_integer(), Some(3));
    assert_eq!(cfg["scheduler"]["max_queue_size"].as_integer(), Some(10));

    // A bad value in the file.
    std::fs::write(&file, "[scheduler]\nlanes = \"two\"\n").unwrap();
    refused(&server(&["--config", f], &[]), &["dap.toml", "scheduler.lanes"]);
    // An unknown key in the file.
    std::fs::write(&file, "[scheduler]\nlane = 2\n").unwrap();
    refused(&server(&["--config", f], &[]), &["scheduler.lane", "unknown"]);
    // A bad value in the environment, then one its field refuses, then an unknown key.
    refused(
        &server(&[], &[("DAP_SCHEDULER__MAX_BATCH_SIZE", "big")]),
        &["scheduler.max_batch_size", "DAP_SCHEDULER__MAX_BATCH_SIZE"],
    );
    refused(&server(&[], &[("DAP_SCHEDULER__BATCHING", "sometimes")]), &["scheduler.batching"]);
    // An unknown precision, from the environment and from the file, names the key and the value.
    refused(&server(&[], &[("DAP_PRECISION", "fp16")]), &["precision", "fp16", "fp32", "int8"]);
    std::fs::write(&file, "precision = \"bf16\"\n").unwrap();
    refused(&server(&["--config", f], &[]), &["dap.toml", "precision", "bf16"]);
    refused(&server(&[], &[("DAP_LIMITS__MAX_BYTES", "1")]), &["DAP_LIMITS__MAX_BYTES", "limits.max_bytes"]);
    // A valid type but an invalid value, and an invalid flag.
    refused(&server(&[], &[("DAP_SCHEDULER__LANES", "0")]), &["scheduler.lanes"]);
    refused(&server(&["--addr", "nowhere"], &[]), &["addr"]);
}
