//! ONNX Runtime sessions of the three graphs, checked against the manifest's contract.
use std::path::Path;
use std::time::Instant;

use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;
use ort::value::{Tensor, ValueType};

use std::sync::Arc;

use super::error::EngineError;
use super::fault::{Corrupt, Fault};
use super::manifest::{read_graph, GraphSpec, Manifest};
use crate::error::ModelError;

/// Settings of the sessions of one executor lane.
#[derive(Debug, Clone)]
pub struct SessionOptions {
    pub intra_threads: usize,
    pub spinning: bool,
    /// ONNX Runtime's CPU memory arena (kept at its peak) instead of the system allocator
    /// (`scheduler.cpu_mem_arena`).
    pub cpu_mem_arena: bool,
}

/// The three graphs of the ONNX contract.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Graph {
    BevEncoder,
    BevDecoder,
    Planner,
}

impl Graph {
    /// The graph's name, as the manifest, the errors and `dap_forward_duration_seconds{graph}`
    /// spell it.
    pub fn name(self) -> &'static str {
        match self {
            Self::BevEncoder => "bev_encoder",
            Self::BevDecoder => "bev_decoder",
            Self::Planner => "planner",
        }
    }
}

impl std::fmt::Display for Graph {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Told the duration of every graph call (the server's Prometheus metrics implement it).
pub trait CallObserver: Send + Sync {
    fn graph_call(&self, graph: Graph, seconds: f64);
}

/// The sessions of one executor lane; `Session::run` takes `&mut self`, so each lane owns its own.
pub struct Graphs {
    pub bev_encoder: Session,
    pub bev_decoder: Session,
    pub planner: Session,
    /// Told each call's duration.
    pub observer: Option<Arc<dyn CallObserver>>,
    /// The fault to inject into the next calls of its graph (`fault`: fault-injection builds only).
    armed: Option<Fault>,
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
        Ok(Self { bev_encoder, bev_decoder, planner, observer: None, armed: None })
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

/// Err naming the graph and output when any value is NaN or infinite.
pub fn non_finite(graph: Graph, output: &str, v: &[f32]) -> Result<(), EngineError> {
    let bad = v.iter().filter(|x| !x.is_finite()).count();
    if bad == 0 {
        Ok(())
    } else {
        Err(EngineError::output(
            graph,
            format!("output {output} has {bad} non-finite values (NaN or Inf) of {}", v.len()),
        ))
    }
}

/// The f32 or i64 output `name` of a finished call.
fn output<T: ort::value::PrimitiveTensorElementType + Clone>(
    out: &ort::session::SessionOutputs<'_>,
    graph: Graph,
    name: &str,
) -> Result<Vec<T>, EngineError> {
    let v = out.get(name).ok_or_else(|| EngineError::output(graph, format!("no output {name}")))?;
    let (_, data) =
        v.try_extract_tensor::<T>().map_err(|e| EngineError::output(graph, format!("output {name}: {e}")))?;
    Ok(data.to_vec())
}

impl Graphs {
    /// Arms the fault a batch asks for (None clears it): it applies to the next calls of its
    /// graph, until armed again.
    pub fn arm(&mut self, fault: Option<Fault>) {
        self.armed = fault;
    }

    /// Every graph call goes through here: the armed fault, if it targets `graph`, strikes
    /// before the call (an error, a panic, a sleep) and corrupts its output; the call's
    /// duration goes to the observer. Returns the output and the call's seconds.
    fn run_graph<T: Corrupt>(
        &mut self,
        graph: Graph,
        call: impl FnOnce(&mut Session) -> Result<T, EngineError>,
    ) -> Result<(T, f64), EngineError> {
        let t0 = Instant::now();
        let fault = self.armed.filter(|f| f.graph() == graph);
        if let Some(f) = fault {
            f.before_call()?;
        }
        let session = match graph {
            Graph::BevEncoder => &mut self.bev_encoder,
            Graph::BevDecoder => &mut self.bev_decoder,
            Graph::Planner => &mut self.planner,
        };
        let mut out = call(session)?;
        if let Some(f) = fault {
            out.corrupt(f);
        }
        let seconds = t0.elapsed().as_secs_f64();
        if let Some(o) = &self.observer {
            o.graph_call(graph, seconds);
        }
        Ok((out, seconds))
    }

    /// bev f32[B,C,H,W] → tokens i64[B,M].
    pub fn encode(&mut self, bev: Vec<f32>, shape: [usize; 4]) -> Result<(Vec<i64>, f64), EngineError> {
        let g = Graph::BevEncoder;
        self.run_graph(g, |s| {
            let x = Tensor::from_array((shape.map(|d| d as i64).to_vec(), bev)).map_err(ort_err(g, "input bev"))?;
            let out = s.run(ort::inputs!["bev" => x]).map_err(ort_err(g, "run"))?;
            output::<i64>(&out, g, "tokens")
        })
    }

    /// tokens i64[B,M] → per-channel probabilities f32[B,C,H,W].
    pub fn decode_bev(&mut self, tokens: Vec<i64>, batch: usize, m: usize) -> Result<(Vec<f32>, f64), EngineError> {
        let g = Graph::BevDecoder;
        let (data, secs) = self.run_graph(g, |s| {
            let x = Tensor::from_array((vec![batch as i64, m as i64], tokens)).map_err(ort_err(g, "input tokens"))?;
            let out = s.run(ort::inputs!["tokens" => x]).map_err(ort_err(g, "run"))?;
            output::<f32>(&out, g, "bev")
        })?;
        non_finite(g, "bev", &data)?;
        Ok((data, secs))
    }

    pub fn plan_step(
        &mut self,
        inp: PlannerInputs,
        past_key: Vec<f32>,
        past_value: Vec<f32>,
        kv_shape: [usize; 5],
    ) -> Result<PlannerOutputs, EngineError> {
        let g = Graph::Planner;
        let (b, s) = (inp.batch as i64, inp.seq as i64);
        let p = kv_shape[3] as i64;
        let bs = vec![b, s];
        let kvs: Vec<i64> = kv_shape.iter().map(|d| *d as i64).collect();
        let e = ort_err(g, "input");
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
        let (mut out, seconds) = self.run_graph(g, |sess| {
            let o = sess.run(inputs).map_err(ort_err(g, "run"))?;
            let (logits, present_key) = (output(&o, g, "logits")?, output(&o, g, "present_key")?);
            Ok(PlannerOutputs { logits, present_key, present_value: output(&o, g, "present_value")?, seconds: 0.0 })
        })?;
        out.seconds = seconds;
        // A real guard, not a test hook: NaN or Inf logits would be sampled into a garbage
        // trajectory (argmax and the sampler order NaN arbitrarily), so the batch fails instead.
        non_finite(g, "logits", &out.logits)?;
        Ok(out)
    }
}

/// A fault corrupts the planner's logits.
impl Corrupt for PlannerOutputs {
    fn corrupt(&mut self, fault: Fault) {
        self.logits.corrupt(fault);
    }
}

fn ort_err(graph: Graph, what: &'static str) -> impl Fn(ort::Error) -> EngineError {
    move |e| EngineError::runtime(graph, format!("{what}: {e}"))
}
