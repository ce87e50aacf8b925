//! The small convex QPs of the post-tuner: the weighted Euclidean projection of a vector onto
//! bounds on its entries and on its first and second differences from a fixed start of 0, solved
//! exactly by a dual active-set method.

/// One bound lo <= Σ coef·x[idx] <= hi on at most three unknowns (unused terms have coef 0).
#[derive(Debug, Clone, Copy)]
pub(super) struct Slab {
    pub(super) idx: [usize; 3],
    pub(super) coef: [f64; 3],
    pub(super) lo: f64,
    pub(super) hi: f64,
}

/// Rows of the k-th difference (k = 1 or 2) of [0; x], the leading 0 being the fixed start,
/// each bounded to [lo, hi].
pub(super) fn diff_rows(n: usize, k: usize, lo: f64, hi: f64) -> Vec<Slab> {
    let stencil: &[f64] = if k == 1 { &[-1.0, 1.0] } else { &[1.0, -2.0, 1.0] };
    // Row r spans extended indices r..=r+k; extended index e > 0 is unknown e − 1.
    (0..(n + 1).saturating_sub(k))
        .map(|r| {
            let (mut idx, mut coef) = ([0; 3], [0.0; 3]);
            for (j, &c) in stencil.iter().enumerate().filter(|&(j, _)| r + j > 0) {
                (idx[j], coef[j]) = (r + j - 1, c);
            }
            Slab { idx, coef, lo, hi }
        })
        .collect()
}

/// Rows bounding each unknown to [lo(i), hi(i)].
pub(super) fn box_rows(n: usize, bound: impl Fn(usize) -> (f64, f64)) -> Vec<Slab> {
    (0..n).map(|i| (i, bound(i))).map(|(i, (lo, hi))| Slab { idx: [i; 3], coef: [1.0, 0.0, 0.0], lo, hi }).collect()
}

/// Weighted Euclidean projection of `t` onto the intersection of the slabs:
/// argmin Σ wᵢ(xᵢ − tᵢ)² subject to every row, by the dual active-set method of Goldfarb and
/// Idnani: from the unconstrained minimum `t`, the most violated bound is added to the active
/// set, dropping any whose multiplier would change sign, until none is violated. Exact up to
/// rounding and finite; a `t` that meets every row comes back unchanged. `None` where the rows
/// have no common point.
pub(super) fn project(t: &[f64], w: &[f64], rows: &[Slab]) -> Option<Vec<f64>> {
    let n = t.len();
    let valid = |r: &Slab| r.idx.iter().all(|&i| i < n) && r.lo <= r.hi;
    (w.len() == n && w.iter().all(|&v| v.is_finite() && v > 0.0) && rows.iter().all(valid)).then_some(())?;
    let h: Vec<f64> = w.iter().map(|v| 1.0 / v).collect();
    // Side `up` of row k: σ·dₖᵀx >= σ·b with σ = 1, b = lo below and σ = −1, b = hi above.
    let dot = |k: usize, x: &[f64]| (0..3).map(|j| rows[k].coef[j] * x[rows[k].idx[j]]).sum::<f64>();
    let hnorm: Vec<f64> =
        rows.iter().map(|r| (0..3).map(|j| r.coef[j] * r.coef[j] * h[r.idx[j]]).sum::<f64>().sqrt()).collect();
    let side = |k: usize, up: bool| if up { (-1.0, rows[k].hi) } else { (1.0, rows[k].lo) };
    let slack = |k: usize, up: bool, x: &[f64]| {
        let (sg, b) = side(k, up);
        sg * (dot(k, x) - b)
    };
    // n₁ᵀ H n₂ of two sides.
    let inner = |(k1, u1): (usize, bool), (k2, u2): (usize, bool)| {
        let (r1, r2) = (&rows[k1], &rows[k2]);
        let mut s = 0.0;
        for i in 0..3 {
            for j in (0..3).filter(|&j| r1.idx[i] == r2.idx[j]) {
                s += r1.coef[i] * r2.coef[j] * h[r1.idx[i]];
            }
        }
        s * side(k1, u1).0 * side(k2, u2).0
    };
    let scale = 1.0 + t.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
    let tol = 1e-12 * scale;
    let mut x = t.to_vec();
    let (mut act, mut u): (Vec<(usize, bool)>, Vec<f64>) = (vec![], vec![]);
    for _ in 0..4 * rows.len() + 8 {
        // The most violated side, by its distance in the W-norm.
        let worst = (0..rows.len())
            .filter(|&k| hnorm[k] > 0.0)
            .flat_map(|k| [(k, false), (k, true)])
            .filter(|&(k, up)| side(k, up).1.is_finite())
            .map(|(k, up)| (slack(k, up, &x) / hnorm[k], (k, up)))
            .filter(|&(s, _)| s < -tol)
            .min_by(|a, b| a.0.total_cmp(&b.0));
        let Some((_, p)) = worst else { return Some(x) };
        let mut up = 0.0;
        loop {
            let q = act.len();
            // r = M⁻¹ N_Aᵀ H n⁺ with M = N_Aᵀ H N_A; z = H (n⁺ − N_A r).
            let mut m: Vec<f64> = (0..q * q).map(|e| inner(act[e / q], act[e % q])).collect();
            let mut r: Vec<f64> = act.iter().map(|&a| inner(a, p)).collect();
            cholesky_solve(&mut m, &mut r, q)?;
            let mut z = vec![0.0; n];
            for (coef, c) in std::iter::once((1.0, p)).chain(r.iter().map(|&rj| -rj).zip(act.iter().copied())) {
                let (row, sg) = (&rows[c.0], side(c.0, c.1).0);
                for j in 0..3 {
                    z[row.idx[j]] += coef * sg * row.coef[j] * h[row.idx[j]];
                }
            }
            let zn = side(p.0, p.1).0 * dot(p.0, &z);
            let full = if zn > 1e-12 * inner(p, p) { -slack(p.0, p.1, &x) / zn } else { f64::INFINITY };
            let (mut part, mut drop) = (f64::INFINITY, None);
            for (j, (&rj, &uj)) in r.iter().zip(&u).enumerate() {
                if rj > 0.0 && uj / rj < part {
                    (part, drop) = (uj / rj, Some(j));
                }
            }
            let step = full.min(part);
            if !step.is_finite() {
                return None;
            }
            if full.is_finite() {
                x.iter_mut().zip(&z).for_each(|(xi, zi)| *xi += step * zi);
            }
            u.iter_mut().zip(&r).for_each(|(uj, rj)| *uj = (*uj - step * rj).max(0.0));
            up += step;
            match drop {
                Some(j) if part < full => {
                    act.remove(j);
                    u.remove(j);
                }
                _ => {
                    act.push(p);
                    u.push(up);
                    break;
                }
            }
        }
        if !x.iter().all(|v| v.is_finite()) {
            return None;
        }
    }
    None
}

/// Solves the q × q symmetric positive-definite system `m` y = `b` in place (b becomes y);
/// `None` for a (numerically) singular `m`.
fn cholesky_solve(m: &mut [f64], b: &mut [f64], q: usize) -> Option<()> {
    for i in 0..q {
        for j in 0..=i {
            let s = m[i * q + j] - (0..j).map(|k| m[i * q + k] * m[j * q + k]).sum::<f64>();
            if i > j {
                m[i * q + j] = s / m[j * q + j];
            } else if s > 1e-14 * m[i * q + i].abs().max(f64::MIN_POSITIVE) {
                m[i * q + i] = s.sqrt();
            } else {
                return None;
            }
        }
    }
    for i in 0..q {
        b[i] = (b[i] - (0..i).map(|k| m[i * q + k] * b[k]).sum::<f64>()) / m[i * q + i];
    }
    for i in (0..q).rev() {
        b[i] = (b[i] - (i + 1..q).map(|k| m[k * q + i] * b[k]).sum::<f64>()) / m[i * q + i];
    }
    Some(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Rows of a small problem: D₂ and D₁ bounds from the fixed start and a box.
    fn some_rows(n: usize) -> Vec<Slab> {
        let mut rows = diff_rows(n, 2, -0.4, 0.4);
        rows.extend(diff_rows(n, 1, -1.0, f64::INFINITY));
        rows.extend(box_rows(n, |i| (-2.0 - i as f64, 2.5)));
        rows
    }
    fn meets(rows: &[Slab], x: &[f64], tol: f64) -> bool {
        rows.iter().all(|r| {
            let v: f64 = (0..3).map(|j| r.coef[j] * x[r.idx[j]]).sum();
            v >= r.lo - tol && v <= r.hi + tol
        })
    }

    #[test]
    fn projection_is_the_nearest_point_that_meets_the_bounds() {
        let (t, w) = ([1.0, -2.0, 0.5, 3.0, 0.0, -1.5], [1.0, 2.0, 1.0, 0.5, 1.0, 3.0]);
        let rows = some_rows(t.len());
        let x = project(&t, &w, &rows).unwrap_or_default();
        assert!(x.len() == t.len() && meets(&rows, &x, 1e-12), "{x:?}");
        assert!(!meets(&rows, &t, 0.0), "the target must violate a bound for the test to mean anything");
        // Optimality of a projection onto a convex set: (t − x)ᵀW(z − x) <= 0 for every z in it.
        let others = [
            [0.0; 6],
            [0.1, 0.3, 0.5, 0.6, 0.6, 0.4],
            [-0.2, -0.7, -1.4, -2.2, -2.9, -3.4],
            [0.3, 0.4, 0.3, 0.1, -0.1, -0.2],
        ];
        for z in &others {
            assert!(meets(&rows, z, 0.0), "{z:?}");
            let vi: f64 = (0..6).map(|i| (t[i] - x[i]) * w[i] * (z[i] - x[i])).sum();
            assert!(vi <= 1e-9, "not the nearest point: {vi} for {z:?}");
        }
        // A point that meets the bounds comes back as it is; so does the projection.
        assert_eq!(project(&x, &w, &rows), Some(x.clone()));
        assert_eq!(project(&others[1], &w, &rows), Some(others[1].to_vec()));
        // Bounds with no common point.
        let mut clash = rows.clone();
        clash.extend(box_rows(6, |_| (3.0, 4.0)));
        assert_eq!(project(&t, &w, &clash), None);
    }
}
