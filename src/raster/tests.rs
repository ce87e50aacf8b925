use super::*;
use crate::proto::Agent;

fn spec() -> RasterSpec {
    crate::spec::models_raster()
}

fn p(x: f64, y: f64) -> Point2 {
    Point2 { x, y }
}

fn lane(pts: &[(f64, f64)], width_m: f64) -> Lane {
    Lane { centerline: pts.iter().map(|&(x, y)| p(x, y)).collect(), width_m, ..Default::default() }
}

fn origin() -> Pose2D {
    Pose2D { x: 0.0, y: 0.0, yaw: 0.0 }
}

fn on(r: &BevRaster, ch: usize, row: usize, col: usize) -> bool {
    r.data[(ch * r.height as usize + row) * r.width as usize + col] == 255
}

fn count(r: &BevRaster, ch: usize) -> usize {
    let n = (r.height * r.width) as usize;
    r.data[ch * n..(ch + 1) * n].iter().filter(|&&v| v == 255).count()
}

#[test]
fn a_straight_lane_through_the_ego() {
    let s = spec();
    let obs = SceneObservation { lanes: vec![lane(&[(-50.0, 0.0), (150.0, 0.0)], 4.0)], agents: vec![] };
    let r = rasterize(&s, &origin(), &obs, None).expect("raster");
    // The centre line is the ego's column (y = 0); the lane is 4 m: columns 15..=17 (y = 2, 0, -2).
    for row in 0..64 {
        assert!(on(&r, 1, row, 16), "centre line at row {row}");
        assert!(on(&r, 0, row, 15) && on(&r, 0, row, 16) && on(&r, 0, row, 17), "drivable at row {row}");
        assert!(!on(&r, 0, row, 14) && !on(&r, 0, row, 18));
        // Side lines at y = +-2 m: columns 15 and 17.
        assert!(on(&r, 2, row, 15) && on(&r, 2, row, 17) && !on(&r, 2, row, 16));
    }
    assert_eq!(count(&r, 1), 64);
    assert_eq!(count(&r, 3), 0);
    // Ego 5 m x 2 m: |x| <= 2.5 (rows 55..=57), |y| <= 1 (column 16).
    assert_eq!(count(&r, 4), 3);
    assert!(on(&r, 4, 55, 16) && on(&r, 4, 57, 16));
}

#[test]
fn boundary_none_is_not_painted_and_explicit_lines_win() {
    let s = spec();
    let mut l = lane(&[(-50.0, 0.0), (150.0, 0.0)], 4.0);
    l.left_boundary = LaneBoundary::None as i32;
    l.right_line = vec![p(-50.0, -8.0), p(150.0, -8.0)];
    let r = rasterize(&s, &origin(), &SceneObservation { lanes: vec![l], agents: vec![] }, None).expect("raster");
    for row in 0..64 {
        assert!(!on(&r, 2, row, 15), "left side not painted");
        assert!(!on(&r, 2, row, 17), "the offset right line is replaced by the explicit one");
        assert!(on(&r, 2, row, 20), "explicit right line at y = -8 m");
    }
}

#[test]
fn frames_are_drawn_in_their_own_ego_pose() {
    let s = spec();
    let agent = Agent { x: 20.0, y: 0.0, length: 4.0, width: 2.0, ..Default::default() };
    let obs = SceneObservation { agents: vec![agent], lanes: vec![] };
    // From (10, 0) the agent is 10 m ahead (row 51); turned to face +y it is 10 m to the right.
    let r = rasterize(&s, &Pose2D { x: 10.0, y: 0.0, yaw: 0.0 }, &obs, None).expect("raster");
    assert!(on(&r, 3, 51, 16) && !on(&r, 3, 56, 16));
    let r = rasterize(&s, &Pose2D { x: 10.0, y: 0.0, yaw: std::f64::consts::FRAC_PI_2 }, &obs, None).expect("r");
    assert!(on(&r, 3, 56, 21), "10 m to the right of the ego");
    assert!(on(&r, 3, 56, 20) && !on(&r, 3, 55, 21), "the 4 m x 2 m box lies across the ego's x axis");
}

#[test]
fn ego_size_default_and_override() {
    let s = spec();
    let obs = SceneObservation::default();
    let r = rasterize(&s, &origin(), &obs, Some(&VehicleSize { length_m: 9.0, width_m: 5.0 })).expect("raster");
    assert_eq!(count(&r, 4), 5 * 3);
    let e = rasterize(&s, &origin(), &obs, Some(&VehicleSize { length_m: 0.0, width_m: 2.0 })).unwrap_err();
    assert!(e.to_string().starts_with("ego_size.length_m: expected a size > 0"), "{e}");
}

#[test]
fn bends_are_filled_and_offsets_follow_the_normal() {
    let s = spec();
    let l = lane(&[(0.0, 20.0), (40.0, 20.0), (40.0, -20.0)], 6.0);
    let left = offset_line(&l.centerline, 3.0, 1.0);
    let right = offset_line(&l.centerline, 3.0, -1.0);
    assert_eq!(left[0], [0.0, 23.0]);
    assert_eq!(right[2], [37.0, -20.0]);
    let k = std::f64::consts::FRAC_1_SQRT_2 * 3.0;
    assert!((left[1][0] - (40.0 + k)).abs() < 1e-12 && (left[1][1] - (20.0 + k)).abs() < 1e-12);
    let r = rasterize(&s, &origin(), &SceneObservation { lanes: vec![l], agents: vec![] }, None).expect("r");
    // The outer corner of the bend (42, 22) is within 3 m of the vertex only: the joint disc.
    assert!(on(&r, 0, 35, 5));
}

#[test]
fn errors_name_the_field() {
    let s = spec();
    let err = |obs: SceneObservation| rasterize(&s, &origin(), &obs, None).unwrap_err().to_string();
    let e = err(SceneObservation { lanes: vec![lane(&[(0.0, 0.0)], 4.0)], agents: vec![] });
    assert_eq!(e, "observations[0].lanes[0].centerline: expected at least 2 points, got 1");
    let e = err(SceneObservation { lanes: vec![lane(&[(0.0, 0.0), (f64::NAN, 1.0)], 4.0)], agents: vec![] });
    assert!(e.starts_with("observations[0].lanes[0].centerline[1].x: expected a finite number"), "{e}");
    let e = err(SceneObservation { lanes: vec![lane(&[(0.0, 0.0), (1.0, 1.0)], 0.0)], agents: vec![] });
    assert!(e.starts_with("observations[0].lanes[0].width_m: expected a size > 0"), "{e}");
    let big = Agent { x: 1e12, length: 4.0, width: 2.0, ..Default::default() };
    let e = err(SceneObservation { agents: vec![big], lanes: vec![] });
    assert!(e.starts_with("observations[0].agents[0].x: expected a finite number with |value| <= 1000000 m"), "{e}");
    let many = vec![Agent { length: 4.0, width: 2.0, ..Default::default() }; MAX_AGENTS + 1];
    let e = err(SceneObservation { agents: many, lanes: vec![] });
    assert_eq!(e, format!("observations[0].agents: expected at most {MAX_AGENTS} agents per frame, got 513"));
    let mut l = lane(&[(0.0, 0.0), (1.0, 1.0)], 4.0);
    l.left_line = vec![p(0.0, 0.0)];
    let e = err(SceneObservation { lanes: vec![l], agents: vec![] });
    assert_eq!(e, "observations[0].lanes[0].left_line: expected no points or at least 2, got 1");
    let poses = [origin(), origin()];
    let e = rasterize_history(&s, &poses, &[SceneObservation::default()], None).unwrap_err().to_string();
    assert_eq!(e, "observations: expected one observation per ego_history entry (2), got 1");
}
