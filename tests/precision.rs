//! The int8 planner (`precision = "int8"`, `graphs.planner_int8`): the real server plans the
//! parity fixture scenes of both shipped models with it, its greedy action tokens agree with the
//! fp32 reference's on at least 95% of the positions (docs/PERFORMANCE.md, "int8 planner"), it
//! says which precision it runs, and its rows are still bitwise independent of their batch.
mod common;

use std::process::Stdio;

use common::*;
use dap::proto::planner_client::PlannerClient;
use dap::proto::{GetModelInfoRequest, PlanResponse};

/// The bound of the int8 variant's greedy action-token agreement with fp32.
const MIN_AGREEMENT: f64 = 0.95;

async fn start_int8(model: &std::path::Path) -> Server {
    let (mut cmd, pending) = server_command(model, &[]);
    cmd.env("DAP_PRECISION", "int8");
    let child = cmd.stdout(Stdio::null()).stderr(Stdio::inherit()).spawn().expect("spawn dap-server");
    pending.serving(child).await
}

fn action_tokens(r: &PlanResponse) -> Vec<u32> {
    r.trajectory.as_ref().map(|t| t.action_tokens.clone()).unwrap_or_default()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn int8_plans_agree_with_fp32_and_keep_batch_invariance() {
    for (model, fixture_dir) in parity_sets() {
        let server = start_int8(&model).await;
        let ch = server.channel().await;
        let mut c = PlannerClient::new(ch.clone());
        let info = c.get_model_info(GetModelInfoRequest {}).await.expect("info").into_inner();
        assert_eq!(info.precision, "int8", "{}", model.display());
        assert_eq!(info.precisions, vec!["fp32", "int8"], "{}", model.display());
        let fx = fixtures_in(&fixture_dir);
        let (mut same, mut total) = (0usize, 0usize);
        let mut solo = Vec::new();
        for s in &fx.scenes {
            let exp = s.expected.as_ref().expect("expected tokens");
            let want: Vec<u32> = serde_json::from_value(exp["action_tokens"].clone()).expect("action_tokens");
            let r = c.plan(scene_request(s)).await.unwrap_or_else(|e| panic!("{}: {e}", s.scene_id)).into_inner();
            let got = action_tokens(&r);
            assert_eq!(got.len(), want.len(), "{}: action tokens", s.scene_id);
            same += got.iter().zip(&want).filter(|(a, b)| a == b).count();
            total += want.len();
            solo.push(got);
        }
        let agreement = same as f64 / total as f64;
        eprintln!("{}: int8 greedy action tokens equal fp32's at {same}/{total} ({agreement:.3})", model.display());
        assert!(agreement >= MIN_AGREEMENT, "{}: agreement {agreement:.3} < {MIN_AGREEMENT}", model.display());
        // Fixed activation scales: a row's tokens do not depend on what shares its calls.
        let mut tasks = Vec::new();
        for round in 0..3 {
            for s in &fx.scenes {
                let (ch, req) = (ch.clone(), scene_request(s));
                tasks.push(tokio::spawn(async move {
                    tokio::time::sleep(std::time::Duration::from_millis(round * 7)).await;
                    PlannerClient::new(ch).plan(req).await.map(|r| r.into_inner())
                }));
            }
        }
        let mut max_rows = 0;
        for (i, t) in tasks.into_iter().enumerate() {
            let r = t.await.expect("join").expect("concurrent int8 plan");
            max_rows = max_rows.max(r.timing.as_ref().map_or(0, |t| t.batch_size));
            let k = i % fx.scenes.len();
            assert_eq!(action_tokens(&r), solo[k], "{}: int8 tokens differ from the solo run", fx.scenes[k].scene_id);
        }
        assert!(max_rows > 1, "no int8 call of more than one row");
        let metrics = scrape(&server.metrics_addr);
        assert!(
            metrics
                .lines()
                .any(|l| l.starts_with("dap_model_info{") && l.contains("precision=\"int8\"") && l.ends_with(" 1")),
            "dap_model_info does not say int8"
        );
    }
}

/// The server's /metrics text (`common::http`).
fn scrape(addr: &str) -> String {
    let (code, text) = http::get(addr, "/metrics").expect("GET /metrics");
    assert_eq!(code, 200, "GET /metrics");
    text
}
