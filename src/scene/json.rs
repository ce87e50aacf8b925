//! Scenes in the JSON form of the fixtures (`tests/fixtures/parity.json`): a scene list or a
//! single scene, each with the request fields and base64 rasters.
use base64::Engine as _;
use serde::Deserialize;

use crate::proto::{BevRaster, EgoState, PlanRequest, Pose2D, SamplingOptions};

#[derive(Debug, Deserialize)]
pub struct PoseJson {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

#[derive(Debug, Deserialize)]
pub struct EgoJson {
    pub pose: PoseJson,
    pub t: f64,
    pub speed: f64,
    #[serde(default)]
    pub acceleration: f64,
}

#[derive(Debug, Deserialize)]
pub struct RasterJson {
    pub channels: u32,
    pub height: u32,
    pub width: u32,
    /// base64 of the uint8 C×H×W bytes.
    pub data: String,
}

/// One scene as the fixtures (`tests/fixtures/parity.json`) store it.
#[derive(Debug, Deserialize)]
pub struct SceneJson {
    pub scene_id: String,
    pub command: i32,
    pub ego_history: Vec<EgoJson>,
    pub bev_history: Vec<RasterJson>,
    #[serde(default)]
    pub expected: Option<serde_json::Value>,
}

#[derive(Debug, Deserialize)]
pub struct SceneListJson {
    pub scenes: Vec<SceneJson>,
}

/// The ego history as the request carries it.
pub fn ego_states(rows: &[EgoJson]) -> Vec<EgoState> {
    rows.iter()
        .map(|e| EgoState {
            pose: Some(Pose2D { x: e.pose.x, y: e.pose.y, yaw: e.pose.yaw }),
            t: e.t,
            speed: e.speed,
            acceleration: e.acceleration,
        })
        .collect()
}

impl SceneJson {
    pub fn to_request(&self, sampling: Option<SamplingOptions>) -> Result<PlanRequest, String> {
        let mut bev = Vec::with_capacity(self.bev_history.len());
        for (i, r) in self.bev_history.iter().enumerate() {
            let data = base64::engine::general_purpose::STANDARD
                .decode(&r.data)
                .map_err(|e| format!("{}: bev_history[{i}].data: not base64: {e}", self.scene_id))?;
            bev.push(BevRaster { channels: r.channels, height: r.height, width: r.width, data });
        }
        Ok(PlanRequest {
            scene_id: self.scene_id.clone(),
            command: self.command,
            ego_history: ego_states(&self.ego_history),
            bev_history: bev,
            sampling,
            return_bev_forecast: false,
            skip_post_tuning: false,
            model: String::new(),
            decode_bev_forecast: false,
            ..Default::default()
        })
    }
}

/// `FILE#index` → (FILE, Some(index)); `FILE` → (FILE, None).
pub fn split_spec(spec: &str) -> Result<(&str, Option<usize>), String> {
    Ok(match spec.rsplit_once('#') {
        Some((p, i)) => (p, Some(i.parse::<usize>().map_err(|_| format!("{spec}: index after # must be a number"))?)),
        None => (spec, None),
    })
}

/// Reads `FILE` or `FILE#index` (a scene list) or a single scene JSON file.
pub fn read_scene(spec: &str) -> Result<SceneJson, String> {
    let (path, index) = split_spec(spec)?;
    let text = std::fs::read_to_string(path).map_err(|e| format!("{path}: cannot read: {e}"))?;
    if let Ok(list) = serde_json::from_str::<SceneListJson>(&text) {
        let i = index.unwrap_or(0);
        let n = list.scenes.len();
        return list.scenes.into_iter().nth(i).ok_or_else(|| format!("{path}: has {n} scenes, no index {i}"));
    }
    serde_json::from_str::<SceneJson>(&text).map_err(|e| format!("{path}: not a scene file: {e}"))
}
