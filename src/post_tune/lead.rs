//! The lead guard (`docs/ARCHITECTURE.md`): the other road users of the rasters, as tracks,
//! and the bounds they put on how far along its path the plan may be at each waypoint.
//!
//! A track is one connected blob of the `vehicles` channel of the current raster, followed
//! back through the earlier history frames (moved into the current ego frame by the ego's pose
//! then) to where its velocity so far puts it, within `lead_match_m`; its position and velocity
//! are the least-squares line through the positions found. The rasters are 2 m pixels, so that
//! velocity is good to about 0.5 m/s over four frames: enough to tell a car braking ahead from
//! one driving away, not a tracker.
//!
//! The bounds are the positions of an IDM follower driven along the path behind the tracks in
//! its way ([`caps`]).
//!
//! The road guard puts one more obstacle in the follower's way: a stopped one, where the ego's
//! box driven along the path would first put a front corner off the drivable area of the
//! current raster ([`road_end`]), so that the plan stops `road_margin_m` short of it rather than
//! leaving the road.

use super::reference::Reference;
use super::{LaneMap, PostTuneConfig, Traffic, P2};
use crate::spec::RasterSpec;

/// Another road user seen in the rasters, in the ego frame at t = 0: position (m) and velocity
/// (m/s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Track {
    pub x: f64,
    pub y: f64,
    pub vx: f64,
    pub vy: f64,
}

/// Name of the raster channel that holds the other vehicles.
pub const VEHICLE_CHANNEL: &str = "vehicles";

/// Centroids (ego frame of the raster, m) of the 4-connected blobs of the vehicles channel of
/// one uint8 C×H×W raster of `spec`; empty when the raster has no such channel or `frame` is
/// not one such raster.
pub fn vehicle_blobs(frame: &[u8], spec: &RasterSpec) -> Vec<P2> {
    let (h, w, plane) = (spec.height as usize, spec.width as usize, spec.plane());
    let Some(ch) = spec.channel(VEHICLE_CHANNEL) else { return Vec::new() };
    let Some(px) = (frame.len() == spec.bytes()).then(|| frame.get(ch * plane..(ch + 1) * plane)).flatten() else {
        return Vec::new();
    };
    let lit = |k: usize| px.get(k).is_some_and(|&v| v >= 128);
    let mut seen = vec![false; plane];
    let mut out = Vec::new();
    let mut stack = Vec::new();
    for start in 0..plane {
        if seen[start] || !lit(start) {
            continue;
        }
        seen[start] = true;
        stack.push(start);
        let (mut n, mut sr, mut sc) = (0.0_f64, 0.0_f64, 0.0_f64);
        while let Some(k) = stack.pop() {
            let (r, c) = (k / w, k % w);
            (n, sr, sc) = (n + 1.0, sr + r as f64, sc + c as f64);
            let near = [
                (r > 0).then(|| k - w),
                (r + 1 < h).then(|| k + w),
                (c > 0).then(|| k - 1),
                (c + 1 < w).then(|| k + 1),
            ];
            for j in near.into_iter().flatten() {
                if !seen[j] && lit(j) {
                    seen[j] = true;
                    stack.push(j);
                }
            }
        }
        let mpp = spec.meters_per_pixel;
        out.push([(spec.ego_row as f64 - sr / n) * mpp, (spec.ego_col as f64 - sc / n) * mpp]);
    }
    out
}

/// Tracks of the current raster's blobs (ego frame at t = 0). `history` is the H rasters of a
/// request, oldest first, each with the ego's pose then (x, y, yaw in the current ego frame),
/// `dt` seconds apart; the last is the current one. Each blob is followed back frame by frame,
/// looking for it where its velocity so far (at first: the ego's, `ego_speed` m/s along x) puts
/// it, within `lead_match_m`; its velocity is the least-squares slope of the positions found
/// (with 2 m pixels the slope over four frames is good to about 0.5 m/s, the difference of two
/// frames only to about 1.6 m/s). A blob found in no earlier frame moves as the ego does.
pub fn tracks(
    history: &[(&[u8], [f64; 3])],
    spec: &RasterSpec,
    dt: f64,
    ego_speed: f64,
    cfg: &PostTuneConfig,
) -> Vec<Track> {
    let ego_v = if ego_speed.is_finite() { ego_speed } else { 0.0 };
    let Some(((current, _), earlier)) = history.split_last() else { return Vec::new() };
    let ok = |p: &[f64; 3]| p.iter().all(|v| v.is_finite());
    // Earlier frames' blobs in the current ego frame, newest first, until one has no usable pose.
    let frames: Vec<Vec<P2>> = if dt > 0.0 && dt.is_finite() {
        earlier
            .iter()
            .rev()
            .take_while(|(_, p)| ok(p))
            .map(|(frame, [px, py, yaw])| {
                let (c, s) = (yaw.cos(), yaw.sin());
                vehicle_blobs(frame, spec).into_iter().map(|[x, y]| [px + c * x - s * y, py + s * x + c * y]).collect()
            })
            .collect()
    } else {
        Vec::new()
    };
    vehicle_blobs(current, spec)
        .into_iter()
        .map(|c| {
            let mut seen: Vec<(f64, P2)> = vec![(0.0, c)];
            let mut v = [ego_v, 0.0];
            for (k, blobs) in frames.iter().enumerate() {
                let (t, last) = (-((k + 1) as f64) * dt, seen[seen.len() - 1].1);
                let guess = [last[0] - v[0] * dt, last[1] - v[1] * dt];
                let best = blobs
                    .iter()
                    .map(|p| ((p[0] - guess[0]).hypot(p[1] - guess[1]), *p))
                    .filter(|(d, _)| *d <= cfg.lead_match_m)
                    .min_by(|a, b| a.0.total_cmp(&b.0));
                let Some((_, p)) = best else { break };
                seen.push((t, p));
                v = slope(&seen);
            }
            // Where the fitted line puts it now: the centroid itself jitters by up to a pixel.
            let at = if seen.len() >= 3 { fitted_now(&seen, v) } else { c };
            Track { x: at[0], y: at[1], vx: v[0], vy: v[1] }
        })
        .collect()
}

/// The position at t = 0 of the least-squares line of velocity `v` through timed positions.
fn fitted_now(pts: &[(f64, P2)], v: P2) -> P2 {
    let n = pts.len() as f64;
    let tm = pts.iter().map(|p| p.0).sum::<f64>() / n;
    [0, 1].map(|k| pts.iter().map(|p| p.1[k]).sum::<f64>() / n - v[k] * tm)
}

/// Least-squares velocity of timed positions (at least two, at distinct times).
fn slope(pts: &[(f64, P2)]) -> P2 {
    let n = pts.len() as f64;
    let tm = pts.iter().map(|p| p.0).sum::<f64>() / n;
    let den: f64 = pts.iter().map(|p| (p.0 - tm).powi(2)).sum();
    [0, 1].map(|k| {
        let m = pts.iter().map(|p| p.1[k]).sum::<f64>() / n;
        if den > 0.0 {
            pts.iter().map(|p| (p.0 - tm) * (p.1[k] - m)).sum::<f64>() / den
        } else {
            0.0
        }
    })
}

/// Upper bounds on the arc lengths (along the reference `project` measures) of the n waypoints,
/// `f64::INFINITY` everywhere when no track comes into the plan's way: the positions of an IDM
/// follower (Treiber, Hennecke and Helbing, 2000) driven along the path from the current speed
/// behind the tracks in its way, each moving on at its velocity. Its desired speed is above
/// anything the plan asks for (1 m/s over its fastest step, and its free acceleration
/// `IDM_FREE_ACCEL_MPS2`), so on a free road it runs ahead of the plan and bounds nothing; its
/// time gap is `lead_headway_s`, its standstill gap `lead_standstill_m`, its comfortable braking
/// `IDM_COMFORT_DECEL_MPS2` and its hardest braking `lead_max_decel_mps2`. The positions never
/// decrease. The bounds depend on the waypoints through the path's shape (which tracks it
/// meets) and its fastest step (the desired speed), so a plan slowed onto them can be bounded a
/// little lower on the next refinement; `settle` repeats the refinement until it leaves the
/// points in place, and that plan is the one returned. `project(p)` gives (s, ℓ, unit tangent)
/// of a point against the reference; `s_raw`, `l_raw` are the waypoints' own.
/// What the guard's follower kept its gap to at a waypoint's time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Obstacle {
    Track,
    RoadEnd,
}

/// With the bounds, the obstacle the follower kept its gap to at each waypoint's time (`None`
/// on a free road).
pub(super) fn caps(
    traffic: &Traffic,
    road_end: Option<f64>,
    s_raw: &[f64],
    l_raw: &[f64],
    project: impl Fn(P2) -> (f64, f64, P2),
    cfg: &PostTuneConfig,
    dt: f64,
) -> (Vec<f64>, Vec<Option<Obstacle>>) {
    let n = s_raw.len();
    let none = (vec![f64::INFINITY; n], vec![None; n]);
    let (ego_length_m, ego_speed) = (traffic.ego_length_m, traffic.ego_speed);
    let tracks: &[Track] = if cfg.lead_guard { traffic.tracks } else { &[] };
    if n == 0 {
        return none;
    }
    let v0 = if ego_speed.is_finite() { ego_speed.max(0.0) } else { 0.0 };
    let fastest = (0..n).map(|i| s_raw[i] - if i == 0 { 0.0 } else { s_raw[i - 1] }).fold(0.0, f64::max) / dt;
    let v_des = v0.max(fastest) + 1.0;
    // The road's end as a stopped lead: at standstill the follower keeps lead_standstill_m to
    // it, so its "gap" is the centre's distance to road_margin_m short of the end plus that.
    let road = road_end.filter(|_| cfg.road_guard);
    if tracks.is_empty() && road.is_none() {
        return none;
    }
    let (a, b) = (IDM_FREE_ACCEL_MPS2, IDM_COMFORT_DECEL_MPS2);
    let h = dt / f64::from(IDM_SUBSTEPS);
    let (mut s, mut v, mut met) = (0.0_f64, v0, false);
    let mut out = Vec::with_capacity(n);
    let mut by = Vec::with_capacity(n);
    for k in 1..=n * IDM_SUBSTEPS as usize {
        let t = (k - 1) as f64 * h;
        // The nearest track ahead in the corridor: its bumper-to-bumper gap and speed along.
        let lead = tracks
            .iter()
            .filter_map(|tr| {
                let (sj, lj, tan) = project([tr.x + tr.vx * t, tr.y + tr.vy * t]);
                let ahead = sj > s + 0.5 * ego_length_m && sj > 0.5 * ego_length_m;
                let within = (lj - offset_at(s_raw, l_raw, sj)).abs() <= cfg.lead_corridor_m;
                (ahead && within)
                    .then(|| (sj - s - ego_length_m, (tr.vx * tan[0] + tr.vy * tan[1]).max(0.0), Obstacle::Track))
            })
            .chain(road.map(|e| (e - cfg.road_margin_m - s + cfg.lead_standstill_m, 0.0, Obstacle::RoadEnd)))
            .min_by(|x, y| x.0.total_cmp(&y.0));
        let free = 1.0 - (v / v_des).powi(4);
        let acc = match lead {
            Some((gap, vl, _)) => {
                met = true;
                let want =
                    cfg.lead_standstill_m + (v * cfg.lead_headway_s + v * (v - vl) / (2.0 * (a * b).sqrt())).max(0.0);
                a * (free - (want / gap.max(0.1)).powi(2))
            }
            None => a * free,
        };
        v = (v + acc.clamp(-cfg.lead_max_decel_mps2, a) * h).max(0.0);
        s += v * h;
        if k % IDM_SUBSTEPS as usize == 0 {
            out.push(s);
            by.push(lead.map(|l| l.2));
        }
    }
    if met {
        (out, by)
    } else {
        none
    }
}

/// The first arc length (along `r`) at which the ego's box, its centre driven along the
/// polyline from the start (0, 0) through `pts` and its heading along the polyline, puts a
/// front corner off the drivable area `road` (a bilinear sample below [`ROAD_OFF_BELOW`]; what
/// the grid does not cover counts as drivable), checked every [`ROAD_STEP_M`]. `None` when the whole
/// path stays on, and when the start already does not (a guard cannot keep on the road a car
/// that is off it; stopping it there would only strand it).
pub(super) fn road_end(road: &LaneMap<'_>, pts: &[P2], traffic: &Traffic, r: &Reference) -> Option<f64> {
    road_exit(road, pts, traffic).map(|(p, _)| r.project(p).0)
}

/// Where along the polyline from (0, 0) through `pts` the ego's box first puts a front corner
/// off the road (see [`road_end`]): the centre's position then and the distance driven to it.
pub(super) fn road_exit(road: &LaneMap<'_>, pts: &[P2], traffic: &Traffic) -> Option<(P2, f64)> {
    if !road.usable() {
        return None;
    }
    let (half_l, half_w) = (0.5 * traffic.ego_length_m.max(0.0), 0.5 * traffic.ego_width_m.max(0.0));
    let off = |p: P2, d: P2| {
        [1.0, -1.0].iter().any(|side| {
            let c = [p[0] + d[0] * half_l - side * d[1] * half_w, p[1] + d[1] * half_l + side * d[0] * half_w];
            road.covers(c[0], c[1]) && road.sample(c[0], c[1]) < ROAD_OFF_BELOW
        })
    };
    let (mut prev, mut driven) = ([0.0, 0.0], 0.0);
    let mut first = true;
    for &q in pts {
        let len = (q[0] - prev[0]).hypot(q[1] - prev[1]);
        if len < 1e-6 {
            continue;
        }
        let d = [(q[0] - prev[0]) / len, (q[1] - prev[1]) / len];
        if first && off(prev, [1.0, 0.0]) {
            return None;
        }
        first = false;
        // At most MAX_ROAD_CHECKS per segment: a segment kilometres long (no plan's) is checked
        // more coarsely rather than for ever.
        let steps = (len / ROAD_STEP_M).ceil().clamp(1.0, MAX_ROAD_CHECKS) as usize;
        for k in 1..=steps {
            let u = len * k as f64 / steps as f64;
            let p = [prev[0] + d[0] * u, prev[1] + d[1] * u];
            if off(p, d) {
                return Some((p, driven + u));
            }
        }
        (prev, driven) = (q, driven + len);
    }
    None
}

/// The drivable sample below which a point counts as off the road: the half-way contour
/// between lit and unlit pixel centres. The models' rasters light a pixel whose centre lies
/// within half a lane width of a lane centre, so this contour lies within half a pixel of the
/// road's true edge, inside it or outside. A quarter (never inside a centred
/// car's corners) was measured on val too: progress +0.037, PDMS −0.014 (not resolved).
const ROAD_OFF_BELOW: f64 = 0.5;

/// Spacing (m) of the road guard's checks along the path: a quarter of the models' 2 m pixels.
const ROAD_STEP_M: f64 = 0.5;
/// Most checks along one segment of the path (512 m at [`ROAD_STEP_M`]).
const MAX_ROAD_CHECKS: f64 = 1024.0;

/// Free-road acceleration (m/s²) of the guard's IDM follower; above what the plans ask for, so
/// that on a free road the follower runs ahead of the plan.
const IDM_FREE_ACCEL_MPS2: f64 = 2.0;
/// Comfortable braking (m/s²) of the follower's IDM, which sets how early it brakes for a slower
/// vehicle ahead.
const IDM_COMFORT_DECEL_MPS2: f64 = 2.0;
/// Integration steps of the follower per waypoint interval.
const IDM_SUBSTEPS: u32 = 5;

/// The offset of a path at arc length s: linear between its waypoints (arc lengths `s_raw`,
/// offsets `l_raw`), from the start (0, 0), the last offset past the end.
pub(super) fn offset_at(s_raw: &[f64], l_raw: &[f64], s: f64) -> f64 {
    let (mut s0, mut l0) = (0.0, 0.0);
    for (&s1, &l1) in s_raw.iter().zip(l_raw) {
        if s <= s1 {
            return if s1 > s0 { l0 + (l1 - l0) * ((s - s0) / (s1 - s0)).max(0.0) } else { l1 };
        }
        (s0, l0) = (s1, l1);
    }
    l0
}
