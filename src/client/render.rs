//! `dap-cli render`: one PNG per scene, drawn with `plotters` on its bitmap backend.
//!
//! The picture, on a white background with dark text: a title line (the scene id, and the
//! model name and version of the reply when it has them); seven panels, each under a two-line
//! label: the current BEV ("current", "now") with the ground-truth (green), post-tuned (red) and
//! raw (blue) trajectories, the predicted BEV of the next three steps ("predicted", "+0.5 s" …)
//! and the ground-truth future rasters ("ground truth", "+0.5 s" …); under them a legend of the
//! trajectory colours and the raster channel colours. A channel whose name is not one of the
//! five known ones is drawn in a fallback colour, listed in the legend as "other".
//!
//! Text does not use the system's fonts (no fontconfig, nothing to install): the font is Hack
//! Regular, which the `epaint_default_fonts` crate embeds with `include_bytes!`, registered with
//! plotters' `ab_glyph` support. Hack is under the MIT licence, with the Bitstream Vera licence
//! for the glyphs it takes from Bitstream Vera; the crate's own code is MIT or Apache-2.0.
//!
//! [`Layout`] says where each part goes; the test of the CLI (tests/render_cli.rs) checks the
//! PNG against it.
use std::sync::OnceLock;

use plotters::element::{BitMapElement, PathElement, Rectangle};
use plotters::prelude::{BitMapBackend, DrawingArea, IntoDrawingArea, IntoFont};
use plotters::style::{register_font, Color, FontStyle, RGBColor, TextStyle};

use crate::proto::{BevRaster, PlanResponse};
use crate::scene::Scene;

/// Pixels per raster pixel.
pub const SCALE: usize = 5;
/// Gap between panels, and between the panels and the legend (pixels).
pub const GAP: usize = 8;
/// White border around everything (pixels).
pub const MARGIN: usize = 10;
/// Forecast steps shown.
pub const STEPS: usize = 3;
/// Panels: current, STEPS predicted, STEPS ground truth.
pub const PANELS: usize = 1 + 2 * STEPS;
/// Height of the title band.
pub const TITLE_H: usize = 30;
/// Height of the two-line label band over the panels.
pub const LABEL_H: usize = 38;
/// Height of one legend row; the rows: trajectories, raster channels.
pub const LEGEND_ROW_H: usize = 24;
pub const LEGEND_ROWS: usize = 2;
/// Width of a legend row's heading, then of each item (a swatch and its name).
pub const LEGEND_HEAD_W: usize = 110;
pub const LEGEND_ITEM_W: usize = 170;
/// The most items in a legend row: the five channels and "other".
pub const LEGEND_ITEMS: usize = 6;
/// Side of a legend swatch.
pub const SWATCH: usize = 14;

/// Background and text colours.
pub const BACKGROUND: [u8; 3] = [255, 255, 255];
pub const TEXT: [u8; 3] = [30, 30, 30];
/// Trajectory colours.
pub const TRUTH: [u8; 3] = [40, 255, 40];
pub const POST_TUNED: [u8; 3] = [255, 50, 50];
pub const RAW: [u8; 3] = [60, 120, 255];
/// The colour of a channel with an unexpected name.
pub const OTHER: [u8; 3] = [150, 60, 150];
/// The known channels: name in the raster spec, name in the legend, colour.
pub const CHANNELS: [(&str, &str, [u8; 3]); 5] = [
    ("drivable", "drivable", [70, 70, 70]),
    ("lane_centerline", "lane centre line", [200, 200, 200]),
    ("lane_divider", "lane divider", [220, 200, 60]),
    ("vehicles", "vehicles", [80, 140, 255]),
    ("ego", "ego", [60, 220, 90]),
];

/// The font family name the embedded font is registered under.
const FONT: &str = "dap-render-hack";
const TITLE_PX: f64 = 18.0;
const TEXT_PX: f64 = 14.0;

fn colour(name: &str) -> [u8; 3] {
    CHANNELS.iter().find(|c| c.0 == name).map_or(OTHER, |c| c.2)
}

/// A rectangle of the picture, in pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Rect {
    pub x: usize,
    pub y: usize,
    pub w: usize,
    pub h: usize,
}

/// Where everything goes, for rasters of `raster_w` × `raster_h` pixels.
#[derive(Clone, Copy, Debug)]
pub struct Layout {
    pub raster_w: usize,
    pub raster_h: usize,
}

impl Layout {
    pub fn new(raster_w: usize, raster_h: usize) -> Self {
        Layout { raster_w, raster_h }
    }

    /// Width inside the margins: the panels, or the legend where it is wider.
    fn content_w(&self) -> usize {
        let panels = PANELS * self.raster_w * SCALE + (PANELS - 1) * GAP;
        panels.max(LEGEND_HEAD_W + LEGEND_ITEMS * LEGEND_ITEM_W)
    }

    /// Width and height of the picture.
    pub fn size(&self) -> (usize, usize) {
        let last = self.legend_row(LEGEND_ROWS - 1);
        (2 * MARGIN + self.content_w(), last.y + last.h + MARGIN)
    }

    pub fn title(&self) -> Rect {
        Rect { x: MARGIN, y: MARGIN, w: self.content_w(), h: TITLE_H }
    }

    /// Panel `i` (0: current, then predicted, then ground truth).
    pub fn panel(&self, i: usize) -> Rect {
        let w = self.raster_w * SCALE;
        Rect { x: MARGIN + i * (w + GAP), y: MARGIN + TITLE_H + LABEL_H, w, h: self.raster_h * SCALE }
    }

    /// The label band over panel `i`.
    pub fn label(&self, i: usize) -> Rect {
        let p = self.panel(i);
        Rect { x: p.x, y: p.y - LABEL_H, w: p.w, h: LABEL_H }
    }

    /// Legend row `row` (0: trajectories, 1: raster channels).
    pub fn legend_row(&self, row: usize) -> Rect {
        let p = self.panel(0);
        Rect { x: MARGIN, y: p.y + p.h + GAP + row * LEGEND_ROW_H, w: self.content_w(), h: LEGEND_ROW_H }
    }

    /// The heading of legend row `row`.
    pub fn legend_heading(&self, row: usize) -> Rect {
        Rect { w: LEGEND_HEAD_W, ..self.legend_row(row) }
    }

    /// The swatch of item `k` of legend row `row`.
    pub fn swatch(&self, row: usize, k: usize) -> Rect {
        let r = self.legend_row(row);
        Rect { x: r.x + LEGEND_HEAD_W + k * LEGEND_ITEM_W, y: r.y + (LEGEND_ROW_H - SWATCH) / 2, w: SWATCH, h: SWATCH }
    }

    /// Where the name of item `k` of legend row `row` goes, right of its swatch.
    pub fn swatch_text(&self, row: usize, k: usize) -> Rect {
        let s = self.swatch(row, k);
        let x = s.x + SWATCH + 6;
        Rect { x, y: self.legend_row(row).y, w: LEGEND_ITEM_W - SWATCH - 12, h: LEGEND_ROW_H }
    }
}

/// One legend row: its heading and its items (name, colour).
#[derive(Clone, Debug, PartialEq)]
pub struct LegendRow {
    pub heading: &'static str,
    pub items: Vec<(&'static str, [u8; 3])>,
}

/// The legend for a raster with these channels: the trajectories, then the five known
/// channels, and "other" when a channel has an unexpected name.
pub fn legend(channels: &[String]) -> [LegendRow; LEGEND_ROWS] {
    let mut raster: Vec<(&'static str, [u8; 3])> = CHANNELS.iter().map(|c| (c.1, c.2)).collect();
    if channels.iter().any(|n| !CHANNELS.iter().any(|c| c.0 == n)) {
        raster.push(("other", OTHER));
    }
    [
        LegendRow {
            heading: "trajectories",
            items: vec![("ground truth", TRUTH), ("post-tuned", POST_TUNED), ("raw", RAW)],
        },
        LegendRow { heading: "raster", items: raster },
    ]
}

/// The two label lines over panel `i`, for steps of `dt_s` seconds.
pub fn panel_label(i: usize, dt_s: f64) -> (&'static str, String) {
    if i == 0 {
        return ("current", "now".into());
    }
    let step = (i - 1) % STEPS + 1;
    let kind = if i <= STEPS { "predicted" } else { "ground truth" };
    let when =
        if dt_s.is_finite() && dt_s > 0.0 { format!("+{:.1} s", step as f64 * dt_s) } else { format!("step {step}") };
    (kind, when)
}

/// The title: the scene id, and the model name and version when the reply has them.
pub fn title(scene_id: &str, r: &PlanResponse) -> String {
    let mut t = format!("scene {scene_id}");
    if !r.model.is_empty() {
        t.push_str(&format!("  —  model {}", r.model));
    }
    if !r.model_version.is_empty() {
        t.push_str(&format!(" (version {})", r.model_version));
    }
    t
}

/// Registers the embedded font with plotters, once.
fn font() -> Result<(), String> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok =
        *REGISTERED.get_or_init(|| register_font(FONT, FontStyle::Normal, epaint_default_fonts::HACK_REGULAR).is_ok());
    if ok {
        Ok(())
    } else {
        Err("render: the embedded font (Hack Regular) could not be loaded".into())
    }
}

fn rgb(c: [u8; 3]) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

fn style(px: f64) -> TextStyle<'static> {
    (FONT, px).into_font().color(&rgb(TEXT))
}

fn coord(v: usize) -> i32 {
    i32::try_from(v).unwrap_or(i32::MAX)
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// Draws `text` with its baseline `baseline` pixels below the top of `r`, cut with "…" to fit.
fn text(area: &Area, s: &str, r: Rect, baseline: usize, px: f64) -> Result<(), String> {
    let st = style(px);
    let fits = |s: &str| area.estimate_text_size(s, &st).map(|(w, _)| w as usize <= r.w);
    let mut kept: Vec<char> = s.chars().collect();
    let mut s = s.to_string();
    while !fits(&s).map_err(|e| format!("render: laying out {s:?}: {e}"))? {
        if kept.pop().is_none() {
            break;
        }
        s = kept.iter().chain(['…'].iter()).collect();
    }
    // plotters' ab_glyph text puts the baseline half the font size below the anchor.
    let y = coord(r.y + baseline) - (px / 2.0) as i32;
    area.draw_text(&s, &st, (coord(r.x), y)).map_err(|e| format!("render: drawing the text {s:?}: {e}"))
}

/// Draws `r` scaled by SCALE on `area`, the channels blended over black in their colours.
fn raster(area: &Area, r: &BevRaster, names: &[String]) -> Result<(), String> {
    let (h, w) = (r.height as usize, r.width as usize);
    for row in 0..h {
        for col in 0..w {
            let mut px = [0.0f32; 3];
            for (ch, name) in names.iter().enumerate().take(r.channels as usize) {
                let v = r.data.get((ch * h + row) * w + col).copied().unwrap_or(0) as f32 / 255.0;
                let c = colour(name);
                for k in 0..3 {
                    px[k] = px[k] * (1.0 - v) + c[k] as f32 * v;
                }
            }
            let px = px.map(|v| v.clamp(0.0, 255.0) as u8);
            if px == [0, 0, 0] {
                continue;
            }
            let (x, y) = (coord(col * SCALE), coord(row * SCALE));
            let s = coord(SCALE);
            area.draw(&Rectangle::new([(x, y), (x + s, y + s)], rgb(px).filled()))
                .map_err(|e| format!("render: drawing a raster: {e}"))?;
        }
    }
    Ok(())
}

/// A polyline of ego-frame points (x forward, y left) on the panel `area`.
fn path(area: &Area, scene: &Scene, pts: &[[f64; 2]], c: [u8; 3]) -> Result<(), String> {
    let r = &scene.raster;
    let to_px = |p: &[f64; 2]| {
        let row = r.ego_row as f64 - p[0] / r.meters_per_pixel;
        let col = r.ego_col as f64 - p[1] / r.meters_per_pixel;
        (((col + 0.5) * SCALE as f64).round() as i32, ((row + 0.5) * SCALE as f64).round() as i32)
    };
    area.draw(&PathElement::new(pts.iter().map(to_px).collect::<Vec<_>>(), rgb(c).stroke_width(2)))
        .map_err(|e| format!("render: drawing a trajectory: {e}"))
}

/// An RGB picture.
pub struct Canvas {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
}

impl Canvas {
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

fn traj(t: &Option<crate::proto::Trajectory>) -> Vec<[f64; 2]> {
    let pts = t.as_ref().map(|t| t.points.as_slice()).unwrap_or_default();
    std::iter::once([0.0, 0.0]).chain(pts.iter().map(|p| p.pose.map(|q| [q.x, q.y]).unwrap_or_default())).collect()
}

/// Draws one panel at `at`: `r`, and on it the trajectories `paths` (clipped to the panel).
fn panel(
    root: &Area,
    at: Rect,
    scene: &Scene,
    r: &BevRaster,
    paths: &[(Vec<[f64; 2]>, [u8; 3])],
) -> Result<(), String> {
    let size = (at.w as u32, at.h as u32);
    let mut tile = BitMapElement::with_owned_buffer((coord(at.x), coord(at.y)), size, vec![0; at.w * at.h * 3])
        .ok_or("render: a panel's buffer does not fit it")?;
    {
        let area = tile.as_bitmap_backend().into_drawing_area();
        raster(&area, r, &scene.raster.channels)?;
        for (pts, c) in paths {
            path(&area, scene, pts, *c)?;
        }
    }
    root.draw(&tile).map_err(|e| format!("render: placing a panel: {e}"))
}

/// Draws `scene` and the reply of a Plan call made with `decode_bev_forecast`.
pub fn draw(scene: &Scene, r: &PlanResponse) -> Result<Canvas, String> {
    font()?;
    let spec = &scene.raster;
    let layout = Layout::new(spec.width as usize, spec.height as usize);
    let (width, height) = layout.size();
    let (w32, h32) = match (u32::try_from(width), u32::try_from(height)) {
        (Ok(w), Ok(h)) => (w, h),
        _ => return Err(format!("render: a {width}×{height} picture is too large")),
    };
    let current = scene.bev_history.last().ok_or("the scene has no BEV history")?;
    let mut rasters = vec![current];
    for k in 0..STEPS {
        let pred = r.bev_forecast.get(k).and_then(|f| f.raster.as_ref());
        rasters.push(pred.ok_or_else(|| format!("the reply has no decoded forecast for step {}", k + 1))?);
    }
    for k in 0..STEPS {
        rasters.push(scene.truth.bev_future.get(k).ok_or_else(|| format!("the scene has no future raster {}", k + 1))?);
    }
    let truth: Vec<[f64; 2]> = std::iter::once([0.0, 0.0])
        .chain(scene.truth.future.iter().map(|e| e.pose.map(|p| [p.x, p.y]).unwrap_or_default()))
        .collect();
    let paths = [(truth, TRUTH), (traj(&r.raw_trajectory), RAW), (traj(&r.trajectory), POST_TUNED)];

    let mut rgb_buf = vec![255; width * height * 3];
    {
        let root = BitMapBackend::with_buffer(&mut rgb_buf, (w32, h32)).into_drawing_area();
        root.fill(&rgb(BACKGROUND)).map_err(|e| format!("render: filling the background: {e}"))?;
        text(&root, &title(&scene.scene_id, r), layout.title(), 22, TITLE_PX)?;
        for (i, ras) in rasters.iter().enumerate() {
            let (kind, when) = panel_label(i, scene.dt_s);
            text(&root, kind, layout.label(i), 15, TEXT_PX)?;
            text(&root, &when, layout.label(i), 32, TEXT_PX)?;
            panel(&root, layout.panel(i), scene, ras, if i == 0 { &paths[..] } else { &[] })?;
        }
        for (row, entry) in legend(&spec.channels).iter().enumerate() {
            text(&root, entry.heading, layout.legend_heading(row), 17, TEXT_PX)?;
            for (k, (name, c)) in entry.items.iter().enumerate() {
                let s = layout.swatch(row, k);
                let (x, y) = (coord(s.x), coord(s.y));
                let corner = (coord(s.x + s.w), coord(s.y + s.h));
                root.draw(&Rectangle::new([(x, y), corner], rgb(*c).filled()))
                    .map_err(|e| format!("render: drawing the legend: {e}"))?;
                text(&root, name, layout.swatch_text(row, k), 17, TEXT_PX)?;
            }
        }
        root.present().map_err(|e| format!("render: {e}"))?;
    }
    Ok(Canvas { width, height, rgb: rgb_buf })
}

/// Plans `scene` on `planner` with the decoded forecast and writes the PNG to `out`.
pub async fn render(
    planner: &mut super::score::balance::Planner,
    scene: &Scene,
    out: &std::path::Path,
) -> Result<(), String> {
    let mut req = scene.to_request(None);
    req.decode_bev_forecast = true;
    let a = planner.plan(req).await.map_err(|s| format!("{}: {}", scene.scene_id, planner.explain(&s)))?;
    let png = draw(scene, &a.response)?.png()?;
    std::fs::write(out, png).map_err(|e| format!("{}: {e}", out.display()))
}
