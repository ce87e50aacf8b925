//! The planner's optional `ego_state` input (docs/ONNX_CONTRACT.md): on a model whose manifest
//! has `ego_state`, the ego's speed at t = 0 changes the plan's tokens (unary and PlanStream);
//! on a model without it, the speed only enters detokenizing; rows of different speeds share
//! calls and each gets exactly its solo result; a manifest and graph that disagree about the
//! input are refused at start, naming the file and the problem.
mod common;

use std::path::{Path, PathBuf};
use std::time::Duration;

use common::*;
use dap::proto::planner_client::PlannerClient;
use dap::proto::{GetModelInfoRequest, PlanRequest, PlanResponse, SamplingOptions};
use tonic::transport::Channel;

/// The model with an `ego_state` section (feature `speed`): dap-fixture.
fn ego_model() -> PathBuf {
    model_dir()
}

/// A model without one.
fn plain_model() -> PathBuf {
    root().join("models/dap-small")
}

/// `req`, greedy, with every history entry at `speed` (poses unchanged).
fn at_speed(req: &PlanRequest, speed: f64) -> PlanRequest {
    let mut r = req.clone();
    r.sampling = None;
    for e in &mut r.ego_history {
        e.speed = speed;
    }
    r
}

/// What a plan decided: its action tokens, the bits of its log-probability, its candidates'
/// tokens.
type Decided = (Vec<u32>, u64, Vec<Vec<u32>>);

fn decided(r: &PlanResponse) -> Decided {
    let t = r.trajectory.clone().unwrap_or_default();
    (t.action_tokens, t.log_prob.to_bits(), r.candidates.iter().map(|c| c.action_tokens.clone()).collect())
}

async fn plan(c: &mut PlannerClient<Channel>, r: PlanRequest) -> PlanResponse {
    let id = r.scene_id.clone();
    c.plan(r).await.unwrap_or_else(|e| panic!("{id}: {e}")).into_inner()
}

async fn ego_features(c: &mut PlannerClient<Channel>) -> Vec<String> {
    c.get_model_info(GetModelInfoRequest {}).await.expect("model info").into_inner().ego_state_features
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_ego_speed_changes_the_plan_of_a_model_that_takes_it() {
    let server = start(&ego_model(), &[]).await;
    let mut c = PlannerClient::new(server.channel().await);
    assert_eq!(ego_features(&mut c).await, vec!["speed"]);
    let fx = fixtures();
    let (mut tokens_differ, mut unary) = (0, Vec::new());
    for s in &fx.scenes {
        let req = scene_request(s);
        let slow = decided(&plan(&mut c, at_speed(&req, 5.0)).await);
        let fast = decided(&plan(&mut c, at_speed(&req, 25.0)).await);
        assert_eq!(decided(&plan(&mut c, at_speed(&req, 5.0)).await), slow, "{}: not deterministic", s.scene_id);
        assert_ne!((&slow.0, slow.1), (&fast.0, fast.1), "{}: 5 m/s and 25 m/s plan the same", s.scene_id);
        tokens_differ += usize::from(slow.0 != fast.0);
        // Only the newest entry's speed (t = 0) is fed.
        let mut newest_fast = at_speed(&req, 5.0);
        if let Some(e) = newest_fast.ego_history.last_mut() {
            e.speed = 25.0;
        }
        assert_eq!(decided(&plan(&mut c, newest_fast).await), fast, "{}: not the t = 0 speed", s.scene_id);
        unary.push((slow, fast));
    }
    eprintln!("{tokens_differ} of {} scenes changed action tokens (all changed log_prob)", fx.scenes.len());
    // A PlanStream session feeds its tick's newest state: a full history at 25 m/s, then one at
    // 5 m/s (later on the session clock, restarting the history), plan as the unary requests.
    let req = scene_request(&fx.scenes[0]);
    let mut later = at_speed(&req, 5.0);
    for e in &mut later.ego_history {
        e.t += 10.0;
    }
    let ticks = vec![at_speed(&req, 25.0), later];
    let mut stream = c.plan_stream(tokio_stream::iter(ticks)).await.expect("stream").into_inner();
    for want in [&unary[0].1, &unary[0].0] {
        let r = stream.message().await.expect("tick").expect("a reply");
        assert!(r.error.is_none(), "{:?}", r.error);
        assert_eq!(&decided(&r), want, "stream tick against the unary plan at its speed");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_ego_state_the_speed_only_enters_detokenizing() {
    let server = start(&plain_model(), &[]).await;
    let mut c = PlannerClient::new(server.channel().await);
    assert!(ego_features(&mut c).await.is_empty());
    for s in &fixtures_in(&root().join("tests/fixtures/dap-small")).scenes {
        let req = scene_request(s);
        let (slow, fast) = (plan(&mut c, at_speed(&req, 5.0)).await, plan(&mut c, at_speed(&req, 25.0)).await);
        assert_eq!(decided(&slow), decided(&fast), "{}: the tokens depend on the speed", s.scene_id);
        // The speed did reach the server: the trajectory integrates from it.
        let end = |r: &PlanResponse| r.trajectory.as_ref().and_then(|t| t.points.last().cloned()).map(|p| p.speed);
        assert_ne!(end(&slow), end(&fast), "{}: the same trajectory at 5 and 25 m/s", s.scene_id);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn rows_of_different_speeds_share_calls_and_match_their_solo_runs() {
    let server = start(&ego_model(), &[]).await;
    let ch = server.channel().await;
    let fx = fixtures();
    // 24 requests, each at its own speed: greedy, and K = 3 sampled candidates.
    let reqs: Vec<PlanRequest> = (0..24)
        .map(|i| {
            let mut r = at_speed(&scene_request(&fx.scenes[i % fx.scenes.len()]), 1.5 * i as f64);
            r.scene_id = format!("{}-{i}", r.scene_id);
            if i % 3 == 2 {
                r.sampling = Some(SamplingOptions {
                    temperature: 0.8,
                    seed: 11 + i as u64,
                    num_samples: 3,
                    ..Default::default()
                });
            }
            r
        })
        .collect();
    let mut c = PlannerClient::new(ch.clone());
    let mut solo = Vec::new();
    for r in &reqs {
        solo.push(decided(&plan(&mut c, r.clone()).await));
    }
    let tasks: Vec<_> = reqs
        .iter()
        .cloned()
        .enumerate()
        .map(|(i, r)| {
            let ch = ch.clone();
            tokio::spawn(async move {
                tokio::time::sleep(Duration::from_millis((i as u64 * 37) % 200)).await;
                PlannerClient::new(ch).plan(r).await.map(|r| r.into_inner())
            })
        })
        .collect();
    let mut max_rows = 0;
    for (i, t) in tasks.into_iter().enumerate() {
        let r = t.await.expect("join").unwrap_or_else(|e| panic!("{}: {e}", reqs[i].scene_id));
        max_rows = max_rows.max(r.timing.as_ref().map_or(0, |t| t.batch_size));
        assert_eq!(decided(&r), solo[i], "{}: differs from its solo run", reqs[i].scene_id);
    }
    assert!(max_rows > 1, "no call of more than one row");
}

/// The files of `model` that the server reads, copied into a fresh directory.
fn copy_model(model: &Path, tag: &str) -> TempDir {
    let tmp = TempDir::new(&format!("ego-state-{tag}"));
    for e in std::fs::read_dir(model).expect("model dir") {
        let p = e.expect("entry").path();
        let name = p.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_string();
        if name == "manifest.json" || name.ends_with(".onnx") {
            std::fs::copy(&p, tmp.path().join(&name)).expect("copy");
        }
    }
    tmp
}

/// Rewrites the copied manifest with `edit`.
fn edit_manifest(dir: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
    let p = dir.join("manifest.json");
    let mut m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).expect("read")).expect("json");
    edit(&mut m);
    std::fs::write(&p, serde_json::to_string_pretty(&m).expect("ser")).expect("write");
}

/// Sets the planner input lists (fp32 and int8) with or without `ego_state` last.
fn set_planner_inputs(m: &mut serde_json::Value, ego_state: bool) {
    for g in ["planner", "planner_int8"] {
        if let Some(ins) = m["graphs"].get_mut(g).and_then(|g| g.get_mut("inputs")).and_then(|i| i.as_array_mut()) {
            ins.retain(|n| n != "ego_state");
            if ego_state {
                ins.push(serde_json::json!("ego_state"));
            }
        }
    }
}

/// Runs the server on `dir`; it must exit non-zero before serving. Returns its stderr.
fn refused_at_start(dir: &Path) -> String {
    let (ok, err) = run_until_exit(dir);
    assert!(!ok, "dap-server exited 0 on {}: {err}", dir.display());
    err
}

#[test]
fn an_unknown_ego_feature_is_refused_at_start() {
    let tmp = copy_model(&ego_model(), "unknown");
    edit_manifest(tmp.path(), |m| m["ego_state"]["features"][0]["name"] = serde_json::json!("yaw_rate"));
    let err = refused_at_start(tmp.path());
    assert!(err.contains("manifest.json") && err.contains("yaw_rate") && err.contains("speed"), "{err}");
}

#[test]
fn a_graph_and_manifest_that_disagree_on_ego_state_are_refused_at_start() {
    // The graph takes ego_state, the manifest does not declare it.
    let tmp = copy_model(&ego_model(), "undeclared");
    edit_manifest(tmp.path(), |m| {
        m.as_object_mut().map(|o| o.remove("ego_state"));
        set_planner_inputs(m, false);
    });
    let err = refused_at_start(tmp.path());
    assert!(err.contains("planner.onnx") && err.contains("does not declare"), "{err}");
    // The manifest declares it, the graph has none.
    let tmp = copy_model(&plain_model(), "missing");
    edit_manifest(tmp.path(), |m| {
        m["ego_state"] =
            serde_json::json!({"input": "ego_state", "features": [{"name": "speed", "offset": 0.0, "scale": 0.1}]});
        set_planner_inputs(m, true);
    });
    let err = refused_at_start(tmp.path());
    assert!(err.contains("planner.onnx") && err.contains("the graph has none"), "{err}");
    // Two features for a graph whose input has one.
    let tmp = copy_model(&ego_model(), "axis");
    edit_manifest(tmp.path(), |m| {
        let f = m["ego_state"]["features"][0].clone();
        m["ego_state"]["features"] = serde_json::json!([f.clone(), f]);
    });
    let err = refused_at_start(tmp.path());
    assert!(err.contains("planner.onnx") && err.contains("ego_state") && err.contains("2 features"), "{err}");
}
