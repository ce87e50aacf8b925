//! `manifest.json`: the contract between the exported graphs and the server
//! (docs/ONNX_CONTRACT.md). Everything the server needs about the model is read from here.
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::sample::ActionRule;
use crate::error::ModelError;
use crate::spec::{ActionSpec, RasterSpec, Vocab, VocabSpec};
use crate::tokens::ActionTokenizer;

/// Schema 2: the planner graph of form 2 (a fixed-capacity KV cache written in place,
/// docs/ONNX_CONTRACT.md). Schema 1 (the concatenating cache) is refused with a message saying so.
pub const SCHEMA_VERSION: u32 = 2;
/// The planner's inputs before the per-layer caches.
pub const PLANNER_INPUTS: [&str; 7] =
    ["input_ids", "step_ids", "slot_ids", "type_ids", "attention_mask", "write_index", "logit_index"];

/// The planner's optional input of the ego's own state, f32[B, F], after the per-layer caches.
pub const EGO_STATE_INPUT: &str = "ego_state";

/// The planner graph's input names for `layers` layers, in order; `ego_state` last when the
/// model takes the ego's state (the manifest's `ego_state` section).
pub fn planner_inputs(layers: usize, ego_state: bool) -> Vec<String> {
    let mut v: Vec<String> = PLANNER_INPUTS.iter().map(|s| s.to_string()).collect();
    for l in 0..layers {
        v.push(format!("past_key_{l}"));
        v.push(format!("past_value_{l}"));
    }
    if ego_state {
        v.push(EGO_STATE_INPUT.to_string());
    }
    v
}

/// The planner graph's output names for `layers` layers, in order.
pub fn planner_outputs(layers: usize) -> Vec<String> {
    let mut v = vec!["logits".to_string()];
    for l in 0..layers {
        v.push(format!("present_key_{l}"));
        v.push(format!("present_value_{l}"));
    }
    v
}

/// `decoding`: how greedy plans pick their tokens.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DecodingSpec {
    /// "argmax" or "expected" (`sample::ActionRule`).
    #[serde(default)]
    pub action: ActionRule,
}

/// A quantity of the ego's own state that the planner can be given (`ego_state.features`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EgoFeature {
    /// `EgoState.speed` (m/s) of the ego state at t = 0: the request's last `ego_history`
    /// entry, or a stream tick's newest state.
    Speed,
}

impl EgoFeature {
    /// Every known feature, as the manifest names them.
    pub const ALL: [Self; 1] = [Self::Speed];

    pub fn name(self) -> &'static str {
        match self {
            Self::Speed => "speed",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|f| f.name() == name)
    }

    /// The feature's raw value for the ego at t = 0, whose speed is `speed` (m/s).
    pub fn raw(self, speed: f64) -> f64 {
        match self {
            Self::Speed => speed,
        }
    }
}

/// One entry of `ego_state.features`: the value fed is (raw − offset) × scale.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EgoFeatureSpec {
    pub name: String,
    pub offset: f64,
    pub scale: f64,
}

/// `ego_state`: the planner takes the ego's own state as its last input, f32[B, F].
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EgoStateSpec {
    /// The graph input's name: exactly `ego_state`.
    pub input: String,
    /// F features, in the order of the input's second axis.
    pub features: Vec<EgoFeatureSpec>,
}

/// The checked `ego_state` section: what the server feeds the planner for each row.
#[derive(Debug, Clone, PartialEq)]
pub struct EgoStateInput {
    /// (feature, offset, scale), in the input's order.
    pub features: Vec<(EgoFeature, f64, f64)>,
}

impl EgoStateInput {
    /// F, the input's second axis.
    pub fn len(&self) -> usize {
        self.features.len()
    }

    pub fn is_empty(&self) -> bool {
        self.features.is_empty()
    }

    /// The feature names, in order.
    pub fn names(&self) -> Vec<&'static str> {
        self.features.iter().map(|(f, _, _)| f.name()).collect()
    }

    /// One row's F values, (raw − offset) × scale as f32, for the ego at t = 0 at `speed`.
    pub fn values(&self, speed: f64) -> Vec<f32> {
        self.features.iter().map(|&(f, offset, scale)| ((f.raw(speed) - offset) * scale) as f32).collect()
    }
}

impl EgoStateSpec {
    /// Checks the section; Err names the field and the problem.
    pub fn resolve(&self) -> Result<EgoStateInput, String> {
        if self.input != EGO_STATE_INPUT {
            return Err(format!(
                "ego_state.input: {:?}, expected {EGO_STATE_INPUT:?} (the planner graph's input name)",
                self.input
            ));
        }
        if self.features.is_empty() {
            return Err("ego_state.features: empty, expected at least one feature".into());
        }
        let known: Vec<&str> = EgoFeature::ALL.iter().map(|f| f.name()).collect();
        let mut features = Vec::with_capacity(self.features.len());
        for (i, f) in self.features.iter().enumerate() {
            let feature = EgoFeature::from_name(&f.name).ok_or_else(|| {
                format!("ego_state.features[{i}].name: unknown feature {:?}, the known features are {known:?}", f.name)
            })?;
            if !f.offset.is_finite() {
                return Err(format!("ego_state.features[{i}].offset: expected a finite number, got {}", f.offset));
            }
            if !f.scale.is_finite() || f.scale == 0.0 {
                return Err(format!(
                    "ego_state.features[{i}].scale: expected a finite number other than 0, got {}",
                    f.scale
                ));
            }
            features.push((feature, f.offset, f.scale));
        }
        Ok(EgoStateInput { features })
    }
}

#[derive(Debug, Clone, Deserialize)]
pub struct ModelDims {
    pub n_layers: usize,
    pub n_heads: usize,
    pub d_model: usize,
    pub head_dim: usize,
    pub n_experts: usize,
    pub expert_top_k: usize,
    pub d_expert: usize,
    pub parameters: u64,
    pub flops_per_plan: f64,
}

#[derive(Debug, Clone, Deserialize)]
pub struct GraphSpec {
    pub file: String,
    pub sha256: String,
    pub inputs: Vec<String>,
    pub outputs: Vec<String>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Graphs {
    pub bev_encoder: GraphSpec,
    pub bev_decoder: GraphSpec,
    pub planner: GraphSpec,
    /// The int8 planner (static QDQ quantization; docs/ONNX_CONTRACT.md), same inputs and
    /// outputs; absent when the model ships fp32 only.
    #[serde(default)]
    pub planner_int8: Option<GraphSpec>,
}

/// The planner graph a server runs (config `precision`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    #[default]
    Fp32,
    Int8,
}

impl Precision {
    pub fn name(self) -> &'static str {
        match self {
            Self::Fp32 => "fp32",
            Self::Int8 => "int8",
        }
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[derive(Debug, Clone, Deserialize)]
pub struct Manifest {
    pub schema_version: u32,
    pub name: String,
    pub version: String,
    pub history_steps: usize,
    pub horizon_steps: usize,
    pub dt_s: f64,
    pub bev_tokens_per_step: usize,
    pub codebook_size: usize,
    /// Positions of the planner's per-row KV cache: (H + T)(M + 1) + 1.
    pub kv_capacity: usize,
    pub raster: RasterSpec,
    pub vocab: VocabSpec,
    pub actions: ActionSpec,
    /// Absent in manifests written before it existed: argmax.
    #[serde(default)]
    pub decoding: DecodingSpec,
    /// The ego's own state fed to the planner; absent: the planner does not take it.
    #[serde(default)]
    pub ego_state: Option<EgoStateSpec>,
    pub model: ModelDims,
    pub graphs: Graphs,
}

impl Manifest {
    /// Reads and checks `dir/manifest.json`; every error names the file and the problem.
    pub fn load(dir: &Path) -> Result<(Self, PathBuf), ModelError> {
        let path = dir.join("manifest.json");
        let text = std::fs::read_to_string(&path).map_err(|e| ModelError::file(&path, format!("cannot read: {e}")))?;
        let m: Manifest =
            serde_json::from_str(&text).map_err(|e| ModelError::file(&path, format!("invalid manifest: {e}")))?;
        m.check().map_err(|e| ModelError::file(&path, e))?;
        Ok((m, path))
    }

    fn check(&self) -> Result<(), String> {
        if self.schema_version != SCHEMA_VERSION {
            let hint = if self.schema_version == 1 {
                " (planner graph form 1, the concatenating KV cache: re-export the model with \
                 `python -m dap_train.export.reform MODEL_DIR`)"
            } else {
                ""
            };
            return Err(format!(
                "schema_version {} is not supported (expected {SCHEMA_VERSION}){hint}",
                self.schema_version
            ));
        }
        let pos = |name: &str, v: usize| if v == 0 { Err(format!("{name}: must be > 0")) } else { Ok(()) };
        pos("history_steps", self.history_steps)?;
        pos("horizon_steps", self.horizon_steps)?;
        pos("bev_tokens_per_step", self.bev_tokens_per_step)?;
        pos("codebook_size", self.codebook_size)?;
        if !(self.dt_s.is_finite() && self.dt_s > 0.0) {
            return Err(format!("dt_s: expected a positive number, got {}", self.dt_s));
        }
        self.raster.check()?;
        let a = &self.actions;
        a.check()?;
        let v = self.vocab();
        v.check()?;
        if v.n_codes != self.codebook_size {
            return Err(format!("vocab.bev: {} codes, codebook_size {}", v.n_codes, self.codebook_size));
        }
        let na = a.num_tokens();
        if v.n_actions != na {
            return Err(format!("vocab.action: {} tokens, the κ–a grid has {na}", v.n_actions));
        }
        if v.n_commands != 4 {
            return Err(format!("vocab.command: expected the 4 DrivingCommand values, got {}", v.n_commands));
        }
        let d = &self.model;
        if d.n_heads * d.head_dim != d.d_model || d.n_layers == 0 {
            return Err(format!("model: n_heads {} x head_dim {} != d_model {}", d.n_heads, d.head_dim, d.d_model));
        }
        let io = |g: &GraphSpec, name: &str, ins: &[&str], outs: &[&str]| {
            if g.inputs != ins || g.outputs != outs {
                Err(format!(
                    "graphs.{name}: inputs {:?} / outputs {:?}, expected {ins:?} / {outs:?}",
                    g.inputs, g.outputs
                ))
            } else {
                Ok(())
            }
        };
        io(&self.graphs.bev_encoder, "bev_encoder", &["bev"], &["tokens"])?;
        io(&self.graphs.bev_decoder, "bev_decoder", &["tokens"], &["bev"])?;
        let ego = self.ego_state_input()?.is_some();
        let (pi, po) = (planner_inputs(d.n_layers, ego), planner_outputs(d.n_layers));
        let (pi, po): (Vec<&str>, Vec<&str>) =
            (pi.iter().map(|s| s.as_str()).collect(), po.iter().map(|s| s.as_str()).collect());
        let planner_io = |g: &GraphSpec, name: &str| {
            io(g, name, &pi, &po).map_err(|e| {
                let lists = g.inputs.iter().any(|i| i == EGO_STATE_INPUT);
                match (ego, lists) {
                    (true, _) => format!(
                        "{e} (the manifest has an ego_state section: the planner's inputs end with \"{EGO_STATE_INPUT}\")"
                    ),
                    (false, true) => format!(
                        "{e} (\"{EGO_STATE_INPUT}\" is listed, but the manifest has no ego_state section declaring it)"
                    ),
                    (false, false) => e,
                }
            })
        };
        planner_io(&self.graphs.planner, "planner")?;
        if let Some(q) = &self.graphs.planner_int8 {
            planner_io(q, "planner_int8")?;
        }
        let want = (self.history_steps + self.horizon_steps) * (self.bev_tokens_per_step + 1) + 1;
        if self.kv_capacity != want {
            return Err(format!(
                "kv_capacity: {} positions, the decode layout needs (H + T)(M + 1) + 1 = {want}",
                self.kv_capacity
            ));
        }
        Ok(())
    }

    /// The checked `ego_state` section; None when the planner does not take the ego's state.
    pub fn ego_state_input(&self) -> Result<Option<EgoStateInput>, String> {
        self.ego_state.as_ref().map(EgoStateSpec::resolve).transpose()
    }

    /// The precisions this model ships, fp32 first.
    pub fn precisions(&self) -> Vec<Precision> {
        let mut v = vec![Precision::Fp32];
        if self.graphs.planner_int8.is_some() {
            v.push(Precision::Int8);
        }
        v
    }

    /// The planner graph of `precision`; Err naming what the manifest has when it lacks it.
    pub fn planner_graph(&self, precision: Precision) -> Result<&GraphSpec, String> {
        match precision {
            Precision::Fp32 => Ok(&self.graphs.planner),
            Precision::Int8 => self.graphs.planner_int8.as_ref().ok_or_else(|| {
                let have: Vec<&str> = self.precisions().iter().map(|p| p.name()).collect();
                format!(
                    "precision \"int8\" was asked for (config `precision`), but the manifest has no \
                     graphs.planner_int8: this model ships {have:?} (add it with \
                     `python -m dap_train.export.quantize MODEL_DIR`)"
                )
            }),
        }
    }

    pub fn vocab(&self) -> Vocab {
        Vocab::from(&self.vocab)
    }

    pub fn action_tokenizer(&self) -> ActionTokenizer {
        ActionTokenizer::from_spec(&self.actions, self.dt_s)
    }
}

/// Reads a graph file and checks its sha256 against the manifest.
pub fn read_graph(dir: &Path, g: &GraphSpec) -> Result<(Vec<u8>, PathBuf), ModelError> {
    let path = dir.join(&g.file);
    let bytes = std::fs::read(&path).map_err(|e| ModelError::file(&path, format!("cannot read: {e}")))?;
    let got = hex::encode(Sha256::digest(&bytes));
    if !got.eq_ignore_ascii_case(&g.sha256) {
        return Err(ModelError::file(&path, format!("sha256 {got} does not match the manifest's {}", g.sha256)));
    }
    Ok((bytes, path))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixture_manifest() -> serde_json::Value {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/dap-fixture/manifest.json");
        serde_json::from_str(&std::fs::read_to_string(&p).expect("fixture manifest")).expect("json")
    }

    #[test]
    fn decoding_rule_is_read_and_defaults_to_argmax() {
        let mut m = fixture_manifest();
        m["decoding"] = serde_json::json!({"action": "expected"});
        let got: Manifest = serde_json::from_value(m.clone()).expect("manifest");
        assert_eq!(got.decoding.action, ActionRule::Expected);
        // Manifests written before `decoding` existed keep the argmax rule.
        m.as_object_mut().map(|o| o.remove("decoding"));
        let got: Manifest = serde_json::from_value(m.clone()).expect("manifest");
        assert_eq!(got.decoding.action, ActionRule::Argmax);
        m["decoding"] = serde_json::json!({"action": "beam"});
        let err = serde_json::from_value::<Manifest>(m.clone()).expect_err("unknown rule").to_string();
        assert!(err.contains("beam") && err.contains("expected"), "{err}");
        m["decoding"] = serde_json::json!({"action": "argmax", "beam_width": 4});
        let err = serde_json::from_value::<Manifest>(m).expect_err("unknown field").to_string();
        assert!(err.contains("beam_width"), "{err}");
    }

    /// The fixture manifest with `ego_state` set to `section` (None: removed), and the planner
    /// input lists (fp32 and int8) as the contract wants them for it.
    fn with_ego_state(section: Option<serde_json::Value>) -> serde_json::Value {
        let mut m = fixture_manifest();
        let layers = m["model"]["n_layers"].as_u64().expect("n_layers") as usize;
        let ins = serde_json::json!(planner_inputs(layers, section.is_some()));
        for g in ["planner", "planner_int8"] {
            if m["graphs"].get(g).is_some() {
                m["graphs"][g]["inputs"] = ins.clone();
            }
        }
        match section {
            Some(s) => m["ego_state"] = s,
            None => {
                m.as_object_mut().map(|o| o.remove("ego_state"));
            }
        }
        m
    }

    fn speed_section() -> serde_json::Value {
        serde_json::json!({"input": "ego_state", "features": [{"name": "speed", "offset": 0.0, "scale": 0.1}]})
    }

    /// `Manifest::load` of `m` written to a scratch directory: the checked manifest or the error.
    fn load(m: &serde_json::Value) -> Result<Manifest, String> {
        static N: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let dir = std::env::temp_dir().join(format!("dap-manifest-unit-{}-{n}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("mkdir");
        std::fs::write(dir.join("manifest.json"), serde_json::to_string(m).expect("ser")).expect("write");
        let got = Manifest::load(&dir).map(|(m, _)| m).map_err(|e| e.to_string());
        let _ = std::fs::remove_dir_all(&dir);
        got
    }

    fn refused(m: &serde_json::Value) -> String {
        let err = load(m).err().unwrap_or_else(|| panic!("accepted: {}", m["ego_state"]));
        assert!(err.contains("manifest.json"), "the error does not name the manifest: {err}");
        err
    }

    #[test]
    fn ego_state_is_read_and_fed_as_offset_and_scale() {
        let m = load(&with_ego_state(Some(speed_section()))).expect("manifest with ego_state");
        let e = m.ego_state_input().expect("checked").expect("ego_state");
        assert_eq!(e.names(), vec!["speed"]);
        assert_eq!(e.values(25.0), vec![2.5f32]);
        assert_eq!(m.graphs.planner.inputs.last().map(String::as_str), Some(EGO_STATE_INPUT));
        // (raw − offset) × scale, in the manifest's order; repeated features are F columns.
        let two = serde_json::json!({"input": "ego_state", "features": [
            {"name": "speed", "offset": 10.0, "scale": 0.5}, {"name": "speed", "offset": 0.0, "scale": -2.0}]});
        let m = load(&with_ego_state(Some(two))).expect("two features");
        let e = m.ego_state_input().expect("checked").expect("ego_state");
        assert_eq!(e.len(), 2);
        assert_eq!(e.values(4.0), vec![-3.0f32, -8.0]);
        // Without the section: today's inputs, nothing fed.
        let m = load(&with_ego_state(None)).expect("manifest without ego_state");
        assert_eq!(m.ego_state_input(), Ok(None));
        assert_eq!(m.graphs.planner.inputs, planner_inputs(m.model.n_layers, false));
    }

    #[test]
    fn ego_state_refusals_name_the_manifest_and_the_problem() {
        let section = |features: serde_json::Value| serde_json::json!({"input": "ego_state", "features": features});
        let err = refused(&with_ego_state(Some(section(serde_json::json!([
            {"name": "yaw_rate", "offset": 0.0, "scale": 1.0}])))));
        assert!(err.contains("ego_state.features[0].name") && err.contains("\"yaw_rate\""), "{err}");
        assert!(err.contains("[\"speed\"]"), "the known features are not listed: {err}");
        let mut m = with_ego_state(Some(speed_section()));
        m["ego_state"]["input"] = serde_json::json!("ego");
        let err = refused(&m);
        assert!(err.contains("ego_state.input") && err.contains("\"ego\"") && err.contains("\"ego_state\""), "{err}");
        let err = refused(&with_ego_state(Some(section(serde_json::json!([])))));
        assert!(err.contains("ego_state.features") && err.contains("empty"), "{err}");
        let err = refused(&with_ego_state(Some(section(serde_json::json!([
            {"name": "speed", "offset": 0.0, "scale": 0.0}])))));
        assert!(err.contains("ego_state.features[0].scale") && err.contains("other than 0"), "{err}");
        // Not a number at all: a parse error naming the field.
        let err = refused(&with_ego_state(Some(section(serde_json::json!([{"name": "speed", "offset": 0.0}])))));
        assert!(err.contains("scale"), "{err}");
        let err = refused(&with_ego_state(Some(section(serde_json::json!([
            {"name": "speed", "offset": 0.0, "scale": 0.1, "clip": 3.0}])))));
        assert!(err.contains("clip"), "{err}");
        // Non-finite values cannot be written in JSON; the check refuses them all the same.
        for (field, v) in [("offset", f64::NAN), ("offset", f64::INFINITY), ("scale", f64::NEG_INFINITY)] {
            let mut spec: EgoStateSpec = serde_json::from_value(speed_section()).expect("section");
            if field == "offset" {
                spec.features[0].offset = v;
            } else {
                spec.features[0].scale = v;
            }
            let err = spec.resolve().expect_err("non-finite");
            assert!(err.contains(&format!("ego_state.features[0].{field}")) && err.contains("finite"), "{err}");
        }
        // The section without `ego_state` in the planner's inputs, and the reverse.
        let mut m = with_ego_state(Some(speed_section()));
        let layers = m["model"]["n_layers"].as_u64().expect("n_layers") as usize;
        m["graphs"]["planner"]["inputs"] = serde_json::json!(planner_inputs(layers, false));
        let err = refused(&m);
        assert!(err.contains("graphs.planner:") && err.contains("ego_state section"), "{err}");
        let mut m = with_ego_state(None);
        m["graphs"]["planner"]["inputs"] = serde_json::json!(planner_inputs(layers, true));
        let err = refused(&m);
        assert!(err.contains("graphs.planner:") && err.contains("no ego_state section"), "{err}");
        // `ego_state` must be the last input, after the caches.
        let mut m = with_ego_state(Some(speed_section()));
        let mut ins = planner_inputs(layers, false);
        ins.insert(PLANNER_INPUTS.len(), EGO_STATE_INPUT.to_string());
        m["graphs"]["planner"]["inputs"] = serde_json::json!(ins);
        let err = refused(&m);
        assert!(err.contains("graphs.planner:"), "{err}");
        // The int8 planner's list follows the same rule.
        let mut m = with_ego_state(Some(speed_section()));
        if m["graphs"].get("planner_int8").is_some() {
            m["graphs"]["planner_int8"]["inputs"] = serde_json::json!(planner_inputs(layers, false));
            let err = refused(&m);
            assert!(err.contains("graphs.planner_int8:") && err.contains("ego_state section"), "{err}");
        }
    }
}
