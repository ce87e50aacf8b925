//! ONNX Runtime sessions of the three graphs, checked against the manifest's contract.
use std::path::Path;
use std::time::Instant;

use ort::memory::{AllocationDevice, AllocatorType, MemoryInfo, MemoryType};
use ort::session::builder::GraphOptimizationLevel;
use ort::session::{IoBinding, Session};
use ort::value::{Shape, Tensor, TensorElementType, TensorRefMut, ValueType};
use ort::AsPointer;

use std::sync::Arc;

use super::error::EngineError;
use super::fault::{Corrupt, Fault};
use super::manifest::{read_graph, GraphSpec, Manifest, Precision, EGO_STATE_INPUT};
use crate::error::ModelError;

/// Settings of the sessions of one executor lane.
#[derive(Debug, Clone)]
pub struct SessionOptions {
    pub intra_threads: usize,
    pub spinning: bool,
    /// ONNX Runtime's CPU memory arena (kept at its peak) instead of the system allocator
    /// (`scheduler.cpu_mem_arena`).
    pub cpu_mem_arena: bool,
    /// Cut each planner call's mask to the attention window when the graph has one
    /// (`scheduler.attention_window`).
    pub attention_window: bool,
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
    /// F, the features of the planner's `ego_state` input f32[B, F]; 0 when it has none.
    pub ego_features: usize,
    /// The planner graph takes a mask narrower than the capacity (its `attention_mask` width is
    /// dynamic: the attention window), and the settings use it. Otherwise every call's mask
    /// spans the whole capacity.
    pub kv_window: bool,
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
        let declared = g.inputs.iter().any(|i| i == EGO_STATE_INPUT);
        let hint = match (declared, ins.contains(&EGO_STATE_INPUT)) {
            (true, false) => format!(
                " (the manifest's ego_state section declares an {EGO_STATE_INPUT:?} input, the graph has none)"
            ),
            (false, true) => format!(
                " (the graph takes an {EGO_STATE_INPUT:?} input that the manifest does not declare: no ego_state section)"
            ),
            _ => String::new(),
        };
        return Err(err(format!(
            "graph has inputs {ins:?} and outputs {outs:?}, the manifest says {:?} and {:?}{hint}",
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

/// The planner's `ego_state` input against the manifest's F features: float32, [B, F] with
/// F fixed or dynamic. Err says what the graph has.
fn check_ego_state(ty: TensorElementType, shape: &[i64], features: usize) -> Result<(), String> {
    let what = format!("input {EGO_STATE_INPUT}");
    if ty != TensorElementType::Float32 {
        return Err(format!("{what}: dtype {ty}, expected float32 (f32)"));
    }
    match shape {
        [_, f] if *f < 0 || *f as usize == features => Ok(()),
        [_, f] => Err(format!(
            "{what}: shape {shape:?}, its second axis {f} is not the {features} features of the manifest's ego_state"
        )),
        _ => Err(format!("{what}: shape {shape:?}, expected [batch, {features}] (the manifest's ego_state features)")),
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
        precision: Precision,
        opt: &SessionOptions,
    ) -> Result<Self, ModelError> {
        let g = &m.graphs;
        let planner_spec = m.planner_graph(precision).map_err(|e| ModelError::file(&dir.join("manifest.json"), e))?;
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
        let planner = open(env, dir, planner_spec, opt)?;
        let p = dir.join(&planner_spec.file);
        let kv = [-1, d.n_heads as i64, m.kv_capacity as i64, d.head_dim as i64];
        for l in 0..d.n_layers {
            for kind in ["key", "value"] {
                check_dims(
                    &p,
                    &format!("input past_{kind}_{l}"),
                    dims(&planner, true, &format!("past_{kind}_{l}")),
                    &kv,
                )?;
                let out = format!("present_{kind}_{l}");
                check_dims(&p, &format!("output {out}"), dims(&planner, false, &out), &kv)?;
            }
        }
        let mask = [-1, -1, m.kv_capacity as i64];
        let mask_dims = dims(&planner, true, "attention_mask");
        let windowed = matches!(mask_dims.as_deref(), Some([_, _, kv]) if *kv < 0);
        check_dims(&p, "input attention_mask", mask_dims, &mask)?;
        check_dims(&p, "output logits", dims(&planner, false, "logits"), &[-1, m.vocab.size as i64])?;
        let ego = m.ego_state_input().map_err(|e| ModelError::file(&dir.join("manifest.json"), e))?;
        let ego_features = ego.map_or(0, |e| e.len());
        if ego_features > 0 {
            let input = planner.inputs().iter().find(|i| i.name() == EGO_STATE_INPUT).map(|i| i.dtype());
            let checked = match input {
                Some(ValueType::Tensor { ty, shape, .. }) => check_ego_state(*ty, shape, ego_features),
                _ => Err(format!("input {EGO_STATE_INPUT}: missing or not a tensor")),
            };
            checked.map_err(|e| ModelError::file(&p, e))?;
        }
        Ok(Self {
            bev_encoder,
            bev_decoder,
            planner,
            ego_features,
            kv_window: windowed && opt.attention_window,
            observer: None,
            armed: None,
        })
    }
}

/// Inputs of one planner call, batch-major; every row has `seq` new positions.
pub struct PlannerInputs {
    pub batch: usize,
    pub seq: usize,
    pub input_ids: Vec<i64>,
    pub step_ids: Vec<i64>,
    pub slot_ids: Vec<i64>,
    pub type_ids: Vec<i64>,
    /// The mask's width: the capacity, or for a windowed graph at least every row's write index
    /// + S (`Graphs::kv_window`).
    pub kv: usize,
    /// bool[B, S, kv]
    pub mask: Vec<bool>,
    /// i64[B]: the cache position of each row's first new position.
    pub write_index: Vec<i64>,
    /// i64[N]: flat indices b·S + s of the positions whose logits are returned.
    pub logit_index: Vec<i64>,
    /// f32[B, F]: each row's ego state, for a planner with an `ego_state` input (empty otherwise).
    pub ego_state: Vec<f32>,
}

/// The planner's per-row KV cache, owned by the lane: one buffer per layer for keys and one for
/// values (`k_0, v_0, k_1, …`), each `[rows, h, CAP, d]` with rows outermost, so that the first
/// B rows are one contiguous `[B, h, CAP, d]` tensor. A call binds that prefix of every buffer
/// as both the past input and the present output, and the graph's `TensorScatter` writes the
/// new positions in place: nothing of the cache is copied per call.
#[derive(Debug, Default)]
pub struct KvCache {
    pub bufs: Vec<Vec<f32>>,
    /// h · CAP · d: floats per row in each buffer.
    pub row_len: usize,
    pub heads: usize,
    pub capacity: usize,
    pub head_dim: usize,
}

impl KvCache {
    pub fn new(layers: usize, heads: usize, capacity: usize, head_dim: usize) -> Self {
        Self { bufs: vec![Vec::new(); 2 * layers], row_len: heads * capacity * head_dim, heads, capacity, head_dim }
    }

    /// Rows the buffers hold now.
    pub fn rows(&self) -> usize {
        self.bufs.first().map_or(0, |b| b.len() / self.row_len.max(1))
    }

    /// Grows every buffer to hold at least `rows` rows (new rows zeroed; never shrinks).
    pub fn reserve_rows(&mut self, rows: usize) {
        if rows <= self.rows() {
            return;
        }
        let n = rows.next_power_of_two() * self.row_len;
        for b in &mut self.bufs {
            b.resize(n, 0.0);
        }
    }

    /// Copies the first `positions` positions of row `src` into row `dst`, in every buffer.
    pub fn copy_row(&mut self, src: usize, dst: usize, positions: usize) {
        let (cap, d) = (self.capacity, self.head_dim);
        for b in &mut self.bufs {
            for h in 0..self.heads {
                let from = (src * self.heads + h) * cap * d;
                let to = (dst * self.heads + h) * cap * d;
                b.copy_within(from..from + positions * d, to);
            }
        }
    }

    /// Zeroes every buffer (after a failed call, so no stale value can reach a later row).
    pub fn clear(&mut self) {
        for b in &mut self.bufs {
            b.iter_mut().for_each(|x| *x = 0.0);
        }
    }
}

/// Binds `value` as the input `name` of `binding` without the copy that `IoBinding::bind_input`
/// makes of borrowed data: the cache is bound, uncopied, as both input and output.
///
/// # Safety
/// `value` must stay alive, and its memory untouched by Rust, until the binding has run.
unsafe fn bind_input_in_place(
    binding: &mut IoBinding,
    name: &str,
    value: &ort::value::TensorRefMut<'_, f32>,
) -> Result<(), String> {
    let cname = std::ffi::CString::new(name).map_err(|e| e.to_string())?;
    let api = ort::api();
    // SAFETY: both pointers are live ONNX Runtime objects; the status is released below.
    let status = unsafe { (api.BindInput)(binding.ptr_mut(), cname.as_ptr(), value.ptr()) };
    if status.0.is_null() {
        return Ok(());
    }
    // SAFETY: a non-null status carries a NUL-terminated message; it is released once.
    let msg = unsafe { std::ffi::CStr::from_ptr((api.GetErrorMessage)(status.0)).to_string_lossy().into_owned() };
    unsafe { (api.ReleaseStatus)(status.0) };
    Err(msg)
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

    /// One planner call over the first `inp.batch` rows of `cache`, which it updates in place.
    /// Returns the logits f32[N, V] and the call's seconds.
    pub fn plan_call(&mut self, inp: PlannerInputs, cache: &mut KvCache) -> Result<(Vec<f32>, f64), EngineError> {
        let g = Graph::Planner;
        let (b, s) = (inp.batch, inp.seq);
        let cap = cache.capacity;
        if b == 0 || cache.rows() < b || cache.bufs.is_empty() {
            return Err(EngineError::Input(format!("planner call of {b} rows on a cache of {} rows", cache.rows())));
        }
        let reach = inp.write_index.iter().map(|&w| w.max(0) as usize + s).max().unwrap_or(s);
        let kv_ok = if self.kv_window { reach <= inp.kv && inp.kv <= cap } else { inp.kv == cap };
        if !kv_ok || inp.mask.len() != b * s * inp.kv {
            return Err(EngineError::Input(format!(
                "planner call with a mask of {} values and width {} for {b} rows of {s} positions reaching \
                 position {reach} (capacity {cap}, attention window {})",
                inp.mask.len(),
                inp.kv,
                if self.kv_window { "on" } else { "off" }
            )));
        }
        let f = self.ego_features;
        if inp.ego_state.len() != b * f {
            return Err(EngineError::Input(format!(
                "planner call of {b} rows with {} ego_state values, the graph takes {f} per row",
                inp.ego_state.len()
            )));
        }
        let (logits, seconds) = self.run_graph(g, |sess| {
            let e = ort_err(g, "input");
            let mut bind = sess.create_binding().map_err(ort_err(g, "io binding"))?;
            let bs = vec![b as i64, s as i64];
            bind.bind_input("input_ids", &Tensor::from_array((bs.clone(), inp.input_ids)).map_err(&e)?).map_err(&e)?;
            bind.bind_input("step_ids", &Tensor::from_array((bs.clone(), inp.step_ids)).map_err(&e)?).map_err(&e)?;
            bind.bind_input("slot_ids", &Tensor::from_array((bs.clone(), inp.slot_ids)).map_err(&e)?).map_err(&e)?;
            bind.bind_input("type_ids", &Tensor::from_array((bs, inp.type_ids)).map_err(&e)?).map_err(&e)?;
            let ms = vec![b as i64, s as i64, inp.kv as i64];
            bind.bind_input("attention_mask", &Tensor::from_array((ms, inp.mask)).map_err(&e)?).map_err(&e)?;
            bind.bind_input("write_index", &Tensor::from_array((vec![b as i64], inp.write_index)).map_err(&e)?)
                .map_err(&e)?;
            let n = inp.logit_index.len() as i64;
            bind.bind_input("logit_index", &Tensor::from_array((vec![n], inp.logit_index)).map_err(&e)?).map_err(&e)?;
            if f > 0 {
                let es = vec![b as i64, f as i64];
                bind.bind_input(EGO_STATE_INPUT, &Tensor::from_array((es, inp.ego_state)).map_err(&e)?).map_err(&e)?;
            }
            let mem = MemoryInfo::new(AllocationDevice::CPU, 0, AllocatorType::Device, MemoryType::Default)
                .map_err(ort_err(g, "memory info"))?;
            let shape = [b, cache.heads, cap, cache.head_dim];
            let used = b * cache.row_len;
            // The views of the caches bound as inputs; alive until the call has run.
            let mut held = Vec::with_capacity(cache.bufs.len());
            for (i, buf) in cache.bufs.iter_mut().enumerate() {
                let (kind, layer) = (if i % 2 == 0 { "key" } else { "value" }, i / 2);
                let ptr = buf[..used].as_mut_ptr().cast::<std::ffi::c_void>();
                // SAFETY: `ptr` addresses `used` floats of a buffer that this call borrows
                // mutably and that outlives the views (dropped before returning).
                let (vin, vout) = unsafe {
                    (
                        TensorRefMut::<f32>::from_raw(mem.clone(), ptr, Shape::from(shape)).map_err(&e)?,
                        TensorRefMut::<f32>::from_raw(mem.clone(), ptr, Shape::from(shape)).map_err(&e)?,
                    )
                };
                // SAFETY: `vin` is kept in `held` until after the run.
                unsafe { bind_input_in_place(&mut bind, &format!("past_{kind}_{layer}"), &vin) }
                    .map_err(|m| EngineError::runtime(g, format!("input past_{kind}_{layer}: {m}")))?;
                bind.bind_output(format!("present_{kind}_{layer}"), vout).map_err(ort_err(g, "output"))?;
                held.push(vin);
            }
            bind.bind_output_to_device("logits", &mem).map_err(ort_err(g, "output logits"))?;
            let logits = {
                let o = sess.run_binding(&bind).map_err(ort_err(g, "run"))?;
                output::<f32>(&o, g, "logits")?
            };
            drop(bind);
            drop(held);
            Ok(logits)
        })?;
        // A real guard, not a test hook: NaN or Inf logits would be sampled into a garbage
        // trajectory (argmax and the sampler order NaN arbitrarily), so the call fails instead.
        non_finite(g, "logits", &logits)?;
        Ok((logits, seconds))
    }
}

fn ort_err(graph: Graph, what: &'static str) -> impl Fn(ort::Error) -> EngineError {
    move |e| EngineError::runtime(graph, format!("{what}: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ego_state_input_must_be_float32_with_the_manifests_feature_count() {
        // float32 [batch, F], F fixed at the feature count or dynamic.
        assert_eq!(check_ego_state(TensorElementType::Float32, &[-1, 1], 1), Ok(()));
        assert_eq!(check_ego_state(TensorElementType::Float32, &[-1, -1], 3), Ok(()));
        assert_eq!(check_ego_state(TensorElementType::Float32, &[-1, 2], 2), Ok(()));
        let err = check_ego_state(TensorElementType::Float64, &[-1, 1], 1).expect_err("f64");
        assert!(err.contains("ego_state") && err.contains("f64") && err.contains("float32"), "{err}");
        let err = check_ego_state(TensorElementType::Int64, &[-1, 1], 1).expect_err("i64");
        assert!(err.contains("i64") && err.contains("float32"), "{err}");
        let err = check_ego_state(TensorElementType::Float32, &[-1, 1], 2).expect_err("axis");
        assert!(err.contains("ego_state") && err.contains("[-1, 1]") && err.contains("2 features"), "{err}");
        let err = check_ego_state(TensorElementType::Float32, &[-1], 1).expect_err("rank");
        assert!(err.contains("[batch, 1]"), "{err}");
        let err = check_ego_state(TensorElementType::Float32, &[-1, 1, 1], 1).expect_err("rank");
        assert!(err.contains("[batch, 1]"), "{err}");
    }
}
