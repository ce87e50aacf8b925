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

/// The planner graph's input names for `layers` layers, in order.
pub fn planner_inputs(layers: usize) -> Vec<String> {
    let mut v: Vec<String> = PLANNER_INPUTS.iter().map(|s| s.to_string()).collect();
    for l in 0..layers {
        v.push(format!("past_key_{l}"));
        v.push(format!("past_value_{l}"));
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
        let (pi, po) = (planner_inputs(d.n_layers), planner_outputs(d.n_layers));
        let (pi, po): (Vec<&str>, Vec<&str>) =
            (pi.iter().map(|s| s.as_str()).collect(), po.iter().map(|s| s.as_str()).collect());
        io(&self.graphs.planner, "planner", &pi, &po)?;
        if let Some(q) = &self.graphs.planner_int8 {
            io(q, "planner_int8", &pi, &po)?;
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
}
