//! The model engine: manifest, graphs, encode, decode, sample. One [`Executor`] per lane owns
//! its ONNX Runtime sessions and plans whole batches of rows at once.
pub mod candidates;
pub mod decode;
pub mod error;
pub mod fault;
pub mod graphs;
pub mod layout;
pub mod manifest;
pub mod runtime;
pub mod sample;

use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::error::ModelError;
use crate::post_tune::{
    drivable_area, lane_likelihood, post_tune_guarded, tracks, Guarded, LaneMap, Pose, PostTuneConfig, Traffic,
};
use crate::spec::Vocab;
use crate::tokens::{ActionTokenizer, KinematicPoint};
pub use candidates::CandidateConfig;
pub use decode::{CallReport, DecodeStats};
use decode::{Forced, KvDims, Pool, Row, RowOut};
pub use error::EngineError;
use fault::Fault;
use graphs::{Graph, Graphs, SessionOptions};
use layout::Layout;
use manifest::Manifest;
pub use manifest::{EgoFeature, EgoStateInput, Precision};
use sample::{ActionRule, Sampler, SamplingParams};

/// A loaded, checked model directory (immutable, shared by every lane).
pub struct Model {
    pub manifest: Manifest,
    /// Which planner graph the lanes run.
    pub precision: Precision,
    pub dir: PathBuf,
    pub vocab: Vocab,
    pub tokenizer: ActionTokenizer,
    pub layout: Layout,
    /// What the planner's `ego_state` input takes; None when the model has no `ego_state`.
    pub ego_state: Option<EgoStateInput>,
}

impl Model {
    /// Loads `dir` for the fp32 planner.
    pub fn load(dir: &Path) -> Result<Self, ModelError> {
        Self::load_with(dir, Precision::Fp32)
    }

    /// Loads `dir` for the planner of `precision`; Err naming the manifest when it lacks it.
    pub fn load_with(dir: &Path, precision: Precision) -> Result<Self, ModelError> {
        let (manifest, path) = Manifest::load(dir)?;
        manifest.planner_graph(precision).map_err(|e| ModelError::file(&path, e))?;
        let ego_state = manifest.ego_state_input().map_err(|e| ModelError::file(&path, e))?;
        let vocab = manifest.vocab();
        let layout =
            Layout { vocab, h: manifest.history_steps, t: manifest.horizon_steps, m: manifest.bev_tokens_per_step };
        Ok(Self {
            tokenizer: manifest.action_tokenizer(),
            vocab,
            layout,
            dir: dir.to_path_buf(),
            manifest,
            precision,
            ego_state,
        })
    }

    pub fn kv_dims(&self) -> KvDims {
        let d = &self.manifest.model;
        KvDims { layers: d.n_layers, heads: d.n_heads, head_dim: d.head_dim, capacity: self.manifest.kv_capacity }
    }

    /// How a greedy plan picks its action tokens when the request does not say.
    pub fn action_rule(&self) -> ActionRule {
        self.manifest.decoding.action
    }
}

/// One validated scene, as the engine takes it.
#[derive(Debug, Clone)]
pub struct PlanInput {
    /// DrivingCommand value, 0 … 3.
    pub command: usize,
    /// H history poses (x, y, yaw), oldest first, in the ego frame at t = 0.
    pub poses: Vec<[f64; 3]>,
    /// Current speed (m/s), the start of the detokenizer's integration, and the `speed` of the
    /// planner's `ego_state` input where the model takes it.
    pub speed: f64,
    /// H uint8 C×H×W rasters, concatenated.
    pub bev: Vec<u8>,
    pub sampling: SamplingParams,
    /// Candidates to sample (≥ 1); the one with the highest log-probability is returned.
    pub num_samples: usize,
    pub skip_post_tuning: bool,
    /// Codes of history frames already encoded (a stream's older frames), by frame; an empty
    /// or missing entry is encoded from `bev`.
    pub known_codes: Vec<Vec<i64>>,
    /// Teacher forcing, for parity checks.
    pub forced: Option<Forced>,
    pub record_logits: bool,
    /// Decode the best candidate's BEV tokens to probabilities (Candidate::bev_probs).
    pub decode_bev: bool,
    /// The engine fault this request asks for (fault-injection builds only; see `fault`).
    pub fault: Option<Fault>,
}

#[derive(Debug, Clone)]
pub struct Candidate {
    pub points: Vec<KinematicPoint>,
    pub raw: Vec<KinematicPoint>,
    pub action_tokens: Vec<u32>,
    pub bev_tokens: Vec<Vec<u32>>,
    pub log_prob: f64,
    /// log_prob less the collision penalty: what ranks the candidates.
    pub score: f64,
    /// Future steps whose predicted BEV puts another vehicle on the ego's footprint.
    pub predicted_collisions: u32,
    pub bev_logits: Vec<f32>,
    pub action_logits: Vec<f32>,
    /// T × C×H×W probabilities of the predicted BEV (the best candidate, when asked for).
    pub bev_probs: Vec<f32>,
    /// Which of the post-tuner's guards held this trajectory back (none when not post-tuned).
    pub guarded: Guarded,
}

#[derive(Debug, Clone, Copy, Default)]
pub struct EngineTiming {
    pub encode_s: f64,
    /// The first planner call (prefix + first query block), part of decode_s.
    pub prefill_s: f64,
    pub decode_s: f64,
    pub post_tune_s: f64,
    /// Seconds inside ONNX Runtime, all graphs.
    pub runtime_s: f64,
    pub forward_calls: u32,
    pub batch_size: u32,
    /// Planner calls of this plan that also carried rows at other steps or phases.
    pub mixed_step_calls: u32,
    /// History rasters of this scene that went through the encoder.
    pub frames_encoded: u32,
    /// Set by the scheduler: the batch this plan ran in.
    pub batch_id: u64,
}

#[derive(Debug, Clone)]
pub struct PlanOutput {
    /// Best first.
    pub candidates: Vec<Candidate>,
    /// [H*M] BEV codes of the history rasters.
    pub history_codes: Vec<i64>,
    pub timing: EngineTiming,
}

/// Err when any value of a trajectory is NaN or infinite, or a speed is negative.
fn check_finite(what: &str, pts: &[KinematicPoint]) -> Result<(), EngineError> {
    let ok = |p: &KinematicPoint| {
        [p.x, p.y, p.yaw, p.speed, p.curvature, p.acceleration].iter().all(|v| v.is_finite()) && p.speed >= 0.0
    };
    match pts.iter().position(|p| !ok(p)) {
        None => Ok(()),
        Some(i) => Err(EngineError::Trajectory(format!(
            "{what}: point {i} is not finite or has a negative speed: {:?}",
            pts[i]
        ))),
    }
}

/// Seed of candidate k of a request: distinct streams from one request seed.
fn candidate_seed(seed: u64, k: usize) -> u64 {
    seed.wrapping_add((k as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

/// The first fault any request of a batch asks for; it applies to the whole batch.
fn batch_fault(inputs: &[PlanInput]) -> Option<Fault> {
    inputs.iter().find_map(|i| i.fault)
}

/// A batch admitted together: its scenes and their encoded history. Its rows decode in the
/// lane's pool (`Executor::admit`), mixed with every other batch in flight there.
pub struct InFlight {
    pub inputs: Vec<PlanInput>,
    pub history_codes: Vec<i64>,
    pub encode_s: f64,
    pub encode_runtime_s: f64,
    /// Per scene: history rasters that went through the encoder (the others had known codes).
    pub frames_encoded: Vec<u32>,
    /// Rows of the batch: num_samples per scene.
    pub rows: usize,
    /// Prefixes and rows, until admitted.
    pending: Option<(Vec<layout::Tokens>, Vec<Vec<Row>>)>,
    /// Set by admit: when its decoding started.
    admitted: Option<Instant>,
}

/// The history codes of a batch: [scenes × H × M].
struct History {
    codes: Vec<i64>,
    /// Per scene: frames that went through the encoder.
    frames_encoded: Vec<u32>,
    runtime_s: f64,
}

/// A planner call that failed: the error and the batches it carried (all evicted).
pub struct StepFailure {
    pub error: EngineError,
    pub groups: Vec<u64>,
}

pub struct Executor {
    pub graphs: Graphs,
    pool: Pool,
}

impl Executor {
    pub fn open(model: &Model, env: &ort::environment::Environment, opt: &SessionOptions) -> Result<Self, ModelError> {
        Ok(Self {
            graphs: Graphs::open(env, &model.dir, &model.manifest, model.precision, opt)?,
            pool: Pool::new(model.kv_dims()),
        })
    }

    /// Encodes every history raster of every scene in one encoder call and sets up the rows:
    /// num_samples per scene, each with its own seeded sampler. `group` names the batch in the
    /// pool.
    pub fn prepare(&mut self, model: &Model, group: u64, inputs: Vec<PlanInput>) -> Result<InFlight, EngineError> {
        let t0 = Instant::now();
        self.graphs.arm(batch_fault(&inputs));
        let history = self.encode_history(model, &inputs)?;
        let lay = &model.layout;
        let per_scene = lay.h * lay.m;
        let mut prefixes = Vec::with_capacity(inputs.len());
        let mut rows = Vec::with_capacity(inputs.len());
        let mut n = 0;
        for (i, inp) in inputs.iter().enumerate() {
            let hist_actions = model.tokenizer.tokenize(&inp.poses);
            prefixes.push(lay.prefix(inp.command, &history.codes[i * per_scene..(i + 1) * per_scene], &hist_actions));
            let ego = model.ego_state.as_ref().map_or_else(Vec::new, |e| e.values(inp.speed));
            let cands: Vec<Row> = (0..inp.num_samples.max(1))
                .map(|k| {
                    let params = SamplingParams { seed: candidate_seed(inp.sampling.seed, k), ..inp.sampling };
                    Row::new(group, i, k, Sampler::new(params), inp.forced.clone(), inp.record_logits)
                        .with_ego(ego.clone())
                })
                .collect();
            n += cands.len();
            rows.push(cands);
        }
        Ok(InFlight {
            inputs,
            history_codes: history.codes,
            encode_s: t0.elapsed().as_secs_f64(),
            encode_runtime_s: history.runtime_s,
            frames_encoded: history.frames_encoded,
            rows: n,
            pending: Some((prefixes, rows)),
            admitted: None,
        })
    }

    /// Puts a prepared batch's rows into the pool: they join the next planner call.
    pub fn admit(&mut self, group: u64, b: &mut InFlight) {
        if let Some((prefixes, rows)) = b.pending.take() {
            self.pool.admit(group, prefixes, rows, batch_fault(&b.inputs));
            b.admitted = Some(Instant::now());
        }
    }

    /// Rows decoding in the pool now.
    pub fn rows_in_flight(&self) -> usize {
        self.pool.rows_in_flight()
    }

    pub fn idle(&self) -> bool {
        self.pool.is_empty()
    }

    /// Drops the rows of batch `group` whose scene `alive` says is no longer wanted.
    pub fn retain_scenes(&mut self, group: u64, alive: &[bool]) {
        self.pool.retain(group, |r| alive.get(r.scene).copied().unwrap_or(false));
    }

    /// Drops a batch from the pool.
    pub fn evict(&mut self, group: u64) {
        self.pool.evict(group);
    }

    /// One planner call for every row in the pool; returns the batches it finished. A failed
    /// call fails (and evicts) every batch it carried.
    pub fn step(&mut self, model: &Model) -> Result<(CallReport, Vec<u64>), StepFailure> {
        // Each entry point arms the fault of its own batch, so none inherits another's.
        self.graphs.arm(self.pool.fault());
        let carried = self.pool.groups_in_flight();
        match self.pool.step(&mut self.graphs, &model.layout, &model.tokenizer, model.action_rule()) {
            Ok(report) => Ok((report, self.pool.done_groups())),
            Err(error) => {
                for g in &carried {
                    self.pool.evict(*g);
                }
                Err(StepFailure { error, groups: carried })
            }
        }
    }

    /// The BEV codes of every history frame: known codes where a request has them (a stream's
    /// older frames), the rest from one encoder call.
    fn encode_history(&mut self, model: &Model, inputs: &[PlanInput]) -> Result<History, EngineError> {
        let m = &model.manifest;
        let (h, mt) = (model.layout.h, model.layout.m);
        let r = &m.raster;
        let frame = r.bytes();
        let mut todo = Vec::new();
        for (i, inp) in inputs.iter().enumerate() {
            if inp.bev.len() != h * frame {
                return Err(EngineError::Input(format!(
                    "scene has {} raster bytes, expected {}",
                    inp.bev.len(),
                    h * frame
                )));
            }
            for f in 0..h {
                if inp.known_codes.get(f).is_none_or(|c| c.len() != mt) {
                    todo.push((i, f));
                }
            }
        }
        let mut codes = vec![0i64; inputs.len() * h * mt];
        for (i, inp) in inputs.iter().enumerate() {
            for (f, c) in inp.known_codes.iter().enumerate().take(h) {
                if c.len() == mt {
                    codes[(i * h + f) * mt..(i * h + f + 1) * mt].copy_from_slice(c);
                }
            }
        }
        let mut runtime_s = 0.0;
        if !todo.is_empty() {
            let mut bev = Vec::with_capacity(todo.len() * frame);
            for &(i, f) in &todo {
                bev.extend(inputs[i].bev[f * frame..(f + 1) * frame].iter().map(|b| *b as f32 * (1.0 / 255.0)));
            }
            let shape = [todo.len(), r.num_channels(), r.height as usize, r.width as usize];
            let (got, rt) = self.graphs.encode(bev, shape)?;
            if got.len() != todo.len() * mt || got.iter().any(|c| *c < 0 || *c as usize >= m.codebook_size) {
                let msg = format!(
                    "returned {} tokens (expected {}) or codes outside 0..{}",
                    got.len(),
                    todo.len() * mt,
                    m.codebook_size
                );
                return Err(EngineError::output(Graph::BevEncoder, msg));
            }
            for (k, &(i, f)) in todo.iter().enumerate() {
                codes[(i * h + f) * mt..(i * h + f + 1) * mt].copy_from_slice(&got[k * mt..(k + 1) * mt]);
            }
            runtime_s = rt;
        }
        let mut frames_encoded = vec![0u32; inputs.len()];
        for &(i, _) in &todo {
            frames_encoded[i] += 1;
        }
        Ok(History { codes, frames_encoded, runtime_s })
    }

    /// The finished batch's plans, one per scene, in order: each row's candidate scored,
    /// detokenized and post-tuned; each scene's candidates ranked; the best one's BEV forecast
    /// decoded where asked. None while its rows are still decoding.
    pub fn finish(
        &mut self,
        model: &Model,
        group: u64,
        b: InFlight,
        pt: &PostTuneConfig,
        cc: &CandidateConfig,
    ) -> Result<Vec<PlanOutput>, EngineError> {
        let (rows, stats) =
            self.pool.take(group).ok_or_else(|| EngineError::Input(format!("batch {group} is not done decoding")))?;
        let decode_s = b.admitted.map_or(0.0, |t| t.elapsed().as_secs_f64());
        let per_scene = model.layout.h * model.layout.m;
        self.graphs.arm(batch_fault(&b.inputs));
        let collisions = candidates::predicted_collisions(&mut self.graphs, model, &b.inputs, &rows, cc)?;
        // Candidate scoring (a bev_decoder call when K > 1) is not post-tuning.
        let t_post = Instant::now();
        let mut results: Vec<PlanOutput> = (0..b.inputs.len())
            .map(|i| PlanOutput {
                candidates: Vec::new(),
                history_codes: b.history_codes[i * per_scene..(i + 1) * per_scene].to_vec(),
                timing: EngineTiming::default(),
            })
            .collect();
        // Each scene's maps and tracks, built at its first candidate that is post-tuned.
        let mut around: Vec<Option<Surroundings>> = (0..b.inputs.len()).map(|_| None).collect();
        for (row, hits) in rows.into_iter().zip(collisions) {
            let inp = &b.inputs[row.scene];
            let score = row.out.log_prob - cc.collision_penalty * hits as f64;
            let c = candidate(model, inp, &mut around[row.scene], row.out, pt, score, hits)?;
            results[row.scene].candidates.push(c);
        }
        let post_tune_s = t_post.elapsed().as_secs_f64() / b.inputs.len().max(1) as f64;
        for (i, res) in results.iter_mut().enumerate() {
            // Best first; a stable sort keeps candidate order among equal scores.
            res.candidates.sort_by(|a, b| b.score.total_cmp(&a.score));
            if let (true, Some(best)) = (b.inputs[i].decode_bev, res.candidates.first_mut()) {
                best.bev_probs = self.bev_forecast(model, &best.bev_tokens)?;
            }
            res.timing = EngineTiming {
                encode_s: b.encode_s,
                prefill_s: stats.prefill_s,
                decode_s,
                post_tune_s,
                runtime_s: b.encode_runtime_s + stats.runtime_s,
                forward_calls: stats.forward_calls,
                batch_size: stats.max_rows,
                mixed_step_calls: stats.mixed_calls,
                frames_encoded: b.frames_encoded[i],
                batch_id: 0,
            };
        }
        Ok(results)
    }

    /// T × C×H×W probabilities of a candidate's predicted BEV.
    fn bev_forecast(&mut self, model: &Model, bev_tokens: &[Vec<u32>]) -> Result<Vec<f32>, EngineError> {
        let tokens: Vec<i64> = bev_tokens.iter().flatten().map(|c| *c as i64).collect();
        Ok(self.graphs.decode_bev(tokens, bev_tokens.len(), model.layout.m)?.0)
    }

    /// Plans a batch start to finish, alone in the pool (tests and tools); an ONNX Runtime
    /// failure fails the whole batch.
    pub fn plan(
        &mut self,
        model: &Model,
        inputs: &[PlanInput],
        pt: &PostTuneConfig,
    ) -> Result<Vec<PlanOutput>, EngineError> {
        const SOLO: u64 = u64::MAX;
        let mut b = self.prepare(model, SOLO, inputs.to_vec())?;
        self.admit(SOLO, &mut b);
        loop {
            let (_, done) = self.step(model).map_err(|f| f.error)?;
            if done.contains(&SOLO) {
                break;
            }
            if self.idle() {
                return Err(EngineError::Input("the pool emptied before the batch finished".into()));
            }
        }
        self.finish(model, SOLO, b, pt, &CandidateConfig::default())
    }
}

/// One decoded row as a candidate: its action tokens detokenized from the current speed, then
/// post-tuned unless the request skips it; both trajectories checked finite.
fn candidate(
    model: &Model,
    inp: &PlanInput,
    around: &mut Option<Surroundings>,
    out: RowOut,
    pt: &PostTuneConfig,
    score: f64,
    predicted_collisions: u32,
) -> Result<Candidate, EngineError> {
    let raw = model
        .tokenizer
        .detokenize(&out.actions, inp.speed)
        .ok_or_else(|| EngineError::output(Graph::Planner, "sampled an action token outside the action range"))?;
    let (points, guarded) = if inp.skip_post_tuning {
        (raw.clone(), Guarded::default())
    } else {
        let around = around.get_or_insert_with(|| Surroundings::of(model, inp, pt));
        post_tuned(model, inp, around, &raw, pt)
    };
    // The last line of defence: never reply with a non-finite trajectory.
    check_finite("raw trajectory", &raw)?;
    check_finite("trajectory", &points)?;
    Ok(Candidate {
        points,
        raw,
        action_tokens: out.actions,
        bev_tokens: out.bev,
        log_prob: out.log_prob,
        score,
        predicted_collisions,
        bev_logits: out.bev_logits,
        action_logits: out.action_logits,
        bev_probs: Vec::new(),
        guarded,
    })
}

/// What the post-tuner reads from one request, built once and shared by all its candidates:
/// the lane-centre map and the drivable area of the current (last) history raster, and the
/// other vehicles' tracks through the history frames (each only when a guard that reads it is
/// on).
struct Surroundings {
    lane: Vec<f32>,
    drivable: Vec<f32>,
    tracks: Vec<crate::post_tune::Track>,
}

impl Surroundings {
    fn of(model: &Model, inp: &PlanInput, pt: &PostTuneConfig) -> Self {
        let r = &model.manifest.raster;
        let h = model.layout.h;
        let frame = |k: usize| inp.bev.get(k * r.bytes()..(k + 1) * r.bytes());
        let current = h.checked_sub(1).and_then(frame).unwrap_or_default();
        let tracks = if pt.lead_guard {
            // The history frames, each with the ego's pose then, give the vehicles' velocities.
            let history: Vec<(&[u8], [f64; 3])> =
                (0..h).filter_map(|k| Some((frame(k)?, *inp.poses.get(k)?))).collect();
            tracks(&history, r, model.manifest.dt_s, inp.speed, pt)
        } else {
            Vec::new()
        };
        Self {
            lane: lane_likelihood(current, r),
            drivable: if pt.road_guard { drivable_area(current, r) } else { Vec::new() },
            tracks,
        }
    }
}

/// Paper §3.3 on one raw trajectory, against the lane-centre map of the request's current
/// raster, with the guards that `pt` turns on; speed, curvature and acceleration recomputed
/// from the tuned poses. With them, which guards held the trajectory back.
fn post_tuned(
    model: &Model,
    inp: &PlanInput,
    around: &Surroundings,
    raw: &[KinematicPoint],
    pt: &PostTuneConfig,
) -> (Vec<KinematicPoint>, Guarded) {
    let r = &model.manifest.raster;
    let map = LaneMap::on_raster(&around.lane, r);
    let raw_poses: Vec<Pose> = raw.iter().map(|p| Pose { x: p.x, y: p.y, yaw: p.yaw }).collect();
    let traffic = Traffic {
        tracks: &around.tracks,
        ego_length_m: r.ego_length_m,
        ego_width_m: r.ego_width_m,
        ego_speed: inp.speed,
        road: (!around.drivable.is_empty()).then(|| LaneMap::on_raster(&around.drivable, r)),
    };
    let (tuned, guarded) = post_tune_guarded(&raw_poses, Some(&map), &traffic, pt, model.manifest.dt_s);
    let xyz: Vec<[f64; 3]> = tuned.iter().map(|p| [p.x, p.y, p.yaw]).collect();
    let kin = model.tokenizer.kinematics(&xyz);
    let points = tuned
        .iter()
        .zip(kin)
        .map(|(p, (speed, curvature, acceleration))| KinematicPoint {
            x: p.x,
            y: p.y,
            yaw: p.yaw,
            speed,
            curvature,
            acceleration,
        })
        .collect();
    (points, guarded)
}
