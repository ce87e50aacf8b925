//! Fault injection for the reliability tests (tests/fault_injection.rs): the engine's one seam
//! for it. Every graph call goes through `Graphs::run_graph`, which applies the fault armed for
//! that graph; nothing else in the engine knows about faults.
//!
//! Only a build with the `fault-injection` cargo feature can inject anything. Without it,
//! [`Fault`] is an enum with no values: no request can ask for one, and the seam compiles to
//! nothing, so a release build carries no fault code.
//!
//! With the feature, a request asks for a fault through its scene id, `fault:[<graph>:]<kind>`,
//! where `<graph>` is `planner` (the default), `bev_encoder` or `bev_decoder`, and `<kind>` is
//! one of:
//! - `ort-error`: each call of that graph in the request's batch returns an error, as ONNX
//!   Runtime would;
//! - `panic`: the call panics inside the engine;
//! - `nan`: the call's output comes back corrupt (a NaN in the planner's logits or the decoder's
//!   probabilities, a code outside the codebook from the encoder); the release path's output
//!   guards must catch it;
//! - `sleep-<ms>`: each call sleeps that long first (at most 60 s);
//! - `hang` or `hang-<ms>`: each call blocks, as a hung ONNX Runtime call would: for
//!   `<ms>` (at most 10 min; `hang` alone is 10 min), far past `scheduler.call_timeout_s`, so
//!   the lane watchdog abandons the lane (src/scheduler/watchdog.rs);
//! - `lane-exit`: the call succeeds, then its lane poisons the queue lock (as a panic under it
//!   would) and its thread ends once its batches are done ([`on_lane_exit`]); the other lanes
//!   and the requests that arrive meanwhile go on, the poisoned lock notwithstanding.
//!
//! The BEV decoder runs only for requests that need it (`num_samples` > 1, or `decode_bev`).
#[cfg(feature = "fault-injection")]
pub use injected::{on_lane_exit, Fault};
#[cfg(not(feature = "fault-injection"))]
pub use none::{on_lane_exit, Fault};

use super::error::EngineError;
use super::graphs::Graph;

/// A graph output that a fault can corrupt.
pub trait Corrupt {
    fn corrupt(&mut self, fault: Fault);
}

/// The BEV encoder's codes: a negative code, for the range check to catch.
impl Corrupt for Vec<i64> {
    fn corrupt(&mut self, fault: Fault) {
        if let (true, Some(x)) = (fault.is_nan(), self.first_mut()) {
            *x = -1;
        }
    }
}

/// Probabilities or logits: a NaN, for the finiteness guard to catch.
impl Corrupt for Vec<f32> {
    fn corrupt(&mut self, fault: Fault) {
        if let (true, Some(x)) = (fault.is_nan(), self.first_mut()) {
            *x = f32::NAN;
        }
    }
}

#[cfg(not(feature = "fault-injection"))]
mod none {
    use super::{EngineError, Graph};

    /// No fault can be asked for in this build.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub enum Fault {}

    /// No lane is ever asked to exit in this build: `poison` is never called.
    pub fn on_lane_exit(_poison: impl FnOnce()) -> bool {
        false
    }

    impl Fault {
        pub fn from_scene_id(_scene_id: &str) -> Option<Self> {
            None
        }

        pub fn graph(self) -> Graph {
            match self {}
        }

        pub fn before_call(self) -> Result<(), EngineError> {
            match self {}
        }

        pub fn is_nan(self) -> bool {
            match self {}
        }
    }
}

#[cfg(feature = "fault-injection")]
mod injected {
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::time::Duration;

    use super::{EngineError, Graph};

    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub enum Kind {
        OrtError,
        Panic,
        Nan,
        Sleep(Duration),
        Hang(Duration),
        LaneExit,
    }

    /// The longest `hang`.
    const MAX_HANG_MS: u64 = 600_000;

    /// Set by a `lane-exit` call; the lane that made it takes it after the call.
    static LANE_EXIT: AtomicBool = AtomicBool::new(false);

    /// Called by a lane after each step: if a `lane-exit` fault struck since, clears it, calls
    /// `poison` (which poisons the queue lock) and says that the lane is to end.
    pub fn on_lane_exit(poison: impl FnOnce()) -> bool {
        let struck = LANE_EXIT.swap(false, Ordering::Relaxed);
        if struck {
            poison();
        }
        struck
    }

    fn millis(s: &str, max: u64) -> Option<Duration> {
        s.parse().ok().map(|ms: u64| Duration::from_millis(ms.min(max)))
    }

    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub struct Fault {
        pub graph: Graph,
        pub kind: Kind,
    }

    /// Scene-id prefix that asks for a fault.
    pub const PREFIX: &str = "fault:";

    impl Fault {
        /// The fault a scene id asks for, if any.
        pub fn from_scene_id(scene_id: &str) -> Option<Self> {
            let rest = scene_id.strip_prefix(PREFIX)?;
            let (graph, kind) = match rest.split_once(':') {
                Some(("planner", k)) => (Graph::Planner, k),
                Some(("bev_encoder", k)) => (Graph::BevEncoder, k),
                Some(("bev_decoder", k)) => (Graph::BevDecoder, k),
                Some(_) => return None,
                None => (Graph::Planner, rest),
            };
            let kind = match kind {
                "ort-error" => Kind::OrtError,
                "panic" => Kind::Panic,
                "nan" => Kind::Nan,
                "hang" => Kind::Hang(Duration::from_millis(MAX_HANG_MS)),
                "lane-exit" => Kind::LaneExit,
                _ => match kind.strip_prefix("hang-") {
                    Some(ms) => Kind::Hang(millis(ms, MAX_HANG_MS)?),
                    None => Kind::Sleep(millis(kind.strip_prefix("sleep-")?, 60_000)?),
                },
            };
            Some(Self { graph, kind })
        }

        pub fn graph(self) -> Graph {
            self.graph
        }

        /// Applied before the call: an error, a panic or a sleep.
        pub fn before_call(self) -> Result<(), EngineError> {
            match self.kind {
                Kind::OrtError => Err(EngineError::runtime(self.graph, "injected ONNX Runtime error")),
                Kind::Panic => panic!("injected panic in the {} call", self.graph),
                Kind::Sleep(d) | Kind::Hang(d) => {
                    std::thread::sleep(d);
                    Ok(())
                }
                Kind::LaneExit => {
                    LANE_EXIT.store(true, Ordering::Relaxed);
                    Ok(())
                }
                Kind::Nan => Ok(()),
            }
        }

        /// Whether the call's output comes back corrupt.
        pub fn is_nan(self) -> bool {
            self.kind == Kind::Nan
        }
    }

    #[cfg(test)]
    mod tests {
        use super::*;

        #[test]
        fn parses_scene_ids() {
            let f = |graph, kind| Some(Fault { graph, kind });
            assert_eq!(Fault::from_scene_id("fault:panic"), f(Graph::Planner, Kind::Panic));
            assert_eq!(
                Fault::from_scene_id("fault:sleep-250"),
                f(Graph::Planner, Kind::Sleep(Duration::from_millis(250)))
            );
            assert_eq!(Fault::from_scene_id("fault:bev_encoder:ort-error"), f(Graph::BevEncoder, Kind::OrtError));
            assert_eq!(Fault::from_scene_id("fault:bev_decoder:nan"), f(Graph::BevDecoder, Kind::Nan));
            assert_eq!(Fault::from_scene_id("fault:planner:panic"), f(Graph::Planner, Kind::Panic));
            assert_eq!(Fault::from_scene_id("fault:other:panic"), None);
            assert_eq!(Fault::from_scene_id("fault:sleep-x"), None);
            assert_eq!(
                Fault::from_scene_id("fault:hang-1500"),
                f(Graph::Planner, Kind::Hang(Duration::from_millis(1500)))
            );
            assert_eq!(Fault::from_scene_id("fault:hang"), f(Graph::Planner, Kind::Hang(Duration::from_secs(600))));
            assert_eq!(Fault::from_scene_id("fault:hang-x"), None);
            assert_eq!(Fault::from_scene_id("fault:lane-exit"), f(Graph::Planner, Kind::LaneExit));
            assert_eq!(Fault::from_scene_id("scene-1"), None);
        }
    }
}
