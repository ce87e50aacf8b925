//! Unit tests of the post-tuner: smoothing, lane centring within its bound, the endpoint and yaw-rate limits, degenerate inputs and idempotence.

use super::*;
use crate::spec::RasterSpec;

// 100 x 64 map at 0.5 m/px with the ego at (90, 32): x ∈ [−4.5, 45] m, y ∈ [−15.5, 16] m.
const DT: f64 = 0.5;
const MPP: f64 = 0.5;

fn ridge(dist: impl Fn(f64, f64) -> f64) -> Vec<f32> {
    let xy = |k: usize| ((90.0 - (k / 64) as f64) * MPP, (32.0 - (k % 64) as f64) * MPP);
    (0..6400).map(|k| (-dist(xy(k).0, xy(k).1).powi(2) / (2.0 * MPP * MPP)).exp() as f32).collect()
}
fn map(data: &[f32]) -> LaneMap<'_> {
    LaneMap { data, height: 100, width: 64, meters_per_pixel: MPP, ego_row: 90, ego_col: 32 }
}
fn pose(x: f64, y: f64, yaw: f64) -> Pose {
    Pose { x, y, yaw }
}
/// The maps above draw the lane centre as a Gaussian ridge, whose centre the anchor finds
/// sub-pixel, so these tests anchor on the ridge itself (no tolerance band).
fn exact() -> PostTuneConfig {
    PostTuneConfig { anchor_tolerance_px: 0.0, ..PostTuneConfig::default() }
}
fn tuned(raw: &[Pose], lane: Option<&[f32]>) -> Vec<Pose> {
    let out = post_tune(raw, lane.map(map).as_ref(), &exact(), DT);
    assert_eq!(out.len(), raw.len());
    out
}
fn zigzag() -> Vec<Pose> {
    (0..8).map(|i| pose(5.0 * (i + 1) as f64, if i % 2 == 0 { 0.3 } else { -0.3 }, 0.0)).collect()
}
fn straight() -> Vec<Pose> {
    (1..=8).map(|i| pose(5.0 * i as f64, 0.0, 0.0)).collect()
}
/// Σ (D₂ y)² including the fixed start at the origin.
fn d2(p: &[Pose]) -> f64 {
    let y: Vec<f64> = std::iter::once(0.0).chain(p.iter().map(|q| q.y)).collect();
    y.windows(3).map(|w| (w[2] - 2.0 * w[1] + w[0]).powi(2)).sum()
}
fn max_shift(a: &[Pose], b: &[Pose]) -> f64 {
    a.iter().zip(b).map(|(p, q)| (p.x - q.x).hypot(p.y - q.y)).fold(0.0, f64::max)
}
fn finite(p: &[Pose]) -> bool {
    p.iter().all(|q| q.x.is_finite() && q.y.is_finite() && q.yaw.is_finite())
}

#[test]
fn zigzag_without_map_is_smoothed() {
    let (raw, out) = (zigzag(), tuned(&zigzag(), None));
    assert!(d2(&out) <= 0.5 * d2(&raw), "{} vs {}", d2(&out), d2(&raw));
}

#[test]
fn zigzag_with_lane_moves_to_centre() {
    let data = ridge(|_, y| y);
    let (raw, out, plain) = (zigzag(), tuned(&zigzag(), Some(&data)), tuned(&zigzag(), None));
    let off = |p: &[Pose]| p.iter().map(|q| q.y.abs()).sum::<f64>();
    assert!(off(&out) < 0.5 * off(&plain) && off(&out) < 0.5 * off(&raw), "{} {}", off(&out), off(&plain));
    assert!(out[7].y.abs() < raw[7].y.abs() && d2(&out) <= 0.5 * d2(&raw));
}

#[test]
fn lane_centred_paths_pass_unchanged() {
    let line = ridge(|_, y| y);
    assert!(max_shift(&tuned(&straight(), Some(&line)), &straight()) < 0.05);
    assert!(max_shift(&tuned(&straight(), None), &straight()) < 0.05);
    let r = 80.0;
    let arc: Vec<Pose> =
        (1..=8).map(|i| 5.0 * i as f64 / r).map(|a| pose(r * a.sin(), r * (1.0 - a.cos()), a)).collect();
    let bend = ridge(|x, y| x.hypot(y - r) - r);
    assert!(max_shift(&tuned(&arc, Some(&bend)), &arc) < 0.05);
    assert!(max_shift(&tuned(&arc, None), &arc) < 0.05);
}

#[test]
fn offset_path_is_pulled_toward_lane_not_beyond() {
    let out = tuned(&straight(), Some(&ridge(|_, y| y + 1.0)));
    assert!(out.iter().all(|p| p.y < 0.0 && p.y > -1.02), "{out:?}");
    assert!(out[7].y < -0.8, "{out:?}");
}

#[test]
fn endpoint_does_not_jump() {
    let raw: Vec<Pose> = (0..8)
        .map(|i| i as f64)
        .map(|t| pose(4.5 * (t + 1.0) + 0.1 * t * t, 0.04 * (t + 1.0).powi(2) + 0.15 * (1.3 * t).sin(), 0.1 * t))
        .collect();
    let (a, b) = (tuned(&raw, None)[7], raw[7]);
    assert!((a.x - b.x).hypot(a.y - b.y) < 0.5, "{a:?} {b:?}");
    // With a lane, the endpoint moves by no more than its anchor's pull plus the smoothing.
    let (a, pull) = (tuned(&raw, Some(&ridge(|_, y| y - 2.0)))[7], (b.y - 2.0).abs());
    assert!((a.x - b.x).hypot(a.y - b.y) < pull + 0.2 && (a.y - 2.0).abs() < pull, "{a:?} {b:?}");
}

#[test]
fn longitudinal_smoothing_keeps_s_monotone() {
    let xs = [5.0, 12.0, 6.0, 15.0, 20.0, 26.0, 29.0, 35.0];
    let raw: Vec<Pose> = xs.iter().map(|&x| pose(x, 0.0, 0.0)).collect();
    let out = tuned(&raw, None);
    assert!(out.windows(2).all(|w| w[1].x >= w[0].x) && out[0].x >= 0.0, "{out:?}");
    let dv = |p: &[Pose]| p.windows(3).map(|w| (w[2].x - 2.0 * w[1].x + w[0].x).powi(2)).sum::<f64>();
    assert!(dv(&out) < 0.5 * dv(&raw));
}

#[test]
fn non_finite_and_degenerate_inputs() {
    let cfg = PostTuneConfig::default();
    let mut raw = zigzag();
    (raw[0].yaw, raw[3].x, raw[5].y) = (f64::NAN, f64::NAN, f64::INFINITY);
    let out = post_tune(&raw, None, &cfg, DT);
    assert!(finite(&out) && out.len() == raw.len() && out[1] == raw[1] && out[3].y == raw[3].y);
    let mut data = ridge(|_, y| y);
    data.iter_mut().step_by(7).for_each(|v| *v = f32::NAN);
    assert!(finite(&tuned(&zigzag(), Some(&data))));
    assert!(finite(&post_tune(&zigzag(), None, &cfg, f64::NAN)));
    let bad = LaneMap { data: &data[..10], meters_per_pixel: f64::NAN, ..map(&data) };
    assert!(finite(&post_tune(&zigzag(), Some(&bad), &cfg, DT)));
    assert!(post_tune(&[], None, &cfg, DT).is_empty());
    let huge = [pose(1e300, -1e300, 0.0), pose(f64::MAX, f64::MAX, 1e300), pose(-f64::MAX, 0.0, -1e300)];
    assert!(finite(&post_tune(&huge, Some(&map(&data)), &cfg, DT)));
    let one = [pose(5.0, 0.1, 0.02)];
    let out = tuned(&one, Some(&ridge(|_, y| y)));
    assert!(finite(&out) && max_shift(&out, &one) < 0.2 && out[0].y.abs() < 0.05, "{out:?}");
    let still = tuned(&[pose(0.0, 0.0, 0.0); 8], None);
    assert!(still.iter().all(|p| p.x == 0.0 && p.y == 0.0 && p.yaw.abs() < 1e-12), "{still:?}");
}

#[test]
fn yaw_rate_is_limited() {
    let cfg = PostTuneConfig { max_yaw_rate_rad_s: 0.4, ..exact() };
    let xy = [(5.0, 0.0), (9.0, 1.0), (11.0, 4.0), (11.5, 8.0), (10.0, 12.0), (7.0, 14.5), (3.0, 15.5), (-1., 15.)];
    let raw: Vec<Pose> = xy.iter().enumerate().map(|(i, &(x, y))| pose(x, y, wrap(0.45 * i as f64))).collect();
    let out = post_tune(&raw, None, &cfg, DT);
    let mut prev = 0.0;
    for p in &out {
        assert!(wrap(p.yaw - prev).abs() <= cfg.max_yaw_rate_rad_s * DT + 1e-9, "{out:?}");
        assert!(p.yaw > -PI && p.yaw <= PI);
        prev = p.yaw;
    }
    assert!(out[7].yaw > 1.0, "the turn is followed as far as the limit allows: {out:?}");
}

/// Poses driven from the origin at speed v0 with constant acceleration a and curvature k,
/// integrated like the detokenizer (speed held at 0 once the car stops).
fn drive(v0: f64, a: f64, k: f64) -> Vec<Pose> {
    let (mut x, mut y, mut yaw, mut v) = (0.0_f64, 0.0_f64, 0.0_f64, v0);
    (0..8)
        .map(|_| {
            let v1 = (v + a * DT).max(0.0);
            let (dist, dyaw) = (0.5 * (v + v1) * DT, k * 0.5 * (v + v1) * DT);
            (x, y) = (x + dist * (yaw + 0.5 * dyaw).cos(), y + dist * (yaw + 0.5 * dyaw).sin());
            (yaw, v) = (yaw + dyaw, v1);
            pose(x, y, yaw)
        })
        .collect()
}

#[test]
fn hard_braking_and_strong_acceleration_pass_unchanged() {
    // 10 m/s braking at 5.75 m/s² to a stop, straight and in a bend; 2 m/s accelerating at
    // 4 m/s² (both within the default bounds).
    for raw in [drive(10.0, -5.75, 0.0), drive(10.0, -5.75, 0.02), drive(2.0, 4.0, 0.0), drive(2.0, 4.0, 0.03)] {
        let out = tuned(&raw, None);
        assert!(max_shift(&out, &raw) < 1e-9, "{raw:?} moved to {out:?}");
    }
    // Braking at 9 m/s² exceeds the longitudinal bound: smoothed, by at most the shift bound.
    let raw = drive(12.0, -9.0, 0.0);
    let out = tuned(&raw, None);
    let shift = max_shift(&out, &raw);
    assert!(shift > 0.05 && shift <= 1.0 + 1e-9, "{shift} m: {out:?}");
}

#[test]
fn a_second_pass_changes_nothing() {
    let (line, offset) = (ridge(|_, y| y), ridge(|_, y| y + 1.0));
    // (path, lane, whether the first pass moves it). The sharp turn from standstill away
    // from a straight lane does not settle, so it keeps its raw positions (the second pass
    // must then leave it too); every other case is moved by the first pass.
    let cases: [(Vec<Pose>, Option<&[f32]>, bool); 7] = [
        (zigzag(), None, true),
        (zigzag(), Some(&line), true),
        (straight(), Some(&offset), true),
        (drive(12.0, -9.0, 0.05), None, true),
        (drive(0.0, 1.5, 0.0), Some(&offset), true),
        (drive(0.0, 1.5, 0.1), Some(&line), false),
        (drive(6.0, 0.0, -0.15), Some(&offset), true),
    ];
    for (raw, lane, moves) in cases {
        let once = tuned(&raw, lane);
        assert_eq!(max_shift(&once, &raw) > 0.01, moves, "the first pass moved the path or not: {raw:?} → {once:?}");
        let twice = tuned(&once, lane);
        let dyaw = once.iter().zip(&twice).map(|(a, b)| wrap(a.yaw - b.yaw).abs()).fold(0.0, f64::max);
        assert!(max_shift(&twice, &once) < 1e-12 && dyaw < 1e-12, "{once:?} moved to {twice:?}");
    }
}

#[test]
fn a_car_backing_up_keeps_its_yaw() {
    // Reversing along −x with the car facing +x (yaw 0): the yaw stays 0, not π.
    let back: Vec<Pose> = (1..=8).map(|i| pose(-2.0 * i as f64, 0.05 * (i % 2) as f64, 0.0)).collect();
    let out = tuned(&back, None);
    assert!(out.iter().all(|p| p.yaw.abs() < 0.05 && p.x < 0.0), "{out:?}");
    // The same points driven forward (facing −x): the yaw turns toward π at the rate limit.
    let fwd: Vec<Pose> = back.iter().map(|p| pose(p.x, p.y, PI)).collect();
    let out = tuned(&fwd, None);
    assert!(out[7].yaw.abs() > 2.0, "{out:?}");
}

#[test]
fn validate_names_bad_keys() {
    assert!(PostTuneConfig::default().validate().is_ok());
    // Both guards are on by default.
    assert!(PostTuneConfig::default().lead_guard && PostTuneConfig::default().road_guard);
    let err = |cfg: PostTuneConfig| cfg.validate().err().unwrap_or_default();
    let e = err(PostTuneConfig { max_lat_accel_mps2: -1.0, ..Default::default() });
    assert!(e.starts_with("post_tune.max_lat_accel_mps2:") && e.ends_with("got -1"), "{e}");
    let e = err(PostTuneConfig { max_long_accel_mps2: f64::NAN, ..Default::default() });
    assert!(e.starts_with("post_tune.max_long_accel_mps2:"), "{e}");
    let e = err(PostTuneConfig { max_yaw_accel_rad_s2: 0.0, ..Default::default() });
    assert!(e.starts_with("post_tune.max_yaw_accel_rad_s2:") && e.contains("> 0"), "{e}");
    let e = err(PostTuneConfig { anchor_tolerance_px: 1.5, ..Default::default() });
    assert!(e.starts_with("post_tune.anchor_tolerance_px:") && e.contains("<= 1"), "{e}");
    let e = err(PostTuneConfig { max_yaw_rate_rad_s: 0.0, ..Default::default() });
    assert!(e.starts_with("post_tune.max_yaw_rate_rad_s:"), "{e}");
    let cfg = PostTuneConfig { max_lat_accel_mps2: f64::INFINITY, ..Default::default() };
    assert!(cfg.validate().is_err() && post_tune(&zigzag(), None, &cfg, DT) == zigzag());
    let e = err(PostTuneConfig { lead_headway_s: -0.5, ..Default::default() });
    assert!(e.starts_with("post_tune.lead_headway_s:") && e.contains(">= 0"), "{e}");
    let e = err(PostTuneConfig { lead_corridor_m: 0.0, ..Default::default() });
    assert!(e.starts_with("post_tune.lead_corridor_m:") && e.contains("> 0"), "{e}");
    let e = err(PostTuneConfig { lead_max_decel_mps2: f64::NAN, ..Default::default() });
    assert!(e.starts_with("post_tune.lead_max_decel_mps2:"), "{e}");
    let e = err(PostTuneConfig { road_margin_m: -1.0, ..Default::default() });
    assert!(e.starts_with("post_tune.road_margin_m:") && e.contains(">= 0"), "{e}");
}

/// A lane centre drawn as the models' rasters draw it: 2 m pixels, 255 where the pixel centre
/// lies within half a pixel of the line y = c (ego-frame metres), else 0; 64 × 32 pixels with
/// the ego at row 56, column 16 (x ∈ [−14, 112] m, y ∈ [−31, 32] m).
fn binary_lane(c: f64) -> Vec<f32> {
    (0..64 * 32).map(|k| ((((16 - (k % 32) as i64) as f64) * 2.0 - c).abs() <= 1.0) as u8 as f32).collect()
}
fn coarse(data: &[f32]) -> LaneMap<'_> {
    LaneMap { data, height: 64, width: 32, meters_per_pixel: 2.0, ego_row: 56, ego_col: 16 }
}

#[test]
fn a_whole_pixel_lane_moves_a_plan_only_past_half_a_pixel() {
    let cfg = PostTuneConfig::default();
    assert_eq!(cfg.anchor_tolerance_px, 0.5);
    let lateral = |c: f64, y: f64| {
        let raw: Vec<Pose> = (1..=8).map(|i| pose(5.0 * i as f64, y, 0.0)).collect();
        post_tune(&raw, Some(&coarse(&binary_lane(c))), &cfg, DT)
    };
    // The line at 0.0, 0.4 and 0.8 m lights the same pixel column (y = 0): the plan at y = 0
    // is inside that pixel, where the line may be, and stays; with no band, the anchor would
    // be the pixel's centre whatever the line's true place.
    for c in [0.0, 0.4, 0.8] {
        let out = lateral(c, 0.0);
        assert!(out.iter().all(|p| p.y.abs() < 0.05), "line at {c} m: {out:?}");
    }
    let out = lateral(0.0, 0.6);
    assert!(out.iter().all(|p| (p.y - 0.6).abs() < 0.05), "0.6 m off the lit pixel's centre stays: {out:?}");
    // 3 m off, the plan moves into the lit pixel (within 1 m of its centre), and not past it.
    let out = lateral(0.0, 3.0);
    assert!(out.iter().all(|p| p.y > 0.0 && p.y < 1.2), "{out:?}");
    // The band at 0 is the old rule: the far waypoints go onto the pixel's centre.
    let old = PostTuneConfig { anchor_tolerance_px: 0.0, ..cfg.clone() };
    let raw: Vec<Pose> = (1..=8).map(|i| pose(5.0 * i as f64, 0.6, 0.0)).collect();
    let out = post_tune(&raw, Some(&coarse(&binary_lane(0.0))), &old, DT);
    assert!(out[7].y.abs() < 0.1, "{out:?}");
    // And the result is a fixed point.
    let once = lateral(0.0, 3.0);
    let twice = post_tune(&once, Some(&coarse(&binary_lane(0.0))), &cfg, DT);
    assert!(max_shift(&once, &twice) < 1e-12, "{once:?} → {twice:?}");
}

// The lead guard (lead.rs), on the models' raster: 64 x 32 at 2 m/px, the ego at (56, 16).
fn raster_spec() -> RasterSpec {
    crate::spec::models_raster()
}
/// A raster with a 3 x 1 pixel car (6 x 2 m) centred at ego-frame (x, y) for each car given,
/// in the frame of the raster.
fn cars(spec: &RasterSpec, at: &[(f64, f64)]) -> Vec<u8> {
    let mut r = vec![0u8; spec.bytes()];
    let ch = spec.channel(VEHICLE_CHANNEL).expect("vehicles");
    for &(x, y) in at {
        let (row, col) = ((56.0 - x / 2.0).round() as i64, (16.0 - y / 2.0).round() as i64);
        for dr in -1..=1 {
            let (rr, cc) = (row + dr, col);
            if (0..64).contains(&rr) && (0..32).contains(&cc) {
                r[ch * spec.plane() + rr as usize * 32 + cc as usize] = 255;
            }
        }
    }
    r
}
/// Neither guard: the paper's post-tuning alone.
fn unguarded() -> PostTuneConfig {
    PostTuneConfig { lead_guard: false, road_guard: false, ..PostTuneConfig::default() }
}
/// The lead guard alone.
fn guard() -> PostTuneConfig {
    PostTuneConfig { lead_guard: true, ..unguarded() }
}
/// Four history frames 0.5 s apart of an ego driving straight at `v` m/s behind a car that
/// drives at `lead_v` m/s and is at `x_now` m ahead now; poses in the current ego frame.
fn following(spec: &RasterSpec, v: f64, lead_v: f64, x_now: f64) -> (Vec<Vec<u8>>, Vec<[f64; 3]>) {
    (0..4)
        .map(|k| {
            let t = -0.5 * (3 - k) as f64;
            let ego_x = v * t;
            (cars(spec, &[(x_now + lead_v * t - ego_x, 0.0)]), [ego_x, 0.0, 0.0])
        })
        .unzip()
}
fn tracks_of(spec: &RasterSpec, frames: &[Vec<u8>], poses: &[[f64; 3]], v: f64) -> Vec<Track> {
    let history: Vec<(&[u8], [f64; 3])> = frames.iter().map(Vec::as_slice).zip(poses.iter().copied()).collect();
    tracks(&history, spec, DT, v, &guard())
}
fn among(raw: &[Pose], tracks: Vec<Track>, speed: f64, cfg: &PostTuneConfig) -> Vec<Pose> {
    let traffic = Traffic { tracks: &tracks, ego_length_m: 5.0, ego_speed: speed, ..Traffic::default() };
    post_tune_among(raw, None, &traffic, cfg, DT)
}
fn cruise(v: f64) -> Vec<Pose> {
    (1..=8).map(|i| pose(v * DT * i as f64, 0.0, 0.0)).collect()
}

#[test]
fn blobs_are_found_where_the_cars_are() {
    let spec = raster_spec();
    let mut b = vehicle_blobs(&cars(&spec, &[(20.0, 0.0), (40.0, 4.0)]), &spec);
    b.sort_by(|p, q| p[0].total_cmp(&q[0]));
    assert_eq!(b.len(), 2, "{b:?}");
    assert!((b[0][0] - 20.0).abs() < 1e-9 && b[0][1].abs() < 1e-9, "{b:?}");
    assert!((b[1][0] - 40.0).abs() < 1e-9 && (b[1][1] - 4.0).abs() < 1e-9, "{b:?}");
    // A raster of the wrong size, or without a vehicles channel, has none.
    assert!(vehicle_blobs(&[0u8; 10], &spec).is_empty());
    let mut other = spec.clone();
    other.channels[3] = "cars".into();
    assert!(vehicle_blobs(&cars(&spec, &[(20.0, 0.0)]), &other).is_empty());
}

#[test]
fn a_track_gets_its_velocity_from_the_history() {
    let spec = raster_spec();
    // The ego at 20 m/s, a car 24 m ahead at 12 m/s: 8 m/s slower, closing.
    let (frames, poses) = following(&spec, 20.0, 12.0, 24.0);
    let t = tracks_of(&spec, &frames, &poses, 20.0);
    assert_eq!(t.len(), 1, "{t:?}");
    assert!((t[0].vx - 12.0).abs() < 1.5 && t[0].vy.abs() < 0.5, "{t:?}");
    assert!((t[0].x - 24.0).abs() < 2.0, "{t:?}");
    // Seen only now, a car is taken to move as the ego does.
    let alone = tracks_of(&spec, &frames[3..], &poses[3..], 20.0);
    assert_eq!((alone[0].vx, alone[0].vy), (20.0, 0.0), "{alone:?}");
}

#[test]
fn the_guard_stops_a_plan_behind_a_stopped_car() {
    // 10 m/s straight at a stopped car 30 m ahead: the raw plan drives 40 m, through it; braking
    // at lead_max_decel_mps2 (3 m/s²) stops the car in 16.7 m.
    let raw = cruise(10.0);
    let stopped = vec![Track { x: 30.0, y: 0.0, vx: 0.0, vy: 0.0 }];
    let out = among(&raw, stopped.clone(), 10.0, &guard());
    let limit = 30.0 - 5.0 - guard().lead_standstill_m;
    assert!(out.iter().all(|p| p.x <= limit + 0.05), "{out:?}");
    assert!(out.iter().all(|p| p.y.abs() < 1e-6), "{out:?}");
    // s is monotone: the car does not back up.
    assert!(out.windows(2).all(|w| w[1].x >= w[0].x - 1e-9), "{out:?}");
    // The guard off, or the car in the next lane (4 m to the left): the plan comes back as it was.
    let off = among(&raw, stopped, 10.0, &unguarded());
    let aside = among(&raw, vec![Track { x: 30.0, y: 4.0, vx: 0.0, vy: 0.0 }], 10.0, &guard());
    // Too fast to stop in the gap at that braking (15 m/s needs 37.5 m), it brakes that hard and
    // no harder, and so still reaches the car: the guard does not brake past its bound.
    let late = among(&cruise(15.0), vec![Track { x: 30.0, y: 0.0, vx: 0.0, vy: 0.0 }], 15.0, &guard());
    let v1 = late[0].x / DT;
    assert!(v1 >= 15.0 - guard().lead_max_decel_mps2 * DT - 0.1 && late[7].x > limit, "{late:?}");
    assert!(max_shift(&off, &raw) < 1e-6 && max_shift(&aside, &raw) < 1e-6, "{off:?} {aside:?}");
}

#[test]
fn the_guard_keeps_a_gap_to_a_slower_car_and_leaves_a_faster_one() {
    let raw = cruise(20.0);
    // 10 m/s faster, 30 m behind (23.5 m between bumpers less the standstill gap): braking at
    // 3 m/s² sheds the difference in 16.7 m.
    let slower = among(&raw, vec![Track { x: 30.0, y: 0.0, vx: 10.0, vy: 0.0 }], 20.0, &guard());
    // At every waypoint the ego stays behind the car's bumper with the standstill gap.
    for (i, p) in slower.iter().enumerate() {
        let lead = 30.0 + 10.0 * DT * (i + 1) as f64;
        assert!(p.x <= lead - 5.0 - guard().lead_standstill_m + 0.05, "waypoint {i}: {} against {lead}", p.x);
    }
    // Its braking is bounded: no step slows by more than lead_max_decel_mps2 (or the
    // tuner's own bound) allows, from the current speed.
    let mut prev = (0.0, 20.0);
    for p in &slower {
        let v = (p.x - prev.0) / DT;
        assert!(prev.1 - v <= guard().max_long_accel_mps2 * DT + 1e-6, "{slower:?}");
        prev = (p.x, v);
    }
    let faster = among(&raw, vec![Track { x: 30.0, y: 0.0, vx: 30.0, vy: 0.0 }], 20.0, &guard());
    assert!(max_shift(&faster, &raw) < 1e-6, "{faster:?}");
}

#[test]
fn a_guarded_plan_passes_a_second_time_unchanged() {
    let lanes = ridge(|_, y| y);
    let cases = [
        (cruise(15.0), Track { x: 30.0, y: 0.0, vx: 0.0, vy: 0.0 }, 15.0),
        (drive(18.0, 0.5, 0.01), Track { x: 25.0, y: 0.5, vx: 8.0, vy: 0.0 }, 18.0),
    ];
    for (raw, track, speed) in cases {
        let traffic = Traffic { tracks: &[track], ego_length_m: 5.0, ego_speed: speed, ..Traffic::default() };
        let once = post_tune_among(&raw, Some(&map(&lanes)), &traffic, &guard(), DT);
        let twice = post_tune_among(&once, Some(&map(&lanes)), &traffic, &guard(), DT);
        assert!(max_shift(&once, &raw) > 1.0, "the guard did nothing: {once:?}");
        assert!(max_shift(&once, &twice) < 1e-6, "{once:?}\n{twice:?}");
    }
}

#[test]
fn the_guard_holds_a_lane_change_back_with_the_car() {
    // A lane change to the left (4 m, an S over 40 m) behind a stopped car: the held-back
    // waypoints take the path's offset at their new arc lengths, so the plan does not step
    // sideways in the few metres left.
    let side = |x: f64| {
        let u = (x / 40.0).clamp(0.0, 1.0);
        4.0 * u * u * (3.0 - 2.0 * u)
    };
    let raw: Vec<Pose> = (1..=8).map(|i| pose(5.0 * i as f64, side(5.0 * i as f64), 0.0)).collect();
    let out = among(&raw, vec![Track { x: 25.0, y: 1.0, vx: 0.0, vy: 0.0 }], 10.0, &guard());
    assert!(out[7].x < 0.5 * raw[7].x, "the guard did nothing: {out:?}");
    for p in &out {
        assert!((p.y - side(p.x)).abs() < 0.3, "{out:?}");
    }
}

/// A drivable plane on the models' raster grid (2 m pixels, ego at row 56, column 16): 1 where
/// `on(x, y)` holds at the pixel centre (ego-frame metres), else 0.
fn road(on: impl Fn(f64, f64) -> bool) -> Vec<f32> {
    (0..64 * 32)
        .map(|k| if on((56.0 - (k / 32) as f64) * 2.0, (16.0 - (k % 32) as f64) * 2.0) { 1.0 } else { 0.0 })
        .collect()
}
/// The road guard alone.
fn road_guard() -> PostTuneConfig {
    PostTuneConfig { road_guard: true, ..unguarded() }
}
fn on_road(raw: &[Pose], plane: &[f32], speed: f64, cfg: &PostTuneConfig) -> Vec<Pose> {
    let traffic = Traffic {
        ego_length_m: 5.0,
        ego_width_m: 2.0,
        ego_speed: speed,
        road: Some(LaneMap::on_raster(plane, &raster_spec())),
        ..Traffic::default()
    };
    post_tune_among(raw, None, &traffic, cfg, DT)
}

#[test]
fn the_road_guard_stops_a_plan_short_of_the_road_end() {
    // 10 m/s straight along a 12 m wide road that ends 30 m ahead (its last pixel centres at
    // x = 30): the raw plan drives 40 m, off its end.
    let ends = road(|x, y| x <= 30.0 && y.abs() <= 6.0);
    let raw = cruise(10.0);
    let out = on_road(&raw, &ends, 10.0, &road_guard());
    // The front bumper (2.5 m ahead of the centre) stays road_margin_m short of where a corner
    // leaves the road; the pixels say where that is to within one (the last lit centre at 30 m,
    // the next unlit at 32 m).
    let limit = 32.0 - 2.5 - road_guard().road_margin_m;
    assert!(out.iter().all(|p| p.x <= limit + 0.05 && p.y.abs() < 1e-6), "{out:?}");
    assert!(out[7].x > limit - 4.0, "stopped far short: {out:?}");
    assert!(out.windows(2).all(|w| w[1].x >= w[0].x - 1e-9), "{out:?}");
    // Braking within lead_max_decel_mps2 from the current speed (the follower's bound; the
    // tuner's own smoothing may spread it, never sharpen it past max_long_accel_mps2).
    let mut prev = (0.0, 10.0);
    for p in &out {
        let v = (p.x - prev.0) / DT;
        assert!(prev.1 - v <= road_guard().max_long_accel_mps2 * DT + 1e-6, "{out:?}");
        prev = (p.x, v);
    }
    assert!(out[0].x / DT >= 10.0 - road_guard().lead_max_decel_mps2 * DT - 0.1, "{out:?}");
    // The guard off, a road that goes on, or no drivable channel: the plan comes back as it was.
    let off = on_road(&raw, &ends, 10.0, &unguarded());
    let goes_on = on_road(&raw, &road(|_, y| y.abs() <= 6.0), 10.0, &road_guard());
    let blind = among(&raw, Vec::new(), 10.0, &road_guard());
    for other in [&off, &goes_on, &blind] {
        assert!(max_shift(other, &raw) < 1e-6, "{other:?}");
    }
}

#[test]
fn the_road_guard_stops_a_plan_whose_corner_leaves_a_curving_road() {
    // The road bends right (y = −x²/60 at its centre, 8 m wide) and the plan goes straight on:
    // its left front corner leaves the road where the centre has moved 4 m − 1 m = 3 m right,
    // at x ≈ 13.4 m less the pixels' slack. The guard stops the plan before that.
    let bends = road(|x, y| (y + x * x / 60.0).abs() <= 4.0);
    let raw = cruise(10.0);
    let out = on_road(&raw, &bends, 10.0, &road_guard());
    assert!(out[7].x < 20.0, "did not stop: {out:?}");
    assert!(out.windows(2).all(|w| w[1].x >= w[0].x - 1e-9), "{out:?}");
}

#[test]
fn a_car_already_off_the_road_is_left_alone() {
    // The road begins 10 m ahead: the ego is off it now, and stopping it there would strand it.
    let ahead = road(|x, y| x >= 10.0 && y.abs() <= 6.0);
    let raw = cruise(10.0);
    assert!(max_shift(&on_road(&raw, &ahead, 10.0, &road_guard()), &raw) < 1e-6);
}

#[test]
fn a_road_guarded_plan_passes_a_second_time_unchanged() {
    let ends = road(|x, y| x <= 30.0 && y.abs() <= 6.0);
    let cfg = PostTuneConfig { lead_guard: true, ..road_guard() };
    for (raw, speed) in [(cruise(10.0), 10.0), (drive(12.0, 0.5, 0.01), 12.0)] {
        let once = on_road(&raw, &ends, speed, &cfg);
        let twice = on_road(&once, &ends, speed, &cfg);
        assert!(max_shift(&once, &raw) > 1.0, "the guard did nothing: {once:?}");
        assert!(max_shift(&once, &twice) < 1e-6, "{once:?}\n{twice:?}");
    }
}

#[test]
fn the_report_names_the_guard_that_held_the_plan_back() {
    let report = |raw: &[Pose], tracks: Vec<Track>, plane: &[f32], cfg: &PostTuneConfig| {
        let traffic = Traffic {
            tracks: &tracks,
            ego_length_m: 5.0,
            ego_width_m: 2.0,
            ego_speed: 10.0,
            road: Some(LaneMap::on_raster(plane, &raster_spec())),
        };
        post_tune_guarded(raw, None, &traffic, cfg, DT).1
    };
    let both = PostTuneConfig { lead_guard: true, road_guard: true, ..unguarded() };
    let (open, ends) = (road(|_, y| y.abs() <= 6.0), road(|x, y| x <= 30.0 && y.abs() <= 6.0));
    let stopped = || vec![Track { x: 30.0, y: 0.0, vx: 0.0, vy: 0.0 }];
    let raw = cruise(10.0);
    assert_eq!(report(&raw, stopped(), &open, &both), Guarded { lead: true, road: false });
    assert_eq!(report(&raw, Vec::new(), &ends, &both), Guarded { lead: false, road: true });
    assert_eq!(report(&raw, Vec::new(), &open, &both), Guarded::default());
    // The guards off: nothing held back, whatever is in the way.
    assert_eq!(report(&raw, stopped(), &ends, &unguarded()), Guarded::default());
    // A plan that stops short of everything by itself is not counted.
    assert_eq!(report(&cruise(2.0), stopped(), &ends, &both), Guarded::default());
}

#[test]
fn the_lane_follower_keeps_a_plan_on_a_curving_road_instead_of_stopping_it() {
    // The road of the curving-road test (8 m wide, bending right, y = −x²/60 at its centre), its
    // lane centre drawn as the models' rasters draw it; the plan goes straight on at 10 m/s.
    let centre = |x: f64| -x * x / 60.0;
    let (bends, lane) = (road(|x, y| (y - centre(x)).abs() <= 4.0), road(|x, y| (y - centre(x)).abs() <= 1.0));
    let raw = cruise(10.0);
    let cfg = PostTuneConfig { road_follow_lane: true, ..road_guard() };
    let lanes = LaneMap::on_raster(&lane, &raster_spec());
    let traffic = Traffic {
        ego_length_m: 5.0,
        ego_width_m: 2.0,
        ego_speed: 10.0,
        road: Some(LaneMap::on_raster(&bends, &raster_spec())),
        ..Traffic::default()
    };
    let (out, guarded) = post_tune_guarded(&raw, Some(&lanes), &traffic, &cfg, DT);
    assert!(guarded.road, "the road guard did not act");
    // It follows the bend, within the 2 m pixels' slack of the lane centre, and drives on.
    for p in &out {
        assert!((p.y - centre(p.x)).abs() < 1.5, "off the lane: {out:?}");
    }
    let driven = out.iter().fold((0.0, [0.0, 0.0]), |(d, q), p| (d + (p.x - q[0]).hypot(p.y - q[1]), [p.x, p.y])).0;
    assert!(driven > 30.0, "stopped: {out:?}");
    // Without the follower the same plan is stopped before the bend takes it off the road.
    let (stopped, _) = post_tune_guarded(&raw, Some(&lanes), &traffic, &road_guard(), DT);
    assert!(stopped[7].x < 20.0, "{stopped:?}");
    // A plan that stays on the road is left to the model: a straight road, the same plan.
    let straight = road(|_, y| y.abs() <= 4.0);
    let on = Traffic { road: Some(LaneMap::on_raster(&straight, &raster_spec())), ..traffic.clone() };
    let (kept, g) = post_tune_guarded(&raw, Some(&lanes), &on, &cfg, DT);
    assert!(!g.road && max_shift(&kept, &post_tune_among(&raw, Some(&lanes), &on, &road_guard(), DT)) < 1e-9);
    // Post-tuning the followed plan again changes it no more than the tuner's settling tolerance.
    let (twice, _) = post_tune_guarded(&out, Some(&lanes), &traffic, &cfg, DT);
    assert!(max_shift(&out, &twice) < 0.1, "{out:?}\n{twice:?}");
}
