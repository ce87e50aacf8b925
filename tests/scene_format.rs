//! Scene shards written by `dap_train.data` (tests/fixtures/scenes/sample.dapscene, from
//! `python -m dap_train.data.fixture_shard`): read here, fed to the real server.
mod common;

use std::collections::BTreeSet;
use std::path::PathBuf;
use std::process::Command;

use common::*;
use dap::proto::planner_client::PlannerClient;
use dap::scene::{Scene, SceneReader};

fn sample() -> PathBuf {
    root().join("tests/fixtures/scenes/sample.dapscene")
}

fn read_all(path: &std::path::Path) -> Vec<Scene> {
    SceneReader::open(path).expect("open").map(|s| s.unwrap_or_else(|e| panic!("{e}"))).collect()
}

/// A copy of the sample shard under target/, changed by `f`.
fn altered(name: &str, f: impl FnOnce(&mut Vec<u8>)) -> PathBuf {
    let mut data = std::fs::read(sample()).expect("sample shard");
    f(&mut data);
    let dir = root().join("target/scene-format-test");
    std::fs::create_dir_all(&dir).expect("mkdir");
    let p = dir.join(name);
    std::fs::write(&p, data).expect("write");
    p
}

fn first_error(path: &std::path::Path) -> String {
    match SceneReader::open(path) {
        Err(e) => e.to_string(),
        Ok(r) => r.filter_map(|s| s.err()).next().map(|e| e.to_string()).expect("an error"),
    }
}

#[test]
fn sample_shard_has_the_request_and_the_ground_truth() {
    let scenes = read_all(&sample());
    assert_eq!(scenes.len(), 8);
    let text = std::fs::read_to_string(model_dir().join("manifest.json")).expect("manifest");
    let manifest: serde_json::Value = serde_json::from_str(&text).expect("manifest json");
    let families: BTreeSet<_> = scenes.iter().map(|s| s.family.as_str()).collect();
    assert_eq!(families.into_iter().collect::<Vec<_>>(), ["highway", "intersection", "merge", "roundabout"]);
    for s in &scenes {
        let id = &s.scene_id;
        assert!((1..=3).contains(&s.command), "{id}: command {}", s.command);
        assert_eq!(s.split, "test");
        assert_eq!(s.dt_s, 0.5);
        // One raster spec: the model manifest's.
        let r = &s.raster;
        let m = &manifest["raster"];
        assert_eq!(r.channels, ["drivable", "lane_centerline", "lane_divider", "vehicles", "ego"]);
        assert_eq!(serde_json::json!(r.channels), m["channels"]);
        assert_eq!((r.height, r.width, r.ego_row, r.ego_col), (64, 32, 56, 16));
        assert_eq!(
            serde_json::json!([r.height, r.width, r.ego_row, r.ego_col, r.meters_per_pixel]),
            serde_json::json!([m["height"], m["width"], m["ego_row"], m["ego_col"], m["meters_per_pixel"]])
        );
        assert_eq!(
            (r.orientation.as_str(), r.lane_centre_channel.as_str()),
            ("row0_front_col0_left", "lane_centerline")
        );
        let t: Vec<f64> = s.ego_history.iter().map(|e| e.t).collect();
        assert_eq!(t, [-1.5, -1.0, -0.5, 0.0], "{id}");
        let now = s.ego_history[3].pose.expect("pose");
        assert_eq!((now.x, now.y, now.yaw), (0.0, 0.0, 0.0), "{id}: the current pose is the origin");
        assert_eq!(s.bev_history.len(), 4);
        for b in s.bev_history.iter().chain(&s.truth.bev_future) {
            assert_eq!((b.channels, b.height, b.width, b.data.len()), (5, 64, 32, 5 * 64 * 32));
            assert!(b.data.iter().all(|&v| v == 0 || v == 255));
        }
        // The ego channel of the current raster holds the ego's box at its pixel (56, 16).
        assert_eq!(s.bev_history[3].data[4 * 64 * 32 + 56 * 32 + 16], 255, "{id}");
        let ft: Vec<f64> = s.truth.future.iter().map(|e| e.t).collect();
        assert_eq!(ft, [0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0], "{id}");
        assert_eq!(s.truth.agent_times.len(), 12);
        assert!(!s.truth.agents.is_empty(), "{id}: agents");
        for a in &s.truth.agents {
            assert_eq!(a.boxes.len(), 12);
            assert!(a.boxes.iter().any(|b| b.is_some()), "{id}: agent {} never present", a.id);
            for b in a.boxes.iter().flatten() {
                assert!(b.length > 0.0 && b.width > 0.0 && b.speed >= 0.0);
            }
        }
        assert!(!s.truth.lanes.is_empty());
        for l in &s.truth.lanes {
            assert!(l.centre.len() >= 2 && l.centre.len() == l.left.len() && l.left.len() == l.right.len());
            assert!(l.width > 0.0);
            for p in &l.centre {
                assert!(p[0].hypot(p[1]) <= 150.0 + 1e-3, "{id}: lane {} outside the crop disc", l.id);
            }
        }
        // The ego at t = 0 stands on a lane: some centre line passes within half a lane width.
        let near = s.truth.lanes.iter().any(|l| {
            l.centre.windows(2).any(|w| {
                let (a, b) = (w[0], w[1]);
                let (vx, vy) = (b[0] - a[0], b[1] - a[1]);
                let t = (-(a[0] * vx + a[1] * vy) / (vx * vx + vy * vy).max(1e-12)).clamp(0.0, 1.0);
                (a[0] + t * vx).hypot(a[1] + t * vy) <= l.width / 2.0
            })
        });
        assert!(near, "{id}: the ego is on no lane");
    }
}

#[test]
fn truncated_shard_names_the_file_and_the_record() {
    let p = altered("truncated.dapscene", |d| d.truncate(d.len() - 1000));
    let e = first_error(&p);
    assert!(e.contains("truncated.dapscene") && e.contains("record 7"), "{e}");
    // The records before the damage still read.
    assert_eq!(SceneReader::open(&p).expect("open").take_while(|s| s.is_ok()).count(), 7);
    let p = altered("cut-header.dapscene", |d| d.truncate(16 + 5));
    let e = first_error(&p);
    assert!(e.contains("cut-header.dapscene: record 0: truncated record header"), "{e}");
}

#[test]
fn corrupt_shard_is_refused_with_the_record() {
    let p = altered("flipped.dapscene", |d| {
        let i = d.len() / 2;
        d[i] ^= 0x5a;
    });
    let e = first_error(&p);
    assert!(e.contains("flipped.dapscene: record") && e.contains("checksum"), "{e}");
    // A length field far past the end of the file is refused before anything is allocated.
    let p = altered("huge.dapscene", |d| d[20..24].copy_from_slice(&(60u32 << 20).to_le_bytes()));
    let e = first_error(&p);
    assert!(e.contains("huge.dapscene: record 0") && e.contains("left in the file"), "{e}");
    let p = altered("magic.dapscene", |d| d[..8].copy_from_slice(b"NOTSCENE"));
    assert!(first_error(&p).contains("magic.dapscene: not a scene shard"));
    let p = altered("version.dapscene", |d| d[8..12].copy_from_slice(&2u32.to_le_bytes()));
    assert!(first_error(&p).contains("format_version 2"));
    let e = SceneReader::read_index(sample(), 8).expect_err("no record 8").to_string();
    assert!(e.contains("has 8 records, no record 8"), "{e}");
}

#[tokio::test]
async fn every_sample_scene_is_planned_by_the_server() {
    let server = start(&model_dir(), &[]).await;
    let mut c = PlannerClient::new(server.channel().await);
    for s in read_all(&sample()) {
        let r = c.plan(s.to_request(None)).await.unwrap_or_else(|e| panic!("{}: {e}", s.scene_id)).into_inner();
        assert_eq!(r.scene_id, s.scene_id);
        assert_eq!(r.trajectory.map(|t| t.points.len()), Some(s.truth.future.len()), "{}", s.scene_id);
    }
    // dap-cli reads a record of the shard by index.
    let spec = format!("{}#5", sample().display());
    let out = Command::new(env!("CARGO_BIN_EXE_dap-cli"))
        .args(["plan", "--server", &server.url(), "--scene", &spec, "--json"])
        .output()
        .expect("run dap-cli");
    assert!(out.status.success(), "dap-cli: {}", String::from_utf8_lossy(&out.stderr));
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    let want = SceneReader::read_index(sample(), 5).expect("record 5").scene_id;
    assert_eq!(j["scene_id"], want.as_str());
}
