//! `dap-cli render` against a real server: a PNG of the expected size whose every panel is drawn.
mod common;
use std::process::{Command, Stdio};

use common::{model_dir, root, start, TempDir};
use dap::client::render::{panel_x, GAP, PANELS, SCALE};

#[tokio::test]
async fn render_draws_every_panel() {
    let server = start(&model_dir(), &[]).await;
    let dir = TempDir::new("render");
    let out = dir.path().join("scene.png");
    let scene = format!("{}#6", root().join("tests/fixtures/scenes/sample.dapscene").display());
    let st = Command::new(env!("CARGO_BIN_EXE_dap-cli"))
        .args(["render", "--server", &server.url(), "--scene", &scene, "--out"])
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
    // The fixture raster: 64 rows × 32 columns.
    let (pw, ph) = (32 * SCALE, 64 * SCALE);
    assert_eq!((info.width as usize, info.height as usize), (panel_x(32, PANELS) - GAP, ph));
    let px = |x: usize, y: usize| {
        let at = (y * info.width as usize + x) * 3;
        [buf[at], buf[at + 1], buf[at + 2]]
    };
    for p in 0..PANELS {
        let x0 = panel_x(32, p);
        let pixels: Vec<[u8; 3]> =
            (0..ph).flat_map(|y| (x0..x0 + pw).map(move |x| (x, y))).map(|(x, y)| px(x, y)).collect();
        let lit = pixels.iter().filter(|c| c.iter().any(|v| *v > 40)).count();
        let frac = lit as f64 / pixels.len() as f64;
        assert!(frac > 0.01 && frac < 0.99, "panel {p}: {frac:.3} of the pixels lit");
    }
    // The trajectories on the current BEV: the post-tuned one red, the ground truth green.
    let panel0: Vec<[u8; 3]> = (0..ph).flat_map(|y| (0..pw).map(move |x| (x, y))).map(|(x, y)| px(x, y)).collect();
    assert!(panel0.contains(&[255, 50, 50]), "post-tuned trajectory drawn");
    assert!(panel0.contains(&[40, 255, 40]), "ground truth drawn");
    // The gaps between panels stay white.
    assert!((0..ph).all(|y| px(pw + 1, y) == [255, 255, 255]));
}
