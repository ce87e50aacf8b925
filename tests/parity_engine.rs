//! Parity, part (a): teacher forcing. The Rust engine is fed the PyTorch reference's tokens and
//! its logits at every sampled position must match the reference's within 1e-4. Also the κ–a
//! tokenizer against the Python one on the shared vectors.
mod common;

use common::*;
use dap::config::SchedulerConfig;
use dap::engine::decode::Forced;
use dap::engine::graphs::SessionOptions;
use dap::engine::sample::SamplingParams;
use dap::engine::{runtime, Executor, Model, PlanInput};
use dap::post_tune::PostTuneConfig;
use dap::scene::json::SceneListJson;

#[test]
fn teacher_forced_logits_match_the_reference() {
    for (model, fixture_dir) in parity_sets() {
        teacher_forced(&model, &fixture_dir);
    }
}

fn teacher_forced(model_dir: &std::path::Path, fixture_dir: &std::path::Path) {
    let model = Model::load(model_dir).expect("model");
    let env = runtime::environment(None).expect("ONNX Runtime");
    let mut ex = Executor::open(
        &model,
        env,
        &SessionOptions { intra_threads: 2, ..SessionOptions::from(&SchedulerConfig::default()) },
    )
    .expect("sessions");
    let fx = fixtures_in(fixture_dir);
    let logits_path = fixture_dir.join("parity_logits.f32");
    let raw = std::fs::read(&logits_path).expect("logits file");
    let reference: Vec<f32> = raw.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    let (t, m, k, a) = (model.layout.t, model.layout.m, model.vocab.n_codes, model.vocab.n_actions);
    let per_scene = t * m * k + t * a;
    assert_eq!(reference.len(), per_scene * fx.scenes.len(), "logits file size");
    let inputs = plan_inputs(&fx, true);
    // All fixture scenes in one batch.
    let outs = ex.plan(&model, &inputs, &PostTuneConfig::default()).expect("plan");
    let mut worst = 0.0f32;
    for (i, (out, s)) in outs.iter().zip(&fx.scenes).enumerate() {
        let c = &out.candidates[0];
        let r = &reference[i * per_scene..(i + 1) * per_scene];
        let got: Vec<f32> = c.bev_logits.iter().chain(&c.action_logits).copied().collect();
        assert_eq!(got.len(), r.len(), "{}: logit count", s.scene_id);
        let d = got.iter().zip(r).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        worst = worst.max(d);
        assert!(d <= 1e-4, "{}: max |Δlogit| {d:e} > 1e-4", s.scene_id);
        let hist: Vec<i64> = s
            .expected
            .as_ref()
            .map(|e| serde_json::from_value(e["history_codes"].clone()).expect("codes"))
            .map(|v: Vec<Vec<i64>>| v.concat())
            .unwrap_or_default();
        assert_eq!(out.history_codes, hist, "{}: VQ-VAE codes of the history", s.scene_id);
    }
    eprintln!("teacher forcing ({}): max |Δlogit| {worst:e} over {} scenes", model_dir.display(), fx.scenes.len());
}

/// The fixture scenes as engine inputs, with their logits recorded; teacher-forced along the
/// reference's tokens (`forced`) or greedy.
fn plan_inputs(fx: &SceneListJson, forced: bool) -> Vec<PlanInput> {
    let mut inputs = Vec::new();
    for s in &fx.scenes {
        let exp = s.expected.as_ref().expect("expected");
        let req = s.to_request(None).expect("scene");
        let bev: Vec<u8> = req.bev_history.iter().flat_map(|b| b.data.clone()).collect();
        inputs.push(PlanInput {
            command: req.command as usize,
            poses: req.ego_history.iter().map(|e| e.pose.map(|p| [p.x, p.y, p.yaw]).unwrap_or_default()).collect(),
            speed: req.ego_history.last().map_or(0.0, |e| e.speed),
            bev,
            sampling: SamplingParams::greedy(),
            num_samples: 1,
            skip_post_tuning: true,
            known_codes: Vec::new(),
            forced: forced.then(|| Forced {
                bev: serde_json::from_value(exp["bev_tokens"].clone()).expect("bev"),
                actions: serde_json::from_value(exp["action_tokens"].clone()).expect("actions"),
            }),
            record_logits: true,
            fault: None,
            decode_bev: false,
        });
    }
    inputs
}

/// The attention window changes no bit: each committed model's greedy plans of its fixture
/// scenes (one batch), tokens and every recorded logit, are the same with the window as with
/// the mask over the whole capacity (`scheduler.attention_window` off), the form a graph without
/// the window is driven in.
#[test]
fn the_attention_window_changes_no_logit() {
    for (model_dir, fixture_dir) in parity_sets() {
        let model = Model::load(&model_dir).expect("model");
        let env = runtime::environment(None).expect("ONNX Runtime");
        let fx = fixtures_in(&fixture_dir);
        let mut runs = Vec::new();
        for window in [true, false] {
            let opt = SessionOptions {
                intra_threads: 2,
                attention_window: window,
                ..SessionOptions::from(&SchedulerConfig::default())
            };
            let mut ex = Executor::open(&model, env, &opt).expect("sessions");
            assert_eq!(ex.graphs.kv_window, window, "{}: the committed graph has the window", model_dir.display());
            let outs = ex.plan(&model, &plan_inputs(&fx, false), &PostTuneConfig::default()).expect("plan");
            runs.push(outs);
        }
        for ((a, b), s) in runs[0].iter().zip(&runs[1]).zip(&fx.scenes) {
            let (a, b) = (&a.candidates[0], &b.candidates[0]);
            assert_eq!(a.action_tokens, b.action_tokens, "{}: action tokens", s.scene_id);
            assert_eq!(a.bev_tokens, b.bev_tokens, "{}: BEV tokens", s.scene_id);
            assert!(!a.action_logits.is_empty() && !a.bev_logits.is_empty(), "{}: logits recorded", s.scene_id);
            let same =
                |x: &[f32], y: &[f32]| x.len() == y.len() && x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits());
            assert!(same(&a.action_logits, &b.action_logits), "{}: action logits differ", s.scene_id);
            assert!(same(&a.bev_logits, &b.bev_logits), "{}: BEV logits differ", s.scene_id);
        }
    }
}

#[test]
fn action_tokenizer_matches_python_vectors() {
    let model = Model::load(&model_dir()).expect("model");
    let p = root().join("tests/fixtures/action_tokens.json");
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).expect("vectors")).expect("json");
    let cases = v["cases"].as_array().expect("cases");
    assert!(cases.len() >= 20);
    let tok = &model.tokenizer;
    for (i, c) in cases.iter().enumerate() {
        let poses: Vec<[f64; 3]> = serde_json::from_value(c["poses"].clone()).expect("poses");
        let want: Vec<u32> = serde_json::from_value(c["tokens"].clone()).expect("tokens");
        assert_eq!(tok.tokenize(&poses), want, "case {i}: tokens");
        let ka: Vec<(f64, f64)> = serde_json::from_value(c["kappa_accel"].clone()).expect("ka");
        for (g, w) in dap::tokens::action::kappa_accel(&poses, model.manifest.dt_s, model.manifest.actions.eps_speed)
            .iter()
            .zip(&ka)
        {
            assert!(
                (g.0 - w.0).abs() <= 1e-9 * (1.0 + w.0.abs()) && (g.1 - w.1).abs() <= 1e-9 * (1.0 + w.1.abs()),
                "case {i}: κ–a"
            );
        }
        let v0 = c["v0"].as_f64().expect("v0");
        let det: Vec<[f64; 6]> = serde_json::from_value(c["detokenized"].clone()).expect("detok");
        let got = tok.detokenize(&want, v0).expect("in range");
        for (g, w) in got.iter().zip(&det) {
            let gv = [g.x, g.y, g.yaw, g.speed, g.curvature, g.acceleration];
            for (a, b) in gv.iter().zip(w) {
                assert!((a - b).abs() <= 1e-6, "case {i}: detokenized {gv:?} vs {w:?}");
            }
        }
    }
}
