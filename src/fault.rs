//! Fault injection for the reliability tests, compiled only with the `fault-injection` cargo
//! feature: a release build has neither this module nor the hooks that call it.
//!
//! A request asks for a fault through its scene id, `fault:[<graph>:]<kind>`, where `<graph>` is
//! `planner` (the default), `bev_encoder` or `bev_decoder`, and `<kind>` is one of:
//! - `ort-error`: each call of that graph in the request's batch returns an error, as ONNX
//!   Runtime would;
//! - `panic`: the call panics inside the engine;
//! - `nan`: the call's output comes back corrupt (a NaN in the planner's logits or the decoder's
//!   probabilities, a code outside the codebook from the encoder); the release path's output
//!   guards must catch it;
//! - `sleep-<ms>`: each call sleeps that long first.
//!
//! The BEV decoder runs only for requests that need it (`num_samples` > 1, or `decode_bev`).
use std::time::Duration;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    OrtError,
    Panic,
    Nan,
    Sleep(Duration),
}

/// The graph whose calls a fault hits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Graph {
    Planner,
    BevEncoder,
    BevDecoder,
}

impl Graph {
    pub fn name(self) -> &'static str {
        match self {
            Self::Planner => "planner",
            Self::BevEncoder => "bev_encoder",
            Self::BevDecoder => "bev_decoder",
        }
    }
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
            _ => kind
                .strip_prefix("sleep-")?
                .parse()
                .ok()
                .map(|ms: u64| Kind::Sleep(Duration::from_millis(ms.min(60_000))))?,
        };
        Some(Self { graph, kind })
    }

    /// Applied before the call: an error, a panic or a sleep.
    pub fn before_call(self) -> Result<(), String> {
        let g = self.graph.name();
        match self.kind {
            Kind::OrtError => Err(format!("{g}: injected ONNX Runtime error")),
            Kind::Panic => panic!("injected panic in the {g} call"),
            Kind::Sleep(d) => {
                std::thread::sleep(d);
                Ok(())
            }
            Kind::Nan => Ok(()),
        }
    }

    /// Applied to a float output (logits, probabilities) before the finiteness guard.
    pub fn corrupt_f32(self, out: &mut [f32]) {
        if let (Kind::Nan, Some(x)) = (self.kind, out.first_mut()) {
            *x = f32::NAN;
        }
    }

    /// Applied to the encoder's codes before their range check: a negative code.
    pub fn corrupt_codes(self, codes: &mut [i64]) {
        if let (Kind::Nan, Some(x)) = (self.kind, codes.first_mut()) {
            *x = -1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_scene_ids() {
        let f = |graph, kind| Some(Fault { graph, kind });
        assert_eq!(Fault::from_scene_id("fault:panic"), f(Graph::Planner, Kind::Panic));
        assert_eq!(Fault::from_scene_id("fault:sleep-250"), f(Graph::Planner, Kind::Sleep(Duration::from_millis(250))));
        assert_eq!(Fault::from_scene_id("fault:bev_encoder:ort-error"), f(Graph::BevEncoder, Kind::OrtError));
        assert_eq!(Fault::from_scene_id("fault:bev_decoder:nan"), f(Graph::BevDecoder, Kind::Nan));
        assert_eq!(Fault::from_scene_id("fault:planner:panic"), f(Graph::Planner, Kind::Panic));
        assert_eq!(Fault::from_scene_id("fault:other:panic"), None);
        assert_eq!(Fault::from_scene_id("fault:sleep-x"), None);
        assert_eq!(Fault::from_scene_id("scene-1"), None);
    }
}
