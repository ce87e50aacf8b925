//! The post-tuner's settings (`[post_tune]` in the server config) and their validation.

use serde::{Deserialize, Serialize};

/// Bounds and search settings of the post-tuner; lives in the server config.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PostTuneConfig {
    /// Run the post-tuner; when false the raw trajectory is returned (non-finite values held).
    pub enabled: bool,
    /// Bound (m/s², > 0) on the lateral acceleration about the reference line, |D₂ℓ| <=
    /// max_lat_accel_mps2 * dt² (Eq. post-lat's D₂ penalty as a bound); the turn the reference
    /// follows is not counted.
    pub max_lat_accel_mps2: f64,
    /// Bound (m/s², > 0) on the longitudinal acceleration: |D₂s| <= max_long_accel_mps2 * dt²
    /// (Eq. post-long's D₂ penalty as a bound).
    pub max_long_accel_mps2: f64,
    /// Maximum ascent iterations per waypoint in the lane anchor search (<= 1000).
    pub anchor_steps: u32,
    /// Initial anchor search step (m); halved whenever a step either way fails to increase P.
    pub anchor_step_m: f64,
    /// Largest lateral distance (m) of a lane anchor from its waypoint (a centre farther away
    /// is anchored at this distance toward it), and of any lateral correction from the waypoint
    /// it corrects, per refinement.
    pub anchor_max_offset_m: f64,
    /// Minimum P at the anchor for a waypoint to get one, in [0, 1].
    pub anchor_min_likelihood: f64,
    /// How near (in pixels of the map, in [0, 1]) an anchor brings a waypoint to the lane
    /// centre it found: a waypoint within this distance of the ridge stays where it is, one
    /// farther moves to this distance from it. A lane centre drawn as whole pixels (the models'
    /// binary rasters) is only known to within half a pixel, so pulling every waypoint onto the
    /// lit pixel's centre moves the plan by up to half a pixel whenever the grid shifts under
    /// the car; 0 anchors on the ridge itself (a map whose profile gives the centre sub-pixel).
    pub anchor_tolerance_px: f64,
    /// Largest change (m) of a waypoint's arc length s by the longitudinal smoothing (keeping s
    /// monotone takes precedence).
    pub max_long_shift_m: f64,
    /// Yaw rate limit (rad/s): |Δyaw| <= max_yaw_rate_rad_s * dt per step, from the start yaw 0.
    pub max_yaw_rate_rad_s: f64,
    /// Bound (rad/s², > 0) on the yaw acceleration: |D₂yaw| <= max_yaw_accel_rad_s2 * dt².
    pub max_yaw_accel_rad_s2: f64,
    /// The lead guard (`lead.rs`): cap each waypoint's arc length where an IDM follower of the
    /// vehicles of the rasters that are in the plan's way would be. Not part of the paper's §3.3;
    /// on by default, with the road guard (chosen on val, `docs/ARCHITECTURE.md`).
    pub lead_guard: bool,
    /// Time gap (s, >= 0) the guard's follower keeps to a vehicle ahead (times its own speed),
    /// on top of the standstill gap.
    pub lead_headway_s: f64,
    /// Gap (m, >= 0) between bumpers the guard keeps to a stopped vehicle ahead.
    pub lead_standstill_m: f64,
    /// How far (m, > 0) sideways from the plan a vehicle's centre may be and still be in its way.
    pub lead_corridor_m: f64,
    /// How far (m, >= 0) a vehicle's blob one history frame earlier may lie from where its
    /// velocity so far puts it (at first: where it would be had it moved as the ego did), to be
    /// matched to it.
    pub lead_match_m: f64,
    /// Hardest braking (m/s², > 0) the guard asks for: where a gap cannot be kept braking this
    /// hard from the current speed, it brakes this hard and no harder. The road guard brakes
    /// within the same bound.
    pub lead_max_decel_mps2: f64,
    /// The road guard (`lead.rs`): where the ego's box, driven along the plan's path, would
    /// first put a front corner off the drivable area of the current raster, the lead guard's
    /// follower stops the plan `road_margin_m` short of it, as behind a stopped car (the lead
    /// guard's time gap, standstill gap and braking bound). Not part of the paper's §3.3.
    pub road_guard: bool,
    /// How far short (m, >= 0) of the first arc length at which a front corner leaves the
    /// drivable area the road guard stops the ego's centre.
    pub road_margin_m: f64,
    /// With the road guard on: where the plan's path would leave the road, move its waypoints
    /// (at the distances it drives) onto a path traced along the lane centre the ego is on, when
    /// that stays on the road longer (`follow.rs`). Not part of the paper's §3.3.
    pub road_follow_lane: bool,
}

impl Default for PostTuneConfig {
    #[rustfmt::skip]
    fn default() -> Self {
        Self {
            enabled: true, max_lat_accel_mps2: 2.0, max_long_accel_mps2: 6.0,
            anchor_steps: 30, anchor_step_m: 0.25, anchor_max_offset_m: 1.5, anchor_min_likelihood: 0.3,
            anchor_tolerance_px: 0.5,
            max_long_shift_m: 1.0, max_yaw_rate_rad_s: 1.0, max_yaw_accel_rad_s2: 2.0,
            lead_guard: true, lead_headway_s: 0.6, lead_standstill_m: 1.5, lead_corridor_m: 2.0, lead_match_m: 4.0,
            lead_max_decel_mps2: 3.0, road_guard: true, road_margin_m: 1.0, road_follow_lane: false,
        }
    }
}

impl PostTuneConfig {
    pub fn validate(&self) -> Result<(), String> {
        // (key, value, lower bound, lower bound exclusive, upper bound)
        let inf = f64::INFINITY;
        let checks = [
            ("max_lat_accel_mps2", self.max_lat_accel_mps2, 0.0, true, inf),
            ("max_long_accel_mps2", self.max_long_accel_mps2, 0.0, true, inf),
            ("anchor_steps", f64::from(self.anchor_steps), 0.0, false, 1000.0),
            ("anchor_step_m", self.anchor_step_m, 0.0, true, inf),
            ("anchor_max_offset_m", self.anchor_max_offset_m, 0.0, false, inf),
            ("anchor_min_likelihood", self.anchor_min_likelihood, 0.0, false, 1.0),
            ("anchor_tolerance_px", self.anchor_tolerance_px, 0.0, false, 1.0),
            ("max_long_shift_m", self.max_long_shift_m, 0.0, false, inf),
            ("max_yaw_rate_rad_s", self.max_yaw_rate_rad_s, 0.0, true, inf),
            ("max_yaw_accel_rad_s2", self.max_yaw_accel_rad_s2, 0.0, true, inf),
            ("lead_headway_s", self.lead_headway_s, 0.0, false, inf),
            ("lead_standstill_m", self.lead_standstill_m, 0.0, false, inf),
            ("lead_corridor_m", self.lead_corridor_m, 0.0, true, inf),
            ("lead_match_m", self.lead_match_m, 0.0, false, inf),
            ("lead_max_decel_mps2", self.lead_max_decel_mps2, 0.0, true, inf),
            ("road_margin_m", self.road_margin_m, 0.0, false, inf),
        ];
        for (key, v, lo, strict, hi) in checks {
            if !(v.is_finite() && (v > lo || (!strict && v == lo)) && v <= hi) {
                let op = if strict { ">" } else { ">=" };
                let upper = if hi.is_finite() { format!(" and <= {hi}") } else { String::new() };
                return Err(format!("post_tune.{key}: expected a finite value {op} {lo}{upper}, got {v}"));
            }
        }
        Ok(())
    }
}
