//! Aggregates (overall, by command, by family), the per-scene CSV and the report files.
use std::collections::BTreeMap;

use serde_json::{json, Value};

use super::metrics::{comfort, SceneMetrics};

/// One scored scene as scenes.csv stores it.
#[derive(Debug, Clone)]
pub struct Row {
    pub key: String,
    pub scene_id: String,
    pub family: String,
    pub command: i32,
    pub latency_s: f64,
    pub m: SceneMetrics,
}

pub const HORIZONS_S: [f64; 4] = [1.0, 2.0, 3.0, 4.0];
const STEPS: usize = 8;
const FLAGS: [&str; 4] = ["collision", "gt_collision", "off_road", "gt_off_road"];
pub const COMFORT: [&str; 6] =
    ["lon_accel_min", "lon_accel_max", "lat_accel_max", "lon_jerk_max", "yaw_rate_max", "yaw_accel_max"];

pub fn csv_header() -> String {
    let l2 = (1..=STEPS).map(|k| format!("l2_{:.1}", k as f64 * 0.5)).collect::<Vec<_>>().join(",");
    format!("key,scene_id,family,command,latency_s,{l2},ade,fde,ahe,fhe,{},{}", FLAGS.join(","), COMFORT.join(","))
}

/// Quotes a CSV field that needs it.
fn field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

fn split_csv(line: &str) -> Vec<String> {
    let (mut out, mut cur, mut quoted, mut chars) = (Vec::new(), String::new(), false, line.chars().peekable());
    while let Some(c) = chars.next() {
        match (c, quoted) {
            ('"', true) if chars.peek() == Some(&'"') => {
                cur.push('"');
                chars.next();
            }
            ('"', _) => quoted = !quoted,
            (',', false) => out.push(std::mem::take(&mut cur)),
            _ => cur.push(c),
        }
    }
    out.push(cur);
    out
}

impl Row {
    pub fn csv(&self) -> String {
        let m = &self.m;
        let mut f = vec![field(&self.key), field(&self.scene_id), field(&self.family), self.command.to_string()];
        f.push(format!("{:e}", self.latency_s));
        f.extend(m.l2.iter().chain([&m.ade, &m.fde, &m.ahe, &m.fhe]).map(|v| format!("{v:e}")));
        f.extend([m.collision, m.gt_collision, m.off_road, m.gt_off_road].map(|b| (b as u8).to_string()));
        f.extend(m.comfort.iter().map(|v| format!("{v:e}")));
        f.join(",")
    }

    pub fn parse(line: &str) -> Result<Row, String> {
        let f = split_csv(line);
        if f.len() != 5 + STEPS + 4 + 4 + 6 {
            return Err(format!("{} fields", f.len()));
        }
        let num = |i: usize| f[i].parse::<f64>().map_err(|e| format!("field {i}: {e}"));
        let nums = |a: usize, b: usize| (a..b).map(num).collect::<Result<Vec<f64>, String>>();
        let flag = |i: usize| Ok::<bool, String>(f[i] == "1");
        let s = 5 + STEPS;
        let m = SceneMetrics {
            l2: nums(5, s)?,
            ade: num(s)?,
            fde: num(s + 1)?,
            ahe: num(s + 2)?,
            fhe: num(s + 3)?,
            collision: flag(s + 4)?,
            gt_collision: flag(s + 5)?,
            off_road: flag(s + 6)?,
            gt_off_road: flag(s + 7)?,
            comfort: nums(s + 8, s + 14)?.try_into().map_err(|_| "comfort columns")?,
        };
        let command = f[3].parse::<i32>().map_err(|e| format!("command: {e}"))?;
        Ok(Row { key: f[0].clone(), scene_id: f[1].clone(), family: f[2].clone(), command, latency_s: num(4)?, m })
    }
}

/// Running sums of one group of scenes.
#[derive(Debug, Clone, Default)]
pub struct Agg {
    n: usize,
    l2: [f64; STEPS],
    ade: f64,
    fde: f64,
    ahe: f64,
    fhe: f64,
    coll_eligible: usize,
    coll: usize,
    road_eligible: usize,
    road: usize,
    comfortable: usize,
}

impl Agg {
    pub fn add(&mut self, m: &SceneMetrics) {
        self.n += 1;
        for (s, v) in self.l2.iter_mut().zip(&m.l2) {
            *s += v;
        }
        self.ade += m.ade;
        self.fde += m.fde;
        self.ahe += m.ahe;
        self.fhe += m.fhe;
        if !m.gt_collision {
            self.coll_eligible += 1;
            self.coll += m.collision as usize;
        }
        if !m.gt_off_road {
            self.road_eligible += 1;
            self.road += m.off_road as usize;
        }
        self.comfortable += m.comfortable() as usize;
    }

    pub fn json(&self) -> Value {
        let n = self.n as f64;
        let rate = |k: usize, of: usize| if of == 0 { Value::Null } else { json!(k as f64 / of as f64) };
        let mut o = serde_json::Map::new();
        o.insert("scenes".into(), json!(self.n));
        if self.n == 0 {
            return Value::Object(o);
        }
        for h in HORIZONS_S {
            let k = (h / 0.5) as usize; // steps up to the horizon
            o.insert(format!("l2_{h:.0}s"), json!(self.l2[k - 1] / n));
            o.insert(format!("l2_avg_{h:.0}s"), json!(self.l2[..k].iter().sum::<f64>() / k as f64 / n));
        }
        o.insert("ade".into(), json!(self.ade / n));
        o.insert("fde".into(), json!(self.fde / n));
        o.insert("ahe".into(), json!(self.ahe / n));
        o.insert("fhe".into(), json!(self.fhe / n));
        o.insert("collision_rate".into(), rate(self.coll, self.coll_eligible));
        o.insert("collision_scenes_excluded".into(), json!(self.n - self.coll_eligible));
        o.insert("off_road_rate".into(), rate(self.road, self.road_eligible));
        o.insert("off_road_scenes_excluded".into(), json!(self.n - self.road_eligible));
        o.insert("comfort_rate".into(), rate(self.comfortable, self.n));
        Value::Object(o)
    }
}

/// Everything the report says, built up one row at a time.
#[derive(Default)]
pub struct Report {
    pub overall: Agg,
    pub by_command: BTreeMap<String, Agg>,
    pub by_family: BTreeMap<String, Agg>,
    pub latencies: Vec<f64>,
    pub keys: Vec<String>,
    pub failures: Vec<Value>,
    /// The request's `sampling.action_decode` (ACTION_DECODE_MODEL_DEFAULT: the model's rule).
    pub action_decode: String,
    /// Plans served and failed attempts of this run, by endpoint (`ip:port`).
    pub endpoints: serde_json::Map<String, Value>,
}

pub fn command_name(c: i32) -> String {
    match c {
        1 => "left".into(),
        2 => "straight".into(),
        3 => "right".into(),
        0 => "unspecified".into(),
        other => format!("command_{other}"),
    }
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    crate::client::bench::percentile(sorted, q)
}

impl Report {
    pub fn add(&mut self, r: &Row) {
        self.overall.add(&r.m);
        self.by_command.entry(command_name(r.command)).or_default().add(&r.m);
        self.by_family.entry(r.family.clone()).or_default().add(&r.m);
        self.latencies.push(r.latency_s);
        self.keys.push(r.key.clone());
    }

    pub fn json(&self) -> Value {
        let groups =
            |g: &BTreeMap<String, Agg>| g.iter().map(|(k, a)| (k.clone(), a.json())).collect::<serde_json::Map<_, _>>();
        let mut lat = self.latencies.clone();
        lat.sort_by(f64::total_cmp);
        let ms = |q: f64| if lat.is_empty() { Value::Null } else { json!(percentile(&lat, q) * 1e3) };
        json!({
            "scored": self.keys.len(),
            "action_decode": self.action_decode,
            "failed": self.failures.len(),
            "overall": self.overall.json(),
            "by_command": groups(&self.by_command),
            "by_family": groups(&self.by_family),
            "latency_ms": {"p50": ms(0.5), "p90": ms(0.9), "p99": ms(0.99), "max": ms(1.0)},
            "comfort_thresholds": {
                "lon_accel_min": comfort::MIN_LON_ACCEL, "lon_accel_max": comfort::MAX_LON_ACCEL,
                "abs_lat_accel_max": comfort::MAX_ABS_LAT_ACCEL, "abs_lon_jerk_max": comfort::MAX_ABS_LON_JERK,
                "abs_yaw_rate_max": comfort::MAX_ABS_YAW_RATE, "abs_yaw_accel_max": comfort::MAX_ABS_YAW_ACCEL,
            },
            "definitions": definitions(),
            "failures": self.failures,
            "endpoints": self.endpoints,
            "scenes": self.keys,
        })
    }

    pub fn markdown(&self) -> String {
        let cols = [
            "scenes",
            "l2_1s",
            "l2_2s",
            "l2_3s",
            "l2_4s",
            "l2_avg_4s",
            "ade",
            "fde",
            "ahe",
            "collision_rate",
            "off_road_rate",
            "comfort_rate",
        ];
        let mut s = String::from("# Open-loop score\n\n");
        s += &format!(
            "Scored {} scenes, {} failed; greedy plans, action tokens by {}. Definitions: docs/SCORING.md.\n\n",
            self.keys.len(),
            self.failures.len(),
            self.action_decode
        );
        s += &format!("| group | {} |\n|{}\n", cols.join(" | "), "---|".repeat(cols.len() + 1));
        let mut line = |name: &str, a: &Agg| {
            let j = a.json();
            let cells: Vec<String> = cols
                .iter()
                .map(|c| match &j[*c] {
                    Value::Number(n) if n.is_u64() => n.to_string(),
                    Value::Number(n) => format!("{:.4}", n.as_f64().unwrap_or(f64::NAN)),
                    _ => "–".into(),
                })
                .collect();
            s += &format!("| {name} | {} |\n", cells.join(" | "));
        };
        line("all", &self.overall);
        for (k, a) in &self.by_command {
            line(&format!("command {k}"), a);
        }
        for (k, a) in &self.by_family {
            line(&format!("family {k}"), a);
        }
        let j = self.json();
        s += &format!("\nClient latency (ms): {}\n", j["latency_ms"]);
        for (k, v) in &self.endpoints {
            s += &format!("\n- endpoint {k}: {} plans, {} failed attempts", v["plans"], v["failed_attempts"]);
        }
        for f in &self.failures {
            s += &format!("\n- FAILED {}: {}", f["where"].as_str().unwrap_or(""), f["error"].as_str().unwrap_or(""));
        }
        s + "\n"
    }
}

fn definitions() -> Value {
    json!({
        "l2_Hs": "mean over scenes of the ego-centre displacement (m) at the future step at H s",
        "l2_avg_Hs": "ST-P3 style: mean over scenes of the mean displacement over the steps 0.5 s … H s",
        "ade": "mean displacement over the 8 steps; fde: displacement at 4 s",
        "ahe": "mean |wrapped yaw error| (rad) over the 8 steps; fhe: at 4 s",
        "collision_rate": "share of scenes whose ego box (scene ego length × width at the predicted pose) overlaps (SAT) any agent's ground-truth box at the same step; scenes whose ground truth collides are excluded",
        "off_road_rate": "share of scenes where the predicted ego centre is outside every lane polygon (left line + right line reversed) at some step; scenes whose ground truth does so are excluded",
        "comfort_rate": "share of scenes within every NAVSIM comfort bound, from finite differences of the predicted poses (t = 0 at the origin): speed per 0.5 s segment, lon accel and jerk its 1st and 2nd differences, yaw rate the wrapped yaw difference / dt, lat accel speed × yaw rate, yaw accel the yaw rate's difference",
        "latency_ms": "client-side time of the successful attempt (send to reply), percentiles over scenes",
    })
}
