//! PlanStream sessions: a 20-tick session sending one frame per tick gives the same plans as
//! unary requests carrying the full history, and encodes one raster per tick.
mod common;

use common::*;
use dap::proto::planner_client::PlannerClient;
use dap::proto::{PlanRequest, PlanResponse, Pose2D, SamplingOptions};

const H: usize = 4;
const DT: f64 = 0.5;

/// Frame k of the drive (`common::odom_pose_at`).
fn odom_pose(k: usize) -> Pose2D {
    common::odom_pose_at(k as f64 * DT)
}

use common::drive_state as ego;

fn key(r: &PlanResponse) -> (Vec<u32>, Vec<Vec<u32>>, Vec<(f64, f64, f64)>) {
    let t = r.trajectory.clone().unwrap_or_default();
    let pts = t.points.iter().map(|p| p.pose.map(|q| (q.x, q.y, q.yaw)).unwrap_or_default()).collect();
    (t.action_tokens, r.bev_forecast.iter().map(|f| f.tokens.clone()).collect(), pts)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stream_session_matches_unary_plans_and_encodes_one_frame_per_tick() {
    let server = start(&model_dir(), &[]).await;
    let ch = server.channel().await;
    let fx = fixtures();
    let base = scene_request(&fx.scenes[2]);
    // 23 frames: rasters cycle through the fixture scenes' frames.
    let rasters: Vec<_> = (0..23)
        .map(|k| fx.scenes[k % fx.scenes.len()].to_request(None).expect("scene").bev_history[k % H].clone())
        .collect();
    let template = PlanRequest {
        scene_id: "stream".into(),
        command: 2,
        return_bev_forecast: true,
        sampling: Some(SamplingOptions { temperature: 0.7, seed: 42, ..Default::default() }),
        ..base
    };

    // Unary: each tick k carries frames k-3 … k, expressed in the ego frame of frame k.
    let mut c = PlannerClient::new(ch.clone());
    let mut unary = Vec::new();
    for k in H - 1..23 {
        let p0 = odom_pose(k);
        let (cs, sn) = (p0.yaw.cos(), p0.yaw.sin());
        let mut r = template.clone();
        r.ego_history = (k + 1 - H..=k)
            .map(|j| {
                let p = odom_pose(j);
                let (dx, dy) = (p.x - p0.x, p.y - p0.y);
                ego(
                    (j as f64 - k as f64) * DT,
                    Pose2D { x: cs * dx + sn * dy, y: -sn * dx + cs * dy, yaw: p.yaw - p0.yaw },
                )
            })
            .collect();
        r.bev_history = rasters[k + 1 - H..=k].to_vec();
        let resp = c.plan(r).await.expect("unary plan").into_inner();
        assert_eq!(resp.timing.as_ref().map(|t| t.frames_encoded), Some(H as u32));
        unary.push(resp);
    }

    // Stream: the full history first, then one frame per tick, poses in the odometry frame.
    let mut msgs = Vec::new();
    let mut first = template.clone();
    first.ego_history = (0..H).map(|j| ego(j as f64 * DT, odom_pose(j))).collect();
    first.bev_history = rasters[..H].to_vec();
    msgs.push(first);
    for k in H..23 {
        let mut m = template.clone();
        m.ego_history = vec![ego(k as f64 * DT, odom_pose(k))];
        m.bev_history = vec![rasters[k].clone()];
        msgs.push(m);
    }
    assert_eq!(msgs.len(), 20);
    let mut stream = c.plan_stream(tokio_stream::iter(msgs)).await.expect("stream").into_inner();
    let mut n = 0;
    while let Some(resp) = stream.message().await.expect("tick") {
        let encoded = resp.timing.as_ref().map(|t| t.frames_encoded).unwrap_or(0);
        assert_eq!(encoded, if n == 0 { H as u32 } else { 1 }, "tick {n}: rasters encoded");
        let (a, b) = (key(&resp), key(&unary[n]));
        assert_eq!(a.0, b.0, "tick {n}: action tokens");
        assert_eq!(a.1, b.1, "tick {n}: BEV tokens");
        for (p, q) in a.2.iter().zip(&b.2) {
            assert!(
                (p.0 - q.0).abs() < 1e-9 && (p.1 - q.1).abs() < 1e-9 && (p.2 - q.2).abs() < 1e-9,
                "tick {n}: poses"
            );
        }
        n += 1;
    }
    assert_eq!(n, 20, "one reply per tick");
}

#[tokio::test]
async fn a_first_tick_alone_is_answered_in_band_until_the_history_is_covered() {
    let server = start(&model_dir(), &[]).await;
    let mut c = PlannerClient::new(server.channel().await);
    let full = scene_request(&fixtures().scenes[0]);
    let mut one = full.clone();
    one.ego_history.truncate(1);
    one.bev_history.truncate(1);
    let mut two = full.clone();
    two.ego_history.truncate(2);
    two.bev_history.truncate(2);
    let mut stream = c.plan_stream(tokio_stream::iter(vec![one, two, full])).await.expect("stream").into_inner();
    let r = stream.message().await.expect("tick").expect("a reply");
    let e = r.error.expect("one frame does not cover the history");
    assert_eq!(e.code, tonic::Code::FailedPrecondition as u32, "{e:?}");
    assert!(e.message.contains("history not yet covered"), "{e:?}");
    // Two frames are neither one nor a full history: refused in band, naming the field.
    let r = stream.message().await.expect("tick").expect("a reply");
    let e = r.error.expect("two frames refused");
    assert_eq!((e.code, e.field.as_str()), (tonic::Code::InvalidArgument as u32, "ego_history"), "{e:?}");
    // The session went on: a full history plans.
    let r = stream.message().await.expect("tick").expect("a reply");
    assert!(r.error.is_none() && r.trajectory.is_some(), "{:?}", r.error);
}

/// Opens a PlanStream whose ticks are sent through the returned sender.
async fn open_stream(
    ch: &tonic::transport::Channel,
) -> (tokio::sync::mpsc::Sender<PlanRequest>, Result<tonic::Streaming<PlanResponse>, tonic::Status>) {
    let (tx, rx) = tokio::sync::mpsc::channel::<PlanRequest>(4);
    let r = PlannerClient::new(ch.clone()).plan_stream(tokio_stream::wrappers::ReceiverStream::new(rx)).await;
    (tx, r.map(|r| r.into_inner()))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_are_capped_and_idle_ones_are_closed() {
    let dir = TempDir::new("stream-cap");
    let server = start_configured(&dir, "[limits]\nmax_stream_sessions = 2\nstream_idle_timeout_s = 1.5\n").await;
    let ch = server.channel().await;
    let first = scene_request(&fixtures().scenes[0]);

    // Two sessions fill the cap (one of them planning a tick); a third is refused at once.
    let (tx1, s1) = open_stream(&ch).await;
    let mut s1 = s1.expect("first session");
    tx1.send(first.clone()).await.expect("send");
    assert!(s1.message().await.expect("tick").is_some_and(|r| r.trajectory.is_some()), "first tick planned");
    let (_tx2, s2) = open_stream(&ch).await;
    let mut s2 = s2.expect("second session");
    let (_tx3, s3) = open_stream(&ch).await;
    let e = s3.expect_err("a third session past the cap of 2");
    assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e:?}");
    assert!(e.message().contains("limits.max_stream_sessions"), "{e:?}");
    // Unary plans are not held up by the cap.
    PlannerClient::new(ch.clone()).plan(first.clone()).await.expect("Plan while the sessions are capped");

    // Neither session sends a tick: both are closed with DEADLINE_EXCEEDED after 1.5 s.
    let t0 = std::time::Instant::now();
    for (i, s) in [&mut s1, &mut s2].into_iter().enumerate() {
        let e = s.message().await.expect_err("an idle session is closed");
        assert_eq!(e.code(), tonic::Code::DeadlineExceeded, "session {i}: {e:?}");
        assert!(e.message().contains("limits.stream_idle_timeout_s"), "session {i}: {e:?}");
    }
    let waited = t0.elapsed().as_secs_f64();
    assert!(waited < 5.0, "idle sessions closed after {waited:.1} s");

    // Their permits are back: a new session opens and plans.
    let (tx4, s4) = open_stream(&ch).await;
    let mut s4 = s4.expect("a session after the idle ones closed");
    tx4.send(first).await.expect("send");
    assert!(s4.message().await.expect("tick").is_some_and(|r| r.trajectory.is_some()), "new session planned");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_connection_opens_at_most_its_stream_limit() {
    let dir = TempDir::new("stream-h2");
    let server = start_configured(&dir, "[transport]\nmax_concurrent_streams = 2\n").await;
    let ch = server.channel().await;
    let (tx1, s1) = open_stream(&ch).await;
    let s1 = s1.expect("first stream");
    let (_tx2, s2) = open_stream(&ch).await;
    let _s2 = s2.expect("second stream");
    // A third call on the same connection waits for a free stream (SETTINGS_MAX_CONCURRENT_STREAMS).
    let waited = tokio::time::timeout(std::time::Duration::from_millis(700), open_stream(&ch)).await;
    assert!(waited.is_err(), "a third stream opened on a connection limited to 2");
    // Another connection is not held up.
    let other = server.channel().await;
    PlannerClient::new(other).plan(scene_request(&fixtures().scenes[0])).await.expect("Plan on another connection");
    // Closing one stream frees its slot on the first connection.
    drop((tx1, s1));
    let (_tx3, s3) =
        tokio::time::timeout(std::time::Duration::from_secs(5), open_stream(&ch)).await.expect("a freed slot");
    s3.expect("third stream once one closed");
}
