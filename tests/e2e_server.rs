//! The real dap-server binary on loopback, over real gRPC.
mod common;

use common::*;
use dap::proto::planner_client::PlannerClient;
use dap::proto::{ActionDecode, GetModelInfoRequest, PlanRequest, SamplingOptions};
use tonic::Code;

#[tokio::test]
async fn parity_greedy_tokens_match_the_pytorch_reference() {
    for (model, fixture_dir) in parity_sets() {
        greedy_parity(&model, &fixture_dir).await;
    }
}

async fn greedy_parity(model: &std::path::Path, fixture_dir: &std::path::Path) {
    let server = start(model, &[]).await;
    let mut c = PlannerClient::new(server.channel().await);
    let info = c.get_model_info(GetModelInfoRequest {}).await.expect("info").into_inner();
    let fx = fixtures_in(fixture_dir);
    assert!(fx.scenes.len() >= 4, "need fixture scenes");
    let mut near_ties = Vec::new();
    for s in &fx.scenes {
        let exp = s.expected.as_ref().expect("expected tokens");
        let mut req = scene_request(s);
        req.return_bev_forecast = true;
        let r = c.plan(req).await.unwrap_or_else(|e| panic!("{}: {e}", s.scene_id)).into_inner();
        let t = r.trajectory.as_ref().expect("trajectory");
        let want_a: Vec<u32> = serde_json::from_value(exp["action_tokens"].clone()).expect("action_tokens");
        let want_v: Vec<Vec<u32>> = serde_json::from_value(exp["bev_tokens"].clone()).expect("bev_tokens");
        let margin = exp["min_margin"].as_f64().unwrap_or(0.0);
        if margin < 1e-3 {
            near_ties.push(format!("{} (top-2 margin {margin:.1e})", s.scene_id));
        }
        assert_eq!(t.action_tokens, want_a, "{}: action tokens", s.scene_id);
        let got_v: Vec<Vec<u32>> = r.bev_forecast.iter().map(|f| f.tokens.clone()).collect();
        assert_eq!(got_v, want_v, "{}: BEV tokens", s.scene_id);
        // The model's rule is the one GetModelInfo names; the other one, asked for by the
        // request, gives the reference decoder's tokens under that rule.
        let rule = exp["action_rule"].as_str().expect("action_rule");
        assert_eq!(ActionDecode::try_from(info.action_decode).ok().map(rule_name), Some(rule), "GetModelInfo");
        let other = &exp["other_rule"];
        let other_rule = other["action_rule"].as_str().expect("other_rule.action_rule");
        let mut req = scene_request(s);
        req.return_bev_forecast = true;
        let code = if other_rule == "expected" { ActionDecode::Expected } else { ActionDecode::Argmax };
        req.sampling = Some(SamplingOptions { action_decode: code as i32, ..Default::default() });
        let r2 = c.plan(req).await.unwrap_or_else(|e| panic!("{} ({other_rule}): {e}", s.scene_id)).into_inner();
        let want_a2: Vec<u32> = serde_json::from_value(other["action_tokens"].clone()).expect("other action_tokens");
        let want_v2: Vec<Vec<u32>> = serde_json::from_value(other["bev_tokens"].clone()).expect("other bev_tokens");
        assert_eq!(r2.trajectory.map(|t| t.action_tokens), Some(want_a2), "{}: {other_rule} action tokens", s.scene_id);
        let got_v2: Vec<Vec<u32>> = r2.bev_forecast.iter().map(|f| f.tokens.clone()).collect();
        assert_eq!(got_v2, want_v2, "{}: {other_rule} BEV tokens", s.scene_id);
        if other["min_margin"].as_f64().unwrap_or(0.0) < 1e-3 {
            near_ties.push(format!(
                "{} ({other_rule}, margin {:.1e})",
                s.scene_id,
                other["min_margin"].as_f64().unwrap_or(0.0)
            ));
        }
        let timing = r.timing.expect("timing");
        // Alone on the server: H prefill chunks, then calls (a) and (b) of each of the T steps.
        let want = info.history_steps + 2 * info.horizon_steps;
        assert_eq!(timing.forward_calls, want, "{}: exactly H + 2T planner calls", s.scene_id);
        assert_eq!(timing.mixed_step_calls, 0, "{}: alone, yet its calls carried rows at other steps", s.scene_id);
        assert_eq!(t.points.len(), info.horizon_steps as usize);
        assert_eq!(r.raw_trajectory.as_ref().map(|t| t.points.len()), Some(info.horizon_steps as usize));
        for p in t.points.iter().chain(r.raw_trajectory.iter().flat_map(|t| &t.points)) {
            let q = p.pose.expect("pose");
            assert!(q.x.is_finite() && q.y.is_finite() && q.yaw.is_finite() && p.speed >= 0.0);
        }
    }
    // Reported, not hidden: scenes whose argmax sits within 1e-3 of a tie still matched above.
    eprintln!("parity ({}): {} scenes matched; near ties: {near_ties:?}", info.name, fx.scenes.len());
}

fn rule_name(d: ActionDecode) -> &'static str {
    match d {
        ActionDecode::ModelDefault => "model_default",
        ActionDecode::Argmax => "argmax",
        ActionDecode::Expected => "expected",
    }
}

fn sampled(s: &PlanRequest, seed: u64) -> PlanRequest {
    let mut r = s.clone();
    r.sampling =
        Some(SamplingOptions { temperature: 1.5, top_k: 0, top_p: 0.0, seed, num_samples: 1, ..Default::default() });
    r.return_bev_forecast = true;
    r
}

#[tokio::test]
async fn seeded_sampling_is_repeatable_and_seed_dependent() {
    let server = start(&model_dir(), &[]).await;
    let mut c = PlannerClient::new(server.channel().await);
    let fx = fixtures();
    let base = scene_request(&fx.scenes[0]);
    let tokens = |r: dap::proto::PlanResponse| {
        let a = r.trajectory.map(|t| t.action_tokens).unwrap_or_default();
        let v: Vec<u32> = r.bev_forecast.into_iter().flat_map(|f| f.tokens).collect();
        (a, v)
    };
    let a1 = tokens(c.plan(sampled(&base, 7)).await.expect("plan").into_inner());
    let a2 = tokens(c.plan(sampled(&base, 7)).await.expect("plan").into_inner());
    let b = tokens(c.plan(sampled(&base, 8)).await.expect("plan").into_inner());
    assert_eq!(a1, a2, "same seed, same tokens");
    assert_ne!(a1, b, "different seed, different tokens");
    // num_samples: candidates come back, best first by log-probability.
    let mut r = sampled(&base, 11);
    r.sampling.as_mut().map(|s| s.num_samples = 3);
    let resp = c.plan(r).await.expect("plan").into_inner();
    assert_eq!(resp.candidates.len(), 2);
    let best = resp.trajectory.expect("trajectory").log_prob;
    assert!(resp.candidates.iter().all(|c| c.log_prob <= best));
}

#[tokio::test]
async fn health_serving_and_reflection_lists_the_planner() {
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    use tonic_reflection::pb::v1::ServerReflectionRequest;

    let server = start(&model_dir(), &[]).await;
    let ch = server.channel().await;
    let mut h = tonic_health::pb::health_client::HealthClient::new(ch.clone());
    let st = h.check(tonic_health::pb::HealthCheckRequest { service: "dap.v1.Planner".into() }).await.expect("health");
    assert_eq!(st.into_inner().status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32);

    let mut r = ServerReflectionClient::new(ch);
    let req = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut stream = r.server_reflection_info(tokio_stream::iter(vec![req])).await.expect("reflection").into_inner();
    let msg = stream.message().await.expect("reply").expect("one reply");
    let names: Vec<String> = match msg.message_response {
        Some(MessageResponse::ListServicesResponse(l)) => l.service.into_iter().map(|s| s.name).collect(),
        other => panic!("unexpected reflection reply {other:?}"),
    };
    assert!(names.iter().any(|n| n == "dap.v1.Planner"), "{names:?}");
    assert!(names.iter().any(|n| n == "grpc.health.v1.Health"), "{names:?}");
}

#[tokio::test]
async fn invalid_requests_name_the_field_and_the_server_keeps_serving() {
    let server = start(&model_dir(), &[]).await;
    let mut c = PlannerClient::new(server.channel().await);
    let good = scene_request(&fixtures().scenes[0]);
    type Mutate = fn(&mut PlanRequest);
    let cases: Vec<(&str, Mutate, &str)> = vec![
        (
            "too few ego entries",
            |r| {
                r.ego_history.pop();
            },
            "ego_history",
        ),
        (
            "too many rasters",
            |r| {
                let x = r.bev_history[0].clone();
                r.bev_history.push(x);
            },
            "bev_history",
        ),
        ("raster shape", |r| r.bev_history[2].width /= 2, "bev_history[2]"),
        (
            "raster bytes",
            |r| {
                r.bev_history[1].data.pop();
            },
            "bev_history[1]",
        ),
        ("NaN pose", |r| r.ego_history[1].pose.as_mut().map_or((), |p| p.x = f64::NAN), "ego_history[1].pose.x"),
        (
            "infinite yaw",
            |r| r.ego_history[0].pose.as_mut().map_or((), |p| p.yaw = f64::INFINITY),
            "ego_history[0].pose.yaw",
        ),
        ("unknown command", |r| r.command = 9, "command"),
        (
            "unknown action rule",
            |r| r.sampling = Some(SamplingOptions { action_decode: 7, ..Default::default() }),
            "sampling.action_decode",
        ),
        (
            "negative temperature",
            |r| r.sampling = Some(SamplingOptions { temperature: -1.0, ..Default::default() }),
            "sampling.temperature",
        ),
        (
            "top_p above 1",
            |r| r.sampling = Some(SamplingOptions { top_p: 1.5, ..Default::default() }),
            "sampling.top_p",
        ),
        ("timestamps out of order", |r| r.ego_history.swap(0, 1), "ego_history[0]"),
        (
            "num_samples 10^6",
            |r| r.sampling = Some(SamplingOptions { num_samples: 1_000_000, ..Default::default() }),
            "sampling.num_samples",
        ),
        (
            "NaN temperature",
            |r| r.sampling = Some(SamplingOptions { temperature: f32::NAN, ..Default::default() }),
            "sampling.temperature",
        ),
        (
            "infinite temperature",
            |r| r.sampling = Some(SamplingOptions { temperature: f32::INFINITY, ..Default::default() }),
            "sampling.temperature",
        ),
        (
            "NaN top_p",
            |r| r.sampling = Some(SamplingOptions { top_p: f32::NAN, ..Default::default() }),
            "sampling.top_p",
        ),
        (
            "infinite top_p",
            |r| r.sampling = Some(SamplingOptions { top_p: f32::NEG_INFINITY, ..Default::default() }),
            "sampling.top_p",
        ),
        ("infinite speed", |r| r.ego_history[2].speed = f64::INFINITY, "ego_history[2].speed"),
        ("speed 1e308", |r| r.ego_history[3].speed = 1e308, "ego_history[3].speed"),
        ("pose 1e9 m away", |r| r.ego_history[0].pose.as_mut().map_or((), |p| p.y = 1e9), "ego_history[0].pose.y"),
        ("NaN acceleration", |r| r.ego_history[1].acceleration = f64::NAN, "ego_history[1].acceleration"),
        ("NaN timestamp", |r| r.ego_history[0].t = f64::NAN, "ego_history[0].t"),
        ("timestamp off the 2 Hz grid", |r| r.ego_history[1].t += 0.2, "ego_history[1].t"),
        ("negative command", |r| r.command = -1, "command"),
        ("raster bytes one too many", |r| r.bev_history[3].data.push(0), "bev_history[3]"),
        (
            "huge dimensions, empty data",
            |r| {
                let b = &mut r.bev_history[1];
                b.channels = 1 << 16;
                b.height = 1 << 16;
                b.width = 1 << 16;
                b.data.clear();
            },
            "bev_history[1]",
        ),
        ("empty message", |r| *r = PlanRequest::default(), "ego_history"),
        ("scene_id of 257 bytes", |r| r.scene_id = "s".repeat(257), "scene_id"),
        ("scene_id of 1 MiB", |r| r.scene_id = "s".repeat(1 << 20), "scene_id"),
        ("scene_id with a newline", |r| r.scene_id = "a\nlevel=ERROR forged".into(), "scene_id"),
        ("scene_id with NUL", |r| r.scene_id = "a\0b".into(), "scene_id"),
        ("missing pose", |r| r.ego_history[2].pose = None, "ego_history[2].pose"),
        ("negative speed", |r| r.ego_history[3].speed = -1.0, "ego_history[3].speed"),
        (
            "current pose off the origin",
            |r| r.ego_history[3].pose.as_mut().map_or((), |p| p.x = 5.0),
            "ego_history[3].pose",
        ),
        // Dimensions whose product overflows 32 bits: refused before anything is allocated.
        (
            "huge dimensions",
            |r| {
                let b = &mut r.bev_history[0];
                b.channels = u32::MAX;
                b.height = u32::MAX;
                b.width = u32::MAX;
            },
            "bev_history[0]",
        ),
    ];
    for (what, mutate, field) in cases {
        let mut r = good.clone();
        mutate(&mut r);
        let e = c.plan(r).await.expect_err(what);
        assert_eq!(e.code(), Code::InvalidArgument, "{what}: {e:?}");
        assert!(e.message().starts_with(field), "{what}: message {:?} should name {field}", e.message());
        // The next good request is answered.
        let ok = c.plan(good.clone()).await.unwrap_or_else(|e| panic!("after {what}: {e}"));
        assert_eq!(ok.into_inner().scene_id, good.scene_id);
    }
    let mut r = good.clone();
    r.model = "no-such-model".into();
    let e = c.plan(r).await.expect_err("model");
    assert_eq!(e.code(), Code::NotFound);
    assert!(e.message().starts_with("model") && e.message().contains("no-such-model"), "{e:?}");
    // The longest scene id accepted, any printable characters: planned and echoed.
    let mut r = good.clone();
    r.scene_id = "é".repeat(128);
    let ok = c.plan(r.clone()).await.expect("a 256-byte scene id").into_inner();
    assert_eq!(ok.scene_id, r.scene_id);
    // num_samples 0 means one candidate: a valid request.
    let mut r = good.clone();
    r.sampling = Some(SamplingOptions { num_samples: 0, ..Default::default() });
    let ok = c.plan(r).await.expect("num_samples 0").into_inner();
    assert!(ok.trajectory.is_some() && ok.candidates.is_empty());
    // Past the configured message limit (4 MiB by default): refused by the transport.
    let mut r = good.clone();
    r.bev_history[0].data = vec![0u8; 5 << 20];
    let e = c.plan(r).await.expect_err("oversized");
    assert_eq!(e.code(), Code::OutOfRange, "oversized: {e:?}");
    assert!(e.message().contains("too large"), "oversized: {e:?}");
    let ok = c.plan(good.clone()).await.expect("after an oversized message");
    assert_eq!(ok.into_inner().scene_id, good.scene_id);
}

#[tokio::test]
async fn model_info_describes_the_manifest() {
    let server = start(&model_dir(), &[]).await;
    let mut c = PlannerClient::new(server.channel().await);
    let i = c.get_model_info(GetModelInfoRequest {}).await.expect("info").into_inner();
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(model_dir().join("manifest.json")).expect("manifest"))
            .expect("json");
    assert_eq!(i.name, m["name"].as_str().unwrap_or_default());
    assert_eq!(i.history_steps as u64, m["history_steps"].as_u64().unwrap_or(0));
    assert_eq!(i.horizon_steps, 8);
    assert_eq!(i.bev_tokens_per_step as u64, m["bev_tokens_per_step"].as_u64().unwrap_or(0));
    assert!(i.parameters > 0 && i.flops_per_plan > 0.0);
    let r = i.raster.expect("raster");
    assert_eq!(r.channels.len(), 5);
    // The default precision, and what the manifest ships.
    assert_eq!(i.precision, "fp32");
    let int8 = m["graphs"].get("planner_int8").is_some();
    let want: Vec<&str> = if int8 { vec!["fp32", "int8"] } else { vec!["fp32"] };
    assert_eq!(i.precisions, want);
}

/// Passes request bytes through untouched, so that the test can send what no client would.
mod raw {
    use prost::bytes::{Buf, BufMut};
    use tonic::codec::{Codec, DecodeBuf, Decoder, EncodeBuf, Encoder};
    use tonic::Status;

    pub struct Bytes;
    pub struct Enc;
    pub struct Dec;

    impl Encoder for Enc {
        type Item = Vec<u8>;
        type Error = Status;
        fn encode(&mut self, item: Vec<u8>, dst: &mut EncodeBuf<'_>) -> Result<(), Status> {
            dst.put_slice(&item);
            Ok(())
        }
    }

    impl Decoder for Dec {
        type Item = Vec<u8>;
        type Error = Status;
        fn decode(&mut self, src: &mut DecodeBuf<'_>) -> Result<Option<Vec<u8>>, Status> {
            Ok(Some(src.copy_to_bytes(src.remaining()).to_vec()))
        }
    }

    impl Codec for Bytes {
        type Encode = Vec<u8>;
        type Decode = Vec<u8>;
        type Encoder = Enc;
        type Decoder = Dec;
        fn encoder(&mut self) -> Enc {
            Enc
        }
        fn decoder(&mut self) -> Dec {
            Dec
        }
    }

    pub async fn plan(ch: tonic::transport::Channel, bytes: Vec<u8>) -> Result<Vec<u8>, Status> {
        let mut g = tonic::client::Grpc::new(ch);
        g.ready().await.map_err(|e| Status::unknown(e.to_string()))?;
        let path = tonic::codegen::http::uri::PathAndQuery::from_static("/dap.v1.Planner/Plan");
        g.unary(tonic::Request::new(bytes), path, Bytes).await.map(|r| r.into_inner())
    }
}

#[tokio::test]
async fn malformed_protobuf_is_invalid_argument_and_the_server_keeps_serving() {
    use prost::Message;
    let server = start(&model_dir(), &[]).await;
    let ch = server.channel().await;
    let good = scene_request(&fixtures().scenes[0]);
    let bytes = good.encode_to_vec();
    let cases: Vec<(&str, Vec<u8>)> = vec![
        ("truncated in the middle", bytes[..bytes.len() / 2].to_vec()),
        ("truncated by one byte", bytes[..bytes.len() - 1].to_vec()),
        ("a length past the end", vec![0x22, 0xff, 0xff, 0xff, 0xff, 0x0f, 0x00]),
        ("an invalid wire type", vec![0x0f, 0x01]),
        ("a varint that never ends", vec![0x10, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff]),
    ];
    for (what, b) in cases {
        let e = raw::plan(ch.clone(), b).await.expect_err(what);
        assert_eq!(e.code(), Code::InvalidArgument, "{what}: {e:?}");
        assert!(e.message().starts_with("request: failed to decode"), "{what}: {:?}", e.message());
        eprintln!("{what}: {}", e.message());
        let ok = raw::plan(ch.clone(), bytes.clone()).await.unwrap_or_else(|e| panic!("after {what}: {e}"));
        let resp = dap::proto::PlanResponse::decode(ok.as_slice()).expect("a PlanResponse");
        assert_eq!(resp.scene_id, good.scene_id);
    }
    // Zero bytes are a valid, empty PlanRequest: refused by validation, naming the field.
    let e = raw::plan(ch.clone(), Vec::new()).await.expect_err("empty");
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().starts_with("ego_history"), "{:?}", e.message());
}
