//! What `dap-cli` needs: requests from scene files (a shard record or the JSON form), the
//! connection options (TLS, the bearer token), open-loop scoring, rendering and the benchmark.
pub mod bench;
pub mod connect;
pub mod render;
pub mod resolve;
pub mod score;

use crate::proto::{ActionDecode, PlanRequest, SamplingOptions};
use crate::scene::json::{read_scene, split_spec, SceneListJson};

/// The sampling options of greedy requests that ask for `rule`; None (the server's defaults) for
/// the model's own rule.
pub fn greedy_sampling(rule: ActionDecode) -> Option<SamplingOptions> {
    (rule != ActionDecode::ModelDefault).then(|| SamplingOptions { action_decode: rule as i32, ..Default::default() })
}

/// The request of `FILE` or `FILE#index`: record `index` (default 0) of a scene shard
/// (`.dapscene`, docs/SCENE_FORMAT.md), or a scene of a JSON scene list or scene file.
pub fn read_request(spec: &str, sampling: Option<SamplingOptions>) -> Result<PlanRequest, String> {
    let (path, index) = split_spec(spec)?;
    if crate::scene::is_scene_shard(path) {
        let s = crate::scene::SceneReader::read_index(path, index.unwrap_or(0)).map_err(|e| e.to_string())?;
        return Ok(s.to_request(sampling));
    }
    read_scene(spec)?.to_request(sampling)
}

/// The requests of every scene in a JSON scene list or a scene shard.
pub fn read_requests(path: &str) -> Result<Vec<PlanRequest>, String> {
    if crate::scene::is_scene_shard(path) {
        let reader = crate::scene::SceneReader::open(path).map_err(|e| e.to_string())?;
        return reader.map(|s| s.map(|s| s.to_request(None)).map_err(|e| e.to_string())).collect();
    }
    let text = std::fs::read_to_string(path).map_err(|e| format!("{path}: {e}"))?;
    let list: SceneListJson = serde_json::from_str(&text).map_err(|e| format!("{path}: not a scene list: {e}"))?;
    list.scenes.iter().map(|s| s.to_request(None)).collect()
}
