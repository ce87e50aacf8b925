//! Per-scene open-loop metrics (definitions in docs/SCORING.md). Every function here takes the
//! scene's ground truth and the predicted poses at the scene's future times.
use super::geometry::{lane_polygon, obb_overlap, point_in_polygon, wrap_angle, Obb};
use crate::scene::Scene;

/// NAVSIM's comfort bounds (navsim/planning/metric_pdm_score ... ego_is_comfortable).
pub mod comfort {
    pub const MIN_LON_ACCEL: f64 = -4.05;
    pub const MAX_LON_ACCEL: f64 = 2.40;
    pub const MAX_ABS_LAT_ACCEL: f64 = 4.89;
    pub const MAX_ABS_LON_JERK: f64 = 4.13;
    pub const MAX_ABS_YAW_RATE: f64 = 0.95;
    pub const MAX_ABS_YAW_ACCEL: f64 = 1.93;
}

/// One predicted pose, ego frame at t = 0.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Pose {
    pub t: f64,
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

/// The metrics of one scene.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SceneMetrics {
    /// Displacement error at each future step (m).
    pub l2: Vec<f64>,
    pub ade: f64,
    pub fde: f64,
    /// Mean and final absolute heading error (rad).
    pub ahe: f64,
    pub fhe: f64,
    pub collision: bool,
    pub gt_collision: bool,
    pub off_road: bool,
    pub gt_off_road: bool,
    /// lon accel min, max, |lat accel| max, |lon jerk| max, |yaw rate| max, |yaw accel| max
    /// (`report::COMFORT` names them).
    pub comfort: [f64; 6],
}

impl SceneMetrics {
    pub fn comfortable(&self) -> bool {
        use comfort::*;
        let c = &self.comfort;
        c[0] >= MIN_LON_ACCEL
            && c[1] <= MAX_LON_ACCEL
            && c[2] <= MAX_ABS_LAT_ACCEL
            && c[3] <= MAX_ABS_LON_JERK
            && c[4] <= MAX_ABS_YAW_RATE
            && c[5] <= MAX_ABS_YAW_ACCEL
    }
}

fn truth_poses(scene: &Scene) -> Vec<Pose> {
    scene
        .truth
        .future
        .iter()
        .map(|e| {
            let p = e.pose.unwrap_or_default();
            Pose { t: e.t, x: p.x, y: p.y, yaw: p.yaw }
        })
        .collect()
}

/// Whether the ego box at `poses[k]` overlaps an agent's box at the same time, at any step.
fn collides(scene: &Scene, poses: &[Pose]) -> bool {
    poses.iter().any(|p| {
        let Some(k) = scene.truth.agent_times.iter().position(|&t| (t - p.t).abs() < 1e-6) else {
            return false;
        };
        let ego = Obb { x: p.x, y: p.y, yaw: p.yaw, length: scene.ego_length, width: scene.ego_width };
        scene
            .truth
            .agents
            .iter()
            .filter_map(|a| a.boxes.get(k).copied().flatten())
            .any(|b| obb_overlap(&ego, &Obb { x: b.x, y: b.y, yaw: b.yaw, length: b.length, width: b.width }))
    })
}

/// Whether the ego centre leaves every lane polygon at some step.
fn off_road(polys: &[Vec<[f64; 2]>], poses: &[Pose]) -> bool {
    poses.iter().any(|p| !polys.iter().any(|poly| point_in_polygon([p.x, p.y], poly)))
}

fn max_abs(v: &[f64]) -> f64 {
    v.iter().fold(0.0, |m, x| m.max(x.abs()))
}

/// (lon accel min, max, |lat accel| max, |lon jerk| max, |yaw rate| max, |yaw accel| max).
fn comfort_values(poses: &[Pose], dt: f64) -> [f64; 6] {
    let mut prev = Pose { t: 0.0, x: 0.0, y: 0.0, yaw: 0.0 };
    let (mut speed, mut yaw_rate) = (Vec::new(), Vec::new());
    for p in poses {
        speed.push((p.x - prev.x).hypot(p.y - prev.y) / dt);
        yaw_rate.push(wrap_angle(p.yaw - prev.yaw) / dt);
        prev = *p;
    }
    let diff = |v: &[f64]| v.windows(2).map(|w| (w[1] - w[0]) / dt).collect::<Vec<f64>>();
    let accel = diff(&speed);
    let lat: Vec<f64> = speed.iter().zip(&yaw_rate).map(|(v, w)| v * w).collect();
    let lo = accel.iter().fold(0.0f64, |m, &a| m.min(a));
    let hi = accel.iter().fold(0.0f64, |m, &a| m.max(a));
    [lo, hi, max_abs(&lat), max_abs(&diff(&accel)), max_abs(&yaw_rate), max_abs(&diff(&yaw_rate))]
}

/// The metrics of `pred` (one pose per ground-truth future step) against `scene`.
pub fn score(scene: &Scene, pred: &[Pose]) -> Result<SceneMetrics, String> {
    let truth = truth_poses(scene);
    if pred.len() != truth.len() || truth.is_empty() {
        return Err(format!("{} predicted poses for {} future steps", pred.len(), truth.len()));
    }
    if pred.iter().any(|p| ![p.x, p.y, p.yaw].iter().all(|v| v.is_finite())) {
        return Err("predicted poses are not finite".into());
    }
    let l2: Vec<f64> = pred.iter().zip(&truth).map(|(p, g)| (p.x - g.x).hypot(p.y - g.y)).collect();
    let he: Vec<f64> = pred.iter().zip(&truth).map(|(p, g)| wrap_angle(p.yaw - g.yaw).abs()).collect();
    let n = l2.len() as f64;
    let polys: Vec<Vec<[f64; 2]>> = scene.truth.lanes.iter().map(|l| lane_polygon(&l.left, &l.right)).collect();
    Ok(SceneMetrics {
        ade: l2.iter().sum::<f64>() / n,
        fde: l2[l2.len() - 1],
        ahe: he.iter().sum::<f64>() / n,
        fhe: he[he.len() - 1],
        l2,
        collision: collides(scene, pred),
        gt_collision: collides(scene, &truth),
        off_road: off_road(&polys, pred),
        gt_off_road: off_road(&polys, &truth),
        comfort: comfort_values(pred, scene.dt_s),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constant_speed_straight_line_is_comfortable() {
        let poses: Vec<Pose> =
            (1..=8).map(|k| Pose { t: k as f64 * 0.5, x: k as f64 * 5.0, y: 0.0, yaw: 0.0 }).collect();
        let c = comfort_values(&poses, 0.5);
        assert_eq!(c, [0.0; 6]);
        // Braking from 10 m/s to 0 in one step: −20 m/s².
        let mut stop = poses.clone();
        for p in stop.iter_mut().skip(1) {
            p.x = 5.0;
        }
        let c = comfort_values(&stop, 0.5);
        assert!((c[0] + 20.0).abs() < 1e-9, "{c:?}");
    }
}
