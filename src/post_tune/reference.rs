//! The post-tuner's reference line: a least-squares quadratic through the fixed start, sampled
//! as a dense polyline, and the Frenet frame (s, ℓ, normal) of points against it.
use super::{MIN_LEN_M, P2};

/// Reference polyline samples per unit τ; it spans τ ∈ [−0.5, 1.5].
const REF_PER_TAU: usize = 128;

/// Dense polyline of the reference line: points, unit left normals, arc length (0 at the start).
pub(super) struct Reference {
    pos: Vec<P2>,
    nrm: Vec<P2>,
    cum: Vec<f64>,
}

impl Reference {
    pub(super) fn fit(p: &[P2]) -> Option<Self> {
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
    pub(super) fn frame(&self, s: f64) -> (P2, P2) {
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
    pub(super) fn project(&self, p: [f64; 2]) -> (f64, f64, P2) {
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
