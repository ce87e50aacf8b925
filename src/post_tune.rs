//! Trajectory post-tuning (paper §3.3): lane anchors by gradient ascent on the lane-centre
//! likelihood map P, regularised least squares on the Frenet offset ℓ (Eq. post-lat) and on the
//! arc length s (Eq. post-long), then yaw recomputed from (x, y) and smoothed under a rate limit.
//!
//! Reference line: the Frenet frame of the raw path itself gives ℓ = 0 everywhere, which hides a
//! zig-zag. The frame is instead taken from a least-squares quadratic r(τ) = a₁τ + a₂τ² fitted
//! to the raw waypoints, with τ the raw cumulative arc length normalised to [0, 1] and no
//! constant term, so the curve passes through the fixed start (0, 0) and ℓ₀ = s₀ = 0. A
//! quadratic follows constant-curvature turns closely but cannot follow alternating wiggles, so
//! they show up in ℓ. With fewer than three waypoints, or when the quadratic has a cusp, the
//! least-squares straight line through the start (the chord) is used. Beyond τ ∈ [0, 1] the
//! reference continues along its end tangents; it is sampled as a dense polyline for projection.
//!
//! Paths shorter than 1 cm (a stationary car) keep their positions. A car cannot turn in place:
//! where the span around a waypoint is under 20 cm its heading is held from the step before
//! (the start yaw 0 for a car that has not moved yet), and the longitudinal smoothing moves a
//! waypoint by at most the mean of its two raw steps, so a stopped car does not creep. A second
//! pass over a tuned path still moves hard-braking, slow or sharply turning paths
//! (tests/properties.rs, the ignored idempotence property).

use serde::{Deserialize, Serialize};
use std::f64::consts::{FRAC_PI_2, PI, TAU};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

/// Lane-centre likelihood map P (paper §3.3), borrowed from a BEV channel scaled to [0, 1].
pub struct LaneMap<'a> {
    pub data: &'a [f32],
    pub height: usize,
    pub width: usize,
    pub meters_per_pixel: f64,
    pub ego_row: usize,
    pub ego_col: usize,
}

impl LaneMap<'_> {
    fn usable(&self) -> bool {
        self.height > 0
            && self.height.checked_mul(self.width) == Some(self.data.len())
            && self.width > 0
            && self.meters_per_pixel.is_finite()
            && self.meters_per_pixel > 0.0
    }

    /// Bilinear sample of P at ego-frame (x, y); reads 0 outside the grid, at non-finite pixels
    /// and for a map whose sizes are inconsistent.
    pub fn sample(&self, x: f64, y: f64) -> f64 {
        let (h, w) = (self.height as f64, self.width as f64);
        let r = self.ego_row as f64 - x / self.meters_per_pixel;
        let c = self.ego_col as f64 - y / self.meters_per_pixel;
        if !(self.usable() && r > -1.0 && r < h && c > -1.0 && c < w) {
            return 0.0;
        }
        let px = |ri: f64, ci: f64| {
            let inside = ri >= 0.0 && ci >= 0.0 && ri < h && ci < w;
            let v = self.data.get(ri as usize * self.width + ci as usize).copied().filter(|v| inside && v.is_finite());
            v.map_or(0.0, |v| f64::from(v).clamp(0.0, 1.0))
        };
        let (r0, c0) = (r.floor(), c.floor());
        let (fr, fc) = (r - r0, c - c0);
        (1.0 - fr) * ((1.0 - fc) * px(r0, c0) + fc * px(r0, c0 + 1.0))
            + fr * ((1.0 - fc) * px(r0 + 1.0, c0) + fc * px(r0 + 1.0, c0 + 1.0))
    }
}

/// Weights of the post-tuner; lives in the server config.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PostTuneConfig {
    /// Run the post-tuner; when false the raw trajectory is returned (non-finite values held).
    pub enabled: bool,
    /// Data weight pulling an anchored waypoint's offset onto its lane anchor (> 0).
    pub w_lane: f64,
    /// Lateral first-difference weight w_ℓ,1 (Eq. post-lat).
    pub w_l1: f64,
    /// Lateral second-difference weight w_ℓ,2 (Eq. post-lat).
    pub w_l2: f64,
    /// Longitudinal first-difference weight w_s,1 (Eq. post-long); > 0 slows the car, hence 0.
    pub w_s1: f64,
    /// Longitudinal second-difference weight w_s,2 (Eq. post-long).
    pub w_s2: f64,
    /// Maximum gradient-ascent iterations per waypoint in the lane anchor search (<= 1000).
    pub anchor_steps: u32,
    /// Initial anchor search step (m); halved whenever a step fails to increase P.
    pub anchor_step_m: f64,
    /// Largest lateral distance (m) of an anchor, and of any lateral correction, from the raw path.
    pub anchor_max_offset_m: f64,
    /// Minimum P at the ascent's end for a waypoint to get an anchor, in [0, 1].
    pub anchor_min_likelihood: f64,
    /// Largest change (m) of a waypoint's arc length s by the longitudinal smoothing.
    pub max_long_shift_m: f64,
    /// Yaw rate limit (rad/s): |Δyaw| <= max_yaw_rate_rad_s * dt per step, from the start yaw 0.
    pub max_yaw_rate_rad_s: f64,
    /// Second-difference weight of the soft yaw smoothing.
    pub yaw_smoothing: f64,
}

impl Default for PostTuneConfig {
    #[rustfmt::skip]
    fn default() -> Self {
        Self {
            enabled: true, w_lane: 1.0, w_l1: 0.1, w_l2: 0.5, w_s1: 0.0, w_s2: 1.0,
            anchor_steps: 30, anchor_step_m: 0.25, anchor_max_offset_m: 1.5, anchor_min_likelihood: 0.3,
            max_long_shift_m: 1.0, max_yaw_rate_rad_s: 1.0, yaw_smoothing: 0.5,
        }
    }
}

impl PostTuneConfig {
    pub fn validate(&self) -> Result<(), String> {
        // (key, value, lower bound, lower bound exclusive, upper bound)
        let inf = f64::INFINITY;
        let checks = [
            ("w_lane", self.w_lane, 0.0, true, inf),
            ("w_l1", self.w_l1, 0.0, false, inf),
            ("w_l2", self.w_l2, 0.0, false, inf),
            ("w_s1", self.w_s1, 0.0, false, inf),
            ("w_s2", self.w_s2, 0.0, false, inf),
            ("anchor_steps", f64::from(self.anchor_steps), 0.0, false, 1000.0),
            ("anchor_step_m", self.anchor_step_m, 0.0, true, inf),
            ("anchor_max_offset_m", self.anchor_max_offset_m, 0.0, false, inf),
            ("anchor_min_likelihood", self.anchor_min_likelihood, 0.0, false, 1.0),
            ("max_long_shift_m", self.max_long_shift_m, 0.0, false, inf),
            ("max_yaw_rate_rad_s", self.max_yaw_rate_rad_s, 0.0, true, inf),
            ("yaw_smoothing", self.yaw_smoothing, 0.0, false, inf),
        ];
        for (key, v, lo, strict, hi) in checks {
            if !(v.is_finite() && (v > lo || (!strict && v == lo)) && v <= hi) {
                let op = if strict { ">" } else { ">=" };
                let upper = if hi.is_finite() { format!(" and <= {hi}") } else { String::new() };
                return Err(format!("post_tune.{key}: expected a finite value {op} {lo}{upper}, got {v}"));
            }
        }
        Ok(())
    }
}

type P2 = [f64; 2];
/// Shorter paths (m) count as stationary.
const MIN_LEN_M: f64 = 0.01;
/// Over a shorter heading span (m) the heading is held: the direction of a few centimetres of
/// motion is noise, and would turn with every millimetre a second pass moves the points.
const MIN_HEADING_SPAN_M: f64 = 0.2;
/// Reference polyline samples per unit τ; it spans τ ∈ [−0.5, 1.5].
const REF_PER_TAU: usize = 128;

/// Post-tunes a raw trajectory; returns exactly `raw.len()` poses, all finite.
///
/// If any input value is non-finite, `dt` is not a positive finite number, `cfg` fails
/// validation, tuning is disabled or the solve fails, the raw poses are returned with each
/// non-finite component replaced by that component of the previous returned pose (the start
/// pose (0, 0, 0) for the first), i.e. the trajectory holds its last finite value.
pub fn post_tune(raw: &[Pose], lane: Option<&LaneMap<'_>>, cfg: &PostTuneConfig, dt: f64) -> Vec<Pose> {
    let finite = |p: &Pose| p.x.is_finite() && p.y.is_finite() && p.yaw.is_finite();
    let ok = !raw.is_empty() && cfg.enabled && cfg.validate().is_ok() && dt.is_finite() && dt > 0.0;
    if ok && raw.iter().all(finite) {
        if let Some(out) = tune(raw, lane.filter(|m| m.usable()), cfg, dt) {
            if out.len() == raw.len() && out.iter().all(finite) {
                return out;
            }
        }
    }
    let pick = |v: f64, prev: f64| if v.is_finite() { v } else { prev };
    let mut prev = Pose { x: 0.0, y: 0.0, yaw: 0.0 };
    raw.iter()
        .map(|p| {
            prev = Pose { x: pick(p.x, prev.x), y: pick(p.y, prev.y), yaw: pick(p.yaw, prev.yaw) };
            prev
        })
        .collect()
}

fn tune(raw: &[Pose], lane: Option<&LaneMap<'_>>, cfg: &PostTuneConfig, dt: f64) -> Option<Vec<Pose>> {
    let pts: Vec<P2> = raw.iter().map(|p| [p.x, p.y]).collect();
    let moved = match Reference::fit(&pts) {
        Some(r) => refine_xy(&pts, &r, lane, cfg)?,
        None => pts,
    };
    let yaw = refine_yaw(&moved, raw, cfg, dt)?;
    Some(moved.iter().zip(yaw).map(|(p, yaw)| Pose { x: p[0], y: p[1], yaw }).collect())
}

fn refine_xy(pts: &[P2], r: &Reference, lane: Option<&LaneMap<'_>>, cfg: &PostTuneConfig) -> Option<Vec<P2>> {
    let frames: Vec<(f64, f64, P2)> = pts.iter().map(|&p| r.project(p)).collect();
    let anchors: Vec<Option<f64>> =
        pts.iter().zip(&frames).map(|(p, f)| lane.and_then(|m| lane_anchor(m, *p, f.2, cfg))).collect();
    // No lane evidence: unit pull toward the raw offset (Δℓ = 0).
    let target: Vec<f64> = frames.iter().zip(&anchors).map(|(f, a)| f.1 + a.unwrap_or(0.0)).collect();
    let weight: Vec<f64> = anchors.iter().map(|a| if a.is_some() { cfg.w_lane } else { 1.0 }).collect();
    // Eq. post-lat, regularising the refined offset ℓ' = ℓ + Δℓ rather than Δℓ alone:
    //   min ‖ℓ' − ℓ_lane‖²_W + w₁‖D₁ℓ'‖² + w₂‖D₂ℓ'‖²  ⇔  (W + w₁D₁ᵀD₁ + w₂D₂ᵀD₂) ℓ' = W ℓ_target.
    // Its data term is the paper's ‖Δℓ − (ℓ_lane − ℓ)‖²; the paper's D·Δℓ form equals it when
    // the raw ℓ is smooth, but without anchors it yields Δℓ = 0 and cannot remove a raw zig-zag.
    let l_new = smooth_fixed_start(&target, &weight, cfg.w_l1, cfg.w_l2)?;
    let s_raw: Vec<f64> = frames.iter().map(|f| f.0).collect();
    // Eq. post-long with s₀ = 0 fixed.
    let s_new = smooth_fixed_start(&s_raw, &vec![1.0; s_raw.len()], cfg.w_s1, cfg.w_s2)?;
    let (mut s_prev, lim) = (0.0_f64, cfg.anchor_max_offset_m);
    // The shift bound of waypoint i: max_long_shift_m, and at most the mean of its raw steps.
    let step = |i: usize| (s_raw[i] - if i == 0 { 0.0 } else { s_raw[i - 1] }).abs();
    let n = s_raw.len();
    let shift_bound = |i: usize| {
        let local = if i + 1 < n { 0.5 * (step(i) + step(i + 1)) } else { step(i) };
        cfg.max_long_shift_m.min(local)
    };
    let mut out = Vec::with_capacity(pts.len());
    for (i, (&(s, l, n0), p)) in frames.iter().zip(pts).enumerate() {
        // The D₂ term rings past a step toward the lane; an anchored point stops at its centre.
        let (lo, hi) = match anchors[i] {
            Some(u) if u < 0.0 => (u, lim),
            Some(u) if u > 0.0 => (-lim, u),
            _ => (-lim, lim),
        };
        let dl = (l_new[i] - l).max(lo).min(hi);
        // Monotone s (the car does not reverse) takes precedence over the shift bound.
        let ls = shift_bound(i);
        let s2 = s_new[i].max(s - ls).min(s + ls).max(s_prev);
        s_prev = s2;
        let ((q0, _), (q1, n1)) = (r.frame(s), r.frame(s2));
        // As a displacement of the raw point, so Δs = Δℓ = 0 returns it exactly.
        let d = |k: usize| q1[k] - q0[k] + (l + dl) * n1[k] - l * n0[k];
        out.push([p[0] + d(0), p[1] + d(1)]);
    }
    Some(out)
}

/// Lateral offset u of the lane anchor from `p` along the unit normal `n`: gradient ascent on P
/// bounded to |u| <= anchor_max_offset_m; `None` where P stays below the acceptance threshold.
fn lane_anchor(m: &LaneMap<'_>, p: P2, n: P2, cfg: &PostTuneConfig) -> Option<f64> {
    let f = |u: f64| m.sample(p[0] + u * n[0], p[1] + u * n[1]);
    let (lim, d) = (cfg.anchor_max_offset_m, m.meters_per_pixel);
    let (mut u, mut fu, mut step) = (0.0_f64, f(0.0), cfg.anchor_step_m);
    for _ in 0..cfg.anchor_steps {
        let g = f(u + 0.5 * d) - f(u - 0.5 * d);
        if g == 0.0 || step < 1e-3 {
            break;
        }
        // Step along the gradient's sign with backtracking, so P's scale does not set the step.
        let cand = (u + step.copysign(g)).clamp(-lim, lim);
        let fc = f(cand);
        if fc > fu {
            (u, fu) = (cand, fc);
        } else {
            step *= 0.5;
        }
    }
    if !(fu > 0.0 && fu >= cfg.anchor_min_likelihood) {
        return None;
    }
    // Bilinear P peaks on grid lines; a log-parabola through samples one pixel apart recovers
    // the sub-pixel ridge centre (exact for a Gaussian profile).
    let (a, c) = (f(u - d), f(u + d));
    let den = a.ln() - 2.0 * fu.ln() + c.ln();
    if a > 1e-6 && c > 1e-6 && den < 0.0 {
        u = (u + (0.5 * d * (a.ln() - c.ln()) / den).clamp(-d, d)).clamp(-lim, lim);
    }
    Some(u)
}

/// Dense polyline of the reference line: points, unit left normals, arc length (0 at the start).
struct Reference {
    pos: Vec<P2>,
    nrm: Vec<P2>,
    cum: Vec<f64>,
}

impl Reference {
    fn fit(p: &[P2]) -> Option<Self> {
        let (mut prev, mut total) = ([0.0, 0.0], 0.0);
        let mut tau = Vec::with_capacity(p.len());
        for q in p {
            total += (q[0] - prev[0]).hypot(q[1] - prev[1]);
            tau.push(total);
            prev = *q;
        }
        if !(total.is_finite() && total > MIN_LEN_M) {
            return None;
        }
        tau.iter_mut().for_each(|t| *t /= total);
        let sum = |f: &dyn Fn(usize) -> f64| (0..p.len()).map(f).sum::<f64>();
        let (s2, s3, s4) = (sum(&|i| tau[i].powi(2)), sum(&|i| tau[i].powi(3)), sum(&|i| tau[i].powi(4)));
        let rhs = |k: i32, c: usize| sum(&|i| tau[i].powi(k) * p[i][c]);
        let det = s2 * s4 - s3 * s3;
        let quad = (p.len() >= 3 && det > 1e-9 * s2 * s4).then(|| {
            let a1 = |c: usize| (s4 * rhs(1, c) - s3 * rhs(2, c)) / det;
            let a2 = |c: usize| (s2 * rhs(2, c) - s3 * rhs(1, c)) / det;
            ([a1(0), a1(1)], [a2(0), a2(1)])
        });
        let chord = ([rhs(1, 0) / s2, rhs(1, 1) / s2], [0.0, 0.0]);
        // |r'(τ)| = |a₁ + 2a₂τ| is convex in τ: its minimum over [0, 1] detects a cusp.
        let no_cusp = |(a1, a2): &([f64; 2], [f64; 2])| {
            let aa = a2[0] * a2[0] + a2[1] * a2[1];
            let t = if aa > 0.0 { (-(a1[0] * a2[0] + a1[1] * a2[1]) / (2.0 * aa)).clamp(0.0, 1.0) } else { 0.0 };
            (a1[0] + 2.0 * a2[0] * t).hypot(a1[1] + 2.0 * a2[1] * t) >= 0.1 * total
        };
        let (a1, a2) = quad.filter(no_cusp).or(Some(chord).filter(no_cusp))?;
        let (mut pos, mut nrm, mut cum): (Vec<P2>, Vec<P2>, Vec<f64>) = (vec![], vec![], vec![0.0]);
        for k in 0..=2 * REF_PER_TAU {
            let t = (k as f64 - 0.5 * REF_PER_TAU as f64) / REF_PER_TAU as f64;
            let tc = t.clamp(0.0, 1.0);
            let tan = [a1[0] + 2.0 * a2[0] * tc, a1[1] + 2.0 * a2[1] * tc];
            let q = [0, 1].map(|c| a1[c] * tc + a2[c] * tc * tc + tan[c] * (t - tc));
            if let (Some(&[x, y]), Some(&c)) = (pos.last(), cum.last()) {
                cum.push(c + (q[0] - x).hypot(q[1] - y));
            }
            let len = tan[0].hypot(tan[1]);
            pos.push(q);
            nrm.push([-tan[1] / len, tan[0] / len]);
        }
        let zero = cum.get(REF_PER_TAU / 2).copied().unwrap_or(0.0);
        cum.iter_mut().for_each(|c| *c -= zero);
        Some(Self { pos, nrm, cum })
    }

    /// Position and unit left normal at arc length s (linear extrapolation past the ends).
    fn frame(&self, s: f64) -> (P2, P2) {
        let k = self.cum.partition_point(|&c| c <= s).saturating_sub(1).min(self.cum.len().saturating_sub(2));
        let get = |v: &[P2], j: usize| v.get(j).copied().unwrap_or([0.0; 2]);
        let lerp = |v: &[P2], t: f64| [0, 1].map(|c| get(v, k)[c] + (get(v, k + 1)[c] - get(v, k)[c]) * t);
        let (c0, c1) = (self.cum.get(k).copied().unwrap_or(0.0), self.cum.get(k + 1).copied().unwrap_or(0.0));
        let t = if c1 > c0 { (s - c0) / (c1 - c0) } else { 0.0 };
        let n = lerp(&self.nrm, t.clamp(0.0, 1.0));
        let len = n[0].hypot(n[1]);
        (lerp(&self.pos, t), if len > 0.0 { [n[0] / len, n[1] / len] } else { [0.0, 1.0] })
    }

    /// (s, ℓ, normal) of point p from its nearest polyline point; ℓ is positive to the left.
    fn project(&self, p: [f64; 2]) -> (f64, f64, P2) {
        let mut best = (f64::INFINITY, 0.0);
        for (w, c) in self.pos.windows(2).zip(&self.cum) {
            let (dx, dy) = (w[1][0] - w[0][0], w[1][1] - w[0][1]);
            let ll = dx * dx + dy * dy;
            let t = if ll > 0.0 { (((p[0] - w[0][0]) * dx + (p[1] - w[0][1]) * dy) / ll).clamp(0.0, 1.0) } else { 0.0 };
            let d2 = (p[0] - w[0][0] - t * dx).powi(2) + (p[1] - w[0][1] - t * dy).powi(2);
            if d2 < best.0 {
                best = (d2, c + t * ll.sqrt());
            }
        }
        let (q, n) = self.frame(best.1);
        (best.1, (p[0] - q[0]) * n[0] + (p[1] - q[1]) * n[1], n)
    }
}

/// Yaw from finite differences of the refined points, softly smoothed, then rate-limited.
fn refine_yaw(p: &[P2], raw: &[Pose], cfg: &PostTuneConfig, dt: f64) -> Option<Vec<f64>> {
    let n = p.len();
    let at = |i: usize| if i == 0 { [0.0, 0.0] } else { p.get(i - 1).copied().unwrap_or([0.0; 2]) };
    let (mut prev, mut unwrapped) = (0.0, Vec::with_capacity(n));
    for (i, rp) in (1..=n).zip(raw) {
        // Central difference inside, the last segment's heading at the end.
        let (a, b) = (at(i - 1), at((i + 1).min(n)));
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let h = match dy.atan2(dx) {
            // No motion, no turn: the heading is held.
            _ if dx.hypot(dy) < MIN_HEADING_SPAN_M => prev,
            // Motion against the raw heading means the car backs up; its yaw is the opposite.
            h if wrap(h - rp.yaw).abs() > FRAC_PI_2 => h + PI,
            h => h,
        };
        prev += wrap(h - prev);
        unwrapped.push(prev);
    }
    let mut yaw = smooth_fixed_start(&unwrapped, &vec![1.0; n], 0.0, cfg.yaw_smoothing)?;
    let (lim, mut prev) = (cfg.max_yaw_rate_rad_s * dt, 0.0_f64);
    for v in yaw.iter_mut() {
        *v = prev + (*v - prev).clamp(-lim, lim);
        prev = *v;
    }
    Some(yaw.into_iter().map(wrap).collect())
}

/// Wraps an angle to (−π, π].
fn wrap(a: f64) -> f64 {
    let r = a.rem_euclid(TAU);
    r - if r > PI { TAU } else { 0.0 }
}

/// Minimises Σ wᵢ(xᵢ − tᵢ)² + w₁‖D₁[0; x]‖² + w₂‖D₂[0; x]‖², the leading 0 being the fixed start.
fn smooth_fixed_start(t: &[f64], w: &[f64], w1: f64, w2: f64) -> Option<Vec<f64>> {
    let n = t.len();
    (w.len() == n).then_some(())?;
    // Band storage a[i][d] = A[i][i − d], half-bandwidth 2 (D₂ᵀD₂ is pentadiagonal).
    let mut a: Vec<[f64; 3]> = w.iter().map(|&wi| [wi, 0.0, 0.0]).collect();
    let b: Vec<f64> = w.iter().zip(t).map(|(wi, ti)| wi * ti).collect();
    // Extended index e ∈ 0..=n is unknown e − 1; the fixed start is 0 and adds nothing to b.
    let mut add = |row: &[(usize, f64)], wt: f64| {
        for &(ei, ci) in row {
            for &(ej, cj) in row.iter().filter(|&&(ej, _)| ej >= 1 && ej <= ei) {
                if let Some(r) = a.get_mut(ei - 1).and_then(|r| r.get_mut(ei - ej)) {
                    *r += wt * ci * cj;
                }
            }
        }
    };
    (1..=n).for_each(|e| add(&[(e - 1, -1.0), (e, 1.0)], w1));
    (1..n).for_each(|e| add(&[(e - 1, 1.0), (e, -2.0), (e + 1, 1.0)], w2));
    solve_band2(a, b)
}

/// Cholesky solve of a symmetric positive-definite pentadiagonal system in band storage.
fn solve_band2(mut a: Vec<[f64; 3]>, mut b: Vec<f64>) -> Option<Vec<f64>> {
    let n = b.len();
    (a.len() == n).then_some(())?;
    for i in 0..n {
        for d in (0..=i.min(2)).rev() {
            let j = i - d;
            let sum = a[i][d] - (i.saturating_sub(2)..j).map(|k| a[i][i - k] * a[j][j - k]).sum::<f64>();
            if d > 0 {
                a[i][d] = sum / a[j][0];
            } else if sum > 1e-12 {
                a[i][0] = sum.sqrt();
            } else {
                return None;
            }
        }
    }
    for i in 0..n {
        b[i] = (b[i] - (i.saturating_sub(2)..i).map(|k| a[i][i - k] * b[k]).sum::<f64>()) / a[i][0];
    }
    for i in (0..n).rev() {
        b[i] = (b[i] - (i + 1..(i + 3).min(n)).map(|k| a[k][k - i] * b[k]).sum::<f64>()) / a[i][0];
    }
    b.iter().all(|v| v.is_finite()).then_some(b)
}

#[cfg(test)]
mod tests {
    use super::*;

    // 100 x 64 map at 0.5 m/px with the ego at (90, 32): x ∈ [−4.5, 45] m, y ∈ [−15.5, 16] m.
    const DT: f64 = 0.5;
    const MPP: f64 = 0.5;

    fn ridge(dist: impl Fn(f64, f64) -> f64) -> Vec<f32> {
        let xy = |k: usize| ((90.0 - (k / 64) as f64) * MPP, (32.0 - (k % 64) as f64) * MPP);
        (0..6400).map(|k| (-dist(xy(k).0, xy(k).1).powi(2) / (2.0 * MPP * MPP)).exp() as f32).collect()
    }
    fn map(data: &[f32]) -> LaneMap<'_> {
        LaneMap { data, height: 100, width: 64, meters_per_pixel: MPP, ego_row: 90, ego_col: 32 }
    }
    fn pose(x: f64, y: f64, yaw: f64) -> Pose {
        Pose { x, y, yaw }
    }
    fn tuned(raw: &[Pose], lane: Option<&[f32]>) -> Vec<Pose> {
        let out = post_tune(raw, lane.map(map).as_ref(), &PostTuneConfig::default(), DT);
        assert_eq!(out.len(), raw.len());
        out
    }
    fn zigzag() -> Vec<Pose> {
        (0..8).map(|i| pose(5.0 * (i + 1) as f64, if i % 2 == 0 { 0.3 } else { -0.3 }, 0.0)).collect()
    }
    fn straight() -> Vec<Pose> {
        (1..=8).map(|i| pose(5.0 * i as f64, 0.0, 0.0)).collect()
    }
    /// Σ (D₂ y)² including the fixed start at the origin.
    fn d2(p: &[Pose]) -> f64 {
        let y: Vec<f64> = std::iter::once(0.0).chain(p.iter().map(|q| q.y)).collect();
        y.windows(3).map(|w| (w[2] - 2.0 * w[1] + w[0]).powi(2)).sum()
    }
    fn max_shift(a: &[Pose], b: &[Pose]) -> f64 {
        a.iter().zip(b).map(|(p, q)| (p.x - q.x).hypot(p.y - q.y)).fold(0.0, f64::max)
    }
    fn finite(p: &[Pose]) -> bool {
        p.iter().all(|q| q.x.is_finite() && q.y.is_finite() && q.yaw.is_finite())
    }

    #[test]
    fn zigzag_without_map_is_smoothed() {
        let (raw, out) = (zigzag(), tuned(&zigzag(), None));
        assert!(d2(&out) <= 0.5 * d2(&raw), "{} vs {}", d2(&out), d2(&raw));
    }

    #[test]
    fn zigzag_with_lane_moves_to_centre() {
        let data = ridge(|_, y| y);
        let (raw, out, plain) = (zigzag(), tuned(&zigzag(), Some(&data)), tuned(&zigzag(), None));
        let off = |p: &[Pose]| p.iter().map(|q| q.y.abs()).sum::<f64>();
        assert!(off(&out) < 0.5 * off(&plain) && off(&out) < 0.5 * off(&raw), "{} {}", off(&out), off(&plain));
        assert!(out[7].y.abs() < raw[7].y.abs() && d2(&out) <= 0.5 * d2(&raw));
    }

    #[test]
    fn lane_centred_paths_pass_unchanged() {
        let line = ridge(|_, y| y);
        assert!(max_shift(&tuned(&straight(), Some(&line)), &straight()) < 0.05);
        assert!(max_shift(&tuned(&straight(), None), &straight()) < 0.05);
        let r = 80.0;
        let arc: Vec<Pose> =
            (1..=8).map(|i| 5.0 * i as f64 / r).map(|a| pose(r * a.sin(), r * (1.0 - a.cos()), a)).collect();
        let bend = ridge(|x, y| x.hypot(y - r) - r);
        assert!(max_shift(&tuned(&arc, Some(&bend)), &arc) < 0.05);
        assert!(max_shift(&tuned(&arc, None), &arc) < 0.05);
    }

    #[test]
    fn offset_path_is_pulled_toward_lane_not_beyond() {
        let out = tuned(&straight(), Some(&ridge(|_, y| y + 1.0)));
        assert!(out.iter().all(|p| p.y < 0.0 && p.y > -1.02), "{out:?}");
        assert!(out[7].y < -0.8, "{out:?}");
    }

    #[test]
    fn endpoint_does_not_jump() {
        let raw: Vec<Pose> = (0..8)
            .map(|i| i as f64)
            .map(|t| pose(4.5 * (t + 1.0) + 0.1 * t * t, 0.04 * (t + 1.0).powi(2) + 0.15 * (1.3 * t).sin(), 0.1 * t))
            .collect();
        let (a, b) = (tuned(&raw, None)[7], raw[7]);
        assert!((a.x - b.x).hypot(a.y - b.y) < 0.5, "{a:?} {b:?}");
        // With a lane, the endpoint moves by no more than its anchor's pull plus the smoothing.
        let (a, pull) = (tuned(&raw, Some(&ridge(|_, y| y - 2.0)))[7], (b.y - 2.0).abs());
        assert!((a.x - b.x).hypot(a.y - b.y) < pull + 0.2 && (a.y - 2.0).abs() < pull, "{a:?} {b:?}");
    }

    #[test]
    fn longitudinal_smoothing_keeps_s_monotone() {
        let xs = [5.0, 12.0, 6.0, 15.0, 20.0, 26.0, 29.0, 35.0];
        let raw: Vec<Pose> = xs.iter().map(|&x| pose(x, 0.0, 0.0)).collect();
        let out = tuned(&raw, None);
        assert!(out.windows(2).all(|w| w[1].x >= w[0].x) && out[0].x >= 0.0, "{out:?}");
        let dv = |p: &[Pose]| p.windows(3).map(|w| (w[2].x - 2.0 * w[1].x + w[0].x).powi(2)).sum::<f64>();
        assert!(dv(&out) < 0.5 * dv(&raw));
    }

    #[test]
    fn non_finite_and_degenerate_inputs() {
        let cfg = PostTuneConfig::default();
        let mut raw = zigzag();
        (raw[0].yaw, raw[3].x, raw[5].y) = (f64::NAN, f64::NAN, f64::INFINITY);
        let out = post_tune(&raw, None, &cfg, DT);
        assert!(finite(&out) && out.len() == raw.len() && out[1] == raw[1] && out[3].y == raw[3].y);
        let mut data = ridge(|_, y| y);
        data.iter_mut().step_by(7).for_each(|v| *v = f32::NAN);
        assert!(finite(&tuned(&zigzag(), Some(&data))));
        assert!(finite(&post_tune(&zigzag(), None, &cfg, f64::NAN)));
        let bad = LaneMap { data: &data[..10], meters_per_pixel: f64::NAN, ..map(&data) };
        assert!(finite(&post_tune(&zigzag(), Some(&bad), &cfg, DT)));
        assert!(post_tune(&[], None, &cfg, DT).is_empty());
        let huge = [pose(1e300, -1e300, 0.0), pose(f64::MAX, f64::MAX, 1e300), pose(-f64::MAX, 0.0, -1e300)];
        assert!(finite(&post_tune(&huge, Some(&map(&data)), &cfg, DT)));
        let one = [pose(5.0, 0.1, 0.02)];
        let out = tuned(&one, Some(&ridge(|_, y| y)));
        assert!(finite(&out) && max_shift(&out, &one) < 0.2 && out[0].y.abs() < 0.05, "{out:?}");
        let still = tuned(&[pose(0.0, 0.0, 0.0); 8], None);
        assert!(still.iter().all(|p| p.x == 0.0 && p.y == 0.0 && p.yaw.abs() < 1e-12), "{still:?}");
    }

    #[test]
    fn yaw_rate_is_limited() {
        let cfg = PostTuneConfig { max_yaw_rate_rad_s: 0.4, ..PostTuneConfig::default() };
        let xy = [(5.0, 0.0), (9.0, 1.0), (11.0, 4.0), (11.5, 8.0), (10.0, 12.0), (7.0, 14.5), (3.0, 15.5), (-1., 15.)];
        let raw: Vec<Pose> = xy.iter().enumerate().map(|(i, &(x, y))| pose(x, y, wrap(0.45 * i as f64))).collect();
        let out = post_tune(&raw, None, &cfg, DT);
        let mut prev = 0.0;
        for p in &out {
            assert!(wrap(p.yaw - prev).abs() <= cfg.max_yaw_rate_rad_s * DT + 1e-9, "{out:?}");
            assert!(p.yaw > -PI && p.yaw <= PI);
            prev = p.yaw;
        }
        assert!(out[7].yaw > 1.0, "the turn is followed as far as the limit allows: {out:?}");
    }

    #[test]
    fn validate_names_bad_keys() {
        assert!(PostTuneConfig::default().validate().is_ok());
        let err = |cfg: PostTuneConfig| cfg.validate().err().unwrap_or_default();
        let e = err(PostTuneConfig { w_l1: -1.0, ..Default::default() });
        assert!(e.starts_with("post_tune.w_l1:") && e.ends_with("got -1"), "{e}");
        assert!(err(PostTuneConfig { w_s2: f64::NAN, ..Default::default() }).starts_with("post_tune.w_s2:"));
        let e = err(PostTuneConfig { max_yaw_rate_rad_s: 0.0, ..Default::default() });
        assert!(e.starts_with("post_tune.max_yaw_rate_rad_s:"), "{e}");
        let cfg = PostTuneConfig { w_l2: f64::INFINITY, ..Default::default() };
        assert!(cfg.validate().is_err() && post_tune(&zigzag(), None, &cfg, DT) == zigzag());
    }

    #[test]
    fn band_solver_zeroes_the_gradient() {
        let (t, w, w1, w2) = ([1.0, -2.0, 0.5, 3.0, 0.0], [1.0, 2.0, 1.0, 0.5, 1.0], 0.3, 0.7);
        let x = smooth_fixed_start(&t, &w, w1, w2).unwrap_or_default();
        assert_eq!(x.len(), 5);
        let e: Vec<f64> = std::iter::once(0.0).chain(x.iter().copied()).collect();
        // Half-gradient of the objective, accumulated term by term over the extended vector.
        let mut g: Vec<f64> = (0..6).map(|i| if i == 0 { 0.0 } else { w[i - 1] * (e[i] - t[i - 1]) }).collect();
        for k in 1..=5 {
            let d = e[k] - e[k - 1];
            (g[k], g[k - 1]) = (g[k] + w1 * d, g[k - 1] - w1 * d);
        }
        for k in 1..5 {
            let d = w2 * (e[k + 1] - 2.0 * e[k] + e[k - 1]);
            (g[k + 1], g[k], g[k - 1]) = (g[k + 1] + d, g[k] - 2.0 * d, g[k - 1] + d);
        }
        assert!(g[1..].iter().all(|v| v.abs() < 1e-9), "{g:?}");
    }
}
