//! A missing or corrupt model makes dap-server exit non-zero with a message naming the file.
mod common;

use std::path::Path;
use std::process::Stdio;

use common::*;

fn copy_model(dst: &Path) {
    std::fs::create_dir_all(dst).expect("mkdir");
    for e in std::fs::read_dir(model_dir()).expect("model dir") {
        let e = e.expect("entry");
        std::fs::copy(e.path(), dst.join(e.file_name())).expect("copy");
    }
}

/// A scratch model directory, removed when the test ends.
fn scratch(name: &str) -> TempDir {
    TempDir::new(&format!("bad-model-{name}"))
}

#[test]
fn missing_graph_file_is_named() {
    let tmp = scratch("missing");
    let d = tmp.path();
    copy_model(d);
    std::fs::remove_file(d.join("planner.onnx")).expect("rm");
    let (ok, err) = run_until_exit(d);
    assert!(!ok);
    assert!(err.contains("planner.onnx"), "{err}");
}

#[test]
fn corrupt_graph_file_is_named() {
    let tmp = scratch("corrupt");
    let d = tmp.path();
    copy_model(d);
    let p = d.join("bev_encoder.onnx");
    let mut bytes = std::fs::read(&p).expect("read");
    let n = bytes.len();
    bytes[n / 2] ^= 0xff;
    std::fs::write(&p, bytes).expect("write");
    let (ok, err) = run_until_exit(d);
    assert!(!ok);
    assert!(err.contains("bev_encoder.onnx") && err.contains("sha256"), "{err}");
}

#[test]
fn corrupt_manifest_is_named() {
    let tmp = scratch("manifest");
    let d = tmp.path();
    copy_model(d);
    std::fs::write(d.join("manifest.json"), "{ not json").expect("write");
    let (ok, err) = run_until_exit(d);
    assert!(!ok);
    assert!(err.contains("manifest.json"), "{err}");
}

#[test]
fn mismatched_manifest_is_refused() {
    let tmp = scratch("mismatch");
    let d = tmp.path();
    copy_model(d);
    let p = d.join("manifest.json");
    let mut m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).expect("read")).expect("json");
    // A raster the encoder graph was not exported for.
    m["raster"]["height"] = serde_json::json!(128);
    std::fs::write(&p, serde_json::to_string(&m).expect("ser")).expect("write");
    let (ok, err) = run_until_exit(d);
    assert!(!ok);
    assert!(err.contains("bev_encoder.onnx") && err.contains("shape"), "{err}");
}

#[test]
fn missing_model_dir_is_named() {
    let tmp = scratch("nothing");
    let d = tmp.path().join("no-such-model");
    let (ok, err) = run_until_exit(&d);
    assert!(!ok);
    assert!(err.contains("manifest.json"), "{err}");
}

#[test]
fn unknown_action_rule_is_named() {
    let tmp = scratch("rule");
    let d = tmp.path();
    copy_model(d);
    let p = d.join("manifest.json");
    let mut m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).expect("read")).expect("json");
    m["decoding"] = serde_json::json!({"action": "beam"});
    std::fs::write(&p, serde_json::to_string(&m).expect("ser")).expect("write");
    let (ok, err) = run_until_exit(d);
    assert!(!ok);
    assert!(err.contains("manifest.json") && err.contains("beam") && err.contains("expected"), "{err}");
}

#[test]
fn absent_precision_is_refused_naming_the_manifest() {
    let tmp = scratch("precision");
    let d = tmp.path();
    copy_model(d);
    // The same model without its int8 planner, if it ships one.
    let p = d.join("manifest.json");
    let mut m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).expect("read")).expect("json");
    if let Some(g) = m["graphs"].as_object_mut() {
        g.remove("planner_int8");
    }
    std::fs::write(&p, serde_json::to_string(&m).expect("ser")).expect("write");
    let (mut cmd, _pending) = server_command(d, &[]);
    cmd.env("DAP_PRECISION", "int8");
    let out = cmd.stdout(Stdio::null()).stderr(Stdio::piped()).output().expect("run");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "served int8 from a manifest without it: {err}");
    assert!(
        err.contains("manifest.json")
            && err.contains("\"int8\"")
            && err.contains("planner_int8")
            && err.contains("fp32"),
        "{err}"
    );
}
