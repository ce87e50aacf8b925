//! The entry functions of the fuzz targets (`fuzz/fuzz_targets/`), shared with the regression
//! test (`tests/fuzz_regression.rs`) that replays the committed corpus in the normal test run.
//! Test support: the `dap` library does not contain it; the fuzz crate builds it as its library
//! and the regression test includes this file as a module.
//!
//! Each takes arbitrary bytes and panics only when an invariant breaks: bad input must come
//! back as an error naming what is wrong, and what is accepted must give finite output. Each
//! returns the outcomes it reached (an error's field, or a label such as `ok`), so that the
//! regression test can check that every committed seed reaches the check it is named for.
use std::sync::OnceLock;

use prost::Message;

use dap::config::Limits;
use dap::engine::Model;
use dap::error::PlanError;
use dap::post_tune::{post_tune as tune, post_tune_among, LaneMap, Pose, PostTuneConfig, Track, Traffic};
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

/// The committed seeds of a target (`fuzz/corpus-regression/<target>/`), sorted by name.
pub fn corpus(target: &str) -> Vec<std::path::PathBuf> {
    let here = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = [here.join("fuzz/corpus-regression"), here.join("corpus-regression")]
        .into_iter()
        .find(|d| d.is_dir())
        .unwrap_or_else(|| here.join("fuzz/corpus-regression"))
        .join(target);
    let mut files: Vec<std::path::PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    assert!(!files.is_empty(), "{}: no corpus files", dir.display());
    files
}

/// The message of a caught panic.
pub fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<String>().cloned().or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string())).unwrap_or_default()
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

/// The outcome label of an error: an INVALID_ARGUMENT's field, else the kind.
pub fn label(e: &PlanError) -> String {
    match e {
        PlanError::InvalidArgument { field, .. } => field.clone(),
        PlanError::ModelNotFound(_) => "not_found".into(),
        PlanError::FailedPrecondition(_) => "failed_precondition".into(),
        other => format!("other: {other}"),
    }
}

/// Checks one validation outcome: an error names a field; an accepted request is finite and
/// sized as the manifest says. Returns the outcome's label (`ok`, or the error's).
fn check_validated(req: &PlanRequest) -> String {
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
            "ok".into()
        }
        Err(PlanError::InvalidArgument { field, msg }) => {
            assert!(!field.is_empty() && !msg.is_empty(), "an INVALID_ARGUMENT must name the field");
            field
        }
        Err(PlanError::ModelNotFound(name)) => {
            assert_eq!(name, req.model);
            "not_found".into()
        }
        Err(e) => panic!("validation may only answer INVALID_ARGUMENT or NOT_FOUND, got {e}"),
    }
}

/// Protobuf decoding plus request validation. The bytes are decoded on their own, and also
/// appended to a valid request's encoding (protobuf merges the two: scalars are overridden,
/// repeated fields extended), which reaches the checks behind a well-formed request.
/// Outcomes: the bytes alone, then merged (`decode` where they do not decode).
pub fn plan_request(data: &[u8]) -> Vec<String> {
    let mut merged = good_request().encode_to_vec();
    merged.extend_from_slice(data);
    [data, merged.as_slice()]
        .into_iter()
        .map(|b| PlanRequest::decode(b).map_or_else(|_| "decode".to_string(), |req| check_validated(&req)))
        .collect()
}

/// The κ–a tokenizer and detokenizer: arbitrary poses (NaN included) give tokens in range;
/// arbitrary tokens detokenize to finite points, speed >= 0 and |κ| within the bins, or to
/// None when a token is out of range. Outcomes: `non_finite_pose` (the poses held NaN or Inf),
/// `tokens_refused` (an out-of-range token gave None), `points_checked` (the detokenized points
/// were checked for finiteness and bounds).
pub fn action_tokens(data: &[u8]) -> Vec<String> {
    let mut out = Vec::new();
    let tok = &model().tokenizer;
    let mut inp = Input(data);
    let n = (inp.u8() % 12) as usize;
    let poses: Vec<[f64; 3]> =
        (0..n).map(|_| [inp.f64_mixed(-200.0, 200.0), inp.f64_mixed(-50.0, 50.0), inp.f64_mixed(-4.0, 4.0)]).collect();
    if poses.iter().flatten().any(|v| !v.is_finite()) {
        out.push("non_finite_pose".to_string());
    }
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
                out.push("points_checked".to_string());
                for p in &pts {
                    let all = [p.x, p.y, p.yaw, p.speed, p.curvature, p.acceleration];
                    assert!(all.iter().all(|v| v.is_finite()), "non-finite point {p:?} from {ids:?} at v0 {v0}");
                    assert!(p.speed >= 0.0 && p.curvature.abs() <= max_k + 1e-12, "{p:?} out of bounds");
                }
            }
        }
        None => {
            assert!(ids.iter().any(|t| *t as usize >= tok.num_tokens()), "valid tokens refused: {ids:?}");
            out.push("tokens_refused".to_string());
        }
    }
    // Kinematics of any path must not panic; a plausible finite path gives finite values.
    let kin = tok.kinematics(&poses);
    if poses.iter().flatten().all(|v| v.is_finite() && v.abs() <= 1e3) {
        assert!(kin.iter().all(|(v, k, a)| v.is_finite() && k.is_finite() && a.is_finite()), "{kin:?} from {poses:?}");
    }
    out
}

/// The post-tuner on random trajectories and lane maps: exactly as many poses back, all finite.
/// Outcomes: `non_finite_pose` (a raw pose held NaN or Inf), `map_size_mismatch` (a lane map
/// whose pixel count disagrees with its dimensions), `nan_pixel`, `no_map`, `odd_dt` (a dt other
/// than 0.5 s, any bit pattern), `tuned` (every call that returned), `guarded` (the same call
/// again with the lead and road guards and the lane follower, given random tracks, ego size and
/// speed, and the map as the drivable area).
pub fn post_tune(data: &[u8]) -> Vec<String> {
    let mut reached = Vec::new();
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
    // The guards: any tracks (NaN and Inf included), any ego size and speed, the map as the road.
    let tracks: Vec<Track> = (0..inp.u8() % 5)
        .map(|_| Track {
            x: inp.f64_mixed(-20.0, 120.0),
            y: inp.f64_mixed(-20.0, 20.0),
            vx: inp.f64_mixed(-30.0, 40.0),
            vy: inp.f64_mixed(-5.0, 5.0),
        })
        .collect();
    let traffic = Traffic {
        tracks: &tracks,
        ego_length_m: inp.f64_mixed(0.0, 10.0),
        ego_width_m: inp.f64_mixed(0.0, 4.0),
        ego_speed: inp.f64_mixed(0.0, 40.0),
        road: use_map.then_some(map),
    };
    let follow = PostTuneConfig { road_follow_lane: true, ..cfg.clone() };
    let guarded = post_tune_among(&raw, use_map.then_some(&map), &traffic, &follow, dt);
    assert_eq!(guarded.len(), raw.len(), "guarded post-tuning must return one pose per input pose");
    for p in &guarded {
        assert!(
            p.x.is_finite() && p.y.is_finite() && p.yaw.is_finite(),
            "non-finite guarded pose {p:?} from {raw:?} among {traffic:?}"
        );
    }
    let flags = [
        (true, "guarded"),
        (raw.iter().any(|p| !(p.x.is_finite() && p.y.is_finite() && p.yaw.is_finite())), "non_finite_pose"),
        (use_map && len != h * w, "map_size_mismatch"),
        (use_map && data.iter().any(|v| v.is_nan()), "nan_pixel"),
        (!use_map, "no_map"),
        (dt != 0.5, "odd_dt"),
        (true, "tuned"),
    ];
    reached.extend(flags.iter().filter(|(on, _)| *on).map(|(_, name)| name.to_string()));
    reached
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
/// a decoded scene makes a request that validation accepts or refuses cleanly. Outcomes: `no_input`,
/// `file: <message>` (the file was refused), `record: <message>` (a record was), or the
/// validation label of a decoded scene's request.
pub fn scene_file(data: &[u8]) -> Vec<String> {
    let Some((flag, rest)) = data.split_first() else { return vec!["no_input".into()] };
    let mut bytes = rest.to_vec();
    if flag & 1 == 1 {
        fix_crcs(&mut bytes);
    }
    let reader = match SceneReader::from_bytes("fuzz.dapscene", bytes) {
        Ok(r) => r,
        Err(e) => {
            assert_eq!(e.file, "fuzz.dapscene", "errors name the file");
            return vec![format!("file: {}", e.message)];
        }
    };
    reader
        .take(64)
        .map(|scene| match scene {
            Ok(s) => check_validated(&s.to_request(None)),
            Err(e) => {
                assert_eq!(e.file, "fuzz.dapscene", "errors name the file");
                format!("record: {}", e.message)
            }
        })
        .collect()
}

/// An agent, mostly plausible, now and then hostile (NaN, Inf, a negative speed, a zero or huge
/// size, an unknown class).
fn agent(inp: &mut Input) -> dap::proto::Agent {
    dap::proto::Agent {
        x: inp.f64_mixed(-80.0, 80.0),
        y: inp.f64_mixed(-80.0, 80.0),
        yaw: inp.f64_mixed(-4.0, 4.0),
        speed: inp.f64_mixed(-1.0, 40.0),
        length: inp.f64_mixed(0.0, 12.0),
        width: inp.f64_mixed(0.0, 4.0),
        class: i32::from(inp.u8() % 4),
    }
}

fn polyline(inp: &mut Input, n: usize) -> Vec<dap::proto::Point2> {
    let (x0, y0) = (inp.f64_mixed(-80.0, 80.0), inp.f64_mixed(-80.0, 80.0));
    (0..n)
        .map(|i| match inp.u8() {
            0 => dap::proto::Point2 { x: inp.f64_mixed(-2e6, 2e6), y: inp.f64_mixed(-2e6, 2e6) },
            _ => dap::proto::Point2 { x: x0 + 5.0 * i as f64, y: y0 + inp.f64_in(-2.0, 2.0) },
        })
        .collect()
}

/// One structured observation. The first byte picks its size: mostly a few agents and lanes,
/// sometimes one over a count limit (agents, lanes, points of one line, points of the frame).
pub fn observation(inp: &mut Input) -> dap::proto::SceneObservation {
    use dap::proto::{Agent, Lane, Point2, SceneObservation};
    use dap::raster::{MAX_AGENTS, MAX_FRAME_POINTS, MAX_LANES, MAX_LINE_POINTS};
    let lane = |inp: &mut Input, n: usize| {
        let centerline = polyline(inp, n);
        let side = |inp: &mut Input| {
            let k = inp.u8() % 4;
            if k < 2 {
                Vec::new()
            } else {
                polyline(inp, usize::from(k))
            }
        };
        Lane {
            centerline,
            width_m: inp.f64_mixed(0.0, 6.0),
            left_boundary: i32::from(inp.u8() % 5),
            right_boundary: i32::from(inp.u8() % 5),
            left_line: side(inp),
            right_line: side(inp),
        }
    };
    match inp.u8() {
        0 => SceneObservation { agents: vec![Agent::default(); MAX_AGENTS + 1], lanes: Vec::new() },
        1 => SceneObservation { agents: Vec::new(), lanes: vec![Lane::default(); MAX_LANES + 1] },
        2 => SceneObservation {
            agents: Vec::new(),
            lanes: vec![Lane { centerline: vec![Point2::default(); MAX_LINE_POINTS + 1], ..Lane::default() }],
        },
        3 => {
            let per = MAX_LINE_POINTS;
            let lanes = MAX_FRAME_POINTS / per + 1;
            SceneObservation {
                agents: Vec::new(),
                lanes: vec![Lane { centerline: vec![Point2::default(); per], ..Lane::default() }; lanes],
            }
        }
        k => {
            let agents = (0..usize::from(k % 6)).map(|_| agent(inp)).collect();
            let lanes = (0..usize::from((k / 6) % 4))
                .map(|_| {
                    let n = usize::from(inp.u8() % 8);
                    lane(inp, n)
                })
                .collect();
            SceneObservation { agents, lanes }
        }
    }
}

fn vehicle_size(inp: &mut Input) -> Option<dap::proto::VehicleSize> {
    (inp.u8() % 4 == 0)
        .then(|| dap::proto::VehicleSize { length_m: inp.f64_mixed(0.0, 8.0), width_m: inp.f64_mixed(0.0, 3.0) })
}

/// Asserts a raster has the spec's shape.
fn check_raster(b: &dap::proto::BevRaster, spec: &dap::spec::RasterSpec) {
    assert_eq!(
        (b.channels as usize, b.height, b.width, b.data.len()),
        (spec.num_channels(), spec.height, spec.width, spec.bytes()),
        "a drawn raster of the wrong size"
    );
}

/// The structured-observation rasterizer (`dap::raster`) on arbitrary observations, poses and
/// ego sizes: `check_counts`, `check_frame`, `rasterize` and `rasterize_history` give a raster
/// of the spec's size per frame or INVALID_ARGUMENT naming a field; a history that draws has
/// frames that each pass `check_frame`. Outcomes: the label of `rasterize_history`.
pub fn observations(data: &[u8]) -> Vec<String> {
    use dap::proto::Pose2D;
    use dap::raster::{check_counts, check_frame, rasterize, rasterize_history};
    let spec = &model().manifest.raster;
    let mut inp = Input(data);
    let frames = usize::from(inp.u8() % 6);
    let poses: Vec<Pose2D> = (0..frames)
        .map(|_| Pose2D { x: inp.f64_mixed(-30.0, 30.0), y: inp.f64_mixed(-5.0, 5.0), yaw: inp.f64_mixed(-1.0, 1.0) })
        .collect();
    let nobs = match inp.u8() % 8 {
        0 => frames + 1,
        1 => frames.saturating_sub(1),
        _ => frames,
    };
    let obs: Vec<_> = (0..nobs).map(|_| observation(&mut inp)).collect();
    let ego = vehicle_size(&mut inp);
    let invalid = |e: &PlanError| {
        assert!(
            matches!(e, PlanError::InvalidArgument { field, msg } if !field.is_empty() && !msg.is_empty()),
            "the rasterizer may only answer INVALID_ARGUMENT naming a field, got {e}"
        );
        label(e)
    };
    let mut frame_ok = true;
    for (k, o) in obs.iter().enumerate() {
        let counts = check_counts(&format!("observations[{k}]"), o);
        let full = check_frame(&format!("observations[{k}]"), o);
        if let Err(e) = &counts {
            invalid(e);
            assert!(full.is_err(), "check_frame passed what check_counts refused");
        }
        if let Err(e) = &full {
            invalid(e);
            frame_ok = false;
        }
    }
    if let (Some(p), Some(o)) = (poses.first(), obs.first()) {
        match rasterize(spec, p, o, ego.as_ref()) {
            Ok(b) => check_raster(&b, spec),
            Err(e) => _ = invalid(&e),
        }
    }
    match rasterize_history(spec, &poses, &obs, ego.as_ref()) {
        Ok(rasters) => {
            assert_eq!(rasters.len(), poses.len(), "one raster per pose");
            assert!(frame_ok, "drew a history whose frames check_frame refuses");
            rasters.iter().for_each(|b| check_raster(b, spec));
            vec!["ok".into()]
        }
        Err(e) => vec![invalid(&e)],
    }
}

/// An ego state near `t` on the model's grid, now and then hostile.
fn ego_state(inp: &mut Input, t: f64) -> dap::proto::EgoState {
    use dap::proto::{EgoState, Pose2D};
    EgoState {
        t: if inp.u8() == 0 { inp.any_f64() } else { t },
        pose: (inp.u8() != 0).then(|| Pose2D {
            x: inp.f64_mixed(-30.0, 30.0),
            y: inp.f64_mixed(-3.0, 3.0),
            yaw: inp.f64_mixed(-0.5, 0.5),
        }),
        speed: inp.f64_mixed(-1.0, 40.0),
        acceleration: inp.f64_mixed(-5.0, 5.0),
    }
}

/// A raster of the spec's shape, or (now and then) of a wrong one.
fn raster(inp: &mut Input) -> dap::proto::BevRaster {
    let spec = &model().manifest.raster;
    let (c, h, w) = match inp.u8() % 16 {
        0 => (spec.num_channels() as u32 + 1, spec.height, spec.width),
        1 => (spec.num_channels() as u32, spec.height / 2, spec.width),
        _ => (spec.num_channels() as u32, spec.height, spec.width),
    };
    let len = (c * h * w) as usize - usize::from(inp.u8() % 16 == 0);
    let fill = inp.u8();
    dap::proto::BevRaster { channels: c, height: h, width: w, data: vec![fill; len] }
}

/// The engine's input path (`dap::service::validate::validate` into `PlanInput`) on requests
/// built field by field from the input, so that most are well formed and one field at a time is
/// hostile: a scene id with control characters, an unknown model or command, a history of the
/// wrong length or times, poses off the origin or beyond range, rasters of the wrong shape or
/// structured observations, sampling options out of range. What is accepted is finite and in
/// range (`check_validated`). Outcome: the validation label.
pub fn engine_input(data: &[u8]) -> Vec<String> {
    use dap::proto::SamplingOptions;
    let m = &model().manifest;
    let h = m.history_steps;
    let mut inp = Input(data);
    let mut req = good_request();
    let flags = inp.u8();
    if flags & 1 == 1 {
        let n = usize::from(inp.u8() % 24);
        req.scene_id = (0..n).map(|_| char::from(inp.u8() % 128)).collect();
    }
    if flags & 2 == 2 {
        req.model = ["", m.name.as_str(), "no-such-model"][usize::from(inp.u8() % 3)].to_string();
    }
    req.command = i32::from(inp.u8() % 5);
    let n = if inp.u8() % 8 == 0 { usize::from(inp.u8() % 8) } else { h };
    req.ego_history = (0..n).map(|i| ego_state(&mut inp, (i as f64 - (h as f64 - 1.0)) * m.dt_s)).collect();
    if inp.u8() % 2 == 0 {
        if let Some(last) = req.ego_history.last_mut() {
            last.pose = Some(dap::proto::Pose2D::default());
        }
    }
    if flags & 4 == 4 {
        req.bev_history.clear();
        req.observations = (0..n).map(|_| observation(&mut inp)).collect();
        req.ego_size = vehicle_size(&mut inp);
        if inp.u8() % 8 == 0 {
            req.bev_history.push(raster(&mut inp));
        }
    } else {
        let nb = if inp.u8() % 8 == 0 { usize::from(inp.u8() % 8) } else { h };
        req.bev_history = (0..nb).map(|_| raster(&mut inp)).collect();
    }
    if flags & 8 == 8 {
        req.sampling = Some(SamplingOptions {
            temperature: inp.f64_mixed(0.0, 2.0) as f32,
            top_k: u32::from(inp.u16()),
            top_p: inp.f64_mixed(-0.1, 1.1) as f32,
            seed: u64::from(inp.u32()),
            num_samples: if inp.u8() == 0 { inp.u32() } else { u32::from(inp.u8() % 40) },
            action_decode: i32::from(inp.u8() % 4),
        });
    }
    vec![check_validated(&req)]
}

/// One PlanStream tick from the input: one frame or a full history (sometimes a count that is
/// neither), as rasters or structured observations, times mostly after the previous tick's.
fn tick(inp: &mut Input, h: usize, t: &mut f64) -> PlanRequest {
    let kind = inp.u8();
    let n = match kind % 8 {
        0 => h,
        1 => usize::from(inp.u8() % 8),
        _ => 1,
    };
    let step = match inp.u8() {
        0 => inp.any_f64(),
        1 => -0.5,
        b => f64::from(b % 32) * 0.05,
    };
    let dt = model().manifest.dt_s;
    let t0 = *t + step;
    let ego_history: Vec<_> = (0..n).map(|i| ego_state(inp, t0 + i as f64 * dt)).collect();
    if let Some(last) = ego_history.last() {
        if last.t.is_finite() {
            *t = last.t;
        }
    }
    let mut req = PlanRequest { scene_id: "fuzz".into(), ego_history, ..Default::default() };
    if kind & 8 == 8 {
        req.observations = (0..n).map(|_| observation(inp)).collect();
        req.ego_size = vehicle_size(inp);
    } else {
        let nb = if kind & 16 == 16 { usize::from(inp.u8() % 8) } else { n };
        req.bev_history = (0..nb).map(|_| raster(inp)).collect();
    }
    req
}

/// A PlanStream session (`dap::service::session::Session`) driven by up to 16 ticks decoded
/// from the input, as the server drives it: `accept`, then `build`, then `commit` when the tick
/// is answered (built, or not yet covered). A refused tick is INVALID_ARGUMENT naming a field and
/// leaves the ring as it was; a built request is one that `validate` accepts or refuses with
/// INVALID_ARGUMENT; the ring stays within MAX_FRAMES. Outcomes: one label per tick
/// (`accept: <field>`, `build: <label>`, `validate: <label>`).
pub fn stream_tick(data: &[u8]) -> Vec<String> {
    use dap::service::session::{Session, MAX_FRAMES};
    let m = &model().manifest;
    let mut session = Session::new(m.history_steps, m.dt_s);
    let mut inp = Input(data);
    let ticks = usize::from(inp.u8() % 16) + 1;
    let mut t = 0.0;
    let mut out = Vec::new();
    for _ in 0..ticks {
        let mut msg = tick(&mut inp, m.history_steps, &mut t);
        let before = session.len();
        let pending = match session.accept(&mut msg, &m.raster) {
            Ok(p) => p,
            Err(e) => {
                assert!(
                    matches!(&e, PlanError::InvalidArgument { field, msg } if !field.is_empty() && !msg.is_empty()),
                    "a refused tick must be INVALID_ARGUMENT naming a field, got {e}"
                );
                assert_eq!(session.len(), before, "a refused tick changed the history");
                out.push(format!("accept: {}", label(&e)));
                continue;
            }
        };
        match session.build(&pending, &msg) {
            Ok(built) => {
                assert_eq!(built.request.ego_history.len(), m.history_steps, "a built request of the wrong length");
                let v = check_validated(&built.request);
                assert!(v != "not_found", "a built request names no model");
                out.push(format!("validate: {v}"));
            }
            Err(PlanError::FailedPrecondition(_)) => out.push("build: failed_precondition".into()),
            Err(e) => {
                assert!(matches!(e, PlanError::InvalidArgument { .. }), "build may only refuse cleanly, got {e}");
                out.push(format!("build: {}", label(&e)));
                continue;
            }
        }
        session.commit(pending);
        assert!(session.len() <= MAX_FRAMES, "the ring holds {} frames", session.len());
    }
    out
}

/// The gRPC request decoder (`dap::service::codec::DapCodec`) on arbitrary message bytes in one
/// well-formed gRPC frame, through tonic's own `Streaming`: a PlanRequest, or INVALID_ARGUMENT
/// (`request: ...`, the path prost reports, or the field whose wire count is past its limit),
/// never a panic nor INTERNAL. Outcomes: `ok`, `request` (refused by prost) or `wire_count`.
pub fn codec(data: &[u8]) -> Vec<String> {
    use std::future::Future;
    use std::task::{Context, Poll, Waker};
    use tonic::codec::{Codec, Streaming};
    let data = &data[..data.len().min(1 << 20)];
    let mut frame = Vec::with_capacity(data.len() + 5);
    frame.push(0);
    frame.extend_from_slice(&(data.len() as u32).to_be_bytes());
    frame.extend_from_slice(data);
    let decoder = dap::service::codec::DapCodec::<dap::proto::PlanResponse, PlanRequest>::default().decoder();
    let mut stream = Streaming::new_request(decoder, axum::body::Body::from(frame), None, None);
    let mut cx = Context::from_waker(Waker::noop());
    let fut = std::pin::pin!(stream.message());
    // The body is in memory: the first poll completes.
    let Poll::Ready(got) = fut.poll(&mut cx) else { panic!("the decoder waited on an in-memory body") };
    match got {
        Ok(Some(_)) => vec!["ok".into()],
        Ok(None) => panic!("a frame decoded to no message"),
        Err(s) => {
            assert_eq!(s.code(), tonic::Code::InvalidArgument, "undecodable bytes must be INVALID_ARGUMENT: {s:?}");
            if s.message().contains(": expected at most ") {
                // Refused from the wire counts (dap::service::wire), before prost decoded it.
                vec!["wire_count".into()]
            } else {
                assert!(s.message().starts_with("request: "), "the status must name the request: {s:?}");
                vec!["request".into()]
            }
        }
    }
}

/// The targets by name, as `fuzz/fuzz_targets/` and the corpus folders name them.
pub const TARGETS: [(&str, fn(&[u8]) -> Vec<String>); 8] = [
    ("plan_request", plan_request),
    ("action_tokens", action_tokens),
    ("post_tune", post_tune),
    ("scene_file", scene_file),
    ("stream_tick", stream_tick),
    ("codec", codec),
    ("observations", observations),
    ("engine_input", engine_input),
];
