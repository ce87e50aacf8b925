//! ONNX Runtime sessions of the three graphs, checked against the manifest's contract.
use std::path::Path;
use std::time::Instant;

use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;
use ort::value::{Tensor, ValueType};

use std::sync::Arc;

use super::manifest::{read_graph, GraphSpec, Manifest};
use crate::error::ModelError;
use crate::metrics::Metrics;

/// Settings of the sessions of one executor lane.
#[derive(Debug, Clone)]
pub struct SessionOptions {
    pub intra_threads: usize,
    pub spinning: bool,
    /// ONNX Runtime's CPU memory arena (kept at its peak) instead of the system allocator
    /// (`scheduler.cpu_mem_arena`).
    pub cpu_mem_arena: bool,
}

impl From<&crate::config::SchedulerConfig> for SessionOptions {
    fn from(c: &crate::config::SchedulerConfig) -> Self {
        Self { intra_threads: c.intra_threads, spinning: c.spinning, cpu_mem_arena: c.cpu_mem_arena }
    }
}

/// The sessions of one executor lane; `Session::run` takes `&mut self`, so each lane owns its own.
pub struct Graphs {
    pub bev_encoder: Session,
    pub bev_decoder: Session,
    pub planner: Session,
    /// Records each call's duration in `dap_forward_duration_seconds{graph}`.
    pub metrics: Option<Arc<Metrics>>,
    /// The fault to inject into the next calls of its graph (tests only).
    #[cfg(feature = "fault-injection")]
    pub inject: Option<crate::fault::Fault>,
}

fn open(
    env: &ort::environment::Environment,
    dir: &Path,
    g: &GraphSpec,
    opt: &SessionOptions,
) -> Result<Session, ModelError> {
    let (bytes, path) = read_graph(dir, g)?;
    let err = |e: String| ModelError::file(&path, e);
    let builder = Session::builder(env).map_err(|e| err(e.to_string()))?;
    let builder = builder.with_optimization_level(GraphOptimizationLevel::Level3).map_err(|e| err(e.to_string()))?;
    let builder = builder.with_intra_threads(opt.intra_threads.max(1)).map_err(|e| err(e.to_string()))?;
    let builder = builder.with_inter_threads(1).map_err(|e| err(e.to_string()))?;
    let builder = builder.with_intra_op_spinning(opt.spinning).map_err(|e| err(e.to_string()))?;
    let builder = builder.with_inter_op_spinning(opt.spinning).map_err(|e| err(e.to_string()))?;
    let cpu = ort::ep::CPU::default().with_arena_allocator(opt.cpu_mem_arena).build();
    let mut builder = builder.with_execution_providers([cpu]).map_err(|e| err(e.to_string()))?;
    let session = builder.commit_from_memory(&bytes).map_err(|e| err(format!("not a loadable ONNX graph: {e}")))?;
    let ins: Vec<&str> = session.inputs().iter().map(|i| i.name()).collect();
    let outs: Vec<&str> = session.outputs().iter().map(|o| o.name()).collect();
    if ins != g.inputs || outs != g.outputs {
        return Err(err(format!(
            "graph has inputs {ins:?} and outputs {outs:?}, the manifest says {:?} and {:?}",
            g.inputs, g.outputs
        )));
    }
    Ok(session)
}

fn dims(s: &Session, input: bool, name: &str) -> Option<Vec<i64>> {
    let list = if input { s.inputs() } else { s.outputs() };
    let o = list.iter().find(|o| o.name() == name)?;
    match o.dtype() {
        ValueType::Tensor { shape, .. } => Some(shape.iter().copied().collect()),
        _ => None,
    }
}

/// Fixed axes must match the manifest; dynamic ones (-1) are accepted.
fn check_dims(path: &Path, what: &str, got: Option<Vec<i64>>, want: &[i64]) -> Result<(), ModelError> {
    let got = got.ok_or_else(|| ModelError::file(path, format!("{what}: missing or not a tensor")))?;
    let ok = got.len() == want.len() && got.iter().zip(want).all(|(g, w)| *w < 0 || *g < 0 || g == w);
    if !ok {
        return Err(ModelError::file(path, format!("{what}: shape {got:?} does not match the manifest's {want:?}")));
    }
    Ok(())
}

impl Graphs {
    pub fn open(
        env: &ort::environment::Environment,
        dir: &Path,
        m: &Manifest,
        opt: &SessionOptions,
    ) -> Result<Self, ModelError> {
        let g = &m.graphs;
        let r = &m.raster;
        let (c, h, w) = (r.num_channels() as i64, r.height as i64, r.width as i64);
        let mt = m.bev_tokens_per_step as i64;
        let d = &m.model;
        let bev_encoder = open(env, dir, &g.bev_encoder, opt)?;
        let p = dir.join(&g.bev_encoder.file);
        check_dims(&p, "input bev", dims(&bev_encoder, true, "bev"), &[-1, c, h, w])?;
        check_dims(&p, "output tokens", dims(&bev_encoder, false, "tokens"), &[-1, mt])?;
        let bev_decoder = open(env, dir, &g.bev_decoder, opt)?;
        let p = dir.join(&g.bev_decoder.file);
        check_dims(&p, "input tokens", dims(&bev_decoder, true, "tokens"), &[-1, mt])?;
        check_dims(&p, "output bev", dims(&bev_decoder, false, "bev"), &[-1, c, h, w])?;
        let planner = open(env, dir, &g.planner, opt)?;
        let p = dir.join(&g.planner.file);
        let kv = [d.n_layers as i64, -1, d.n_heads as i64, -1, d.head_dim as i64];
        check_dims(&p, "input past_key", dims(&planner, true, "past_key"), &kv)?;
        check_dims(&p, "output present_key", dims(&planner, false, "present_key"), &kv)?;
        check_dims(&p, "output logits", dims(&planner, false, "logits"), &[-1, -1, m.vocab.size as i64])?;
        Ok(Self {
            bev_encoder,
            bev_decoder,
            planner,
            metrics: None,
            #[cfg(feature = "fault-injection")]
            inject: None,
        })
    }
}

/// Inputs of one planner call, batch-major.
pub struct PlannerInputs {
    pub batch: usize,
    pub seq: usize,
    pub input_ids: Vec<i64>,
    pub step_ids: Vec<i64>,
    pub slot_ids: Vec<i64>,
    pub type_ids: Vec<i64>,
    /// bool[B, S, P+S]
    pub mask: Vec<bool>,
    pub logit_index: Vec<i64>,
    pub n_logits: usize,
}

/// Outputs of one planner call: logits f32[B, N, V] and the present cache f32[L, B, h, P+S, d].
pub struct PlannerOutputs {
    pub logits: Vec<f32>,
    pub present_key: Vec<f32>,
    pub present_value: Vec<f32>,
    pub seconds: f64,
}

impl Graphs {
    /// The armed fault if it targets `graph`, after its before-call effect (an error, a panic
    /// or a sleep); the caller corrupts the output with it (tests only).
    #[cfg(feature = "fault-injection")]
    fn fault_before(&self, graph: crate::fault::Graph) -> Result<Option<crate::fault::Fault>, String> {
        let fault = self.inject.filter(|f| f.graph == graph);
        if let Some(f) = fault {
            f.before_call()?;
        }
        Ok(fault)
    }

    fn observe(&self, graph: &str, seconds: f64) {
        if let Some(m) = &self.metrics {
            m.forward_duration.with_label_values(&[graph]).observe(seconds);
        }
    }
}

/// Err naming the graph and output when any value is NaN or infinite.
pub fn non_finite(graph: &str, output: &str, v: &[f32]) -> Result<(), String> {
    let bad = v.iter().filter(|x| !x.is_finite()).count();
    if bad == 0 {
        Ok(())
    } else {
        Err(format!("{graph}: output {output} has {bad} non-finite values (NaN or Inf) of {}", v.len()))
    }
}

fn ort_err(what: &str) -> impl Fn(ort::Error) -> String + '_ {
    move |e| format!("{what}: {e}")
}

impl Graphs {
    /// bev f32[B,C,H,W] → tokens i64[B,M].
    pub fn encode(&mut self, bev: Vec<f32>, shape: [usize; 4]) -> Result<(Vec<i64>, f64), String> {
        let t0 = Instant::now();
        #[cfg(feature = "fault-injection")]
        let fault = self.fault_before(crate::fault::Graph::BevEncoder)?;
        let x = Tensor::from_array((shape.map(|d| d as i64).to_vec(), bev)).map_err(ort_err("bev_encoder input"))?;
        let out = self.bev_encoder.run(ort::inputs!["bev" => x]).map_err(ort_err("bev_encoder"))?;
        let v = out.get("tokens").ok_or("bev_encoder: no output tokens")?;
        let (_, data) = v.try_extract_tensor::<i64>().map_err(ort_err("bev_encoder output"))?;
        #[allow(unused_mut)]
        let mut data = data.to_vec();
        drop(out);
        #[cfg(feature = "fault-injection")]
        if let Some(f) = fault {
            f.corrupt_codes(&mut data);
        }
        let secs = t0.elapsed().as_secs_f64();
        self.observe("bev_encoder", secs);
        Ok((data, secs))
    }

    /// tokens i64[B,M] → per-channel probabilities f32[B,C,H,W].
    pub fn decode_bev(&mut self, tokens: Vec<i64>, batch: usize, m: usize) -> Result<(Vec<f32>, f64), String> {
        let t0 = Instant::now();
        #[cfg(feature = "fault-injection")]
        let fault = self.fault_before(crate::fault::Graph::BevDecoder)?;
        let x = Tensor::from_array((vec![batch as i64, m as i64], tokens)).map_err(ort_err("bev_decoder input"))?;
        let out = self.bev_decoder.run(ort::inputs!["tokens" => x]).map_err(ort_err("bev_decoder"))?;
        let v = out.get("bev").ok_or("bev_decoder: no output bev")?;
        let (_, data) = v.try_extract_tensor::<f32>().map_err(ort_err("bev_decoder output"))?;
        #[allow(unused_mut)]
        let mut data = data.to_vec();
        drop(out);
        #[cfg(feature = "fault-injection")]
        if let Some(f) = fault {
            f.corrupt_f32(&mut data);
        }
        non_finite("bev_decoder", "bev", &data)?;
        let secs = t0.elapsed().as_secs_f64();
        self.observe("bev_decoder", secs);
        Ok((data, secs))
    }

    pub fn plan_step(
        &mut self,
        inp: PlannerInputs,
        past_key: Vec<f32>,
        past_value: Vec<f32>,
        kv_shape: [usize; 5],
    ) -> Result<PlannerOutputs, String> {
        let t0 = Instant::now();
        #[cfg(feature = "fault-injection")]
        let fault = self.fault_before(crate::fault::Graph::Planner)?;
        let (b, s) = (inp.batch as i64, inp.seq as i64);
        let p = kv_shape[3] as i64;
        let bs = vec![b, s];
        let kvs: Vec<i64> = kv_shape.iter().map(|d| *d as i64).collect();
        let e = ort_err("planner input");
        let inputs = ort::inputs![
            "input_ids" => Tensor::from_array((bs.clone(), inp.input_ids)).map_err(&e)?,
            "step_ids" => Tensor::from_array((bs.clone(), inp.step_ids)).map_err(&e)?,
            "slot_ids" => Tensor::from_array((bs.clone(), inp.slot_ids)).map_err(&e)?,
            "type_ids" => Tensor::from_array((bs, inp.type_ids)).map_err(&e)?,
            "attention_mask" => Tensor::from_array((vec![b, s, p + s], inp.mask)).map_err(&e)?,
            "past_key" => Tensor::from_array((kvs.clone(), past_key)).map_err(&e)?,
            "past_value" => Tensor::from_array((kvs, past_value)).map_err(&e)?,
            "logit_index" => Tensor::from_array((vec![b, inp.n_logits as i64], inp.logit_index)).map_err(&e)?,
        ];
        let out = self.planner.run(inputs).map_err(ort_err("planner"))?;
        let get = |name: &str| -> Result<Vec<f32>, String> {
            let v = out.get(name).ok_or_else(|| format!("planner: no output {name}"))?;
            let (_, d) = v.try_extract_tensor::<f32>().map_err(ort_err("planner output"))?;
            Ok(d.to_vec())
        };
        #[allow(unused_mut)]
        let (mut logits, present_key, present_value) = (get("logits")?, get("present_key")?, get("present_value")?);
        drop(out);
        #[cfg(feature = "fault-injection")]
        if let Some(f) = fault {
            f.corrupt_f32(&mut logits);
        }
        // A real guard, not a test hook: NaN or Inf logits would be sampled into a garbage
        // trajectory (argmax and the sampler order NaN arbitrarily), so the batch fails instead.
        non_finite("planner", "logits", &logits)?;
        let seconds = t0.elapsed().as_secs_f64();
        self.observe("planner", seconds);
        Ok(PlannerOutputs { logits, present_key, present_value, seconds })
    }
}
