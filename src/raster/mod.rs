//! Structured observations → the model's BEV raster, drawn exactly as the training data was
//! (`dap_train.data.raster.render_layers` over `MapLayers`, docs/OBSERVATIONS.md):
//!
//! - `drivable`: pixels whose centre projects inside a lane's centre-line segment within half
//!   the lane width (square ends), or lies within half the width of an interior vertex;
//! - `lane_centerline`: pixels within half a pixel of a centre-line segment;
//! - `lane_divider`: pixels within half a pixel of a painted side line (a side whose boundary is
//!   not `LANE_BOUNDARY_NONE`; the lane's `left_line`/`right_line`, or the centre line offset by
//!   half the width);
//! - `vehicles`: pixel centres inside an agent's box (every class);
//! - `ego`: pixel centres inside the ego's box at the origin of the frame's own ego pose.
//!
//! Each observation is checked ([`check_frame`]) before anything is drawn; every error names
//! the field. [`rasterize`] draws one frame (a PlanStream tick's one new frame);
//! [`rasterize_history`] a unary Plan's H frames.
mod draw;

use crate::error::PlanError;
use crate::proto::{AgentClass, BevRaster, Lane, LaneBoundary, Point2, Pose2D, SceneObservation, VehicleSize};
use crate::spec::RasterSpec;
use draw::{Frame, Plane};

/// Most agents in one observation.
pub const MAX_AGENTS: usize = 512;
/// Most lanes in one observation.
pub const MAX_LANES: usize = 512;
/// Most points of one polyline (a centre line, a left or a right line).
pub const MAX_LINE_POINTS: usize = 4096;
/// Most points of one observation, all its lanes' polylines together.
pub const MAX_FRAME_POINTS: usize = 65_536;
/// Largest |x|, |y| of a point, an agent or the ego pose of a frame (m).
pub const MAX_COORD: f64 = 1_000_000.0;
/// Largest agent or ego length and width (m).
pub const MAX_BOX_M: f64 = 100.0;
/// Largest lane width (m).
pub const MAX_LANE_WIDTH_M: f64 = 50.0;

fn bad(field: String, msg: String) -> PlanError {
    PlanError::invalid(field, msg)
}

fn coord(field: impl FnOnce() -> String, v: f64) -> Result<(), PlanError> {
    if v.is_finite() && v.abs() <= MAX_COORD {
        Ok(())
    } else {
        Err(bad(field(), format!("expected a finite number with |value| <= {MAX_COORD} m, got {v}")))
    }
}

fn finite(field: impl FnOnce() -> String, v: f64) -> Result<(), PlanError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(bad(field(), format!("expected a finite number, got {v}")))
    }
}

fn size(field: impl FnOnce() -> String, v: f64, max: f64) -> Result<(), PlanError> {
    if v.is_finite() && v > 0.0 && v <= max {
        Ok(())
    } else {
        Err(bad(field(), format!("expected a size > 0 and <= {max} m, got {v}")))
    }
}

fn boundary(field: impl FnOnce() -> String, v: i32) -> Result<LaneBoundary, PlanError> {
    LaneBoundary::try_from(v).map_err(|_| {
        bad(
            field(),
            format!("unknown LaneBoundary value {v}, expected 0 (UNKNOWN), 1 (NONE), 2 (STRIPED) or 3 (CONTINUOUS)"),
        )
    })
}

/// Err unless the polyline has at most [`MAX_LINE_POINTS`] points, at least `min` of them
/// (or none, when `may_be_empty`), each within [`MAX_COORD`].
fn polyline(field: &str, pts: &[Point2], may_be_empty: bool) -> Result<(), PlanError> {
    if pts.len() > MAX_LINE_POINTS {
        return Err(bad(field.into(), format!("expected at most {MAX_LINE_POINTS} points, got {}", pts.len())));
    }
    if pts.len() < 2 && !(may_be_empty && pts.is_empty()) {
        let want = if may_be_empty { "no points or at least 2" } else { "at least 2 points" };
        return Err(bad(field.into(), format!("expected {want}, got {}", pts.len())));
    }
    for (i, p) in pts.iter().enumerate() {
        coord(|| format!("{field}[{i}].x"), p.x)?;
        coord(|| format!("{field}[{i}].y"), p.y)?;
    }
    Ok(())
}

/// Checks the counts of one observation (`field` is its path, e.g. `observations[2]`): at most
/// [`MAX_AGENTS`] agents, [`MAX_LANES`] lanes and [`MAX_FRAME_POINTS`] points. Cheap: reads
/// lengths only, so a request can be refused before its values are looked at.
pub fn check_counts(field: &str, obs: &SceneObservation) -> Result<(), PlanError> {
    if obs.agents.len() > MAX_AGENTS {
        return Err(bad(
            format!("{field}.agents"),
            format!("expected at most {MAX_AGENTS} agents per frame, got {}", obs.agents.len()),
        ));
    }
    if obs.lanes.len() > MAX_LANES {
        return Err(bad(
            format!("{field}.lanes"),
            format!("expected at most {MAX_LANES} lanes per frame, got {}", obs.lanes.len()),
        ));
    }
    let points: usize = obs.lanes.iter().map(|l| l.centerline.len() + l.left_line.len() + l.right_line.len()).sum();
    if points > MAX_FRAME_POINTS {
        return Err(bad(
            format!("{field}.lanes"),
            format!("expected at most {MAX_FRAME_POINTS} points per frame (all polylines together), got {points}"),
        ));
    }
    Ok(())
}

/// Checks one observation completely: its counts, then every agent (finite pose within
/// [`MAX_COORD`], speed >= 0, size in (0, [`MAX_BOX_M`]], a known class) and every lane (a
/// centre line of at least 2 points, side lines empty or of at least 2 points, width in
/// (0, [`MAX_LANE_WIDTH_M`]], known boundary kinds).
pub fn check_frame(field: &str, obs: &SceneObservation) -> Result<(), PlanError> {
    check_counts(field, obs)?;
    for (i, a) in obs.agents.iter().enumerate() {
        let f = |name: &str| format!("{field}.agents[{i}].{name}");
        coord(|| f("x"), a.x)?;
        coord(|| f("y"), a.y)?;
        finite(|| f("yaw"), a.yaw)?;
        if !(a.speed.is_finite() && a.speed >= 0.0) {
            return Err(bad(f("speed"), format!("expected a finite speed >= 0 m/s, got {}", a.speed)));
        }
        size(|| f("length"), a.length, MAX_BOX_M)?;
        size(|| f("width"), a.width, MAX_BOX_M)?;
        AgentClass::try_from(a.class).map_err(|_| {
            bad(
                f("class"),
                format!("unknown AgentClass value {}, expected 0 (UNSPECIFIED), 1 (VEHICLE) or 2 (OBSTACLE)", a.class),
            )
        })?;
    }
    for (i, l) in obs.lanes.iter().enumerate() {
        let f = |name: &str| format!("{field}.lanes[{i}].{name}");
        polyline(&f("centerline"), &l.centerline, false)?;
        size(|| f("width_m"), l.width_m, MAX_LANE_WIDTH_M)?;
        boundary(|| f("left_boundary"), l.left_boundary)?;
        boundary(|| f("right_boundary"), l.right_boundary)?;
        polyline(&f("left_line"), &l.left_line, true)?;
        polyline(&f("right_line"), &l.right_line, true)?;
    }
    Ok(())
}

/// The ego box (length, width) to draw: the request's `ego_size` (`field`, checked), or the
/// model's (`spec.ego_length_m`, `spec.ego_width_m`) when it is unset.
pub fn ego_box(spec: &RasterSpec, field: &str, ego_size: Option<&VehicleSize>) -> Result<(f64, f64), PlanError> {
    match ego_size {
        None => Ok((spec.ego_length_m, spec.ego_width_m)),
        Some(s) => {
            size(|| format!("{field}.length_m"), s.length_m, MAX_BOX_M)?;
            size(|| format!("{field}.width_m"), s.width_m, MAX_BOX_M)?;
            Ok((s.length_m, s.width_m))
        }
    }
}

/// Err unless the pose of a frame is finite and within [`MAX_COORD`].
fn check_pose(field: &str, p: &Pose2D) -> Result<(), PlanError> {
    coord(|| format!("{field}.x"), p.x)?;
    coord(|| format!("{field}.y"), p.y)?;
    finite(|| format!("{field}.yaw"), p.yaw)
}

/// The side line of a lane at signed offset `side` (+1 left, −1 right) of its centre line, at
/// the same stations: each vertex moved by half the width along the normal of the mean of its
/// segments' directions (on an evenly sampled arc, the radius; the end points use their one
/// segment), as highway-env places `lane.position(s, ±w/2)`.
fn offset_line(centre: &[Point2], half_width: f64, side: f64) -> Vec<[f64; 2]> {
    let n = centre.len();
    let dir = |i: usize| {
        let (a, b) = (&centre[i], &centre[i + 1]);
        let (dx, dy) = (b.x - a.x, b.y - a.y);
        let l = dx.hypot(dy);
        if l > 1e-12 {
            [dx / l, dy / l]
        } else {
            [0.0, 0.0]
        }
    };
    (0..n)
        .map(|i| {
            let before = if i > 0 { dir(i - 1) } else { [0.0, 0.0] };
            let after = if i + 1 < n { dir(i) } else { [0.0, 0.0] };
            let mut t = [before[0] + after[0], before[1] + after[1]];
            let mut l = t[0].hypot(t[1]);
            if l <= 1e-12 {
                // A reversal (or segments of no length): the direction that exists.
                t = if before != [0.0, 0.0] { before } else { after };
                l = t[0].hypot(t[1]).max(1e-12);
            }
            let (nx, ny) = (-t[1] / l, t[0] / l);
            [centre[i].x + side * half_width * nx, centre[i].y + side * half_width * ny]
        })
        .collect()
}

fn xy(pts: &[Point2]) -> Vec<[f64; 2]> {
    pts.iter().map(|p| [p.x, p.y]).collect()
}

/// The painted side lines of one lane, in the request frame (`world.painted_lines`).
fn painted(l: &Lane) -> Vec<Vec<[f64; 2]>> {
    let mut out = Vec::new();
    for (kind, line, side) in [(l.left_boundary, &l.left_line, 1.0), (l.right_boundary, &l.right_line, -1.0)] {
        if kind == LaneBoundary::None as i32 {
            continue;
        }
        out.push(if line.is_empty() { offset_line(&l.centerline, 0.5 * l.width_m, side) } else { xy(line) });
    }
    out
}

/// Draws one checked observation in the ego frame of `ego` (a pose of the request frame).
fn draw(spec: &RasterSpec, ego: &Pose2D, obs: &SceneObservation, ego_box: (f64, f64)) -> BevRaster {
    let f = Frame::new(ego.x, ego.y, ego.yaw);
    let mpp = spec.meters_per_pixel;
    let px = |p: [f64; 2]| f.to_pixel(spec, p);
    let (mut drivable, mut centre, mut divider, mut vehicles, mut ego_m) =
        (Plane::new(spec), Plane::new(spec), Plane::new(spec), Plane::new(spec), Plane::new(spec));
    for l in &obs.lanes {
        let pts: Vec<[f64; 2]> = l.centerline.iter().map(|p| px([p.x, p.y])).collect();
        let thr = (0.5 * l.width_m) / mpp;
        for s in pts.windows(2) {
            drivable.segment(s[0], s[1], thr, true);
            centre.segment(s[0], s[1], 0.5, false);
        }
        for &p in pts.iter().skip(1).take(pts.len().saturating_sub(2)) {
            drivable.disc(p, thr);
        }
        for line in painted(l) {
            let pts: Vec<[f64; 2]> = line.into_iter().map(px).collect();
            for s in pts.windows(2) {
                divider.segment(s[0], s[1], 0.5, false);
            }
        }
    }
    for a in &obs.agents {
        vehicles.oriented_box(spec, &f, [a.x, a.y, a.yaw, a.length, a.width]);
    }
    ego_m.ego_box(spec, ego_box.0, ego_box.1);
    let n = spec.plane();
    let mut data = vec![0u8; spec.bytes()];
    for (i, name) in spec.channels.iter().enumerate() {
        let plane = match name.as_str() {
            "drivable" => &drivable,
            "lane_centerline" => &centre,
            "lane_divider" => &divider,
            "vehicles" => &vehicles,
            "ego" => &ego_m,
            _ => continue,
        };
        for (o, &on) in data[i * n..(i + 1) * n].iter_mut().zip(&plane.on) {
            if on {
                *o = 255;
            }
        }
    }
    BevRaster { channels: spec.num_channels() as u32, height: spec.height, width: spec.width, data }
}

/// The raster of one frame: `obs` drawn in the ego frame of `ego_pose_of_frame` (both in the
/// frame of the request's ego poses), with the ego box `ego_size` (unset: the model's). The
/// observation is checked first; errors name `observations[0]...` and `ego_size...`, the
/// fields of a PlanStream tick that carries one new frame.
pub fn rasterize(
    spec: &RasterSpec,
    ego_pose_of_frame: &Pose2D,
    obs: &SceneObservation,
    ego_size: Option<&VehicleSize>,
) -> Result<BevRaster, PlanError> {
    check_pose("ego_history[0].pose", ego_pose_of_frame)?;
    check_frame("observations[0]", obs)?;
    let b = ego_box(spec, "ego_size", ego_size)?;
    Ok(draw(spec, ego_pose_of_frame, obs, b))
}

/// The H rasters of a unary Plan: observation k drawn in the ego frame of `poses[k]`. Checks
/// that there is one observation per pose and every frame's counts before any value, then
/// every frame, before anything is drawn.
pub fn rasterize_history(
    spec: &RasterSpec,
    poses: &[Pose2D],
    observations: &[SceneObservation],
    ego_size: Option<&VehicleSize>,
) -> Result<Vec<BevRaster>, PlanError> {
    if observations.len() != poses.len() {
        return Err(bad(
            "observations".into(),
            format!("expected one observation per ego_history entry ({}), got {}", poses.len(), observations.len()),
        ));
    }
    for (k, o) in observations.iter().enumerate() {
        check_counts(&format!("observations[{k}]"), o)?;
    }
    for (k, (o, p)) in observations.iter().zip(poses).enumerate() {
        check_pose(&format!("ego_history[{k}].pose"), p)?;
        check_frame(&format!("observations[{k}]"), o)?;
    }
    let b = ego_box(spec, "ego_size", ego_size)?;
    Ok(observations.iter().zip(poses).map(|(o, p)| draw(spec, p, o, b)).collect())
}

#[cfg(test)]
mod tests;
