//! PlanStream sessions: the server keeps each stream's last H frames, so a simulator sends
//! only the newest ego state and raster per tick, and the VQ-VAE codes of frames already seen
//! are reused. Each tick becomes the unary request it stands for (history re-expressed in the
//! newest ego frame), validated by the same code as Plan.
use std::collections::VecDeque;

use crate::error::PlanError;
use crate::proto::{BevRaster, EgoState, PlanRequest, Pose2D};
use crate::tokens::action::wrap;

/// One remembered frame: the ego state in the session frame, its raster and, once encoded,
/// its codes.
struct Frame {
    ego: EgoState,
    raster: BevRaster,
    codes: Vec<i64>,
}

pub struct Session {
    h: usize,
    dt: f64,
    frames: VecDeque<Frame>,
}

/// Tolerance on the session clock between ticks (s).
const T_TOL: f64 = 0.05;

impl Session {
    pub fn new(h: usize, dt: f64) -> Self {
        Self { h, dt, frames: VecDeque::with_capacity(h + 1) }
    }

    /// Folds one message into the history and returns the equivalent unary request plus the
    /// known codes of each of its frames (empty where the frame is new).
    pub fn tick(&mut self, mut msg: PlanRequest) -> Result<(PlanRequest, Vec<Vec<i64>>), PlanError> {
        let (ne, nb) = (msg.ego_history.len(), msg.bev_history.len());
        if ne != nb {
            return Err(PlanError::invalid(
                "ego_history",
                format!("{ne} ego states but {nb} rasters: send them in pairs"),
            ));
        }
        if ne == self.h {
            self.frames.clear();
        } else if ne != 1 || self.frames.is_empty() {
            let want = if self.frames.is_empty() {
                format!("{} (the first message carries the full history)", self.h)
            } else {
                format!("1 or {}", self.h)
            };
            return Err(PlanError::invalid(
                "ego_history",
                format!("expected {want} entries in this stream message, got {ne}"),
            ));
        }
        for (e, b) in std::mem::take(&mut msg.ego_history).into_iter().zip(std::mem::take(&mut msg.bev_history)) {
            if let Some(last) = self.frames.back() {
                let want = last.ego.t + self.dt;
                if !(e.t - want).abs().le(&T_TOL) {
                    return Err(PlanError::invalid(
                        "ego_history[0].t",
                        format!(
                            "expected {want:.2} s on the session clock ({} s after the previous tick), got {}",
                            self.dt, e.t
                        ),
                    ));
                }
            }
            self.frames.push_back(Frame { ego: e, raster: b, codes: Vec::new() });
            if self.frames.len() > self.h {
                self.frames.pop_front();
            }
        }
        // Re-express the history in the ego frame of the newest state; times relative to it.
        let cur = self.frames.back().map(|f| (f.ego.pose.clone().unwrap_or_default(), f.ego.t)).unwrap_or_default();
        let (p0, t0) = cur;
        let (c, s) = (p0.yaw.cos(), p0.yaw.sin());
        msg.ego_history = self
            .frames
            .iter()
            .map(|f| {
                let p = f.ego.pose.clone().unwrap_or_default();
                let (dx, dy) = (p.x - p0.x, p.y - p0.y);
                EgoState {
                    pose: Some(Pose2D { x: c * dx + s * dy, y: -s * dx + c * dy, yaw: wrap(p.yaw - p0.yaw) }),
                    t: f.ego.t - t0,
                    speed: f.ego.speed,
                    acceleration: f.ego.acceleration,
                }
            })
            .collect();
        msg.bev_history = self.frames.iter().map(|f| f.raster.clone()).collect();
        let known = self.frames.iter().map(|f| f.codes.clone()).collect();
        Ok((msg, known))
    }

    /// Remembers the codes the engine computed for the current history (H×M, by frame).
    pub fn store_codes(&mut self, codes: &[i64]) {
        let m = if self.h == 0 { 0 } else { codes.len() / self.h };
        if m == 0 || self.frames.len() != self.h {
            return;
        }
        for (f, chunk) in self.frames.iter_mut().zip(codes.chunks(m)) {
            f.codes = chunk.to_vec();
        }
    }
}
