//! Hot model reload on SIGHUP: new requests go to the reloaded model, requests already accepted
//! finish on the old one, none is lost; a model that fails to load, or that breaks the serving
//! contract, leaves the current one serving.
mod common;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use common::{fixtures, one_row_per_batch, scene_request, spawn_plans, wait_count, wait_serving, TempDir};
use dap::proto::{planner_client::PlannerClient, GetModelInfoRequest};

fn set_version(dir: &std::path::Path, version: &str) {
    let p = dir.join("manifest.json");
    let mut m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    m["version"] = serde_json::Value::String(version.into());
    std::fs::write(&p, serde_json::to_string_pretty(&m).unwrap()).unwrap();
}

async fn version(client: &mut PlannerClient<tonic::transport::Channel>) -> String {
    client.get_model_info(GetModelInfoRequest::default()).await.unwrap().into_inner().version
}

#[tokio::test]
async fn sighup_switches_models_without_losing_requests() {
    let dir = TempDir::new("reload");
    let model = dir.path().join("model");
    std::fs::create_dir_all(&model).unwrap();
    for e in std::fs::read_dir(common::model_dir()).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), model.join(e.file_name())).unwrap();
    }
    let (mut cmd, addr, metrics_addr) = common::server_command(&model, &[]);
    one_row_per_batch(&mut cmd);
    let child = cmd.stdout(std::process::Stdio::null()).spawn().expect("spawn dap-server");
    let server = wait_serving(common::Server { child, addr, metrics_addr }).await;
    let ch = server.channel().await;
    let mut info = PlannerClient::new(ch.clone());
    let before = version(&mut info).await;
    let scenes = fixtures().scenes;

    const N: usize = 16;
    let (done, tasks) = spawn_plans(&ch, N);
    wait_count(&done, 2).await;
    set_version(&model, "reloaded");
    let pid = server.child.id() as libc::pid_t;
    assert_eq!(unsafe { libc::kill(pid, libc::SIGHUP) }, 0);
    let t0 = Instant::now();
    while version(&mut info).await != "reloaded" {
        assert!(t0.elapsed() < Duration::from_secs(30), "the reloaded model never answered");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let pending_at_switch = N - done.load(Ordering::SeqCst);
    for (i, t) in tasks.into_iter().enumerate() {
        let r = t.await.unwrap().unwrap_or_else(|e| panic!("request {i} lost across the reload: {e:?}"));
        assert!(r.into_inner().trajectory.is_some());
    }
    // New requests are served by the new generation.
    let r = PlannerClient::new(ch.clone()).plan(scene_request(&scenes[0])).await.unwrap().into_inner();
    assert!(r.trajectory.is_some());

    assert!(
        pending_at_switch > 0,
        "no request was still in flight when the new model answered, so the test proved nothing about the switch"
    );
    assert_eq!(reloads(&server.metrics_addr, "ok"), 1.0);

    // A broken model directory: the reload fails, the current model keeps serving.
    std::fs::write(model.join("manifest.json"), "{ not json").unwrap();
    assert_eq!(unsafe { libc::kill(pid, libc::SIGHUP) }, 0);
    wait_reloads(&server.metrics_addr, "load_failed", 1.0).await;
    assert_eq!(version(&mut info).await, "reloaded");
    assert!(PlannerClient::new(ch.clone()).plan(scene_request(&scenes[1])).await.is_ok());

    // A model that loads but breaks the serving contract (dap-small's action bins differ from the
    // fixture model's): refused, naming the difference, and the current model keeps serving.
    for e in std::fs::read_dir(common::root().join("models/dap-small")).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_file() {
            std::fs::copy(e.path(), model.join(e.file_name())).unwrap();
        }
    }
    assert_eq!(unsafe { libc::kill(pid, libc::SIGHUP) }, 0);
    wait_reloads(&server.metrics_addr, "incompatible", 1.0).await;
    assert_eq!(version(&mut info).await, "reloaded");
    let info_now = info.get_model_info(GetModelInfoRequest::default()).await.unwrap().into_inner();
    assert_eq!(info_now.name, "dap-fixture", "the fixture model still serves");
    assert!(PlannerClient::new(ch).plan(scene_request(&scenes[1])).await.is_ok());
    assert_eq!(reloads(&server.metrics_addr, "ok"), 1.0);
    eprintln!(
        "reload: {before} -> reloaded with {pending_at_switch} of {N} requests still pending at the switch; none lost"
    );
}

/// `dap_model_reloads_total{outcome}` on the server's /metrics.
fn reloads(metrics_addr: &str, outcome: &str) -> f64 {
    let (_, body) = common::http::get(metrics_addr, "/metrics").expect("scrape /metrics");
    let key = format!("dap_model_reloads_total{{outcome=\"{outcome}\"}} ");
    body.lines().find_map(|l| l.strip_prefix(&key)).and_then(|v| v.trim().parse().ok()).expect("reload counter")
}

async fn wait_reloads(metrics_addr: &str, outcome: &str, want: f64) {
    let t0 = Instant::now();
    while reloads(metrics_addr, outcome) < want {
        assert!(t0.elapsed() < Duration::from_secs(60), "no reload counted as {outcome}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}
