//! The entry functions of the fuzz targets (`fuzz/fuzz_targets/`), shared with the regression
//! test (`tests/fuzz_regression.rs`) that replays the committed corpus in the normal test run.
//! Test support: the `dap` library does not contain it; the fuzz crate builds it as its library
//! and the regression test includes this file as a module.
//!
//! Each takes arbitrary bytes and panics only when an invariant breaks: bad input must come
//! back as an error naming what is wrong, and what is accepted must give finite output.
use std::sync::OnceLock;

use prost::Message;

use dap::config::Limits;
use dap::engine::Model;
use dap::error::PlanError;
use dap::post_tune::{post_tune as tune, LaneMap, Pose, PostTuneConfig};
use dap::proto::PlanRequest;
use dap::scene::SceneReader;

/// The fixture model's manifest (no graph is opened), loaded once. The package that builds
/// this file is the repository root (the regression test) or `fuzz/` (the fuzz targets).
pub fn model() -> &'static Model {
    static MODEL: OnceLock<Model> = OnceLock::new();
    MODEL.get_or_init(|| {
        let here = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let dir = [here.join("models/dap-fixture"), here.join("../models/dap-fixture")]
            .into_iter()
            .find(|d| d.join("manifest.json").is_file())
            .unwrap_or_else(|| here.join("models/dap-fixture"));
        Model::load(&dir).unwrap_or_else(|e| panic!("fuzzing needs the fixture manifest: {e}"))
    })
}

/// A valid request for the fixture model: a straight drive at 10 m/s over blank rasters.
pub fn good_request() -> PlanRequest {
    use dap::proto::{BevRaster, EgoState, Pose2D};
    let m = &model().manifest;
    let h = m.history_steps;
    let r = &m.raster;
    PlanRequest {
        scene_id: "fuzz".into(),
        command: 0,
        ego_history: (0..h)
            .map(|i| {
                let t = (i as f64 - (h - 1) as f64) * m.dt_s;
                EgoState { t, pose: Some(Pose2D { x: 10.0 * t, y: 0.0, yaw: 0.0 }), speed: 10.0, acceleration: 0.0 }
            })
            .collect(),
        bev_history: (0..h)
            .map(|_| BevRaster {
                channels: r.num_channels() as u32,
                height: r.height,
                width: r.width,
                data: vec![0; r.bytes()],
            })
            .collect(),
        ..Default::default()
    }
}

/// Reads the fuzz input as a stream of numbers; zeros once it runs out.
pub struct Input<'a>(pub &'a [u8]);

impl Input<'_> {
    pub fn u8(&mut self) -> u8 {
        let (b, rest) = self.0.split_first().map_or((0, &[][..]), |(b, r)| (*b, r));
        self.0 = rest;
        b
    }

    pub fn u16(&mut self) -> u16 {
        u16::from_le_bytes([self.u8(), self.u8()])
    }

    pub fn u32(&mut self) -> u32 {
        u32::from_le_bytes([self.u8(), self.u8(), self.u8(), self.u8()])
    }

    /// Any f64 bit pattern, NaN and infinities included.
    pub fn any_f64(&mut self) -> f64 {
        f64::from_bits(u64::from(self.u32()) | (u64::from(self.u32()) << 32))
    }

    /// A value in [lo, hi] on a 16-bit grid.
    pub fn f64_in(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * f64::from(self.u16()) / f64::from(u16::MAX)
    }

    /// Mostly plausible numbers, now and then a hostile one.
    pub fn f64_mixed(&mut self, lo: f64, hi: f64) -> f64 {
        match self.u8() {
            0 => f64::NAN,
            1 => f64::INFINITY,
            2 => f64::NEG_INFINITY,
            3 => self.any_f64(),
            _ => self.f64_in(lo, hi),
        }
    }
}

/// Checks one validation outcome: an error names a field; an accepted request is finite and
/// sized as the manifest says.
fn check_validated(req: &PlanRequest) {
    let model = model();
    let limits = Limits::default();
    match dap::service::validate::validate(req, model, &limits) {
        Ok(input) => {
            let m = &model.manifest;
            assert_eq!(input.poses.len(), m.history_steps, "accepted a history of the wrong length");
            assert!(input.poses.iter().flatten().all(|v| v.is_finite()), "accepted a non-finite pose");
            assert!(input.speed.is_finite() && input.speed >= 0.0, "accepted speed {}", input.speed);
            assert_eq!(input.bev.len(), m.history_steps * m.raster.bytes(), "accepted a raster of the wrong size");
            let s = input.sampling;
            assert!(s.temperature.is_finite() && s.temperature >= 0.0, "accepted temperature {}", s.temperature);
            assert!(s.top_p.is_finite() && (0.0..=1.0).contains(&s.top_p), "accepted top_p {}", s.top_p);
            assert!((1..=limits.max_num_samples as usize).contains(&input.num_samples), "accepted num_samples");
            assert!(input.command < 4, "accepted command {}", input.command);
        }
        Err(PlanError::InvalidArgument { field, msg }) => {
            assert!(!field.is_empty() && !msg.is_empty(), "an INVALID_ARGUMENT must name the field");
        }
        Err(PlanError::ModelNotFound(name)) => assert_eq!(name, req.model),
        Err(e) => panic!("validation may only answer INVALID_ARGUMENT or NOT_FOUND, got {e}"),
    }
}

/// Protobuf decoding plus request validation. The bytes are decoded on their own, and also
/// appended to a valid request's encoding (protobuf merges the two: scalars are overridden,
/// repeated fields extended), which reaches the checks behind a well-formed request.
pub fn plan_request(data: &[u8]) {
    if let Ok(req) = PlanRequest::decode(data) {
        check_validated(&req);
    }
    let mut merged = good_request().encode_to_vec();
    merged.extend_from_slice(data);
    if let Ok(req) = PlanRequest::decode(merged.as_slice()) {
        check_validated(&req);
    }
}

/// The κ–a tokenizer and detokenizer: arbitrary poses (NaN included) give tokens in range;
/// arbitrary tokens detokenize to finite points, speed >= 0 and |κ| within the bins, or to
/// None when a token is out of range.
pub fn action_tokens(data: &[u8]) {
    let tok = &model().tokenizer;
    let mut inp = Input(data);
    let n = (inp.u8() % 12) as usize;
    let poses: Vec<[f64; 3]> =
        (0..n).map(|_| [inp.f64_mixed(-200.0, 200.0), inp.f64_mixed(-50.0, 50.0), inp.f64_mixed(-4.0, 4.0)]).collect();
    let tokens = tok.tokenize(&poses);
    assert_eq!(tokens.len(), n, "one token per pose");
    assert!(tokens.iter().all(|t| (*t as usize) < tok.num_tokens()), "token out of range: {tokens:?}");
    let v0 = inp.f64_mixed(0.0, 40.0);
    let k = (inp.u8() % 12) as usize;
    let ids: Vec<u32> = (0..k).map(|_| u32::from(inp.u16()) % (tok.num_tokens() as u32 + 8)).collect();
    let max_k = tok.max_abs_curvature();
    match tok.detokenize(&ids, v0) {
        Some(pts) => {
            assert_eq!(pts.len(), ids.len());
            // Within the speeds validation accepts; beyond them (1e308 m/s) positions overflow.
            if v0.is_finite() && v0 <= dap::service::validate::MAX_SPEED {
                for p in &pts {
                    let all = [p.x, p.y, p.yaw, p.speed, p.curvature, p.acceleration];
                    assert!(all.iter().all(|v| v.is_finite()), "non-finite point {p:?} from {ids:?} at v0 {v0}");
                    assert!(p.speed >= 0.0 && p.curvature.abs() <= max_k + 1e-12, "{p:?} out of bounds");
                }
            }
        }
        None => assert!(ids.iter().any(|t| *t as usize >= tok.num_tokens()), "valid tokens refused: {ids:?}"),
    }
    // Kinematics of any path must not panic; a plausible finite path gives finite values.
    let kin = tok.kinematics(&poses);
    if poses.iter().flatten().all(|v| v.is_finite() && v.abs() <= 1e3) {
        assert!(kin.iter().all(|(v, k, a)| v.is_finite() && k.is_finite() && a.is_finite()), "{kin:?} from {poses:?}");
    }
}

/// The post-tuner on random trajectories and lane maps: exactly as many poses back, all finite.
pub fn post_tune(data: &[u8]) {
    let mut inp = Input(data);
    let n = (inp.u8() % 17) as usize;
    let raw: Vec<Pose> = (0..n)
        .map(|i| Pose {
            x: i as f64 * 4.0 + inp.f64_mixed(-10.0, 10.0),
            y: inp.f64_mixed(-10.0, 10.0),
            yaw: inp.f64_mixed(-3.5, 3.5),
        })
        .collect();
    let (h, w) = (inp.u8() as usize % 40, inp.u8() as usize % 40);
    let mpp = inp.f64_mixed(0.05, 4.0);
    let (ego_row, ego_col) = (inp.u8() as usize, inp.u8() as usize);
    // A map whose byte count may disagree with its dimensions, as a broken caller would give.
    let len = if inp.u8() % 8 == 0 { (h * w).saturating_sub(1) } else { h * w };
    let data: Vec<f32> = (0..len)
        .map(|_| match inp.u8() {
            0 => f32::NAN,
            b => f32::from(b) / 255.0,
        })
        .collect();
    let map = LaneMap { data: &data, height: h, width: w, meters_per_pixel: mpp, ego_row, ego_col };
    let mut cfg = PostTuneConfig::default();
    if inp.u8() % 2 == 1 {
        cfg.max_lat_accel_mps2 = inp.f64_in(0.0, 10.0);
        cfg.max_long_accel_mps2 = inp.f64_in(0.0, 10.0);
        cfg.max_long_shift_m = inp.f64_in(0.0, 10.0);
        cfg.anchor_steps = u32::from(inp.u16() % 200);
        cfg.max_yaw_accel_rad_s2 = inp.f64_in(0.0, 10.0);
    }
    let dt = if inp.u8() == 0 { inp.any_f64() } else { 0.5 };
    let use_map = inp.u8() % 4 != 0;
    let out = tune(&raw, use_map.then_some(&map), &cfg, dt);
    assert_eq!(out.len(), raw.len(), "post-tuning must return one pose per input pose");
    for p in &out {
        assert!(
            p.x.is_finite() && p.y.is_finite() && p.yaw.is_finite(),
            "non-finite post-tuned pose {p:?} from {raw:?}"
        );
    }
}

/// Rewrites each complete record's CRC-32 so that mutations get past the checksum to the
/// header and array decoding.
fn fix_crcs(bytes: &mut [u8]) {
    use dap::scene::format::{Crc32, FILE_HEADER_BYTES, RECORD_HEADER_BYTES};
    let crc = Crc32::default();
    let le =
        |b: &[u8], at: usize| b.get(at..at + 4).map_or(0, |w| u32::from_le_bytes([w[0], w[1], w[2], w[3]]) as usize);
    let (mut pos, rh) = (FILE_HEADER_BYTES as usize, RECORD_HEADER_BYTES as usize);
    while pos + rh <= bytes.len() {
        let (hl, bl) = (le(bytes, pos), le(bytes, pos + 4));
        let Some(end) = (pos + rh).checked_add(hl).and_then(|e| e.checked_add(bl)).filter(|e| *e <= bytes.len()) else {
            return;
        };
        let sum = crc.update(crc.update(0, &bytes[pos + rh..pos + rh + hl]), &bytes[pos + rh + hl..end]);
        bytes[pos + 8..pos + 12].copy_from_slice(&sum.to_le_bytes());
        pos = end;
    }
}

/// The scene-file reader on arbitrary shard bytes (after a first byte whose low bit asks for
/// the checksums to be fixed up): every record decodes or gives an error that names the file;
/// a decoded scene makes a request that validation accepts or refuses cleanly.
pub fn scene_file(data: &[u8]) {
    let Some((flag, rest)) = data.split_first() else { return };
    let mut bytes = rest.to_vec();
    if flag & 1 == 1 {
        fix_crcs(&mut bytes);
    }
    let Ok(reader) = SceneReader::from_bytes("fuzz.dapscene", bytes) else { return };
    for scene in reader.take(64) {
        match scene {
            Ok(s) => check_validated(&s.to_request(None)),
            Err(e) => assert_eq!(e.file, "fuzz.dapscene", "errors name the file"),
        }
    }
}

/// The targets by name, as `fuzz/fuzz_targets/` and the corpus folders name them.
pub const TARGETS: [(&str, fn(&[u8])); 4] = [
    ("plan_request", plan_request),
    ("action_tokens", action_tokens),
    ("post_tune", post_tune),
    ("scene_file", scene_file),
];
