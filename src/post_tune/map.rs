//! The maps the post-tuner reads off the current raster: the lane-centre likelihood P (paper
//! §3.3) and the drivable area (the road guard's), each one H×W plane in [0, 1].

use crate::spec::RasterSpec;

/// P of one uint8 C×H×W raster of `spec`: its lane-centre channel scaled to [0, 1]. Empty when
/// `frame` is not one such raster, which leaves the tuner without a map.
pub fn lane_likelihood(frame: &[u8], spec: &RasterSpec) -> Vec<f32> {
    channel_plane(frame, spec, spec.lane_channel_index())
}

/// Name of the raster channel that holds the drivable area (the road guard's map).
pub const DRIVABLE_CHANNEL: &str = "drivable";

/// The drivable channel of one uint8 C×H×W raster of `spec`, scaled to [0, 1]; empty when the
/// raster has no such channel or `frame` is not one such raster (the road guard then has no map
/// and bounds nothing).
pub fn drivable_area(frame: &[u8], spec: &RasterSpec) -> Vec<f32> {
    spec.channel(DRIVABLE_CHANNEL).map_or_else(Vec::new, |ch| channel_plane(frame, spec, ch))
}

fn channel_plane(frame: &[u8], spec: &RasterSpec, ch: usize) -> Vec<f32> {
    let plane = spec.plane();
    match (frame.len() == spec.bytes()).then(|| frame.get(ch * plane..(ch + 1) * plane)).flatten() {
        Some(p) => p.iter().map(|b| *b as f32 / 255.0).collect(),
        None => Vec::new(),
    }
}

/// Lane-centre likelihood map P (paper §3.3), borrowed from a BEV channel scaled to [0, 1]; the
/// road guard reads the drivable channel through the same type.
#[derive(Debug, Clone, Copy)]
pub struct LaneMap<'a> {
    pub data: &'a [f32],
    pub height: usize,
    pub width: usize,
    pub meters_per_pixel: f64,
    pub ego_row: usize,
    pub ego_col: usize,
}

impl<'a> LaneMap<'a> {
    /// P on the grid of `spec`'s rasters; `data` is one H×W plane in [0, 1]
    /// ([`lane_likelihood`]).
    pub fn on_raster(data: &'a [f32], spec: &RasterSpec) -> Self {
        Self {
            data,
            height: spec.height as usize,
            width: spec.width as usize,
            meters_per_pixel: spec.meters_per_pixel,
            ego_row: spec.ego_row as usize,
            ego_col: spec.ego_col as usize,
        }
    }

    /// Whether ego-frame (x, y) lies on the grid (the road guard takes what it cannot see as
    /// drivable).
    pub(super) fn covers(&self, x: f64, y: f64) -> bool {
        let r = self.ego_row as f64 - x / self.meters_per_pixel;
        let c = self.ego_col as f64 - y / self.meters_per_pixel;
        r >= 0.0 && c >= 0.0 && r <= (self.height as f64 - 1.0) && c <= (self.width as f64 - 1.0)
    }

    pub(super) fn usable(&self) -> bool {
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
