//! dap-cli: the command-line client of the DAP planner.
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use dap::client::connect::{ConnectArgs, Connector};
use dap::client::read_request;
use dap::proto::{ActionDecode, GetModelInfoRequest, SamplingOptions};

#[derive(Parser)]
#[command(name = "dap-cli", version, about = "Client of the DAP planner service")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Plans one scene and prints the trajectory and the timings.
    Plan {
        /// Server URL, e.g. http://127.0.0.1:50051 (https://: TLS).
        #[arg(long, default_value = "http://127.0.0.1:50051")]
        server: String,
        #[command(flatten)]
        conn: ConnectArgs,
        /// Scene file: FILE or FILE#index, for a scene shard (.dapscene) or a JSON scene list.
        #[arg(long)]
        scene: String,
        /// Sampling temperature (0 = greedy).
        #[arg(long, default_value_t = 0.0)]
        temperature: f32,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// How a greedy plan picks its action tokens (default: the model's rule).
        #[arg(long, value_enum, default_value_t = Decode::Model)]
        action_decode: Decode,
        /// Print the response as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Exits 0 when the server's health service says SERVING (for container health checks).
    Health {
        #[arg(long, default_value = "http://127.0.0.1:50051")]
        server: String,
        #[command(flatten)]
        conn: ConnectArgs,
    },
    /// Sends N Plan requests from a scene list at a given concurrency and reports latency
    /// percentiles and the split between ONNX Runtime and everything else.
    Bench {
        #[arg(long, default_value = "http://127.0.0.1:50051")]
        server: String,
        #[command(flatten)]
        conn: ConnectArgs,
        /// Scene list (e.g. tests/fixtures/parity.json) or scene shard (.dapscene).
        #[arg(long)]
        scenes: String,
        #[arg(long, default_value_t = 100)]
        requests: usize,
        #[arg(long, default_value_t = 1)]
        concurrency: usize,
        /// Unmeasured requests sent first.
        #[arg(long, default_value_t = 10)]
        warmup: usize,
        /// Open-loop Poisson arrivals at this many requests/s instead of closed-loop clients.
        #[arg(long)]
        rate: Option<f64>,
        /// Seed of the Poisson arrival process.
        #[arg(long, default_value_t = 1)]
        arrival_seed: u64,
        /// Write the summary as JSON to this file ("-" for standard output).
        #[arg(long)]
        json: Option<String>,
        /// How the greedy plans pick their action tokens (default: the model's rule).
        #[arg(long, value_enum, default_value_t = Decode::Model)]
        action_decode: Decode,
    },
    /// Plans every scene of some scene shards, balanced over every --server, and scores the
    /// plans against the ground truth (docs/SCORING.md): report.json, report.md, scenes.csv and
    /// predictions.jsonl in --out. Exits 1 when any scene or file failed (listed in the report).
    Score {
        /// Server URL; repeat to balance over several (power of two choices, least pending). A
        /// host name stands for every address it resolves to (IPv4 and IPv6; e.g. each replica
        /// behind a headless Kubernetes Service); TLS verifies the name, not the address. The TLS
        /// and token options apply to every one.
        #[arg(long, required = true)]
        server: Vec<String>,
        /// `/etc/hosts`-style file (lines `ADDRESS NAME...`, `#` comments) whose addresses stand
        /// for a name before DNS is asked; read again at each re-resolution.
        #[arg(long, env = "DAP_CLI_HOSTS_FILE", value_name = "FILE")]
        hosts_file: Option<std::path::PathBuf>,
        /// Resolve the server names again this often, in seconds, adding the new addresses and
        /// removing the gone ones (0: resolve once, at the start).
        #[arg(long, default_value_t = 10.0, value_name = "SECONDS")]
        resolve_interval_s: f64,
        #[command(flatten)]
        conn: ConnectArgs,
        /// Scene shards (.dapscene); a path given twice is scored twice.
        #[arg(long, required = true, num_args = 1..)]
        scenes: Vec<String>,
        #[arg(long, default_value_t = 4)]
        concurrency: usize,
        #[arg(long)]
        out: std::path::PathBuf,
        /// Skip the scenes already in OUT/scenes.csv (and keep them in the report).
        #[arg(long)]
        resume: bool,
        /// Deadline of one attempt, in seconds.
        #[arg(long, default_value_t = 30.0)]
        deadline_s: f64,
        /// Attempts per scene on UNAVAILABLE / RESOURCE_EXHAUSTED (exponential backoff).
        #[arg(long, default_value_t = 8)]
        attempts: u32,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
        /// Render the K worst scenes (by L2 at 4 s) to OUT/render/worst-NN.png.
        #[arg(long, default_value_t = 0)]
        render: usize,
        /// How the greedy plans pick their action tokens (default: the model's rule).
        #[arg(long, value_enum, default_value_t = Decode::Model)]
        action_decode: Decode,
    },
    /// Draws one scene to a PNG: the current BEV with the ground-truth (green), post-tuned
    /// (red) and raw (blue) trajectories, the predicted BEV of the next three steps and the
    /// ground-truth future rasters, under a title and panel labels, over a colour legend.
    Render {
        #[arg(long, default_value = "http://127.0.0.1:50051")]
        server: String,
        #[command(flatten)]
        conn: ConnectArgs,
        /// FILE#index of a scene shard.
        #[arg(long)]
        scene: String,
        #[arg(long)]
        out: std::path::PathBuf,
    },
    /// Prints the served model's description.
    Info {
        #[arg(long, default_value = "http://127.0.0.1:50051")]
        server: String,
        #[command(flatten)]
        conn: ConnectArgs,
    },
}

/// `sampling.action_decode` of the requests.
#[derive(Clone, Copy, clap::ValueEnum)]
enum Decode {
    /// The served model's rule (its manifest's `decoding.action`).
    Model,
    /// The most likely token of each step.
    Argmax,
    /// The token of the mean (curvature, acceleration) of each step.
    Expected,
}

impl Decode {
    fn proto(self) -> ActionDecode {
        match self {
            Decode::Model => ActionDecode::ModelDefault,
            Decode::Argmax => ActionDecode::Argmax,
            Decode::Expected => ActionDecode::Expected,
        }
    }
}

impl Cmd {
    /// The connection options of the subcommand (every one talks to a server).
    fn conn(&self) -> &ConnectArgs {
        match self {
            Cmd::Plan { conn, .. }
            | Cmd::Health { conn, .. }
            | Cmd::Bench { conn, .. }
            | Cmd::Score { conn, .. }
            | Cmd::Render { conn, .. }
            | Cmd::Info { conn, .. } => conn,
        }
    }
}

async fn run(cli: Cli) -> Result<bool, String> {
    let conn = Connector::new(cli.cmd.conn())?;
    match cli.cmd {
        Cmd::Render { server, scene, out, .. } => {
            let (path, i) = scene.rsplit_once('#').unwrap_or((scene.as_str(), "0"));
            let i: usize = i.parse().map_err(|_| format!("{scene}: index after # must be a number"))?;
            let s = dap::scene::SceneReader::read_index(path, i).map_err(|e| e.to_string())?;
            let policy = dap::client::score::balance::RetryPolicy {
                attempts: 3,
                first_backoff: std::time::Duration::from_millis(100),
                max_backoff: std::time::Duration::from_secs(1),
                deadline: std::time::Duration::from_secs(30),
            };
            let mut p = dap::client::score::balance::Planner::connect(&[server], &conn, policy, 2).await?;
            dap::client::render::render(&mut p, &s, &out).await?;
            println!("{}", out.display());
        }
        Cmd::Score {
            server,
            hosts_file,
            resolve_interval_s,
            scenes,
            concurrency,
            out,
            resume,
            deadline_s,
            attempts,
            quiet,
            render,
            action_decode,
            ..
        } => {
            if !(deadline_s.is_finite() && deadline_s > 0.0) {
                return Err(format!("--deadline-s: expected a positive number, got {deadline_s}"));
            }
            if !(resolve_interval_s.is_finite() && resolve_interval_s >= 0.0) {
                return Err(format!("--resolve-interval-s: expected 0 or a positive number, got {resolve_interval_s}"));
            }
            let o = dap::client::score::Options {
                servers: server,
                hosts_file,
                resolve_every: (resolve_interval_s > 0.0)
                    .then(|| std::time::Duration::from_secs_f64(resolve_interval_s)),
                conn,
                scenes,
                concurrency,
                out,
                resume,
                deadline: std::time::Duration::from_secs_f64(deadline_s),
                attempts,
                progress: !quiet,
                render,
                action_decode: action_decode.proto(),
            };
            return dap::client::score::run(o).await;
        }
        Cmd::Plan { server, scene, temperature, seed, action_decode, json, .. } => {
            let sampling = SamplingOptions {
                temperature,
                seed,
                action_decode: action_decode.proto() as i32,
                ..Default::default()
            };
            let req = read_request(&scene, Some(sampling))?;
            let mut c = conn.planner(&server).await?;
            let r = c.plan(req).await.map_err(|e| format!("{server}: {}", conn.explain(&e)))?.into_inner();
            if json {
                println!("{}", serde_json::to_string_pretty(&plan_json(&r)).map_err(|e| e.to_string())?);
                return Ok(true);
            }
            println!("scene {} · model {} {}", r.scene_id, r.model, r.model_version);
            println!("{:>5} {:>9} {:>9} {:>8} {:>7} {:>9} {:>7}", "t", "x", "y", "yaw", "v", "kappa", "a");
            for p in r.trajectory.iter().flat_map(|t| &t.points) {
                let q = p.pose.unwrap_or_default();
                println!(
                    "{:>5.1} {:>9.3} {:>9.3} {:>8.4} {:>7.3} {:>9.5} {:>7.3}",
                    p.t, q.x, q.y, q.yaw, p.speed, p.curvature, p.acceleration
                );
            }
            if let Some(t) = &r.trajectory {
                println!("action tokens {:?} · log p {:.3}", t.action_tokens, t.log_prob);
            }
            if let Some(t) = &r.timing {
                println!(
                    "timing: total {:.2} ms: queue {:.2} + encode {:.2} + decode {:.2} (prefill {:.2}) + post-tune {:.3} ms; ONNX Runtime {:.2} ms; {} planner calls; batch {} of {} rows",
                    t.total_s * 1e3, t.queue_s * 1e3, t.encode_s * 1e3, t.decode_s * 1e3, t.prefill_s * 1e3, t.post_tune_s * 1e3,
                    t.runtime_s * 1e3, t.forward_calls, t.batch_id, t.batch_size
                );
            }
        }
        Cmd::Health { server, .. } => {
            use tonic_health::pb::{health_client::HealthClient, HealthCheckRequest};
            let ch = conn.authed(conn.channel(&server).await?);
            let r = HealthClient::new(ch)
                .check(HealthCheckRequest { service: "dap.v1.Planner".into() })
                .await
                .map_err(|e| format!("{server}: health: {}", conn.explain(&e)))?;
            if r.into_inner().status != 1 {
                return Err("dap.v1.Planner is not SERVING".into());
            }
            println!("SERVING");
        }
        Cmd::Bench {
            server, scenes, requests, concurrency, warmup, rate, arrival_seed, json, action_decode, ..
        } => {
            let load = match rate {
                Some(r) if r.is_finite() && r > 0.0 => {
                    dap::client::bench::Load::Poisson { rate: r, seed: arrival_seed }
                }
                Some(r) => return Err(format!("--rate: expected a positive number, got {r}")),
                None => dap::client::bench::Load::Closed { clients: concurrency.max(1) },
            };
            let sampling = dap::client::greedy_sampling(action_decode.proto());
            let summary = dap::client::bench::run(&server, &conn, &scenes, requests, load, warmup, sampling).await?;
            println!("{}", summary.text());
            if let Some(path) = json {
                let text = serde_json::to_string_pretty(&summary).map_err(|e| e.to_string())?;
                if path == "-" {
                    println!("{text}");
                } else {
                    std::fs::write(&path, text + "\n").map_err(|e| format!("{path}: {e}"))?;
                }
            }
        }
        Cmd::Info { server, .. } => {
            let mut c = conn.planner(&server).await?;
            let i = c
                .get_model_info(GetModelInfoRequest {})
                .await
                .map_err(|e| format!("{server}: {}", conn.explain(&e)))?
                .into_inner();
            println!("{i:#?}");
        }
    }
    Ok(true)
}

fn plan_json(r: &dap::proto::PlanResponse) -> serde_json::Value {
    let traj = |t: &Option<dap::proto::Trajectory>| {
        t.as_ref().map(|t| {
            serde_json::json!({
                "action_tokens": t.action_tokens,
                "log_prob": t.log_prob,
                "points": t.points.iter().map(|p| {
                    let q = p.pose.unwrap_or_default();
                    serde_json::json!({"t": p.t, "x": q.x, "y": q.y, "yaw": q.yaw, "speed": p.speed,
                                       "curvature": p.curvature, "acceleration": p.acceleration})
                }).collect::<Vec<_>>()
            })
        })
    };
    let t = r.timing.unwrap_or_default();
    serde_json::json!({
        "scene_id": r.scene_id, "model": r.model, "model_version": r.model_version,
        "trajectory": traj(&r.trajectory), "raw_trajectory": traj(&r.raw_trajectory),
        "timing": {"queue_s": t.queue_s, "encode_s": t.encode_s, "decode_s": t.decode_s,
                   "post_tune_s": t.post_tune_s, "total_s": t.total_s, "runtime_s": t.runtime_s,
                   "prefill_s": t.prefill_s, "forward_calls": t.forward_calls, "batch_size": t.batch_size,
                   "batch_id": t.batch_id}
    })
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let rt = match tokio::runtime::Builder::new_multi_thread().enable_all().build() {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("dap-cli: {e}");
            return ExitCode::FAILURE;
        }
    };
    match rt.block_on(run(cli)) {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::FAILURE,
        Err(e) => {
            eprintln!("dap-cli: {e}");
            ExitCode::FAILURE
        }
    }
}
