//! The lead guard through the real server (`post_tune.lead_guard`, docs/ARCHITECTURE.md): a car
//! painted into every history raster just ahead of the ego, moving with it, slows the plan of a
//! server with the guard on, against one with both guards off (the raw post-tuned plan);
//! a car painted in the next lane slows neither. The road guard (`post_tune.road_guard`) likewise:
//! a drivable area painted to end 60 m ahead stops the plan short of it only with the guard on.
mod common;

use common::*;
use dap::proto::planner_client::PlannerClient;
use dap::proto::{PlanRequest, TrajectoryPoint};

/// Paints a 3 × 1 pixel car (6 × 2 m) at ego-frame (x, y) into every history raster of the
/// fixture model's kind (2 m pixels, the ego at row 56, column 16; vehicles are channel 3), so
/// that it moves with the ego.
fn paint_car(req: &mut PlanRequest, x: f64, y: f64) {
    for r in &mut req.bev_history {
        let (h, w) = (r.height as usize, r.width as usize);
        let (row, col) = ((56.0 - x / 2.0).round() as usize, (16.0 - y / 2.0).round() as usize);
        for rr in row - 1..=row + 1 {
            r.data[3 * h * w + rr * w + col] = 255;
        }
    }
}

/// The first fixture scene's request, greedy, with its vehicles channel cleared (so that only
/// the painted car is in it).
fn base() -> PlanRequest {
    let scenes = fixtures().scenes;
    let s = scenes.first().expect("a fixture scene");
    let mut req = scene_request(s);
    req.sampling = None;
    for r in &mut req.bev_history {
        let n = (r.height * r.width) as usize;
        r.data[3 * n..4 * n].iter_mut().for_each(|v| *v = 0);
    }
    req
}

/// `dap_post_tune_guarded_total{guard="..."}` on the server's /metrics.
fn guarded(server: &Server, guard: &str) -> f64 {
    let (code, body) = http::get(&server.metrics_addr, "/metrics").expect("scrape /metrics");
    assert_eq!(code, 200);
    let key = format!("dap_post_tune_guarded_total{{guard=\"{guard}\"}} ");
    body.lines()
        .find_map(|l| l.strip_prefix(&key))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("{key}: not on /metrics"))
}

/// The paper's post-tuning alone: both guards off (they are on by default).
const UNGUARDED: &str = "[post_tune]\nlead_guard = false\nroad_guard = false\n";

fn travelled(p: &[TrajectoryPoint]) -> Vec<f64> {
    let mut prev = (0.0, 0.0);
    let mut d = 0.0;
    p.iter()
        .map(|q| {
            let pose = q.pose.unwrap_or_default();
            d += (pose.x - prev.0).hypot(pose.y - prev.1);
            prev = (pose.x, pose.y);
            d
        })
        .collect()
}

async fn plan(ch: &tonic::transport::Channel, req: PlanRequest) -> Vec<f64> {
    let resp = PlannerClient::new(ch.clone()).plan(req).await.unwrap_or_else(|e| panic!("plan: {e}")).into_inner();
    travelled(&resp.trajectory.unwrap_or_default().points)
}

#[tokio::test]
async fn a_car_just_ahead_slows_the_plan_only_with_the_guard_on() {
    let (dir, dir_off) = (TempDir::new("lead-guard"), TempDir::new("lead-guard-off"));
    let off = start_configured(&dir_off, UNGUARDED).await;
    let on = start_configured(&dir, "[post_tune]\nlead_guard = true\nroad_guard = false\n").await;
    let (off_ch, on_ch) = (off.channel().await, on.channel().await);
    let free = base();
    let (mut ahead, mut aside) = (base(), base());
    // 8 m ahead (3 m between bumpers) at the ego's speed: the guard wants 1.5 m + 0.6 s × the
    // ego's speed (about 16.6 m/s here). The other car is two lanes over, 8 m to the left.
    paint_car(&mut ahead, 8.0, 0.0);
    paint_car(&mut aside, 8.0, 8.0);
    let raw = plan(&off_ch, free.clone()).await;
    assert!(raw[raw.len() - 1] > 20.0, "the raw plan barely moves ({raw:?}): the test needs one that does");
    // The painted car may change the model's own tokens, so each plan with a car is compared
    // with the same request's plan from the server without the guard.
    let (on_free, on_ahead, on_aside) =
        (plan(&on_ch, free).await, plan(&on_ch, ahead.clone()).await, plan(&on_ch, aside.clone()).await);
    let (off_ahead, off_aside) = (plan(&off_ch, ahead).await, plan(&off_ch, aside).await);
    assert_eq!(on_free, raw, "no car: the guard must leave the plan as it was");
    let last = |v: &[f64]| v[v.len() - 1];
    assert!(last(&on_ahead) < last(&off_ahead) - 2.0, "guarded {on_ahead:?} against {off_ahead:?}");
    for (g, u) in on_ahead.iter().zip(&off_ahead) {
        assert!(g <= &(u + 0.05), "the guard lengthened the plan: {on_ahead:?} against {off_ahead:?}");
    }
    assert_eq!(on_aside, off_aside, "a car in the next lane is not in the way");
    // Of the three plans, the guard held back one, and the servers count exactly that.
    assert_eq!((guarded(&on, "lead"), guarded(&on, "road")), (1.0, 0.0));
    assert_eq!((guarded(&off, "lead"), guarded(&off, "road")), (0.0, 0.0));
}

/// Sets the drivable channel (channel 0) of every history raster: lit wherever the pixel centre
/// is less than `ahead_m` ahead of the ego (ego-frame x), dark beyond.
fn road_ending_at(req: &mut PlanRequest, ahead_m: f64) {
    for r in &mut req.bev_history {
        let (h, w) = (r.height as usize, r.width as usize);
        for row in 0..h {
            let lit = (56.0 - row as f64) * 2.0 < ahead_m;
            r.data[row * w..(row + 1) * w].iter_mut().for_each(|v| *v = if lit { 255 } else { 0 });
        }
    }
}

#[tokio::test]
async fn a_road_that_ends_stops_the_plan_only_with_the_road_guard_on() {
    let (dir, dir_off) = (TempDir::new("road-guard"), TempDir::new("road-guard-off"));
    let off = start_configured(&dir_off, UNGUARDED).await;
    let on = start_configured(&dir, "[post_tune]\nroad_guard = true\nlead_guard = false\n").await;
    let (off_ch, on_ch) = (off.channel().await, on.channel().await);
    let (mut open, mut ends) = (base(), base());
    road_ending_at(&mut open, f64::INFINITY);
    road_ending_at(&mut ends, 60.0);
    let (off_open, off_ends) = (plan(&off_ch, open.clone()).await, plan(&off_ch, ends.clone()).await);
    let (on_open, on_ends) = (plan(&on_ch, open).await, plan(&on_ch, ends).await);
    let last = |v: &[f64]| v[v.len() - 1];
    assert!(
        last(&off_ends) > 65.0,
        "the raw plan stops short by itself ({off_ends:?}): the test needs one that does not"
    );
    assert_eq!(on_open, off_open, "a road that goes on: the guard must leave the plan as it was");
    // The last lit pixel centre is at 58 m, the first dark one at 60 m: a front corner (2.5 m
    // ahead of the centre) leaves the road by 59 m, and the centre stops road_margin_m (1 m)
    // short of where it would. At about 16.6 m/s the follower needs 46 m at its 3 m/s² bound.
    assert!(last(&on_ends) <= 59.0 - 2.5 - 1.0 + 0.6, "guarded {on_ends:?} against {off_ends:?}");
    assert!(last(&on_ends) < last(&off_ends) - 10.0, "guarded {on_ends:?} against {off_ends:?}");
    for (g, u) in on_ends.iter().zip(&off_ends) {
        assert!(g <= &(u + 0.05), "the guard lengthened the plan: {on_ends:?} against {off_ends:?}");
    }
    assert_eq!((guarded(&on, "road"), guarded(&on, "lead")), (1.0, 0.0));
    assert_eq!((guarded(&off, "road"), guarded(&off, "lead")), (0.0, 0.0));
}
