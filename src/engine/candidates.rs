//! Scoring of the K sampled candidates of one scene: the model's log-probability, less a
//! penalty for each future step where the candidate's own predicted BEV (decoded with
//! `bev_decoder`) puts another vehicle on the ego's footprint. Each forecast raster is in the
//! ego frame of its own step, like the history rasters, so the footprint sits at the ego pixel.
use serde::{Deserialize, Serialize};

use super::decode::Row;
use super::error::EngineError;
use super::graphs::{Graph, Graphs};
use super::{Model, PlanInput};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CandidateConfig {
    /// Score subtracted per future step with a predicted collision (log-probability units).
    pub collision_penalty: f64,
    /// Ego box length (m), centred on the ego pixel.
    pub ego_length_m: f64,
    /// Ego box width (m).
    pub ego_width_m: f64,
    /// Vehicle probability over the footprint above which a step counts as a collision.
    pub occupancy_threshold: f32,
}

impl Default for CandidateConfig {
    fn default() -> Self {
        Self { collision_penalty: 10.0, ego_length_m: 4.5, ego_width_m: 1.9, occupancy_threshold: 0.5 }
    }
}

impl CandidateConfig {
    pub fn validate(&self) -> Result<(), String> {
        let ok = |k: &str, v: f64| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(format!("candidates.{k}: expected a finite value >= 0, got {v}"))
            }
        };
        ok("collision_penalty", self.collision_penalty)?;
        ok("ego_length_m", self.ego_length_m)?;
        ok("ego_width_m", self.ego_width_m)?;
        if !(0.0..=1.0).contains(&self.occupancy_threshold) {
            return Err(format!("candidates.occupancy_threshold: expected 0..1, got {}", self.occupancy_threshold));
        }
        Ok(())
    }
}

/// Pixel indices (row-major within one plane) covered by the ego box at the ego pixel.
pub fn footprint(model: &Model, cc: &CandidateConfig) -> Vec<usize> {
    let r = &model.manifest.raster;
    let mpp = r.meters_per_pixel;
    let mut px = Vec::new();
    for row in 0..r.height as usize {
        for col in 0..r.width as usize {
            let x = (r.ego_row as f64 - row as f64) * mpp;
            let y = (r.ego_col as f64 - col as f64) * mpp;
            if x.abs() <= cc.ego_length_m / 2.0 && y.abs() <= cc.ego_width_m / 2.0 {
                px.push(row * r.width as usize + col);
            }
        }
    }
    px
}

/// Collision steps per row; rows of single-candidate scenes are not checked (0).
pub fn predicted_collisions(
    graphs: &mut Graphs,
    model: &Model,
    inputs: &[PlanInput],
    rows: &[Row],
    cc: &CandidateConfig,
) -> Result<Vec<u32>, EngineError> {
    let mut hits = vec![0u32; rows.len()];
    let checked: Vec<usize> = (0..rows.len()).filter(|&i| inputs[rows[i].scene].num_samples > 1).collect();
    let r = &model.manifest.raster;
    let Some(veh) = r.channel("vehicles") else {
        return Ok(hits);
    };
    if checked.is_empty() {
        return Ok(hits);
    }
    let (t, m) = (model.layout.t, model.layout.m);
    let mut tokens = Vec::with_capacity(checked.len() * t * m);
    for &i in &checked {
        for step in &rows[i].out.bev {
            tokens.extend(step.iter().map(|c| *c as i64));
        }
    }
    let n = tokens.len() / m;
    let (probs, _) = graphs.decode_bev(tokens, n, m)?;
    let (plane, c) = (r.plane(), r.num_channels());
    if probs.len() != n * c * plane {
        let msg = format!("returned {} values, expected {}", probs.len(), n * c * plane);
        return Err(EngineError::output(Graph::BevDecoder, msg));
    }
    let fp = footprint(model, cc);
    for (j, &i) in checked.iter().enumerate() {
        for s in 0..t {
            let base = ((j * t + s) * c + veh) * plane;
            let max = fp.iter().map(|p| probs[base + p]).fold(0.0f32, f32::max);
            if max > cc.occupancy_threshold {
                hits[i] += 1;
            }
        }
    }
    Ok(hits)
}
