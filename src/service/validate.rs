//! Request validation: shapes, lengths, finiteness and enums, checked before anything is
//! allocated from client-given sizes. Each error names the field's path and what was expected.
use crate::config::Limits;
use crate::engine::fault::Fault;
use crate::engine::sample::{ActionRule, SamplingParams};
use crate::engine::{Model, PlanInput};
use crate::error::PlanError;
use crate::proto::{ActionDecode, BevRaster, DrivingCommand, EgoState, PlanRequest, Pose2D};
use crate::raster;
use crate::spec::RasterSpec;

/// Tolerance on history timestamps (s) and on the current pose being the frame origin.
const T_TOL: f64 = 0.05;
const ORIGIN_TOL: f64 = 1e-2;
/// Largest ego speed accepted (m/s): the detokenizer integrates from it, and an absurd speed
/// would make an absurd (at the extreme, infinite) trajectory.
pub const MAX_SPEED: f64 = 100.0;
/// Largest |x|, |y| of a history pose (m): 1.5 s of history at MAX_SPEED is 150 m.
pub const MAX_COORD: f64 = 1000.0;

fn finite(field: String, v: f64) -> Result<f64, PlanError> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(PlanError::invalid(field, format!("expected a finite number, got {v}")))
    }
}

/// FNV-1a: a stable seed from the scene id when the request gives none.
pub fn seed_from_scene(scene_id: &str) -> u64 {
    scene_id.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
}

/// Longest `scene_id` accepted, in bytes: the id is logged, echoed in the reply and hashed into
/// the sampling seed.
pub const MAX_SCENE_ID_BYTES: usize = 256;

/// Err unless `id` is at most [`MAX_SCENE_ID_BYTES`] long and has no control characters (which
/// would forge lines in the text logs).
pub fn scene_id(id: &str) -> Result<(), PlanError> {
    if id.len() > MAX_SCENE_ID_BYTES {
        return Err(PlanError::invalid(
            "scene_id",
            format!("expected at most {MAX_SCENE_ID_BYTES} bytes, got {}", id.len()),
        ));
    }
    if let Some((at, c)) = id.char_indices().find(|(_, c)| c.is_control()) {
        return Err(PlanError::invalid(
            "scene_id",
            format!("expected no control characters, got {:?} at byte {at}", c),
        ));
    }
    Ok(())
}

/// The scene id as the logs may show it: itself when valid, else empty (its request is refused).
pub fn loggable_scene_id(id: &str) -> &str {
    if scene_id(id).is_ok() {
        id
    } else {
        ""
    }
}

/// The checks of one ego state that hold in any frame (a unary request's ego frame or a
/// session's own): a pose, finite numbers, a speed in 0..=MAX_SPEED. `field` names the state,
/// e.g. `ego_history[2]`. Returns its pose.
pub fn ego_state(field: &str, e: &EgoState) -> Result<[f64; 3], PlanError> {
    let f = |name: &str| format!("{field}.{name}");
    let p = e.pose.as_ref().ok_or_else(|| PlanError::invalid(f("pose"), "required"))?;
    let pose = [finite(f("pose.x"), p.x)?, finite(f("pose.y"), p.y)?, finite(f("pose.yaw"), p.yaw)?];
    finite(f("t"), e.t)?;
    let speed = finite(f("speed"), e.speed)?;
    if !(0.0..=MAX_SPEED).contains(&speed) {
        return Err(PlanError::invalid(f("speed"), format!("expected 0..={MAX_SPEED} m/s, got {speed}")));
    }
    finite(f("acceleration"), e.acceleration)?;
    Ok(pose)
}

/// One raster's shape and byte length against the model's raster spec; `field` names it.
pub fn raster_shape(field: &str, b: &BevRaster, r: &RasterSpec) -> Result<(), PlanError> {
    let (c, hh, w) = (r.num_channels() as u64, r.height as u64, r.width as u64);
    let frame = r.bytes();
    // Compare the dimensions before any product of client-given numbers is formed.
    if (b.channels as u64, b.height as u64, b.width as u64) != (c, hh, w) || b.data.len() != frame {
        return Err(PlanError::invalid(
            field,
            format!(
                "expected {c}x{hh}x{w} uint8 ({frame} bytes, channels {:?}), got {}x{}x{} with {} bytes",
                r.channels,
                b.channels,
                b.height,
                b.width,
                b.data.len()
            ),
        ));
    }
    Ok(())
}

pub fn validate(req: &PlanRequest, model: &Model, limits: &Limits) -> Result<PlanInput, PlanError> {
    scene_id(&req.scene_id)?;
    let m = &model.manifest;
    if !req.model.is_empty() && req.model != m.name {
        return Err(PlanError::ModelNotFound(req.model.clone()));
    }
    let command = DrivingCommand::try_from(req.command).map_err(|_| {
        PlanError::invalid("command", format!("unknown DrivingCommand value {}, expected 0..3", req.command))
    })? as usize;

    let h = m.history_steps;
    if req.ego_history.len() != h {
        return Err(PlanError::invalid(
            "ego_history",
            format!("expected {h} entries (oldest first, the last at t = 0), got {}", req.ego_history.len()),
        ));
    }
    let mut poses = Vec::with_capacity(h);
    let mut speed = 0.0;
    for (i, e) in req.ego_history.iter().enumerate() {
        let f = |name: &str| format!("ego_history[{i}].{name}");
        let [x, y, yaw] = ego_state(&format!("ego_history[{i}]"), e)?;
        for (name, v) in [("pose.x", x), ("pose.y", y)] {
            if v.abs() > MAX_COORD {
                return Err(PlanError::invalid(f(name), format!("expected |{name}| <= {MAX_COORD} m, got {v}")));
            }
        }
        let want_t = (i as f64 - (h - 1) as f64) * m.dt_s;
        if (e.t - want_t).abs() > T_TOL {
            return Err(PlanError::invalid(
                f("t"),
                format!("expected {want_t:.2} s (oldest first, {} s apart, the last at 0), got {}", m.dt_s, e.t),
            ));
        }
        speed = e.speed;
        poses.push([x, y, yaw]);
    }
    if let Some(last) = poses.last() {
        if last[0].abs() > ORIGIN_TOL || last[1].abs() > ORIGIN_TOL || last[2].abs() > ORIGIN_TOL {
            return Err(PlanError::invalid(
                format!("ego_history[{}].pose", h - 1),
                format!(
                    "expected the origin (0, 0, 0): poses are in the ego frame at t = 0, got ({}, {}, {})",
                    last[0], last[1], last[2]
                ),
            ));
        }
    }

    let r = &m.raster;
    let drawn;
    let rasters = if req.observations.is_empty() {
        &req.bev_history
    } else {
        if !req.bev_history.is_empty() {
            return Err(PlanError::invalid(
                "bev_history",
                format!(
                    "expected no rasters when observations are sent (the server draws them), got {} rasters and {} observations",
                    req.bev_history.len(),
                    req.observations.len()
                ),
            ));
        }
        let pose = |p: &[f64; 3]| Pose2D { x: p[0], y: p[1], yaw: p[2] };
        let frames: Vec<Pose2D> = poses.iter().map(pose).collect();
        drawn = raster::rasterize_history(r, &frames, &req.observations, req.ego_size.as_ref())?;
        &drawn
    };
    if rasters.len() != h {
        return Err(PlanError::invalid(
            "bev_history",
            format!("expected {h} rasters (or {h} observations), got {}", rasters.len()),
        ));
    }
    let mut bev = Vec::with_capacity(h * r.bytes());
    for (i, b) in rasters.iter().enumerate() {
        raster_shape(&format!("bev_history[{i}]"), b, r)?;
        bev.extend_from_slice(&b.data);
    }

    let s = req.sampling.unwrap_or_default();
    let temperature = s.temperature;
    if !temperature.is_finite() || temperature < 0.0 {
        return Err(PlanError::invalid(
            "sampling.temperature",
            format!("expected a finite value >= 0 (0 = greedy), got {temperature}"),
        ));
    }
    if !s.top_p.is_finite() || !(0.0..=1.0).contains(&s.top_p) {
        return Err(PlanError::invalid("sampling.top_p", format!("expected a value in [0, 1], got {}", s.top_p)));
    }
    let max = limits.max_num_samples;
    if s.num_samples > max {
        return Err(PlanError::invalid("sampling.num_samples", format!("expected 0..{max}, got {}", s.num_samples)));
    }
    let action_rule = match ActionDecode::try_from(s.action_decode) {
        Ok(ActionDecode::ModelDefault) => None,
        Ok(ActionDecode::Argmax) => Some(ActionRule::Argmax),
        Ok(ActionDecode::Expected) => Some(ActionRule::Expected),
        Err(_) => {
            return Err(PlanError::invalid(
                "sampling.action_decode",
                format!(
                    "expected ACTION_DECODE_MODEL_DEFAULT (0), ACTION_DECODE_ARGMAX (1) or ACTION_DECODE_EXPECTED (2), got {}",
                    s.action_decode
                ),
            ))
        }
    };
    let seed = if s.seed == 0 { seed_from_scene(&req.scene_id) } else { s.seed };
    Ok(PlanInput {
        command,
        poses,
        speed,
        bev,
        sampling: SamplingParams { temperature, top_k: s.top_k, top_p: s.top_p, seed, action_rule },
        num_samples: s.num_samples.max(1) as usize,
        skip_post_tuning: req.skip_post_tuning,
        known_codes: Vec::new(),
        forced: None,
        record_logits: false,
        decode_bev: req.decode_bev_forecast,
        fault: Fault::from_scene_id(&req.scene_id),
    })
}
