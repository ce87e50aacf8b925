//! The pixel tests of the training rasterizer (`dap_train.data.raster.render_layers`), each run
//! only over the pixels that can pass it: the bounding box of a segment (clipped to the raster
//! and widened by its threshold), of a disc, of an oriented box. The tests themselves are the
//! same expressions, in the same order, as the Python ones.
use crate::spec::RasterSpec;

/// Pixels beyond a test's threshold that a bounding box still takes in (pixel units): room for
/// the rounding of the box's own corners, far below any margin the tests resolve.
const SLACK: f64 = 1e-6;

/// One channel plane under construction: `true` where the pixel is drawn.
pub struct Plane {
    pub h: usize,
    pub w: usize,
    pub on: Vec<bool>,
}

/// The ego frame of one pose, in the frame of the request's ego poses.
#[derive(Debug, Clone, Copy)]
pub struct Frame {
    pub x: f64,
    pub y: f64,
    pub cos: f64,
    pub sin: f64,
}

impl Frame {
    pub fn new(x: f64, y: f64, yaw: f64) -> Self {
        Self { x, y, cos: yaw.cos(), sin: yaw.sin() }
    }

    /// A point of the request frame → continuous (row, col): the pixel (r, c) has its centre at
    /// (r, c) (`_to_pixels`).
    pub fn to_pixel(&self, spec: &RasterSpec, p: [f64; 2]) -> [f64; 2] {
        let (dx, dy) = (p[0] - self.x, p[1] - self.y);
        let (x, y) = (self.cos * dx + self.sin * dy, -self.sin * dx + self.cos * dy);
        let m = spec.meters_per_pixel;
        [spec.ego_row as f64 - x / m, spec.ego_col as f64 - y / m]
    }
}

/// Ego-frame (x, y) of the centre of pixel (r, c) (`pixel_grid`).
fn grid(spec: &RasterSpec, r: usize, c: usize) -> (f64, f64) {
    let m = spec.meters_per_pixel;
    ((spec.ego_row as f64 - r as f64) * m, (spec.ego_col as f64 - c as f64) * m)
}

impl Plane {
    pub fn new(spec: &RasterSpec) -> Self {
        let (h, w) = (spec.height as usize, spec.width as usize);
        Self { h, w, on: vec![false; h * w] }
    }

    /// Rows and columns of the pixels whose centres lie in [lo, hi] (continuous pixel
    /// coordinates), clamped to the plane; empty ranges when the box misses it.
    fn span(&self, lo: [f64; 2], hi: [f64; 2]) -> (std::ops::Range<usize>, std::ops::Range<usize>) {
        let axis = |lo: f64, hi: f64, n: usize| {
            let a = lo.floor().max(0.0);
            let b = (hi.ceil() + 1.0).min(n as f64);
            if a < b {
                a as usize..b as usize
            } else {
                0..0
            }
        };
        (axis(lo[0], hi[0], self.h), axis(lo[1], hi[1], self.w))
    }

    /// Pixels within `thr` (pixel units) of the segment a→b (row, col): with `tube`, those whose
    /// foot point lies inside the segment's span (square ends), else the distance to the
    /// segment (`_stamp_segments`). Segments of no length draw nothing, as there.
    pub fn segment(&mut self, a: [f64; 2], b: [f64; 2], thr: f64, tube: bool) {
        let d = [b[0] - a[0], b[1] - a[1]];
        if d[0] * d[0] + d[1] * d[1] <= 1e-12 {
            return;
        }
        let m = thr + 1.0;
        let Some((t0, t1)) = clip(a, d, [-m, -m], [self.h as f64 - 1.0 + m, self.w as f64 - 1.0 + m]) else {
            return;
        };
        let p0 = [a[0] + t0 * d[0], a[1] + t0 * d[1]];
        let p1 = [a[0] + t1 * d[0], a[1] + t1 * d[1]];
        // A pixel of the plane within thr of the segment is within thr of its clipped part.
        let e = thr + SLACK;
        let lo = [p0[0].min(p1[0]) - e, p0[1].min(p1[1]) - e];
        let hi = [p0[0].max(p1[0]) + e, p0[1].max(p1[1]) + e];
        let (rows, cols) = self.span(lo, hi);
        let ll = (d[0] * d[0] + d[1] * d[1]).max(1e-12);
        let norm = ll.sqrt();
        for r in rows {
            let wx = r as f64 - a[0];
            for c in cols.clone() {
                let wy = c as f64 - a[1];
                let t = (wx * d[0] + wy * d[1]) / ll;
                let hit = if tube {
                    let perp = (wx * d[1] - wy * d[0]).abs() / norm;
                    (0.0..=1.0).contains(&t) && perp <= thr
                } else {
                    let tc = t.clamp(0.0, 1.0);
                    (wx - tc * d[0]).hypot(wy - tc * d[1]) <= thr
                };
                if hit {
                    self.on[r * self.w + c] = true;
                }
            }
        }
    }

    /// Pixels within `thr` of the point p (`_stamp_discs`).
    pub fn disc(&mut self, p: [f64; 2], thr: f64) {
        let e = thr + SLACK;
        let (rows, cols) = self.span([p[0] - e, p[1] - e], [p[0] + e, p[1] + e]);
        for r in rows {
            for c in cols.clone() {
                if (r as f64 - p[0]).hypot(c as f64 - p[1]) <= thr {
                    self.on[r * self.w + c] = true;
                }
            }
        }
    }

    /// Pixels whose centres, taken into the request frame from the ego frame `f`, lie inside
    /// the oriented box (x, y, yaw, length, width) of the request frame (`boxes_mask`).
    pub fn oriented_box(&mut self, spec: &RasterSpec, f: &Frame, b: [f64; 5]) {
        let [bx, by, byaw, length, width] = b;
        let (c, s) = (byaw.cos(), byaw.sin());
        let (hl, hw) = (length / 2.0, width / 2.0);
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for (u, v) in [(hl, hw), (hl, -hw), (-hl, hw), (-hl, -hw)] {
            let p = f.to_pixel(spec, [bx + c * u - s * v, by + s * u + c * v]);
            for k in 0..2 {
                lo[k] = lo[k].min(p[k] - 1.0);
                hi[k] = hi[k].max(p[k] + 1.0);
            }
        }
        let (rows, cols) = self.span(lo, hi);
        for r in rows {
            for col in cols.clone() {
                let (gx, gy) = grid(spec, r, col);
                let (wx, wy) = (f.x + f.cos * gx - f.sin * gy, f.y + f.sin * gx + f.cos * gy);
                let (dx, dy) = (wx - bx, wy - by);
                let (u, v) = (c * dx + s * dy, -s * dx + c * dy);
                if u.abs() <= hl && v.abs() <= hw {
                    self.on[r * self.w + col] = true;
                }
            }
        }
    }

    /// The ego's own box at the origin, axis-aligned (`_in_box` on the pixel grid).
    pub fn ego_box(&mut self, spec: &RasterSpec, length: f64, width: f64) {
        for r in 0..self.h {
            for c in 0..self.w {
                let (gx, gy) = grid(spec, r, c);
                if gx.abs() <= length / 2.0 && gy.abs() <= width / 2.0 {
                    self.on[r * self.w + c] = true;
                }
            }
        }
    }
}

/// Liang–Barsky: the parameters [t0, t1] of the segment a + t·d inside the box [lo, hi], or
/// `None` when it misses the box (`_clip_rect`).
fn clip(a: [f64; 2], d: [f64; 2], lo: [f64; 2], hi: [f64; 2]) -> Option<(f64, f64)> {
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for k in 0..2 {
        for (p, q) in [(-d[k], a[k] - lo[k]), (d[k], hi[k] - a[k])] {
            if p.abs() < 1e-12 {
                if q < 0.0 {
                    return None;
                }
            } else if p < 0.0 {
                t0 = t0.max(q / p);
            } else {
                t1 = t1.min(q / p);
            }
        }
    }
    (t1 >= t0).then_some((t0, t1))
}
