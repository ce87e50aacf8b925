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
    s.ego_history[k].pose.expect("pose")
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

/// The scene's request with its history as observations instead of rasters.
fn observed_request(s: &Scene) -> PlanRequest {
    let mut req = s.to_request(None);
    req.bev_history.clear();
    req.observations = (0..s.ego_history.len()).map(|k| s.observation(k).expect("frame")).collect();
    req
}

/// A plan from observations is the plan from the rasters the library draws from them; a plan
/// from the stored rasters is not asserted equal (the drivable edge ties above may move a code).
#[tokio::test]
async fn plans_from_observations_equal_plans_from_their_rasters() {
    let server = start(&model_dir(), &[]).await;
    let mut c = PlannerClient::new(server.channel().await);
    let info = c.get_model_info(dap::proto::GetModelInfoRequest {}).await.expect("info").into_inner();
    let size = info.ego_size.expect("ModelInfo.ego_size");
    assert_eq!((size.length_m, size.width_m), (5.0, 2.0), "the training ego (highway-env's Vehicle)");
    let spec = scenes()[0].raster.clone();
    let mut checked = 0;
    for s in &scenes() {
        let obs = observed_request(s);
        let poses: Vec<Pose2D> = (0..s.ego_history.len()).map(|k| pose(s, k)).collect();
        let mut drawn = s.to_request(None);
        drawn.bev_history = rasterize_history(&spec, &poses, &obs.observations, None).expect("rasterize");
        let a = c.plan(obs).await.unwrap_or_else(|e| panic!("{}: {e}", s.scene_id)).into_inner();
        let b = c.plan(drawn).await.unwrap_or_else(|e| panic!("{}: {e}", s.scene_id)).into_inner();
        let (ta, tb) = (a.trajectory.expect("trajectory"), b.trajectory.expect("trajectory"));
        assert_eq!(ta.action_tokens.len(), info.horizon_steps as usize, "{}", s.scene_id);
        assert_eq!(ta.action_tokens, tb.action_tokens, "{}", s.scene_id);
        assert_eq!(ta.points, tb.points, "{}", s.scene_id);
        assert_eq!(a.raw_trajectory, b.raw_trajectory, "{}", s.scene_id);
        checked += 1;
    }
    assert_eq!(checked, 8);
}

#[tokio::test]
async fn bad_observations_are_refused_naming_the_field() {
    let server = start(&model_dir(), &[]).await;
    let mut c = PlannerClient::new(server.channel().await);
    let s = &scenes()[0];
    let good = observed_request(s);
    assert!(!good.observations[0].lanes.is_empty() && !good.observations[0].agents.is_empty());
    let agent = Agent { length: 4.0, width: 2.0, ..Default::default() };
    type Mutate = Box<dyn Fn(&mut PlanRequest)>;
    let cases: Vec<(&str, &str, Mutate)> = vec![
        (
            "a lane with one point",
            "observations[0].lanes[2].centerline: expected at least 2 points, got 1",
            Box::new(|r| r.observations[0].lanes[2].centerline.truncate(1)),
        ),
        (
            "a NaN coordinate",
            "observations[1].agents[0].y: expected a finite number",
            Box::new(|r| r.observations[1].agents[0].y = f64::NAN),
        ),
        (
            "a huge coordinate",
            "observations[3].lanes[0].left_line[1].x: expected a finite number with |value| <= 1000000 m, got 1000000000000",
            Box::new(|r| r.observations[3].lanes[0].left_line[1] = Point2 { x: 1e12, y: 0.0 }),
        ),
        (
            "100,000 agents",
            "observations[2].agents: expected at most 512 agents per frame, got 100000",
            Box::new(move |r| r.observations[2].agents = vec![agent; 100_000]),
        ),
        (
            "an agent of no size",
            "observations[0].agents[1].width: expected a size > 0",
            Box::new(|r| r.observations[0].agents[1].width = 0.0),
        ),
        (
            "fewer observations than ego states",
            "observations: expected one observation per ego_history entry (4), got 3",
            Box::new(|r| {
                r.observations.pop();
            }),
        ),
        (
            "rasters and observations",
            "bev_history: expected no rasters when observations are sent",
            Box::new(|r| r.bev_history = scenes()[0].bev_history.clone()),
        ),
        (
            "an ego of no length",
            "ego_size.length_m: expected a size > 0",
            Box::new(|r| r.ego_size = Some(VehicleSize { length_m: 0.0, width_m: 2.0 })),
        ),
    ];
    for (what, want, mutate) in cases {
        let mut r = good.clone();
        mutate(&mut r);
        let e = c.plan(r).await.expect_err(what);
        assert_eq!(e.code(), tonic::Code::InvalidArgument, "{what}: {e:?}");
        assert!(e.message().starts_with(want), "{what}: {:?} should start with {want:?}", e.message());
        let ok = c.plan(good.clone()).await.unwrap_or_else(|e| panic!("after {what}: {e}")).into_inner();
        assert!(ok.trajectory.is_some_and(|t| !t.points.is_empty()), "after {what}");
    }
}
