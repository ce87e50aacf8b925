//! `dap-cli render`: one PNG per scene, drawn pixel by pixel (no font or drawing library):
//! the current BEV with the ground-truth (green), post-tuned (red) and raw (blue) trajectories,
//! then the predicted BEV of the next three steps, then the ground-truth future rasters.
use crate::proto::{BevRaster, PlanResponse};
use crate::scene::Scene;

/// Pixels per raster pixel.
pub const SCALE: usize = 4;
/// Gap between panels (pixels).
pub const GAP: usize = 4;
/// Forecast steps shown.
pub const STEPS: usize = 3;
/// Panels: current, STEPS predicted, STEPS ground truth.
pub const PANELS: usize = 1 + 2 * STEPS;

/// Colours of the channels (drivable, lane_centerline, lane_divider, vehicles, ego).
fn colour(name: &str) -> [f32; 3] {
    match name {
        "drivable" => [70.0, 70.0, 70.0],
        "lane_centerline" => [200.0, 200.0, 200.0],
        "lane_divider" => [220.0, 200.0, 60.0],
        "vehicles" => [80.0, 140.0, 255.0],
        "ego" => [60.0, 220.0, 90.0],
        _ => [150.0, 60.0, 150.0],
    }
}

/// An RGB canvas.
pub struct Canvas {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
}

impl Canvas {
    fn new(width: usize, height: usize) -> Self {
        Canvas { width, height, rgb: vec![255; width * height * 3] }
    }

    fn set(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            let at = (y as usize * self.width + x as usize) * 3;
            self.rgb[at..at + 3].copy_from_slice(&c);
        }
    }

    /// Blits a C×H×W raster (values 0..255) scaled by SCALE with its top-left at (x0, 0).
    fn raster(&mut self, r: &BevRaster, names: &[String], x0: usize) {
        let (h, w) = (r.height as usize, r.width as usize);
        for row in 0..h {
            for col in 0..w {
                let mut px = [0.0f32; 3];
                for (ch, name) in names.iter().enumerate().take(r.channels as usize) {
                    let v = r.data.get((ch * h + row) * w + col).copied().unwrap_or(0) as f32 / 255.0;
                    let c = colour(name);
                    for k in 0..3 {
                        px[k] = px[k] * (1.0 - v) + c[k] * v;
                    }
                }
                let px = px.map(|v| v.clamp(0.0, 255.0) as u8);
                for dy in 0..SCALE {
                    for dx in 0..SCALE {
                        self.set((x0 + col * SCALE + dx) as i64, (row * SCALE + dy) as i64, px);
                    }
                }
            }
        }
    }

    /// A polyline of ego-frame points (x forward, y left) over the panel at x0.
    fn path(&mut self, scene: &Scene, pts: &[[f64; 2]], x0: usize, c: [u8; 3]) {
        let r = &scene.raster;
        let to_px = |p: [f64; 2]| {
            let row = r.ego_row as f64 - p[0] / r.meters_per_pixel;
            let col = r.ego_col as f64 - p[1] / r.meters_per_pixel;
            (x0 as f64 + (col + 0.5) * SCALE as f64, (row + 0.5) * SCALE as f64)
        };
        let pw = (r.width as usize * SCALE + x0) as f64;
        for seg in pts.windows(2) {
            let ((ax, ay), (bx, by)) = (to_px(seg[0]), to_px(seg[1]));
            let n = ((bx - ax).abs().max((by - ay).abs()).ceil() as usize).max(1);
            for i in 0..=n {
                let f = i as f64 / n as f64;
                let (x, y) = (ax + (bx - ax) * f, ay + (by - ay) * f);
                if x >= x0 as f64 && x < pw {
                    for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                        self.set(x as i64 + dx, y as i64 + dy, c);
                    }
                }
            }
        }
    }

    pub fn png(&self) -> Result<Vec<u8>, String> {
        let mut out = Vec::new();
        let mut enc = png::Encoder::new(&mut out, self.width as u32, self.height as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().map_err(|e| format!("png: {e}"))?;
        w.write_image_data(&self.rgb).map_err(|e| format!("png: {e}"))?;
        w.finish().map_err(|e| format!("png: {e}"))?;
        Ok(out)
    }
}

/// The x offset of panel `i`.
pub fn panel_x(scene_width: usize, i: usize) -> usize {
    i * (scene_width * SCALE + GAP)
}

fn traj(t: &Option<crate::proto::Trajectory>) -> Vec<[f64; 2]> {
    let pts = t.as_ref().map(|t| t.points.as_slice()).unwrap_or_default();
    std::iter::once([0.0, 0.0])
        .chain(pts.iter().map(|p| p.pose.clone().map(|q| [q.x, q.y]).unwrap_or_default()))
        .collect()
}

/// Draws `scene` and the reply of a Plan call made with `decode_bev_forecast`.
pub fn draw(scene: &Scene, r: &PlanResponse) -> Result<Canvas, String> {
    let spec = &scene.raster;
    let (w, h) = (spec.width as usize, spec.height as usize);
    let mut c = Canvas::new(panel_x(w, PANELS) - GAP, h * SCALE);
    let current = scene.bev_history.last().ok_or("the scene has no BEV history")?;
    c.raster(current, &spec.channels, 0);
    let truth: Vec<[f64; 2]> = std::iter::once([0.0, 0.0])
        .chain(scene.truth.future.iter().map(|e| e.pose.clone().map(|p| [p.x, p.y]).unwrap_or_default()))
        .collect();
    c.path(scene, &truth, 0, [40, 255, 40]);
    c.path(scene, &traj(&r.raw_trajectory), 0, [60, 120, 255]);
    c.path(scene, &traj(&r.trajectory), 0, [255, 50, 50]);
    for k in 0..STEPS {
        let pred = r.bev_forecast.get(k).and_then(|f| f.raster.as_ref());
        let pred = pred.ok_or_else(|| format!("the reply has no decoded forecast for step {}", k + 1))?;
        c.raster(pred, &spec.channels, panel_x(w, 1 + k));
        let gt = scene.truth.bev_future.get(k).ok_or_else(|| format!("the scene has no future raster {}", k + 1))?;
        c.raster(gt, &spec.channels, panel_x(w, 1 + STEPS + k));
    }
    Ok(c)
}

/// Plans `scene` on `planner` with the decoded forecast and writes the PNG to `out`.
pub async fn render(
    planner: &mut super::score::balance::Planner,
    scene: &Scene,
    out: &std::path::Path,
) -> Result<(), String> {
    let mut req = scene.to_request(None);
    req.decode_bev_forecast = true;
    let a = planner.plan(req).await.map_err(|s| format!("{}: {:?}: {}", scene.scene_id, s.code(), s.message()))?;
    let png = draw(scene, &a.response)?.png()?;
    std::fs::write(out, png).map_err(|e| format!("{}: {e}", out.display()))
}
