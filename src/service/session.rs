//! PlanStream sessions (docs/STREAMING.md): the server keeps a time-stamped ring of each
//! stream's frames, so a simulator sends only the newest ego state and raster per tick, at any
//! rate of at least 2 Hz, and the VQ-VAE codes of frames already seen are reused. Each tick that
//! plans becomes the unary request it stands for: for each of the model's H target times, dt
//! apart and ending at the newest tick, the ring's nearest frame, re-expressed in the newest
//! ego frame and validated by the same code as Plan. A tick is checked before its frame joins
//! the ring, and the frame joins only once the tick is answered, so a refused tick leaves the
//! history as it was.
use std::collections::{HashMap, VecDeque};
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};

use prometheus::IntGauge;

use crate::config::Limits;
use crate::error::PlanError;
use crate::proto::{BevRaster, EgoState, PlanRequest, Pose2D};
use crate::raster;
use crate::service::validate;
use crate::spec::RasterSpec;
use crate::tokens::action::wrap;

/// Most frames a session's ring holds, whatever their span: ticks faster than about
/// MAX_FRAMES / ((H−1)·dt + dt/2) per second (36 Hz for H = 4, dt = 0.5 s) push the oldest
/// frames out before they are needed, and such a session's ticks are answered "history not
/// covered" (FAILED_PRECONDITION); send every k-th frame instead.
pub const MAX_FRAMES: usize = 64;

/// Tolerance on the spacing of a full-history message (s), as Plan's on its timestamps.
const FULL_T_TOL: f64 = 0.05;

/// One remembered frame: the ego state in the session frame, its raster and, once encoded,
/// its codes. `seq` identifies it across ticks.
struct Frame {
    seq: u64,
    ego: EgoState,
    raster: BevRaster,
    codes: Vec<i64>,
}

pub struct Session {
    h: usize,
    dt: f64,
    frames: VecDeque<Frame>,
    next_seq: u64,
}

/// A tick's frames, checked but not yet in the ring (`restart`: a full history, which replaces
/// the ring).
pub struct Pending {
    frames: Vec<Frame>,
    restart: bool,
}

/// The unary request a tick stands for, the known codes of its H frames (empty where the frame
/// was never encoded) and which frames it used.
pub struct Built {
    pub request: PlanRequest,
    pub known: Vec<Vec<i64>>,
    seqs: Vec<u64>,
}

impl Session {
    pub fn new(h: usize, dt: f64) -> Self {
        Self { h, dt, frames: VecDeque::with_capacity(h + 1), next_seq: 0 }
    }

    /// Takes the tick's ego states and rasters out of `msg` and checks them: one of each, or a
    /// full history (H of each, dt apart); finite values, a speed in range, the raster's shape;
    /// times after the ring's newest frame. Nothing joins the ring here (see [`Self::commit`]).
    pub fn accept(&mut self, msg: &mut PlanRequest, spec: &RasterSpec) -> Result<Pending, PlanError> {
        let ne = msg.ego_history.len();
        if ne != 1 && ne != self.h {
            return Err(PlanError::invalid(
                "ego_history",
                format!(
                    "expected 1 entry (the newest frame) or {} (a full history) per stream message, got {ne}",
                    self.h
                ),
            ));
        }
        if !msg.observations.is_empty() {
            // Structured observations: only the tick's own frames are drawn, each in the ego frame
            // of its pose (all in the session frame); from here on the tick is a raster tick.
            if !msg.bev_history.is_empty() {
                return Err(PlanError::invalid(
                    "bev_history",
                    format!(
                        "expected no rasters when observations are sent (the server draws them), got {} rasters and {} observations",
                        msg.bev_history.len(),
                        msg.observations.len()
                    ),
                ));
            }
            for (i, e) in msg.ego_history.iter().enumerate() {
                validate::ego_state(&format!("ego_history[{i}]"), e)?;
            }
            let poses: Vec<Pose2D> = msg.ego_history.iter().map(|e| e.pose.unwrap_or_default()).collect();
            msg.bev_history = raster::rasterize_history(spec, &poses, &msg.observations, msg.ego_size.as_ref())?;
            msg.observations.clear();
        }
        let nb = msg.bev_history.len();
        if ne != nb {
            return Err(PlanError::invalid(
                "ego_history",
                format!("{ne} ego states but {nb} rasters: send them in pairs"),
            ));
        }
        let restart = ne == self.h && self.h > 1;
        for (i, (e, b)) in msg.ego_history.iter().zip(&msg.bev_history).enumerate() {
            validate::ego_state(&format!("ego_history[{i}]"), e)?;
            validate::raster_shape(&format!("bev_history[{i}]"), b, spec)?;
        }
        let ts: Vec<f64> = msg.ego_history.iter().map(|e| e.t).collect();
        if restart {
            for (i, w) in ts.windows(2).enumerate() {
                if (w[1] - w[0] - self.dt).abs() > FULL_T_TOL {
                    return Err(PlanError::invalid(
                        format!("ego_history[{}].t", i + 1),
                        format!(
                            "a full history is {} s apart: expected {:.3} s, got {}",
                            self.dt,
                            w[0] + self.dt,
                            w[1]
                        ),
                    ));
                }
            }
        } else if let Some(last) = self.frames.back() {
            if ts[0].partial_cmp(&last.ego.t) != Some(std::cmp::Ordering::Greater) {
                return Err(PlanError::invalid(
                    "ego_history[0].t",
                    format!(
                        "expected a time after the previous frame's {} s on the session clock, got {}",
                        last.ego.t, ts[0]
                    ),
                ));
            }
        }
        let eg = std::mem::take(&mut msg.ego_history);
        let bv = std::mem::take(&mut msg.bev_history);
        let frames = eg.into_iter().zip(bv).map(|(ego, raster)| Frame { seq: 0, ego, raster, codes: Vec::new() });
        Ok(Pending { frames: frames.collect(), restart })
    }

    /// The unary request of the ring with `p` added: for each target time τ_j = t − (H−1−j)·dt
    /// (t the newest frame's time), the frame nearest τ_j (the newer of two equally near), if it
    /// lies less than dt/2 from τ_j; its pose, speed and acceleration as they are, labelled τ_j.
    /// No such frame: FAILED_PRECONDITION (history not covered).
    pub fn build(&self, p: &Pending, msg: &PlanRequest) -> Result<Built, PlanError> {
        // Each frame with its seq: the pending ones get theirs in `commit`, in order.
        let ring = self.frames.iter().filter(|_| !p.restart).map(|f| (f.seq, f));
        let new = p.frames.iter().enumerate().map(|(i, f)| (self.next_seq + i as u64, f));
        let all: Vec<(u64, &Frame)> = ring.chain(new).collect();
        let Some(&(_, newest)) = all.last() else {
            return Err(PlanError::invalid("ego_history", "expected at least one ego state"));
        };
        let t0 = newest.ego.t;
        let tol = self.dt / 2.0;
        let mut picks = Vec::with_capacity(self.h);
        for j in 0..self.h {
            let tau = t0 - (self.h - 1 - j) as f64 * self.dt;
            let dist = |f: &Frame| (f.ego.t - tau).abs();
            // `rev`: min_by keeps the first of equals, here the newer frame.
            let best = all.iter().rev().min_by(|a, b| dist(a.1).total_cmp(&dist(b.1)));
            match best {
                Some(&(seq, f)) if dist(f) < tol => picks.push((tau - t0, seq, f)),
                _ => {
                    let span = all.first().map_or(t0, |f| f.1.ego.t);
                    return Err(PlanError::FailedPrecondition(format!(
                        "history not yet covered: no frame within {tol} s of t = {tau} s on the session clock \
                         (the session's frames span {span} .. {t0} s); the model needs {} frames {} s apart, \
                         so ticks must come at least every {} s",
                        self.h, self.dt, self.dt
                    )));
                }
            }
        }
        // Re-express the chosen frames in the ego frame of the newest state.
        let p0 = newest.ego.pose.unwrap_or_default();
        let (c, s) = (p0.yaw.cos(), p0.yaw.sin());
        let mut request = msg.clone();
        request.ego_history = picks
            .iter()
            .map(|(t, _, f)| {
                let p = f.ego.pose.unwrap_or_default();
                let (dx, dy) = (p.x - p0.x, p.y - p0.y);
                EgoState {
                    pose: Some(Pose2D { x: c * dx + s * dy, y: -s * dx + c * dy, yaw: wrap(p.yaw - p0.yaw) }),
                    t: *t,
                    speed: f.ego.speed,
                    acceleration: f.ego.acceleration,
                }
            })
            .collect();
        request.bev_history = picks.iter().map(|(_, _, f)| f.raster.clone()).collect();
        let known = picks.iter().map(|(_, _, f)| f.codes.clone()).collect();
        let seqs = picks.iter().map(|(_, seq, _)| *seq).collect();
        Ok(Built { request, known, seqs })
    }

    /// Adds the tick's frames to the ring (a full history replaces it), then bounds the ring: by
    /// time, frames older than (H−1)·dt + dt/2 before the newest (no target time can use them),
    /// and by count, at most MAX_FRAMES (the oldest go first).
    pub fn commit(&mut self, p: Pending) {
        if p.restart {
            self.frames.clear();
        }
        for mut f in p.frames {
            f.seq = self.next_seq;
            self.next_seq += 1;
            self.frames.push_back(f);
        }
        let newest = self.frames.back().map_or(0.0, |f| f.ego.t);
        let keep = (self.h.saturating_sub(1)) as f64 * self.dt + self.dt / 2.0;
        while self.frames.front().is_some_and(|f| f.ego.t < newest - keep) || self.frames.len() > MAX_FRAMES {
            self.frames.pop_front();
        }
    }

    /// Remembers the codes the engine computed for a built request's frames (H×M, by frame).
    pub fn store_codes(&mut self, built: &Built, codes: &[i64]) {
        let m = if built.seqs.is_empty() { 0 } else { codes.len() / built.seqs.len() };
        if m == 0 {
            return;
        }
        for (seq, chunk) in built.seqs.iter().zip(codes.chunks(m)) {
            if let Some(f) = self.frames.iter_mut().find(|f| f.seq == *seq) {
                f.codes = chunk.to_vec();
            }
        }
    }

    /// Drops every frame's cached codes (after a move to another model's encoder); the frames
    /// stay, and are encoded again when next used.
    pub fn forget_codes(&mut self) {
        for f in &mut self.frames {
            f.codes.clear();
        }
    }

    /// Frames in the ring (for tests of the bounds).
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }
}

/// The open sessions of a server, over every connection and per connection (the peer's
/// ip:port); shared by every model generation, so a reload does not reset the counts.
pub struct Registry {
    max: usize,
    max_per_connection: usize,
    open: Mutex<(usize, HashMap<Option<SocketAddr>, usize>)>,
    gauge: IntGauge,
}

/// One open session's place in the registry, given back on drop.
pub struct Permit {
    registry: Arc<Registry>,
    peer: Option<SocketAddr>,
}

impl Registry {
    pub fn new(limits: &Limits, gauge: IntGauge) -> Self {
        Self {
            max: limits.max_stream_sessions,
            max_per_connection: limits.max_stream_sessions_per_connection,
            open: Mutex::new((0, HashMap::new())),
            gauge,
        }
    }

    /// A place for one more session of `peer`, or RESOURCE_EXHAUSTED naming the cap reached.
    pub fn open(self: &Arc<Self>, peer: Option<SocketAddr>) -> Result<Permit, PlanError> {
        let mut g = self.open.lock().unwrap_or_else(|p| p.into_inner());
        let (total, by_peer) = &mut *g;
        if *total >= self.max {
            return Err(PlanError::Overloaded(format!(
                "{} PlanStream sessions are open, the most this server holds (limits.max_stream_sessions)",
                self.max
            )));
        }
        let mine = by_peer.entry(peer).or_insert(0);
        if *mine >= self.max_per_connection {
            return Err(PlanError::Overloaded(format!(
                "{} PlanStream sessions are open on this connection, the most one connection may hold \
                 (limits.max_stream_sessions_per_connection)",
                self.max_per_connection
            )));
        }
        *mine += 1;
        *total += 1;
        self.gauge.set(*total as i64);
        Ok(Permit { registry: self.clone(), peer })
    }
}

impl Drop for Permit {
    fn drop(&mut self) {
        let r = &self.registry;
        let mut g = r.open.lock().unwrap_or_else(|p| p.into_inner());
        let (total, by_peer) = &mut *g;
        *total = total.saturating_sub(1);
        if let Some(n) = by_peer.get_mut(&self.peer) {
            *n = n.saturating_sub(1);
            if *n == 0 {
                by_peer.remove(&self.peer);
            }
        }
        r.gauge.set(*total as i64);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> RasterSpec {
        RasterSpec {
            channels: vec!["lane_centre".into()],
            height: 2,
            width: 2,
            meters_per_pixel: 1.0,
            ego_row: 1,
            ego_col: 1,
            orientation: "x_up".into(),
            lane_centre_channel: "lane_centre".into(),
            ego_length_m: 5.0,
            ego_width_m: 2.0,
        }
    }

    fn tick(t: f64) -> PlanRequest {
        PlanRequest {
            ego_history: vec![EgoState {
                pose: Some(Pose2D { x: t, y: 0.0, yaw: 0.0 }),
                t,
                speed: 1.0,
                acceleration: 0.0,
            }],
            bev_history: vec![BevRaster { channels: 1, height: 2, width: 2, data: vec![(t * 10.0) as u8; 4] }],
            ..Default::default()
        }
    }

    /// Feeds ticks at `ts`, committing each; returns the build result of the last.
    fn feed(s: &mut Session, ts: &[f64]) -> Result<Built, PlanError> {
        let mut last = Err(PlanError::Internal("no tick".into()));
        for &t in ts {
            let mut m = tick(t);
            let p = s.accept(&mut m, &spec()).expect("accepted");
            last = s.build(&p, &m);
            s.commit(p);
        }
        last
    }

    #[test]
    fn nearest_frames_dt_apart_at_10_hz() {
        let mut s = Session::new(4, 0.5);
        let ts: Vec<f64> = (0..=20).map(|k| k as f64 * 0.1).collect();
        let b = feed(&mut s, &ts).expect("covered");
        let xs: Vec<f64> = b.request.ego_history.iter().map(|e| e.pose.unwrap_or_default().x).collect();
        for (x, want) in xs.iter().zip([-1.5, -1.0, -0.5, 0.0]) {
            assert!((x - want).abs() < 1e-9, "{xs:?}");
        }
        let t: Vec<f64> = b.request.ego_history.iter().map(|e| e.t).collect();
        assert_eq!(t, vec![-1.5, -1.0, -0.5, 0.0]);
        // Bounded by time: frames back to 1.75 s before the newest.
        assert_eq!(s.len(), 18);
    }

    #[test]
    fn a_gap_or_a_slow_rate_is_not_covered_and_times_must_increase() {
        let mut s = Session::new(4, 0.5);
        assert!(matches!(feed(&mut s, &[0.0]), Err(PlanError::FailedPrecondition(_))));
        assert!(feed(&mut s, &[0.5, 1.0, 1.5]).is_ok());
        // 0.8 s without a tick leaves τ = 2.0 s without a frame within 0.25 s.
        assert!(matches!(feed(&mut s, &[2.3]), Err(PlanError::FailedPrecondition(_))));
        let mut m = tick(2.3);
        let e = s.accept(&mut m, &spec()).err().expect("same time again");
        assert!(e.to_string().starts_with("ego_history[0].t"), "{e}");
    }

    #[test]
    fn the_count_cap_bounds_the_ring() {
        let mut s = Session::new(4, 0.5);
        let ts: Vec<f64> = (0..400).map(|k| k as f64 * 0.005).collect();
        let _ = feed(&mut s, &ts);
        assert_eq!(s.len(), MAX_FRAMES);
    }
}
