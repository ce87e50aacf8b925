//! `--ready-file`: with port 0 for both listeners the server reports the ports it bound, so that
//! a supervisor (and these tests) never race another process for a port picked in advance.
mod common;
use std::process::Stdio;

use common::{http, model_dir, server_command, TempDir};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn servers_started_at_once_on_port_zero_report_distinct_ports_they_serve_on() {
    let (mut a, pa) = server_command(&model_dir(), &[]);
    let (mut b, pb) = server_command(&model_dir(), &[]);
    let mut ca = a.stdout(Stdio::null()).spawn().expect("spawn a");
    let mut cb = b.stdout(Stdio::null()).spawn().expect("spawn b");
    let (ga, ma) = pa.addresses(&mut ca).await;
    let (gb, mb) = pb.addresses(&mut cb).await;
    for (path, pid) in [(pa.ready_file(), ca.id()), (pb.ready_file(), cb.id())] {
        let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path).expect("ready")).expect("json");
        assert_eq!(v["pid"].as_u64(), Some(u64::from(pid)), "{}", path.display());
    }
    let port = |a: &str| a.rsplit(':').next().and_then(|p| p.parse::<u16>().ok()).expect("port");
    let ports = [port(&ga), port(&ma), port(&gb), port(&mb)];
    assert!(ports.iter().all(|&p| p != 0), "{ports:?}");
    let mut distinct = ports.to_vec();
    distinct.sort_unstable();
    distinct.dedup();
    assert_eq!(distinct.len(), 4, "ports reported twice: {ports:?}");
    // The reported addresses are the ones serving: gRPC health, and /metrics.
    let a = pa.serving(ca).await;
    let b = pb.serving(cb).await;
    for s in [&a, &b] {
        let (code, body) = http::get(&s.metrics_addr, "/metrics").expect("scrape");
        assert_eq!(code, 200, "{}", s.metrics_addr);
        assert!(body.contains("dap_"), "{body:.300}");
    }
    assert_eq!((a.addr.as_str(), b.addr.as_str()), (ga.as_str(), gb.as_str()));
}

#[test]
fn a_ready_file_that_cannot_be_written_stops_the_server_naming_it() {
    let dir = TempDir::new("ready-missing");
    let path = dir.path().join("no-such-dir").join("ready.json");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_dap-server"))
        .args(["--addr", "127.0.0.1:0", "--metrics-addr", "127.0.0.1:0", "--ready-file"])
        .arg(&path)
        .arg("--model-dir")
        .arg(model_dir())
        .env("RUST_LOG", "off")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .output()
        .expect("run dap-server");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "exited 0: {err}");
    assert!(err.contains(&path.display().to_string()) && err.contains("ready file"), "{err}");
}
