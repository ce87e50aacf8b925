//! κ–a action tokenizer (paper §3.1a, Eq. 2–4), the twin of `training/dap_train/model/action_tokens.py`;
//! both are checked against the shared vectors in `tests/fixtures/action_tokens.json`.
//!
//! `kappa_accel` over N poses gives pair j for the segment j → j+1, the last pair copying the
//! one before it. History tokens are A_{-H+1} … A_0 from the H history poses; the future tokens
//! A_1 … A_T are detokenized from the origin at the current speed.

/// Maps an angle to (-π, π].
pub fn wrap(a: f64) -> f64 {
    use std::f64::consts::PI;
    let mut r = (a + PI) % (2.0 * PI);
    if r <= 0.0 {
        r += 2.0 * PI;
    }
    r - PI
}

/// Node-wise speeds: finite-difference segment speeds, trapezoidally smoothed (Eq. 2).
pub fn node_speeds(poses: &[[f64; 3]], dt: f64) -> Vec<f64> {
    let n = poses.len();
    if n < 2 {
        return vec![0.0; n];
    }
    let s: Vec<f64> = poses.windows(2).map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]) / dt).collect();
    let mut v = Vec::with_capacity(n);
    v.push(s[0]);
    for t in 1..n - 1 {
        v.push(0.5 * (s[t - 1] + s[t]));
    }
    v.push(s[n - 2]);
    v
}

/// Eq. 2–3: (κ_t, a_t) per pose, the last pair copying the one before it.
pub fn kappa_accel(poses: &[[f64; 3]], dt: f64, eps: f64) -> Vec<(f64, f64)> {
    let n = poses.len();
    if n < 2 {
        return vec![(0.0, 0.0); n];
    }
    let v = node_speeds(poses, dt);
    let mut out = Vec::with_capacity(n);
    for t in 0..n - 1 {
        let a = (v[t + 1] - v[t]) / dt; // Eq. 2
        let v_mid = 0.5 * (v[t] + v[t + 1]);
        let kappa = wrap(poses[t + 1][2] - poses[t][2]) / (dt * v_mid.max(eps)); // Eq. 3
        out.push((kappa, a));
    }
    out.push(out[n - 2]);
    out
}

/// One detokenized future point (ego frame at t = 0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KinematicPoint {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub speed: f64,
    pub curvature: f64,
    pub acceleration: f64,
}

#[derive(Debug, Clone)]
pub struct ActionTokenizer {
    kappa_edges: Vec<f64>,
    kappa_centers: Vec<f64>,
    accel_centers: Vec<f64>,
    accel_min: f64,
    accel_step: f64,
    eps: f64,
    dt: f64,
}

impl ActionTokenizer {
    /// Built from the manifest's bin definitions; the caller has validated their shapes.
    pub fn new(
        kappa_edges: Vec<f64>,
        kappa_centers: Vec<f64>,
        accel_centers: Vec<f64>,
        accel_min: f64,
        accel_step: f64,
        eps: f64,
        dt: f64,
    ) -> Self {
        Self { kappa_edges, kappa_centers, accel_centers, accel_min, accel_step, eps, dt }
    }

    /// The tokenizer of a manifest's κ–a bins, at its step `dt` (s).
    pub fn from_spec(a: &crate::spec::ActionSpec, dt: f64) -> Self {
        Self::new(
            a.kappa_edges.clone(),
            a.kappa_centers.clone(),
            a.accel_centers.clone(),
            a.accel_min,
            a.accel_step,
            a.eps_speed,
            dt,
        )
    }

    pub fn num_tokens(&self) -> usize {
        self.kappa_centers.len() * self.accel_centers.len()
    }

    pub fn max_abs_curvature(&self) -> f64 {
        self.kappa_centers.iter().fold(0.0, |m, k| m.max(k.abs()))
    }

    fn kappa_index(&self, kappa: f64) -> usize {
        // Interior edges only: values beyond the grid fall into the outer bins.
        let n = self.kappa_edges.len();
        if n < 3 {
            return 0;
        }
        self.kappa_edges[1..n - 1].partition_point(|e| *e <= kappa)
    }

    fn accel_index(&self, a: f64) -> usize {
        let i = ((a - self.accel_min) / self.accel_step).floor();
        let max = self.accel_centers.len().saturating_sub(1) as f64;
        // NaN compares false everywhere and lands in bin 0; callers reject non-finite poses.
        if i.is_nan() || i < 0.0 {
            0
        } else {
            i.min(max) as usize
        }
    }

    /// Eq. 4: S = iκ·A + ia.
    pub fn pack(&self, kappa: f64, a: f64) -> u32 {
        (self.kappa_index(kappa) * self.accel_centers.len() + self.accel_index(a)) as u32
    }

    /// The "expected" action rule: the token of the mean action, pack(Σ p_S·κ_S, Σ p_S·a_S)
    /// under p = softmax(logits) over the A action logits, in f64 (as the PyTorch reference,
    /// `ActionTokenizer.expected_tokens`, computes it). None when `logits` is not A long or
    /// holds a non-finite value.
    pub fn expected_token(&self, logits: &[f32]) -> Option<u32> {
        let na = self.accel_centers.len();
        if na == 0 || logits.len() != self.num_tokens() || logits.iter().any(|x| !x.is_finite()) {
            return None;
        }
        let max = logits.iter().fold(f32::NEG_INFINITY, |m, x| m.max(*x)) as f64;
        let (mut total, mut kappa, mut accel) = (0.0f64, 0.0f64, 0.0f64);
        for (i, x) in logits.iter().enumerate() {
            let w = (*x as f64 - max).exp();
            total += w;
            kappa += w * self.kappa_centers[i / na];
            accel += w * self.accel_centers[i % na];
        }
        Some(self.pack(kappa / total, accel / total))
    }

    /// Bin centres of a token; None when it is out of range.
    pub fn unpack(&self, token: u32) -> Option<(f64, f64)> {
        let na = self.accel_centers.len();
        let t = token as usize;
        if na == 0 || t >= self.num_tokens() {
            return None;
        }
        Some((self.kappa_centers[t / na], self.accel_centers[t % na]))
    }

    pub fn tokenize(&self, poses: &[[f64; 3]]) -> Vec<u32> {
        kappa_accel(poses, self.dt, self.eps).into_iter().map(|(k, a)| self.pack(k, a)).collect()
    }

    /// Integrates A_1 … A_T from the origin at speed v0: each step holds its bin-centre (κ, a)
    /// for dt, turning by κ·dt·max(v_mid, ε) (Eq. 3 inverted) along the mid-step heading.
    pub fn detokenize(&self, tokens: &[u32], v0: f64) -> Option<Vec<KinematicPoint>> {
        let (mut x, mut y, mut yaw) = (0.0f64, 0.0f64, 0.0f64);
        let mut v = v0.max(0.0);
        let mut out = Vec::with_capacity(tokens.len());
        for &tok in tokens {
            let (kappa, a) = self.unpack(tok)?;
            let v_next = (v + a * self.dt).max(0.0);
            let v_mid = 0.5 * (v + v_next);
            let dyaw = kappa * self.dt * v_mid.max(self.eps);
            let heading = yaw + 0.5 * dyaw;
            let dist = v_mid * self.dt;
            x += dist * heading.cos();
            y += dist * heading.sin();
            yaw = wrap(yaw + dyaw);
            out.push(KinematicPoint {
                x,
                y,
                yaw,
                speed: v_next,
                curvature: kappa,
                acceleration: (v_next - v) / self.dt,
            });
            v = v_next;
        }
        Some(out)
    }

    /// Speed, curvature and acceleration of a (post-tuned) path, by Eq. 2–3 on [origin, poses]:
    /// point t takes the node speed v_t and the pair of the segment arriving at it.
    pub fn kinematics(&self, poses: &[[f64; 3]]) -> Vec<(f64, f64, f64)> {
        let mut all = Vec::with_capacity(poses.len() + 1);
        all.push([0.0, 0.0, 0.0]);
        all.extend_from_slice(poses);
        let v = node_speeds(&all, self.dt);
        let ka = kappa_accel(&all, self.dt, self.eps);
        (1..all.len()).map(|t| (v[t], ka[t - 1].0, ka[t - 1].1)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tok() -> ActionTokenizer {
        let edges = vec![-0.2, -0.01, 0.01, 0.2];
        let centers = vec![-0.105, 0.0, 0.105];
        ActionTokenizer::new(edges, centers, vec![-1.0, 0.0, 1.0], -1.5, 1.0, 0.5, 0.5)
    }

    #[test]
    fn wrap_range() {
        use std::f64::consts::PI;
        assert!((wrap(PI) - PI).abs() < 1e-12);
        assert!((wrap(-PI) - PI).abs() < 1e-12);
        assert!((wrap(3.0 * PI / 2.0) + PI / 2.0).abs() < 1e-12);
    }

    #[test]
    fn pack_unpack_roundtrip_and_clamping() {
        let t = tok();
        assert_eq!(t.num_tokens(), 9);
        for s in 0..9u32 {
            let (k, a) = t.unpack(s).unwrap();
            assert_eq!(t.pack(k, a), s);
        }
        assert_eq!(t.pack(5.0, 100.0), 8);
        assert_eq!(t.pack(-5.0, -100.0), 0);
        assert!(t.unpack(9).is_none());
    }

    /// Logits [9] (3 κ × 3 a, token = iκ·3 + ia) from probabilities.
    fn logits(p: [f64; 9]) -> Vec<f32> {
        p.iter().map(|q| if *q > 0.0 { q.ln() as f32 } else { -1e4 }).collect()
    }

    #[test]
    fn expected_token_is_the_token_of_the_mean_action() {
        let t = tok();
        // All mass on one token: that token.
        let mut one = [0.0; 9];
        one[7] = 1.0;
        assert_eq!(t.expected_token(&logits(one)), Some(7));
        // Half on (κ -0.105, a -1) and half on (κ 0.105, a 1): the mean (0, 0) is token 4,
        // which has no mass at all; the argmax would be one of the two modes.
        let mut two = [0.0; 9];
        two[0] = 0.5;
        two[8] = 0.5;
        assert_eq!(t.expected_token(&logits(two)), Some(4));
        // 0.6 on κ 0.105, 0.4 on κ -0.105 (a 0): mean κ 0.021 is past the 0.01 edge, so iκ = 2.
        let mut skew = [0.0; 9];
        skew[7] = 0.6;
        skew[1] = 0.4;
        assert_eq!(t.expected_token(&logits(skew)), Some(7));
        // 0.55 / 0.45: mean κ 0.0105, still past the edge; 0.52 / 0.48: 0.0042, the centre bin.
        let (mut a, mut b) = ([0.0; 9], [0.0; 9]);
        (a[7], a[1], b[7], b[1]) = (0.55, 0.45, 0.52, 0.48);
        assert_eq!(t.expected_token(&logits(a)), Some(7));
        assert_eq!(t.expected_token(&logits(b)), Some(4));
        // Not the grid's length, or not finite: no token.
        assert_eq!(t.expected_token(&[0.0; 8]), None);
        let mut nan = logits(one);
        nan[3] = f32::NAN;
        assert_eq!(t.expected_token(&nan), None);
    }

    #[test]
    fn straight_constant_speed() {
        let t = tok();
        let poses: Vec<[f64; 3]> = (0..4).map(|i| [5.0 * i as f64, 0.0, 0.0]).collect();
        let ka = kappa_accel(&poses, 0.5, 0.5);
        assert!(ka.iter().all(|(k, a)| k.abs() < 1e-12 && a.abs() < 1e-12));
        let toks = t.tokenize(&poses);
        assert_eq!(toks.len(), 4);
        let det = t.detokenize(&toks, 10.0).unwrap();
        assert!((det[0].x - 5.0).abs() < 1e-9 && det[0].y.abs() < 1e-9, "{:?}", det[0]);
    }
}
