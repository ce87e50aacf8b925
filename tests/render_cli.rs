//! `dap-cli render` against a real server: a PNG of the size `render::Layout` gives, every panel
//! drawn, the trajectories on the first, text in the title, label and legend bands and none in
//! the margins and gaps, the legend swatches in the trajectory and channel colours. Then
//! `render::draw` itself (no server): a channel with an unexpected name is drawn in the fallback
//! colour and listed in the legend; a reply without the decoded forecast is an error.
mod common;
use std::process::{Command, Stdio};

use common::{model_dir, root, start, TempDir};
use dap::client::render::{
    draw, legend, Layout, Rect, BACKGROUND, GAP, LEGEND_ITEMS, MARGIN, OTHER, PANELS, POST_TUNED, RAW, TRUTH,
};
use dap::proto::{BevForecast, PlanResponse};
use dap::scene::{Scene, SceneReader};

// A merge scene: dap-fixture is trained on procedural straight and curved roads, and its BEV
// forecast of the sample's roundabout scenes decodes to an empty raster (every probability under
// the drawing threshold), which would leave the forecast panels blank whatever the renderer does.
const INDEX: usize = 2;

fn fixture() -> std::path::PathBuf {
    root().join("tests/fixtures/scenes/sample.dapscene")
}

fn scene() -> Scene {
    SceneReader::read_index(fixture(), INDEX).expect("the fixture scene")
}

/// An RGB picture, as decoded from the PNG or drawn by `render::draw`.
struct Picture {
    width: usize,
    height: usize,
    rgb: Vec<u8>,
}

impl Picture {
    fn px(&self, x: usize, y: usize) -> [u8; 3] {
        let at = (y * self.width + x) * 3;
        [self.rgb[at], self.rgb[at + 1], self.rgb[at + 2]]
    }

    fn pixels(&self, r: Rect) -> Vec<[u8; 3]> {
        assert!(r.x + r.w <= self.width && r.y + r.h <= self.height, "{r:?} inside the picture");
        (r.y..r.y + r.h).flat_map(|y| (r.x..r.x + r.w).map(move |x| (x, y))).map(|(x, y)| self.px(x, y)).collect()
    }

    /// Pixels of text colour (dark) in `r`.
    fn dark(&self, r: Rect) -> usize {
        self.pixels(r).iter().filter(|c| c.iter().all(|v| *v < 110)).count()
    }

    fn blank(&self, r: Rect) -> bool {
        self.pixels(r).iter().all(|c| *c == BACKGROUND)
    }
}

/// Pixels of `c` in `r`.
fn count(p: &Picture, r: Rect, c: [u8; 3]) -> usize {
    p.pixels(r).iter().filter(|v| **v == c).count()
}

#[tokio::test]
async fn render_draws_every_panel() {
    let server = start(&model_dir(), &[]).await;
    let dir = TempDir::new("render");
    let out = dir.path().join("scene.png");
    let arg = format!("{}#{INDEX}", fixture().display());
    let st = Command::new(env!("CARGO_BIN_EXE_dap-cli"))
        .args(["render", "--server", &server.url(), "--scene", &arg, "--out"])
        .arg(&out)
        .stdout(Stdio::null())
        .status()
        .expect("run dap-cli");
    assert_eq!(st.code(), Some(0));

    let file = std::fs::File::open(&out).expect("png written");
    let mut dec = png::Decoder::new(std::io::BufReader::new(file)).read_info().expect("a PNG");
    let mut buf = vec![0; dec.output_buffer_size().expect("size")];
    let info = dec.next_frame(&mut buf).expect("decode");
    assert_eq!(info.color_type, png::ColorType::Rgb);
    let pic = Picture { width: info.width as usize, height: info.height as usize, rgb: buf };

    let scene = scene();
    let l = Layout::new(scene.raster.width as usize, scene.raster.height as usize);
    assert_eq!((pic.width, pic.height), l.size());
    for p in 0..PANELS {
        let pixels = pic.pixels(l.panel(p));
        let lit = pixels.iter().filter(|c| c.iter().any(|v| *v > 40)).count();
        let frac = lit as f64 / pixels.len() as f64;
        assert!(frac > 0.01 && frac < 0.99, "panel {p}: {frac:.3} of the pixels lit");
    }
    // The trajectories on the current BEV: the post-tuned one red, the ground truth green.
    assert!(count(&pic, l.panel(0), POST_TUNED) > 0, "post-tuned trajectory drawn");
    assert!(count(&pic, l.panel(0), TRUTH) > 0, "ground truth drawn");

    // Text where the layout puts it: the title, two lines over each panel, the legend.
    let title = l.title();
    assert!(pic.dark(title) > 100, "title: {} dark pixels", pic.dark(title));
    for p in 0..PANELS {
        let r = l.label(p);
        let (top, bottom) = (Rect { h: r.h / 2, ..r }, Rect { y: r.y + r.h / 2, h: r.h - r.h / 2, ..r });
        assert!(
            pic.dark(top) > 30 && pic.dark(bottom) > 15,
            "label {p}: {} + {} dark",
            pic.dark(top),
            pic.dark(bottom)
        );
    }
    let rows = legend(&scene.raster.channels);
    for (row, entry) in rows.iter().enumerate() {
        assert!(pic.dark(l.legend_heading(row)) > 30, "legend heading {row}");
        for (k, (name, c)) in entry.items.iter().enumerate() {
            assert!(pic.dark(l.swatch_text(row, k)) > 10, "legend {row}: {name:?} written");
            let s = l.swatch(row, k);
            assert_eq!(count(&pic, s, *c), s.w * s.h, "legend {row}: the swatch of {name:?}");
        }
        // Past the last item the row is blank.
        for k in entry.items.len()..LEGEND_ITEMS {
            assert!(pic.blank(l.swatch(row, k)) && pic.blank(l.swatch_text(row, k)), "legend {row}, slot {k}");
        }
    }
    assert_eq!(rows[0].items.iter().map(|i| i.1).collect::<Vec<_>>(), [TRUTH, POST_TUNED, RAW]);

    // No text, nor anything else, in the margins and the gaps.
    let (w, h) = l.size();
    let p0 = l.panel(0);
    let legend_top = l.legend_row(0).y;
    let blank = [
        Rect { x: 0, y: 0, w, h: MARGIN },
        Rect { x: 0, y: h - MARGIN, w, h: MARGIN },
        Rect { x: 0, y: 0, w: MARGIN, h },
        Rect { x: w - MARGIN, y: 0, w: MARGIN, h },
        Rect { x: 0, y: p0.y + p0.h, w, h: legend_top - (p0.y + p0.h) },
    ];
    for r in blank {
        assert!(pic.blank(r), "{r:?} blank");
    }
    for p in 0..PANELS - 1 {
        let (a, b) = (l.label(p), l.panel(p + 1));
        let gap = Rect { x: a.x + a.w, y: a.y, w: b.x - (a.x + a.w), h: a.h + b.h };
        assert_eq!(gap.w, GAP);
        assert!(pic.blank(gap), "gap after panel {p}");
    }
}

/// The reply `render::draw` needs, made of the scene's own future rasters.
fn reply(scene: &Scene, steps: usize) -> PlanResponse {
    let bev_forecast = (0..steps)
        .map(|k| BevForecast { step: k as u32 + 1, tokens: vec![], raster: Some(scene.truth.bev_future[k].clone()) })
        .collect();
    PlanResponse { scene_id: scene.scene_id.clone(), bev_forecast, ..Default::default() }
}

#[test]
fn an_unknown_channel_renders_in_the_fallback_colour() {
    let mut scene = scene();
    let known = draw(&scene, &reply(&scene, 3)).expect("draws");
    // The ego box is drawn last, in every panel: renamed, it comes out in the fallback colour.
    let ego = scene.raster.channels.iter().position(|c| c == "ego").expect("an ego channel");
    scene.raster.channels[ego] = "potholes".into();
    let c = draw(&scene, &reply(&scene, 3)).expect("draws with an unknown channel");
    let l = Layout::new(scene.raster.width as usize, scene.raster.height as usize);
    assert_eq!((c.width, c.height), l.size());
    let pic = Picture { width: c.width, height: c.height, rgb: c.rgb };
    let before = Picture { width: known.width, height: known.height, rgb: known.rgb };
    for p in 0..PANELS {
        assert_eq!(count(&before, l.panel(p), OTHER), 0, "panel {p}: no fallback colour with known channels");
        assert!(count(&pic, l.panel(p), OTHER) > 0, "panel {p}: the unknown channel in the fallback colour");
    }
    let rows = legend(&scene.raster.channels);
    assert_eq!(rows[1].items.last(), Some(&("other", OTHER)));
    let k = rows[1].items.len() - 1;
    let s = l.swatch(1, k);
    assert_eq!(count(&pic, s, OTHER), s.w * s.h, "the legend's swatch for other channels");
    assert!(pic.dark(l.swatch_text(1, k)) > 10);
    assert!(before.blank(l.swatch(1, k)), "no such swatch with known channels");
}

#[test]
fn draw_names_what_is_missing() {
    let mut scene = scene();
    let e = draw(&scene, &reply(&scene, 2)).err().expect("an error");
    assert!(e.contains("decoded forecast for step 3"), "{e}");
    scene.bev_history.clear();
    let e = draw(&scene, &reply(&scene, 3)).err().expect("an error");
    assert!(e.contains("no BEV history"), "{e}");
}
