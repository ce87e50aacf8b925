//! Structured observations (docs/OBSERVATIONS.md): the library's rasterizer against the rasters
//! the training pipeline stored in the fixture shard, plans from observations against plans
//! from the rasters drawn from them, and refused observations, on the real server.
mod common;

use std::path::PathBuf;

use common::*;
use dap::proto::planner_client::PlannerClient;
use dap::proto::{Agent, BevRaster, PlanRequest, Point2, Pose2D, SceneObservation, VehicleSize};
use dap::raster::{rasterize, rasterize_history};
use dap::scene::{Scene, SceneReader};

fn scenes() -> Vec<Scene> {
    let p: PathBuf = root().join("tests/fixtures/scenes/sample.dapscene");
    SceneReader::open(&p).expect("open").map(|s| s.unwrap_or_else(|e| panic!("{e}"))).collect()
}

fn pose(s: &Scene, k: usize) -> Pose2D {
    s.ego_history[k].pose.clone().expect("pose")
}

fn ego_size(s: &Scene) -> VehicleSize {
    VehicleSize { length_m: s.ego_length, width_m: s.ego_width }
}

/// Differing pixels of each channel.
fn diff(a: &BevRaster, b: &BevRaster) -> Vec<usize> {
    let n = (a.height * a.width) as usize;
    (0..a.channels as usize)
        .map(|c| a.data[c * n..(c + 1) * n].iter().zip(&b.data[c * n..(c + 1) * n]).filter(|(x, y)| x != y).count())
        .collect()
}

/// Metres within which a pixel centre counts as lying on a drivable edge.
const TIE_M: f64 = 1e-6;

/// How far the centre of pixel (r, c) of the raster drawn from `pose` is from deciding the
/// drivable test of `obs` (m): the least, over the lanes, of its distance to a tube's side, to a
/// square end within the tube, or to the rim of an interior vertex's disc.
fn drivable_margin(s: &Scene, pose: &Pose2D, obs: &SceneObservation, r: usize, c: usize) -> f64 {
    let m = s.raster.meters_per_pixel;
    let (gx, gy) = ((s.raster.ego_row as f64 - r as f64) * m, (s.raster.ego_col as f64 - c as f64) * m);
    let (co, si) = (pose.yaw.cos(), pose.yaw.sin());
    let (wx, wy) = (pose.x + co * gx - si * gy, pose.y + si * gx + co * gy);
    let mut best = f64::INFINITY;
    for l in &obs.lanes {
        let hw = 0.5 * l.width_m;
        let pts = &l.centerline;
        for (i, seg) in pts.windows(2).enumerate() {
            let (ax, ay, dx, dy) = (seg[0].x, seg[0].y, seg[1].x - seg[0].x, seg[1].y - seg[0].y);
            let len = dx.hypot(dy);
            let t = ((wx - ax) * dx + (wy - ay) * dy) / (len * len);
            let perp = ((wx - ax) * dy - (wy - ay) * dx).abs() / len;
            if (-TIE_M..=1.0 + TIE_M).contains(&t) {
                best = best.min((perp - hw).abs());
            }
            if perp <= hw + TIE_M {
                best = best.min((t * len).abs()).min(((t - 1.0) * len).abs());
            }
            if i > 0 {
                best = best.min(((wx - ax).hypot(wy - ay) - hw).abs());
            }
        }
    }
    best
}

/// Every history frame of every fixture scene, drawn from the scene's own agents, lanes (with
/// their stored side lines and line types) and ego box, against the raster the training
/// renderer stored. Four channels are equal pixel for pixel. The drivable channel is equal but
/// for pixels whose centre lies on a lane's edge (within TIE_M): the intersection's lanes have
/// their edges exactly on pixel centres (4 m lanes, 2 m pixels), where the test `perp <= half
/// width` is a tie that the ~1e-15 m rounding noise decides, differently in the training
/// renderer's float64 world frame than in the shard's float32 ego frame.
#[test]
fn parity_with_the_training_rasters() {
    let scenes = scenes();
    assert!(scenes.len() >= 8, "the fixture shard has {} scenes", scenes.len());
    let mut report = Vec::new();
    let mut pixels = [0usize; 5];
    let (mut total, mut ties) = ([0usize; 5], 0);
    let mut off_edge = Vec::new();
    for s in &scenes {
        let names = &s.raster.channels;
        assert_eq!(names, &["drivable", "lane_centerline", "lane_divider", "vehicles", "ego"]);
        let n = s.raster.plane();
        for k in 0..s.ego_history.len() {
            let obs = s.observation(k).expect("a history frame");
            let p = pose(s, k);
            let r = rasterize(&s.raster, &p, &obs, Some(&ego_size(s))).expect("rasterize");
            let want = &s.bev_history[k];
            for (c, px) in pixels.iter_mut().enumerate() {
                *px += want.data[c * n..(c + 1) * n].iter().filter(|&&v| v == 255).count();
            }
            let d = diff(&r, want);
            for (t, d) in total.iter_mut().zip(&d) {
                *t += d;
            }
            for i in (0..n).filter(|&i| r.data[i] != want.data[i]) {
                let margin = drivable_margin(s, &p, &obs, i / s.raster.width as usize, i % s.raster.width as usize);
                if margin <= TIE_M {
                    ties += 1;
                } else {
                    off_edge.push(format!("{} frame {k} pixel {i}: {margin} m from an edge", s.scene_id));
                }
            }
            let per: Vec<String> = names.iter().zip(&d).map(|(n, d)| format!("{n} {d}")).collect();
            report.push(format!("{} frame {k}: {}", s.scene_id, per.join(", ")));
        }
    }
    println!("differing pixels per channel:\n{}", report.join("\n"));
    println!("in all: {total:?} of {pixels:?} drawn pixels; {ties} drivable pixels on an edge");
    // The stored rasters are not empty in any channel: equality is a real check.
    assert!(pixels.iter().all(|&p| p > 0), "drawn pixels per channel in the stored rasters: {pixels:?}");
    assert_eq!(&total[1..], &[0, 0, 0, 0], "lane_centerline, lane_divider, vehicles, ego:\n{}", report.join("\n"));
    assert!(off_edge.is_empty(), "drivable pixels that differ off an edge:\n{}", off_edge.join("\n"));
}

/// A copy of `obs` without the stored side lines: the server offsets the centre lines instead.
fn without_side_lines(obs: &SceneObservation) -> SceneObservation {
    let mut o = obs.clone();
    for l in &mut o.lanes {
        l.left_line.clear();
        l.right_line.clear();
    }
    o
}

/// Most lane_divider pixels per frame that may differ in the roundabout family when the side
/// lines are derived: its entries and exits are highway-env `SineLane`s, whose side lines are
/// offset across the lane's straight base direction, not along the normal of the sine curve.
const SINE_LANE_TOLERANCE: usize = 16;

/// The side lines the server derives from a centre line and a width draw the stored lane
/// dividers: exactly where highway-env's side lines are offsets along the normal (straight
/// lanes and arcs), within SINE_LANE_TOLERANCE pixels in the roundabout.
#[test]
fn offset_side_lines_draw_the_stored_dividers() {
    let (mut differing, mut report) = (Vec::new(), Vec::new());
    for s in &scenes() {
        let ch = s.raster.channel("lane_divider").expect("lane_divider");
        let n = s.raster.plane();
        let allowed = if s.family == "roundabout" { SINE_LANE_TOLERANCE } else { 0 };
        for k in 0..s.ego_history.len() {
            let obs = without_side_lines(&s.observation(k).expect("frame"));
            let r = rasterize(&s.raster, &pose(s, k), &obs, None).expect("rasterize");
            let want = &s.bev_history[k].data[ch * n..(ch + 1) * n];
            let d = r.data[ch * n..(ch + 1) * n].iter().zip(want).filter(|(a, b)| a != b).count();
            report.push(format!("{} frame {k}: {d}", s.scene_id));
            if d > allowed {
                differing.push(format!("{} frame {k}: {d} (allowed {allowed})", s.scene_id));
            }
        }
    }
    println!("lane_divider pixels that differ with derived side lines:\n{}", report.join("\n"));
    assert!(differing.is_empty(), "lane_divider pixels that differ:\n{}", differing.join("\n"));
}
