//! `dap-cli score`: plans every scene of some scene shards over one or more servers and scores
//! the plans against the shards' ground truth (docs/SCORING.md). Scenes stream: a reader thread
//! feeds a bounded channel, workers plan and score, one collector writes the rows as they come.
pub mod balance;
pub mod geometry;
pub mod metrics;
pub mod report;

use std::collections::{BTreeMap, HashSet};
use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use serde_json::{json, Value};
use tokio::sync::{mpsc, Mutex};

use crate::client::connect::{Connector, Probe};
use crate::client::resolve::{Resolved, Resolver};
use crate::proto::{ActionDecode, SamplingOptions};
use crate::scene::{Scene, SceneReader};
use balance::{Planner, RetryPolicy};
use metrics::Pose;
use report::{Report, Row};

pub struct Options {
    pub servers: Vec<String>,
    /// `/etc/hosts`-style names and addresses consulted before DNS, read at each resolution.
    pub hosts_file: Option<PathBuf>,
    /// How often the server names are resolved again (None: never).
    pub resolve_every: Option<Duration>,
    /// TLS and the bearer token, for every server.
    pub conn: Connector,
    pub scenes: Vec<String>,
    pub concurrency: usize,
    pub out: PathBuf,
    pub resume: bool,
    pub deadline: Duration,
    pub attempts: u32,
    pub progress: bool,
    /// Render this many worst scenes (by L2 at 4 s) to OUT/render/.
    pub render: usize,
    /// How the server picks the greedy plans' action tokens (recorded in the report).
    pub action_decode: ActionDecode,
}

/// What the reader hands the workers.
enum Item {
    Scene { key: String, scene: Box<Scene> },
    Failed { at: String, error: String },
}

/// What the workers hand the collector.
enum Done {
    Row { row: Row, pred: Vec<Pose>, endpoint: Option<Arc<str>> },
    Failed { at: String, error: String },
}

/// The key of record `i` of the `occ`-th occurrence of `path` among the --scenes arguments.
fn key(path: &str, i: usize, occ: usize) -> String {
    if occ == 0 {
        format!("{path}#{i}")
    } else {
        format!("{path}#{i}~{occ}")
    }
}

/// Counts the records of the shards (framing and checksums only) for the progress bar.
fn count(paths: &[String]) -> u64 {
    let mut n = 0;
    for p in paths {
        if let Ok(mut r) = crate::scene::format::RecordReader::open(p) {
            while let Some(Ok(_)) = r.next_record() {
                n += 1;
            }
        }
    }
    n
}

fn read_all(paths: Vec<String>, done: HashSet<String>, tx: mpsc::Sender<Item>) {
    for (a, path) in paths.iter().enumerate() {
        let occ = paths[..a].iter().filter(|p| *p == path).count();
        let reader = match SceneReader::open(path) {
            Ok(r) => r,
            Err(e) => {
                if tx.blocking_send(Item::Failed { at: path.clone(), error: e.to_string() }).is_err() {
                    return;
                }
                continue;
            }
        };
        for (i, s) in reader.enumerate() {
            let item = match s {
                Ok(scene) => {
                    let key = key(path, i, occ);
                    if done.contains(&key) {
                        continue;
                    }
                    Item::Scene { key, scene: Box::new(scene) }
                }
                Err(e) => Item::Failed { at: key(path, e.record.unwrap_or(i), occ), error: e.to_string() },
            };
            if tx.blocking_send(item).is_err() {
                return;
            }
        }
    }
}

fn poses(r: &crate::proto::PlanResponse) -> Vec<Pose> {
    let pts = r.trajectory.as_ref().map(|t| t.points.as_slice()).unwrap_or_default();
    pts.iter()
        .map(|p| {
            let q = p.pose.unwrap_or_default();
            Pose { t: p.t, x: q.x, y: q.y, yaw: q.yaw }
        })
        .collect()
}

async fn work(
    mut planner: Planner,
    rx: Arc<Mutex<mpsc::Receiver<Item>>>,
    tx: mpsc::Sender<Done>,
    sampling: Option<SamplingOptions>,
) {
    loop {
        let item = {
            let mut guard = rx.lock().await;
            guard.recv().await
        };
        let out = match item {
            None => return,
            Some(Item::Failed { at, error }) => Done::Failed { at, error },
            Some(Item::Scene { key, scene }) => match planner.plan(scene.to_request(sampling)).await {
                Err(s) => Done::Failed { at: key, error: planner.explain(&s) },
                Ok(a) => {
                    let pred = poses(&a.response);
                    match metrics::score(&scene, &pred) {
                        Err(e) => Done::Failed { at: key, error: format!("{}: {e}", scene.scene_id) },
                        Ok(m) => {
                            let (scene_id, family, command) =
                                (scene.scene_id.clone(), scene.family.clone(), scene.command);
                            let row = Row { key, scene_id, family, command, latency_s: a.latency_s, m };
                            Done::Row { row, pred, endpoint: a.endpoint }
                        }
                    }
                }
            },
        };
        if tx.send(out).await.is_err() {
            return;
        }
    }
}

fn io_err(p: &std::path::Path, e: impl std::fmt::Display) -> String {
    format!("{}: {e}", p.display())
}

/// Loads scenes.csv of an earlier run into `report`; the keys already scored.
fn resume(path: &std::path::Path, report: &mut Report) -> Result<HashSet<String>, String> {
    let mut keys = HashSet::new();
    let Ok(text) = std::fs::read_to_string(path) else { return Ok(keys) };
    for (i, line) in text.lines().enumerate().skip(1).filter(|(_, l)| !l.is_empty()) {
        let row = Row::parse(line).map_err(|e| format!("{}: line {}: {e}", path.display(), i + 1))?;
        if keys.insert(row.key.clone()) {
            report.add(&row);
        }
    }
    Ok(keys)
}

fn open_append(p: &std::path::Path, header: Option<&str>) -> Result<std::fs::File, String> {
    let fresh = !p.exists() || std::fs::metadata(p).map(|m| m.len() == 0).unwrap_or(true);
    let mut f = std::fs::OpenOptions::new().create(true).append(true).open(p).map_err(|e| io_err(p, e))?;
    if let (true, Some(h)) = (fresh, header) {
        writeln!(f, "{h}").map_err(|e| io_err(p, e))?;
    }
    Ok(f)
}

/// Peak resident memory of this process (VmHWM), in kB, where /proc has it.
pub fn peak_rss_kb() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// Asks every address of every server for its model first, so that settings no server accepts
/// (the TLS handshake, the token) fail at once rather than scene by scene: an error when a
/// server refuses them or none answers; a warning for each server that is away while another
/// answers.
async fn check_servers(resolver: &Resolver, addrs: &[Resolved], conn: &Connector) -> Result<(), String> {
    let mut probes = tokio::task::JoinSet::new();
    let (mut refused, mut down) = (Vec::new(), Vec::new());
    for r in addrs {
        let t = &resolver.targets[r.target];
        let name = if t.ip.is_some() { t.url.clone() } else { format!("{} ({})", t.url, r.addr) };
        match conn.endpoint_at(t, r.addr) {
            Ok(e) => {
                let conn = conn.clone();
                probes.spawn(async move { conn.probe_endpoint(&name, e, Duration::from_secs(5)).await });
            }
            Err(e) => refused.push(format!("--server {e}")),
        }
    }
    while let Some(p) = probes.join_next().await {
        match p.map_err(|e| e.to_string())? {
            Probe::Ready => {}
            Probe::Down(why) => down.push(why),
            Probe::Refused(why) => refused.push(why),
        }
    }
    if !refused.is_empty() || down.len() == addrs.len() {
        return Err(refused.into_iter().chain(down).collect::<Vec<_>>().join("\n"));
    }
    for why in down {
        eprintln!("warning: {why}; scoring on the other servers");
    }
    Ok(())
}

/// Plans served and failed attempts by endpoint, for report.json and stderr.
fn endpoint_counts(served: &BTreeMap<String, u64>, failed: &BTreeMap<String, u64>) -> serde_json::Map<String, Value> {
    let mut out = serde_json::Map::new();
    for k in served.keys().chain(failed.keys()) {
        let n = |m: &BTreeMap<String, u64>| m.get(k).copied().unwrap_or(0);
        out.insert(k.clone(), json!({"plans": n(served), "failed_attempts": n(failed)}));
    }
    out
}

/// Scores every scene; Ok(true) when every scene was scored.
pub async fn run(o: Options) -> Result<bool, String> {
    let resolver = Resolver::new(&o.servers, o.hosts_file.clone())?;
    let initial = resolver.resolve().await?;
    check_servers(&resolver, &initial, &o.conn).await?;
    std::fs::create_dir_all(&o.out).map_err(|e| io_err(&o.out, e))?;
    let (csv_path, pred_path) = (o.out.join("scenes.csv"), o.out.join("predictions.jsonl"));
    let mut report = Report { action_decode: o.action_decode.as_str_name().to_string(), ..Report::default() };
    let sampling = crate::client::greedy_sampling(o.action_decode);
    let done = if o.resume { resume(&csv_path, &mut report)? } else { HashSet::new() };
    if !o.resume {
        for p in [&csv_path, &pred_path] {
            let _ = std::fs::remove_file(p);
        }
    }
    let mut csv = open_append(&csv_path, Some(&report::csv_header()))?;
    let mut preds = open_append(&pred_path, None)?;
    let policy = RetryPolicy {
        attempts: o.attempts.max(1),
        first_backoff: Duration::from_millis(50),
        max_backoff: Duration::from_secs(2),
        deadline: o.deadline,
    };
    let workers = o.concurrency.max(1);
    let mut planner = Planner::new(resolver, &initial, o.resolve_every, &o.conn, policy, workers * 2)?;
    let total = if o.progress { count(&o.scenes).saturating_sub(done.len() as u64) } else { 0 };
    let bar = if o.progress { indicatif::ProgressBar::new(total) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} scenes · {per_sec} · ETA {eta} {msg}")
            .map_err(|e| e.to_string())?,
    );
    let (item_tx, item_rx) = mpsc::channel(workers * 2);
    let (done_tx, mut done_rx) = mpsc::channel(workers * 2);
    let paths = o.scenes.clone();
    let reader = std::thread::spawn(move || read_all(paths, done, item_tx));
    let item_rx = Arc::new(Mutex::new(item_rx));
    for _ in 0..workers {
        tokio::spawn(work(planner.clone(), item_rx.clone(), done_tx.clone(), sampling));
    }
    drop(done_tx);
    let mut worst: Vec<(f64, String)> = Vec::new();
    let mut served: BTreeMap<String, u64> = BTreeMap::new();
    while let Some(d) = done_rx.recv().await {
        match d {
            Done::Row { row, pred, endpoint } => {
                *served.entry(endpoint.as_deref().unwrap_or("?").to_string()).or_default() += 1;
                writeln!(csv, "{}", row.csv()).map_err(|e| io_err(&csv_path, e))?;
                let p = json!({"key": row.key, "scene_id": row.scene_id, "poses": pred});
                writeln!(preds, "{p}").map_err(|e| io_err(&pred_path, e))?;
                report.add(&row);
                worst.push((row.m.l2.last().copied().unwrap_or(0.0), row.key));
                worst.sort_by(|a, b| b.0.total_cmp(&a.0));
                worst.truncate(o.render);
            }
            Done::Failed { at, error } => {
                bar.println(format!("failed: {error}"));
                report.failures.push(json!({"where": at, "error": error}));
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    if reader.join().is_err() {
        return Err("the scene reader panicked".into());
    }
    report.endpoints = endpoint_counts(&served, &planner.failed_attempts());
    let j = report.json();
    let text = serde_json::to_string_pretty(&j).map_err(|e| e.to_string())?;
    let rj = o.out.join("report.json");
    std::fs::write(&rj, text + "\n").map_err(|e| io_err(&rj, e))?;
    let rm = o.out.join("report.md");
    std::fs::write(&rm, report.markdown()).map_err(|e| io_err(&rm, e))?;
    let o4 = &j["overall"];
    eprintln!(
        "scored {} scenes, {} failed · L2@4s {} · collision {} · off-road {} → {}",
        j["scored"],
        j["failed"],
        o4["l2_4s"],
        o4["collision_rate"],
        o4["off_road_rate"],
        rj.display()
    );
    let spread: Vec<String> = report
        .endpoints
        .iter()
        .map(|(k, v)| match v["failed_attempts"].as_u64().unwrap_or(0) {
            0 => format!("{k} {} plans", v["plans"]),
            f => format!("{k} {} plans ({f} failed attempts)", v["plans"]),
        })
        .collect();
    eprintln!("endpoints: {}", if spread.is_empty() { "none used".into() } else { spread.join(" · ") });
    if let Some(kb) = peak_rss_kb() {
        eprintln!("peak RSS (VmHWM): {kb} kB");
    }
    if let Some(f) = report.failures.first() {
        let (at, error) = (f["where"].as_str().unwrap_or("?"), f["error"].as_str().unwrap_or("?"));
        eprintln!("{} failed, the first: {at}: {error}", report.failures.len());
    }
    let mut ok = report.failures.is_empty();
    for (n, (_, key)) in worst.iter().enumerate() {
        let png = o.out.join("render").join(format!("worst-{:02}.png", n + 1));
        if let Err(e) = render_key(&mut planner, key, &png).await {
            eprintln!("render {key}: {e}");
            ok = false;
        }
    }
    Ok(ok)
}

/// Renders the scene of a scenes.csv key (`PATH#RECORD`, `~k` for repeats) to `png`.
async fn render_key(planner: &mut Planner, key: &str, png: &std::path::Path) -> Result<(), String> {
    let spec = key.rsplit_once('~').map_or(key, |(k, _)| k);
    let (path, i) = spec.rsplit_once('#').ok_or("not PATH#RECORD")?;
    let i: usize = i.parse().map_err(|_| "not PATH#RECORD")?;
    let scene = SceneReader::read_index(path, i).map_err(|e| e.to_string())?;
    if let Some(d) = png.parent() {
        std::fs::create_dir_all(d).map_err(|e| io_err(d, e))?;
    }
    super::render::render(planner, &scene, png).await
}
