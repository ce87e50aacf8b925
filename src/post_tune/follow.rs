//! The road guard's lane follower (`post_tune.road_follow_lane`): where a plan's path would
//! leave the road, and a path traced along the lane centre the ego is on stays on it longer,
//! the plan's waypoints are moved onto that path at the distances the plan drives, before the
//! refinement (which then bounds them as any other path). It keeps the model's speeds and
//! changes only where they lead: the car that the model would have driven off the road follows
//! its lane instead of stopping at the edge. Not part of the paper's §3.3.

use super::lead::road_exit;
use super::{LaneMap, Traffic, P2};

/// Spacing (m) of the traced points.
const STEP_M: f64 = 1.0;
/// How far (m) to either side of the straight continuation the next point looks for the lane
/// centre, in steps of [`SEARCH_STEP_M`].
const SEARCH_M: f64 = 2.0;
const SEARCH_STEP_M: f64 = 0.25;
/// Cost per metre off the straight continuation, against the lane map's likelihood in [0, 1]:
/// of two equally lit centres the nearer one is followed, so the trace keeps to its lane.
const OFFSET_COST_PER_M: f64 = 0.05;
/// Lowest likelihood at which a point still counts as on a lane centre; below it the trace
/// ends.
const MIN_LIKELIHOOD: f64 = 0.3;
/// Sharpest turn (rad per metre) of the trace: a curvature above any the action tokens encode.
const MAX_TURN_PER_M: f64 = 0.25;
/// How much farther (m) the traced path must stay on the road than the plan's for the plan to
/// be moved onto it.
const GAIN_M: f64 = 1.0;

/// A path along the lane centres of `lane` from the start (0, 0), heading along x: each point
/// [`STEP_M`] on from the last, moved sideways onto the best-lit lane centre within
/// [`SEARCH_M`] (nearer ones preferred), turning at most [`MAX_TURN_PER_M`]; it ends after
/// `length_m` or where no lane centre is lit enough. The start is its first point.
pub(super) fn lane_path(lane: &LaneMap<'_>, length_m: f64) -> Vec<P2> {
    let (mut p, mut h) = ([0.0_f64, 0.0_f64], [1.0_f64, 0.0_f64]);
    let mut out = vec![p];
    let mut driven = 0.0;
    let reach = (SEARCH_M / SEARCH_STEP_M).round() as i32;
    while driven < length_m && out.len() < 1000 {
        let q = [p[0] + h[0] * STEP_M, p[1] + h[1] * STEP_M];
        let n = [-h[1], h[0]];
        let at = |u: f64| lane.sample(q[0] + n[0] * u, q[1] + n[1] * u);
        let best = (-reach..=reach)
            .map(|k| f64::from(k) * SEARCH_STEP_M)
            .map(|u| (at(u) - OFFSET_COST_PER_M * u.abs(), u))
            .max_by(|a, b| a.0.total_cmp(&b.0));
        let Some((_, u)) = best else { break };
        if !(at(u) >= MIN_LIKELIHOOD) {
            break;
        }
        let c = [q[0] + n[0] * u, q[1] + n[1] * u];
        let (dx, dy) = (c[0] - p[0], c[1] - p[1]);
        let len = dx.hypot(dy);
        if !(len > 1e-6) {
            break;
        }
        let turn = (h[0] * dy - h[1] * dx).atan2(h[0] * dx + h[1] * dy);
        let turn = turn.clamp(-MAX_TURN_PER_M * len, MAX_TURN_PER_M * len);
        let (cs, sn) = (turn.cos(), turn.sin());
        h = [h[0] * cs - h[1] * sn, h[0] * sn + h[1] * cs];
        p = [p[0] + h[0] * len, p[1] + h[1] * len];
        driven += len;
        out.push(p);
    }
    out
}

/// `pts` moved onto the lane path ([`lane_path`]) at the distances the plan drives along its own
/// polyline from (0, 0), when the plan's path would leave the road (`traffic.road`) and the lane
/// path stays on it at least [`GAIN_M`] farther; `None` otherwise (the plan is kept).
pub(super) fn onto_lane(pts: &[P2], lane: &LaneMap<'_>, traffic: &Traffic) -> Option<Vec<P2>> {
    let road = traffic.road.as_ref()?;
    let (_, exit) = road_exit(road, pts, traffic)?;
    let dist = cumulative(pts);
    let total = dist.last().copied().unwrap_or(0.0);
    let path = lane_path(lane, total + STEP_M);
    let along = cumulative(&path[1..]);
    let path_len = along.last().copied().unwrap_or(0.0);
    let stays = road_exit(road, &path[1..], traffic).map_or(path_len, |(_, d)| d.min(path_len));
    if stays < exit + GAIN_M {
        return None;
    }
    Some(dist.iter().map(|&d| point_at(&path, d.min(path_len))).collect())
}

/// Distances driven from (0, 0) to each point of a polyline through `pts`.
fn cumulative(pts: &[P2]) -> Vec<f64> {
    let mut prev = [0.0, 0.0];
    let mut d = 0.0;
    pts.iter()
        .map(|q| {
            d += (q[0] - prev[0]).hypot(q[1] - prev[1]);
            prev = *q;
            d
        })
        .collect()
}

/// The point `d` metres along the polyline `path` (its first point the start), its last point
/// past the end.
fn point_at(path: &[P2], d: f64) -> P2 {
    let mut driven = 0.0;
    for w in path.windows(2) {
        let len = (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
        if driven + len >= d && len > 0.0 {
            let u = (d - driven) / len;
            return [w[0][0] + (w[1][0] - w[0][0]) * u, w[0][1] + (w[1][1] - w[0][1]) * u];
        }
        driven += len;
    }
    path.last().copied().unwrap_or([0.0, 0.0])
}
