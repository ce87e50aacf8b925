//! Plane geometry of the scorer: oriented boxes (separating-axis overlap), polygons, angles.

/// Wraps an angle to (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let mut w = a % t;
    if w > std::f64::consts::PI {
        w -= t;
    } else if w <= -std::f64::consts::PI {
        w += t;
    }
    w
}

/// An oriented box: centre, heading, full length (along the heading) and width.
#[derive(Debug, Clone, Copy)]
pub struct Obb {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub length: f64,
    pub width: f64,
}

impl Obb {
    /// The four corners, counter-clockwise from front-left.
    pub fn corners(&self) -> [[f64; 2]; 4] {
        let (s, c) = self.yaw.sin_cos();
        let (hl, hw) = (self.length / 2.0, self.width / 2.0);
        let at = |a: f64, b: f64| [self.x + a * c - b * s, self.y + a * s + b * c];
        [at(hl, hw), at(-hl, hw), at(-hl, -hw), at(hl, -hw)]
    }

    /// The unit axes of the box's edges.
    fn axes(&self) -> [[f64; 2]; 2] {
        let (s, c) = self.yaw.sin_cos();
        [[c, s], [-s, c]]
    }
}

fn project(corners: &[[f64; 2]; 4], axis: [f64; 2]) -> (f64, f64) {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for p in corners {
        let d = p[0] * axis[0] + p[1] * axis[1];
        lo = lo.min(d);
        hi = hi.max(d);
    }
    (lo, hi)
}

/// Whether two oriented boxes overlap (separating-axis theorem; touching counts as overlap).
pub fn obb_overlap(a: &Obb, b: &Obb) -> bool {
    let (ca, cb) = (a.corners(), b.corners());
    for axis in a.axes().into_iter().chain(b.axes()) {
        let (a0, a1) = project(&ca, axis);
        let (b0, b1) = project(&cb, axis);
        if a1 < b0 || b1 < a0 {
            return false;
        }
    }
    true
}

/// Even–odd point-in-polygon test (the polygon closes itself).
pub fn point_in_polygon(p: [f64; 2], poly: &[[f64; 2]]) -> bool {
    let mut inside = false;
    let n = poly.len();
    if n < 3 {
        return false;
    }
    let mut j = n - 1;
    for i in 0..n {
        let (a, b) = (poly[i], poly[j]);
        if (a[1] > p[1]) != (b[1] > p[1]) {
            let x = a[0] + (p[1] - a[1]) * (b[0] - a[0]) / (b[1] - a[1]);
            if p[0] < x {
                inside = !inside;
            }
        }
        j = i;
    }
    inside
}

/// A lane piece's drivable polygon: its left line, then its right line reversed.
pub fn lane_polygon(left: &[[f64; 2]], right: &[[f64; 2]]) -> Vec<[f64; 2]> {
    left.iter().copied().chain(right.iter().rev().copied()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn b(x: f64, y: f64, yaw: f64) -> Obb {
        Obb { x, y, yaw, length: 4.0, width: 2.0 }
    }

    #[test]
    fn separating_axes() {
        assert!(obb_overlap(&b(0.0, 0.0, 0.0), &b(3.9, 0.0, 0.0)));
        assert!(!obb_overlap(&b(0.0, 0.0, 0.0), &b(4.1, 0.0, 0.0)));
        assert!(!obb_overlap(&b(0.0, 0.0, 0.0), &b(0.0, 2.1, 0.0)));
        let q = std::f64::consts::FRAC_PI_2;
        assert!(obb_overlap(&b(0.0, 0.0, 0.0), &b(0.0, 2.9, q)));
        assert!(!obb_overlap(&b(0.0, 0.0, 0.0), &b(0.0, 3.1, q)));
        assert!(!obb_overlap(&b(0.0, 0.0, 0.0), &b(3.1, 0.0, q)));
        // 45°: the axis-aligned test alone would call these overlapping; the diagonal separates.
        let d = std::f64::consts::FRAC_PI_4;
        assert!(!obb_overlap(&b(0.0, 0.0, d), &b(2.6, -2.6, d + q)));
    }

    #[test]
    fn polygons_and_angles() {
        let sq = [[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]];
        assert!(point_in_polygon([1.0, 1.0], &sq));
        assert!(!point_in_polygon([3.0, 1.0], &sq));
        assert!((wrap_angle(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
        assert!((wrap_angle(-0.5) + 0.5).abs() < 1e-12);
    }
}
