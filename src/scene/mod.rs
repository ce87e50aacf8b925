//! Scene shards (docs/SCENE_FORMAT.md), written by `dap_train.data`: each record is one logged
//! scene with the request fields (command, ego history, BEV history) and the ground truth the
//! metrics and rewards need (future poses, every agent's box at every step, lane geometry).
//!
//! `SceneReader` streams a shard one record at a time; every error names the file and the
//! record.
pub mod arrays;
pub mod format;
pub mod json;

use std::path::Path;

use serde::Deserialize;

use crate::proto::{
    Agent as ObservedAgent, AgentClass, BevRaster, EgoState, Lane as ObservedLane, LaneBoundary, PlanRequest, Point2,
    SamplingOptions, SceneObservation,
};
use crate::spec::RasterSpec;
pub use format::{is_scene_shard, SceneError, FORMAT_VERSION};
use json::{ego_states, EgoJson};

#[derive(Debug, Deserialize)]
struct AgentsJson {
    ids: Vec<i64>,
    kinds: Vec<String>,
    times: Vec<f64>,
}

#[derive(Debug, Deserialize)]
struct LaneJson {
    id: String,
    width: f64,
    left: String,
    right: String,
    points: u64,
}

#[derive(Debug, Deserialize)]
struct EgoSize {
    length: f64,
    width: f64,
}

/// The JSON header of a record. Unknown fields are ignored: additions that old readers may
/// skip keep the format version.
#[derive(Debug, Deserialize)]
struct HeaderJson {
    scene_id: String,
    family: String,
    split: String,
    seed: u64,
    t0_s: f64,
    dt_s: f64,
    command: i32,
    ego: EgoSize,
    ego_history: Vec<EgoJson>,
    ego_future: Vec<EgoJson>,
    raster: RasterSpec,
    agents: AgentsJson,
    lanes: Vec<LaneJson>,
    arrays: arrays::ArrayIndex,
    #[serde(default)]
    source: serde_json::Value,
}

/// An agent's oriented box at one step, in the ego frame at t = 0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AgentBox {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub length: f64,
    pub width: f64,
    pub speed: f64,
}

#[derive(Debug, Clone)]
pub struct Agent {
    pub id: i64,
    /// "vehicle" or "obstacle".
    pub kind: String,
    /// One entry per `GroundTruth::agent_times`; `None` where the agent is absent.
    pub boxes: Vec<Option<AgentBox>>,
}

/// A lane piece inside the crop disc; `left`/`right` are its side lines at the same stations
/// as `centre` (the drivable polygon is `left` then `right` reversed).
#[derive(Debug, Clone)]
pub struct Lane {
    pub id: String,
    pub width: f64,
    /// "none", "striped" or "continuous".
    pub left_type: String,
    pub right_type: String,
    pub centre: Vec<[f64; 2]>,
    pub left: Vec<[f64; 2]>,
    pub right: Vec<[f64; 2]>,
}

#[derive(Debug, Clone)]
pub struct GroundTruth {
    /// t = dt … T·dt: the expert's future in the ego frame at t = 0.
    pub future: Vec<EgoState>,
    /// The times of the agent boxes: the H history steps, then the T future steps.
    pub agent_times: Vec<f64>,
    pub agents: Vec<Agent>,
    pub lanes: Vec<Lane>,
    pub bev_future: Vec<BevRaster>,
}

/// One scene, decoded and checked.
#[derive(Debug, Clone)]
pub struct Scene {
    pub scene_id: String,
    pub family: String,
    pub split: String,
    pub seed: u64,
    pub t0_s: f64,
    pub dt_s: f64,
    pub command: i32,
    pub ego_length: f64,
    pub ego_width: f64,
    pub raster: RasterSpec,
    pub ego_history: Vec<EgoState>,
    pub bev_history: Vec<BevRaster>,
    pub truth: GroundTruth,
    pub source: serde_json::Value,
}

impl Scene {
    /// The Plan request of this scene (the same fields `json::SceneJson::to_request` fills).
    pub fn to_request(&self, sampling: Option<SamplingOptions>) -> PlanRequest {
        PlanRequest {
            scene_id: self.scene_id.clone(),
            command: self.command,
            ego_history: self.ego_history.clone(),
            bev_history: self.bev_history.clone(),
            sampling,
            return_bev_forecast: false,
            skip_post_tuning: false,
            model: String::new(),
            decode_bev_forecast: false,
            ..Default::default()
        }
    }
}

/// A side-line type of the shard ("none", "striped", "continuous") as a `LaneBoundary`.
fn boundary(kind: &str) -> LaneBoundary {
    match kind {
        "none" => LaneBoundary::None,
        "striped" => LaneBoundary::Striped,
        "continuous" => LaneBoundary::Continuous,
        _ => LaneBoundary::Unknown,
    }
}

impl Scene {
    /// What a simulator would send for history frame `k` (docs/OBSERVATIONS.md): the agents
    /// present at that step and the lanes with their side lines, in the ego frame at t = 0 like
    /// the ego history. `None` past the history.
    pub fn observation(&self, k: usize) -> Option<SceneObservation> {
        if k >= self.ego_history.len() {
            return None;
        }
        let pts = |v: &[[f64; 2]]| v.iter().map(|p| Point2 { x: p[0], y: p[1] }).collect();
        let agents = self
            .truth
            .agents
            .iter()
            .filter_map(|a| {
                let b = a.boxes.get(k).copied().flatten()?;
                let class = if a.kind == "obstacle" { AgentClass::Obstacle } else { AgentClass::Vehicle };
                Some(ObservedAgent {
                    x: b.x,
                    y: b.y,
                    yaw: b.yaw,
                    speed: b.speed,
                    length: b.length,
                    width: b.width,
                    class: class as i32,
                })
            })
            .collect();
        let lanes = self
            .truth
            .lanes
            .iter()
            .map(|l| ObservedLane {
                centerline: pts(&l.centre),
                width_m: l.width,
                left_boundary: boundary(&l.left_type) as i32,
                right_boundary: boundary(&l.right_type) as i32,
                left_line: pts(&l.left),
                right_line: pts(&l.right),
            })
            .collect();
        Some(SceneObservation { agents, lanes })
    }
}

fn rasters(
    a: &arrays::ArrayIndex,
    blob: &[u8],
    name: &str,
    r: &RasterSpec,
    frames: usize,
) -> Result<Vec<BevRaster>, String> {
    let c = r.channels.len() as u64;
    let want = [frames as u64, c, r.height as u64, r.width as u64];
    let v = arrays::view(a, blob, name)?;
    let data = v.expect_shape(name, &want)?.to_u8(name)?;
    let frame = c.checked_mul(r.height as u64).and_then(|v| v.checked_mul(r.width as u64));
    let frame = match frame {
        Some(f) if f > 0 && f <= arrays::MAX_ELEMENTS && frames > 0 => f as usize,
        _ => return Err(format!("arrays.{name}: no rasters of shape {want:?}")),
    };
    let (channels, height, width) = (c as u32, r.height, r.width);
    Ok(data.chunks_exact(frame).map(|d| BevRaster { channels, height, width, data: d.to_vec() }).collect())
}

fn points(v: &[f32], at: usize) -> [f64; 2] {
    [v[at] as f64, v[at + 1] as f64]
}

fn decode(h: HeaderJson, blob: &[u8]) -> Result<Scene, String> {
    let (nh, nt) = (h.ego_history.len(), h.ego_future.len());
    let bev_history = rasters(&h.arrays, blob, "bev_history", &h.raster, nh)?;
    let bev_future = rasters(&h.arrays, blob, "bev_future", &h.raster, nt)?;
    let (steps, n) = (h.agents.times.len(), h.agents.ids.len());
    if h.agents.kinds.len() != n {
        return Err(format!("agents: {} ids but {} kinds", n, h.agents.kinds.len()));
    }
    let boxes = arrays::view(&h.arrays, blob, "agent_boxes")?;
    let boxes = boxes.expect_shape("agent_boxes", &[steps as u64, n as u64, 6])?.to_f32("agent_boxes")?;
    let valid = arrays::view(&h.arrays, blob, "agent_valid")?;
    let valid = valid.expect_shape("agent_valid", &[steps as u64, n as u64])?.to_u8("agent_valid")?;
    let mut agents: Vec<Agent> = h
        .agents
        .ids
        .iter()
        .zip(&h.agents.kinds)
        .map(|(&id, kind)| Agent { id, kind: kind.clone(), boxes: Vec::with_capacity(steps) })
        .collect();
    for k in 0..steps {
        for (j, agent) in agents.iter_mut().enumerate() {
            let at = (k * n + j) * 6;
            let b = &boxes[at..at + 6];
            let entry = if valid[k * n + j] != 0 {
                if b.iter().any(|v| !v.is_finite()) {
                    return Err(format!("agent_boxes[{k}][{j}]: marked valid but not finite"));
                }
                let f = |i: usize| b[i] as f64;
                Some(AgentBox { x: f(0), y: f(1), yaw: f(2), length: f(3), width: f(4), speed: f(5) })
            } else {
                None
            };
            agent.boxes.push(entry);
        }
    }
    let total =
        h.lanes.iter().try_fold(0u64, |acc, l| acc.checked_add(l.points)).ok_or("lanes: point counts overflow")?;
    let pts = arrays::view(&h.arrays, blob, "lane_points")?;
    let pts = pts.expect_shape("lane_points", &[total, 3, 2])?.to_f32("lane_points")?;
    if pts.iter().any(|v| !v.is_finite()) {
        return Err("lane_points: not finite".into());
    }
    let mut lanes = Vec::with_capacity(h.lanes.len());
    let mut row = 0usize;
    for l in h.lanes {
        let m = l.points as usize; // fits: the sum was checked against the array's length
        let station = |i: usize, side: usize| points(&pts, (i * 3 + side) * 2);
        lanes.push(Lane {
            id: l.id,
            width: l.width,
            left_type: l.left,
            right_type: l.right,
            centre: (row..row + m).map(|i| station(i, 0)).collect(),
            left: (row..row + m).map(|i| station(i, 1)).collect(),
            right: (row..row + m).map(|i| station(i, 2)).collect(),
        });
        row += m;
    }
    Ok(Scene {
        scene_id: h.scene_id,
        family: h.family,
        split: h.split,
        seed: h.seed,
        t0_s: h.t0_s,
        dt_s: h.dt_s,
        command: h.command,
        ego_length: h.ego.length,
        ego_width: h.ego.width,
        raster: h.raster,
        ego_history: ego_states(&h.ego_history),
        bev_history,
        truth: GroundTruth {
            future: ego_states(&h.ego_future),
            agent_times: h.agents.times,
            agents,
            lanes,
            bev_future,
        },
        source: h.source,
    })
}

/// Streams the scenes of one shard, in order.
pub struct SceneReader {
    records: format::RecordReader,
}

impl SceneReader {
    pub fn open(path: impl AsRef<Path>) -> Result<Self, SceneError> {
        Ok(SceneReader { records: format::RecordReader::open(path)? })
    }

    /// A shard held in memory; `name` stands for the file in errors.
    pub fn from_bytes(name: &str, bytes: Vec<u8>) -> Result<Self, SceneError> {
        Ok(SceneReader { records: format::RecordReader::from_bytes(name, bytes)? })
    }

    /// Scene `index` (0-based); the records before it are checked (framing and checksum) but
    /// not decoded.
    pub fn read_index(path: impl AsRef<Path>, index: usize) -> Result<Scene, SceneError> {
        let mut r = Self::open(path)?;
        let mut seen = 0;
        while let Some(rec) = r.records.next_record() {
            let rec = rec?;
            if rec.index == index {
                return r.decode(rec);
            }
            seen = rec.index + 1;
        }
        Err(SceneError {
            file: r.records.path().to_string(),
            record: None,
            message: format!("has {seen} records, no record {index}"),
        })
    }

    fn decode(&self, rec: format::RawRecord) -> Result<Scene, SceneError> {
        let h: HeaderJson =
            serde_json::from_slice(&rec.header).map_err(|e| self.records.error(rec.index, format!("header: {e}")))?;
        decode(h, &rec.blob).map_err(|e| self.records.error(rec.index, e))
    }
}

impl Iterator for SceneReader {
    type Item = Result<Scene, SceneError>;

    fn next(&mut self) -> Option<Self::Item> {
        let rec = self.records.next_record()?;
        Some(rec.and_then(|r| self.decode(r)))
    }
}
