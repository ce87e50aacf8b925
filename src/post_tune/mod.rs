//! Trajectory post-tuning (paper §3.3): lane anchors by gradient ascent on the lane-centre
//! likelihood map P, least squares on the Frenet offset ℓ (Eq. post-lat) and on the arc length s
//! (Eq. post-long), then yaw recomputed from (x, y) under a rate limit.
//!
//! The tuner is a projection: post-tuning a post-tuned trajectory returns it unchanged
//! (tests/properties.rs). The paper's Eq. post-lat and post-long penalise the first and second
//! differences of ℓ and s; a penalised solve is not a projection (a second pass smooths again,
//! 0.31 m on a hard-braking path), so here the penalties are turned into bounds: the nearest
//! offsets, arc lengths and yaws (in least squares) whose second differences, from the fixed
//! start, stay within an acceleration bound (lateral, longitudinal, yaw) times dt². A path that
//! meets the bounds comes back as it is; one that does not is moved onto them, and a second
//! pass finds it there. Each such solve is a small convex QP, solved exactly by a dual
//! active-set method (`qp::project`). Each waypoint's correction is bounded too (laterally by
//! anchor_max_offset_m, along the path by max_long_shift_m and its raw steps); where the
//! acceleration bound cannot be met within that, ℓ is left as it is and s is only made
//! monotone. The first-difference penalties have no counterpart: they
//! would bound the speed along the path (the paper's w_s,1 > 0 slows the car) and the drift
//! across the reference, neither of which is the tuner's to change.
//!
//! Reference line: the Frenet frame of the path itself gives ℓ = 0 everywhere, which hides a
//! zig-zag. The frame is instead taken from a least-squares quadratic r(τ) = a₁τ + a₂τ² fitted
//! to the waypoints, with τ the cumulative arc length normalised to [0, 1] and no constant
//! term, so the curve passes through the fixed start (0, 0) and ℓ₀ = s₀ = 0. A quadratic
//! follows constant-curvature turns closely but cannot follow alternating wiggles, so they show
//! up in ℓ. With fewer than three waypoints, or when the quadratic has a cusp, the
//! least-squares straight line through the start (the chord) is used. Beyond τ ∈ [0, 1] the
//! reference continues along its end tangents; it is sampled as a dense polyline for projection.
//! The frame depends on the points it is fitted to, so one refinement of a path is not yet a
//! fixed point: the refinement is repeated on its own result until it leaves the points in
//! place (`settle`), and a path that does not settle keeps its raw positions.
//!
//! The lane: after the smoothing, each waypoint looks for a lane centre along its normal. A
//! centre found within anchor_max_offset_m is the anchor; one that lies at or beyond it (a
//! straight plan drifting off a curving or merging lane) gives an anchor at anchor_max_offset_m
//! toward it, where P there is at least anchor_min_likelihood, and the next refinement, starting
//! nearer, finds it nearer. The anchor is not the ridge itself but the near edge of a band of
//! anchor_tolerance_px pixels around it: the models' rasters draw the lane centre as whole
//! pixels (2 m), which say where the centre is only to within half a pixel, and a waypoint
//! already inside that band is its own anchor. Pulling onto the lit pixel's centre instead moved
//! the plan by up to a metre whenever the grid shifted under the car, tick by tick (the weaving
//! and the yaw-acceleration failures of the closed loop). An anchored waypoint moves to its anchor, as far as the lateral
//! bound allows and not past it. The other waypoints yield: they keep their offsets in least
//! squares with a small weight against the anchored ones, so they follow the anchored
//! neighbours where the lateral bound ties them together (each by at most
//! anchor_max_offset_m) instead of holding them off their lanes. There is no weight trading a
//! lane centre against the path it anchors: every pass would strike that compromise again.
//! Each refinement moves a waypoint laterally by at most anchor_max_offset_m from its input;
//! over the passes of `settle` a waypoint goes as far as the lane centre it climbs to and not
//! past it, so the total is bounded by the distance to that centre (and by MAX_PASSES times
//! anchor_max_offset_m), not by anchor_max_offset_m from the raw path. A bound relative to the
//! raw path would not be idempotent: a path held at it would be moved on by the next call,
//! whose raw path it is.
//!
//! Paths shorter than 1 cm (a stationary car) keep their positions. A car cannot turn in place:
//! where the span around a waypoint is under 20 cm its heading is held from the step before
//! (the start yaw 0 for a car that has not moved yet), and the longitudinal smoothing moves a
//! waypoint by at most the mean of its two raw steps, so a stopped car does not creep. The yaw
//! takes one gear for the whole trajectory, forward or backing up, whichever is nearer the
//! input yaw.

use std::f64::consts::{PI, TAU};

mod config;
mod follow;
mod lead;
mod map;
mod qp;
mod reference;
pub use config::PostTuneConfig;
pub use lead::{tracks, vehicle_blobs, Track, VEHICLE_CHANNEL};
pub use map::{drivable_area, lane_likelihood, LaneMap, DRIVABLE_CHANNEL};
use qp::{box_rows, diff_rows, project};
use reference::Reference;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

type P2 = [f64; 2];
/// Shorter paths (m) count as stationary.
const MIN_LEN_M: f64 = 0.01;
/// Over a shorter heading span (m) the heading is held: the direction of a few centimetres of
/// motion is noise, and would turn with every millimetre a second pass moves the points.
const MIN_HEADING_SPAN_M: f64 = 0.2;

/// Post-tunes a raw trajectory; returns exactly `raw.len()` poses, all finite.
///
/// If any input value is non-finite, `dt` is not a positive finite number, `cfg` fails
/// validation, tuning is disabled or the solve fails, the raw poses are returned with each
/// non-finite component replaced by that component of the previous returned pose (the start
/// pose (0, 0, 0) for the first), i.e. the trajectory holds its last finite value.
pub fn post_tune(raw: &[Pose], lane: Option<&LaneMap<'_>>, cfg: &PostTuneConfig, dt: f64) -> Vec<Pose> {
    post_tune_among(raw, lane, &Traffic::default(), cfg, dt)
}

/// What the lead and road guards bound a plan against: the other road users, the drivable
/// area, and the ego's size and speed.
#[derive(Debug, Clone, Default)]
pub struct Traffic<'a> {
    pub tracks: &'a [Track],
    pub ego_length_m: f64,
    pub ego_width_m: f64,
    /// The ego's speed now (m/s), from which the guard's braking is bounded.
    pub ego_speed: f64,
    /// The current raster's drivable channel in [0, 1] ([`drivable_area`]), for the road guard.
    pub road: Option<LaneMap<'a>>,
}

/// Which guards held a plan back: a guard is set when its bound moved at least one waypoint
/// to a shorter arc length than the refinement's input had (the obstacle the follower kept its
/// gap to at that waypoint's time was a track, or the road's end); `road` also when the lane
/// follower moved the plan onto its lane.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Guarded {
    pub lead: bool,
    pub road: bool,
}

impl Guarded {
    fn or(self, o: Guarded) -> Guarded {
        Guarded { lead: self.lead || o.lead, road: self.road || o.road }
    }
}

/// [`post_tune`] with the guards' traffic (used where `cfg.lead_guard` or `cfg.road_guard` is on).
pub fn post_tune_among(
    raw: &[Pose],
    lane: Option<&LaneMap<'_>>,
    traffic: &Traffic,
    cfg: &PostTuneConfig,
    dt: f64,
) -> Vec<Pose> {
    post_tune_guarded(raw, lane, traffic, cfg, dt).0
}

/// [`post_tune_among`], and which guards held the plan back (none where the raw poses are
/// returned).
pub fn post_tune_guarded(
    raw: &[Pose],
    lane: Option<&LaneMap<'_>>,
    traffic: &Traffic,
    cfg: &PostTuneConfig,
    dt: f64,
) -> (Vec<Pose>, Guarded) {
    let finite = |p: &Pose| p.x.is_finite() && p.y.is_finite() && p.yaw.is_finite();
    let ok = !raw.is_empty() && cfg.enabled && cfg.validate().is_ok() && dt.is_finite() && dt > 0.0;
    if ok && raw.iter().all(finite) {
        if let Some((out, guarded)) = tune(raw, lane.filter(|m| m.usable()), traffic, cfg, dt) {
            if out.len() == raw.len() && out.iter().all(finite) {
                return (out, guarded);
            }
        }
    }
    let pick = |v: f64, prev: f64| if v.is_finite() { v } else { prev };
    let mut prev = Pose { x: 0.0, y: 0.0, yaw: 0.0 };
    let held = raw
        .iter()
        .map(|p| {
            prev = Pose { x: pick(p.x, prev.x), y: pick(p.y, prev.y), yaw: pick(p.yaw, prev.yaw) };
            prev
        })
        .collect();
    (held, Guarded::default())
}

fn tune(
    raw: &[Pose],
    lane: Option<&LaneMap<'_>>,
    traffic: &Traffic,
    cfg: &PostTuneConfig,
    dt: f64,
) -> Option<(Vec<Pose>, Guarded)> {
    let mut pts: Vec<P2> = raw.iter().map(|p| [p.x, p.y]).collect();
    // The road guard's lane follower moves a path that would leave the road onto its lane first.
    let followed = match lane.filter(|_| cfg.road_guard && cfg.road_follow_lane) {
        Some(m) => follow::onto_lane(&pts, m, traffic),
        None => None,
    };
    let on_lane = followed.is_some();
    if let Some(f) = followed {
        pts = f;
    }
    let (moved, guarded) = settle(&pts, lane, traffic, cfg, dt).unwrap_or((pts, Guarded::default()));
    let guarded = guarded.or(Guarded { lead: false, road: on_lane });
    let yaw = refine_yaw(&moved, raw, cfg, dt)?;
    Some((moved.iter().zip(yaw).map(|(p, yaw)| Pose { x: p[0], y: p[1], yaw }).collect(), guarded))
}

/// Weight of an unanchored waypoint's offset against an anchored one's in the lane step: it
/// yields to its anchored neighbours (within anchor_max_offset_m) where the lateral bound ties
/// them together, rather than holding them off their lanes.
const YIELD_WEIGHT: f64 = 1e-2;

/// Most refinements per trajectory (see [`settle`]).
const MAX_PASSES: usize = 8;

/// Movement (m) below which a refinement counts as leaving the points where they are. It
/// does not loosen idempotence (a second call repeats the last refinement and returns the same
/// points exactly); it is the centimetre jitter of a sub-pixel lane centre on a coarse raster
/// (2 m pixels) that a tighter tolerance would turn into a path that never settles.
const SETTLED_M: f64 = 0.05;

/// The refined points: the first points that a refinement leaves where they are, refining the
/// raw points, then the result, and so on. Each refinement fits its reference line to its own
/// input, and the bounds are stated in that frame; the frame fitted to the raw points is not
/// the one a second pass fits to the refined ones, so a single refinement is not yet a fixed
/// point. Returning only a point that has been refined once more and not moved (by more than
/// [`SETTLED_M`]) makes the tuner idempotent: a second pass repeats that last refinement.
/// `None` (keep the raw points) where the path has no reference or does not settle within
/// [`MAX_PASSES`] refinements. With the points, which guards held them back in any pass.
fn settle(
    pts: &[P2],
    lane: Option<&LaneMap<'_>>,
    traffic: &Traffic,
    cfg: &PostTuneConfig,
    dt: f64,
) -> Option<(Vec<P2>, Guarded)> {
    let mut cur = pts.to_vec();
    let mut guarded = Guarded::default();
    for _ in 0..MAX_PASSES {
        let (next, g) = refine_xy(&cur, &Reference::fit(&cur)?, lane, traffic, cfg, dt);
        guarded = guarded.or(g);
        let moved = cur.iter().zip(&next).map(|(p, q)| (p[0] - q[0]).hypot(p[1] - q[1])).fold(0.0, f64::max);
        if moved <= SETTLED_M {
            return Some((cur, guarded));
        }
        cur = next;
    }
    None
}

/// One refinement of the points in the frame `r`: (1) the offsets ℓ and arc lengths s are
/// projected onto their bounds (kept where the bounds cannot be met near the input), then (2)
/// anchored waypoints move toward their lane centres as far as the lateral bound allows, every
/// other offset held where (1) left it.
fn refine_xy(
    pts: &[P2],
    r: &Reference,
    lane: Option<&LaneMap<'_>>,
    traffic: &Traffic,
    cfg: &PostTuneConfig,
    dt: f64,
) -> (Vec<P2>, Guarded) {
    let n = pts.len();
    let frames: Vec<(f64, f64, P2)> = pts.iter().map(|&p| r.project(p)).collect();
    let (s_raw, l_raw): (Vec<f64>, Vec<f64>) = frames.iter().map(|f| (f.0, f.1)).unzip();
    let ones = vec![1.0; n];
    // Eq. post-lat with its D₂ penalty as a bound: the nearest offsets whose second differences
    // from the fixed start ℓ₀ = 0 stay within max_lat_accel_mps2 * dt², each within
    // anchor_max_offset_m of the input. The bound is on the refined offset ℓ + Δℓ, not on Δℓ as
    // in the paper's literal form, which would leave a raw zig-zag in place.
    let c_l = cfg.max_lat_accel_mps2 * dt * dt;
    let lim = cfg.anchor_max_offset_m;
    let mut lat = diff_rows(n, 2, -c_l, c_l);
    let lat_bounds = lat.len();
    lat.extend(box_rows(n, |i| (l_raw[i] - lim, l_raw[i] + lim)));
    let l_smooth = project(&l_raw, &ones, &lat).unwrap_or_else(|| l_raw.clone());
    // Eq. post-long likewise, with s₀ = 0 fixed and s monotone (the car does not reverse); each
    // waypoint moves by at most max_long_shift_m and the mean of its raw steps, so a stopped car
    // does not creep. Where the acceleration bound cannot be met within the shift bound, s is
    // only made monotone, within the shift bound if it can be. The lead guard's caps bound s
    // from above in every case, past the shift bound where they must (they never decrease, so
    // monotone s can meet them all).
    let tangent = |p: P2| {
        let (s, l, n) = r.project(p);
        (s, l, [n[1], -n[0]])
    };
    let road_end =
        if cfg.road_guard { traffic.road.as_ref().and_then(|m| lead::road_end(m, pts, traffic, r)) } else { None };
    let (cap, by) = lead::caps(traffic, road_end, &s_raw, &l_raw, tangent, cfg, dt);
    let c_s = cfg.max_long_accel_mps2 * dt * dt;
    let mut long = diff_rows(n, 2, -c_s, c_s);
    let accel = long.len();
    long.extend(diff_rows(n, 1, 0.0, f64::INFINITY));
    let mono = long.len();
    let step = |i: usize| (s_raw[i] - if i == 0 { 0.0 } else { s_raw[i - 1] }).abs();
    long.extend(box_rows(n, |i| {
        let local = if i + 1 < n { 0.5 * (step(i) + step(i + 1)) } else { step(i) };
        let b = cfg.max_long_shift_m.min(local);
        ((s_raw[i] - b).min(cap[i]), (s_raw[i] + b).min(cap[i]))
    }));
    let s_new = [&long[..], &long[accel..], &long[accel..mono]]
        .iter()
        .find_map(|rows| project(&s_raw, &ones, rows))
        .unwrap_or_else(|| s_raw.iter().zip(&cap).map(|(s, c)| s.min(*c)).collect());
    let place = |i: usize, s2: f64, l2: f64| {
        let ((q0, n0), (q1, n1), l, p) = (r.frame(s_raw[i]), r.frame(s2), l_raw[i], pts[i]);
        // As a displacement of the raw point, so Δs = Δℓ = 0 returns it exactly.
        let d = |k: usize| q1[k] - q0[k] + l2 * n1[k] - l * n0[k];
        [p[0] + d(0), p[1] + d(1)]
    };
    // A waypoint the lead guard holds back stays on the path: its offset becomes the path's at
    // its new arc length, not the one it had farther on (a lane change would otherwise be made
    // in the few metres left before a stop).
    let held = |i: usize| cap[i] < s_raw[i] && s_new[i] < s_raw[i];
    let held_by = |o: lead::Obstacle| (0..n).any(|i| held(i) && by[i] == Some(o));
    let guarded = Guarded { lead: held_by(lead::Obstacle::Track), road: held_by(lead::Obstacle::RoadEnd) };
    let l_smooth: Vec<f64> =
        (0..n).map(|i| if held(i) { lead::offset_at(&s_raw, &l_smooth, s_new[i]) } else { l_smooth[i] }).collect();
    let smooth: Vec<P2> = (0..n).map(|i| place(i, s_new[i], l_smooth[i])).collect();
    let Some(m) = lane else { return (smooth, guarded) };
    // (2) The lane: anchors searched from the smoothed points. An anchored offset moves toward
    // its lane centre and not past it, the others stay. There is no trade-off weight between
    // the lane and the path: a compromise would be struck again by every later pass.
    let anchors: Vec<Option<f64>> = (0..n).map(|i| lane_anchor(m, smooth[i], r.frame(s_new[i]).1, cfg)).collect();
    if anchors.iter().all(Option::is_none) {
        return (smooth, guarded);
    }
    let target: Vec<f64> = l_smooth.iter().zip(&anchors).map(|(l, a)| l + a.unwrap_or(0.0)).collect();
    let weight: Vec<f64> = anchors.iter().map(|a| if a.is_some() { 1.0 } else { YIELD_WEIGHT }).collect();
    lat.truncate(lat_bounds);
    lat.extend(box_rows(n, |i| match anchors[i] {
        Some(_) => (l_smooth[i].min(target[i]), l_smooth[i].max(target[i])),
        None => (l_smooth[i] - lim, l_smooth[i] + lim),
    }));
    let l_new = project(&target, &weight, &lat).unwrap_or(l_smooth);
    ((0..n).map(|i| place(i, s_new[i], l_new[i])).collect(), guarded)
}

/// Lateral offset u of the lane anchor from `p` along the unit normal `n`: the ridge of P found
/// by an ascent along the normal and refined to sub-pixel, or ±anchor_max_offset_m toward a
/// ridge at or beyond that distance; `None` where P at the anchor is below the acceptance
/// threshold.
fn lane_anchor(m: &LaneMap<'_>, p: P2, n: P2, cfg: &PostTuneConfig) -> Option<f64> {
    let f = |u: f64| m.sample(p[0] + u * n[0], p[1] + u * n[1]);
    let (lim, d) = (cfg.anchor_max_offset_m, m.meters_per_pixel);
    // Bilinear P peaks on grid lines, up to half a pixel from the centre the refinement finds,
    // so the ascent may go a pixel past the bound; stopped at its own bound, it has not found
    // the ridge.
    let reach = lim + d;
    let (mut u, mut fu, mut step) = (0.0_f64, f(0.0), cfg.anchor_step_m);
    // First the way P's slope over a pixel points, then whichever way P rises, halving the step
    // where it rises neither way, so P's scale does not set the step and the ascent ends on the
    // grid line of the local maximum itself, wherever along the normal it started (a second
    // pass starts nearer).
    let mut dir = (f(0.5 * d) - f(-0.5 * d)).signum();
    for _ in 0..cfg.anchor_steps {
        if step < 1e-3 {
            break;
        }
        let (ahead, behind) = ((u + step * dir).clamp(-reach, reach), (u - step * dir).clamp(-reach, reach));
        let (fa, fb) = (f(ahead), f(behind));
        if fa > fu {
            (u, fu) = (ahead, fa);
        } else if fb > fu {
            (u, fu, dir) = (behind, fb, -dir);
        } else {
            step *= 0.5;
        }
    }
    // Stopped at the search bound, the ascent has not found the ridge but knows which way it
    // lies: the anchor is taken at anchor_max_offset_m that way if P there is high enough.
    if u.abs() >= reach {
        let at = lim.copysign(u);
        return (f(at) >= cfg.anchor_min_likelihood && f(at) > 0.0).then_some(at);
    }
    if !(fu > 0.0 && fu >= cfg.anchor_min_likelihood) {
        return None;
    }
    // A log-parabola through samples one pixel apart recovers the sub-pixel ridge centre
    // (exact for a Gaussian profile).
    let (a, c) = (f(u - d), f(u + d));
    let den = a.ln() - 2.0 * fu.ln() + c.ln();
    if a > 1e-6 && c > 1e-6 && den < 0.0 {
        u += (0.5 * d * (a.ln() - c.ln()) / den).clamp(-d, d);
    }
    // A centre at or past the bound is taken at the bound, where P is high enough; the next
    // refinement, starting nearer, finds it nearer (see `settle`).
    if u.abs() < lim {
        // Within the ridge's uncertainty the waypoint is its own anchor; beyond it, the anchor
        // is the near edge of that band.
        let tol = cfg.anchor_tolerance_px * d;
        return Some(u.signum() * (u.abs() - tol).max(0.0));
    }
    let at = lim.copysign(u);
    (f(at) >= cfg.anchor_min_likelihood && f(at) > 0.0).then_some(at)
}

/// Yaw from finite differences of the refined points, projected onto the yaw rate and yaw
/// acceleration bounds. One gear for the whole trajectory: driving forward (yaw = heading of
/// motion) or backing up (the opposite), whichever yaw lies nearer the input yaw. Comparing
/// the projected yaws, not the raw headings, keeps a second pass in the same gear even where
/// the rate limit leaves the yaw far behind the heading.
fn refine_yaw(p: &[P2], raw: &[Pose], cfg: &PostTuneConfig, dt: f64) -> Option<Vec<f64>> {
    let n = p.len();
    let at = |i: usize| if i == 0 { [0.0, 0.0] } else { p.get(i - 1).copied().unwrap_or([0.0; 2]) };
    // Central difference inside, the last segment's heading at the end; None: no motion.
    let heading: Vec<Option<f64>> = (1..=n)
        .map(|i| {
            let (a, b) = (at(i - 1), at((i + 1).min(n)));
            let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
            (dx.hypot(dy) >= MIN_HEADING_SPAN_M).then(|| dy.atan2(dx))
        })
        .collect();
    let (rate, accel) = (cfg.max_yaw_rate_rad_s * dt, cfg.max_yaw_accel_rad_s2 * dt * dt);
    let mut rows = diff_rows(n, 1, -rate, rate);
    rows.extend(diff_rows(n, 2, -accel, accel));
    let gear = |flip: f64| {
        // No motion, no turn: the heading is held (the start yaw 0 before the car moves).
        let mut prev = 0.0;
        let unwrapped: Vec<f64> = heading
            .iter()
            .map(|h| {
                prev += h.map_or(0.0, |h| wrap(h + flip - prev));
                prev
            })
            .collect();
        let yaw = project(&unwrapped, &vec![1.0; n], &rows)?;
        let miss = yaw.iter().zip(raw).map(|(y, r)| 1.0 - (y - r.yaw).cos()).sum::<f64>();
        Some((miss, yaw))
    };
    let (fwd, back) = (gear(0.0)?, gear(PI)?);
    let yaw = if back.0 < fwd.0 { back.1 } else { fwd.1 };
    Some(yaw.into_iter().map(wrap).collect())
}

/// Wraps an angle to (−π, π].
fn wrap(a: f64) -> f64 {
    let r = a.rem_euclid(TAU);
    r - if r > PI { TAU } else { 0.0 }
}

#[cfg(test)]
mod tests;
