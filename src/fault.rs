//! Fault injection for the reliability tests, compiled only with the `fault-injection` cargo
//! feature: a release build has neither this module nor the hooks that call it.
//!
//! A request asks for a fault through its scene id, `fault:<kind>`:
//! - `fault:ort-error`: each planner call of its batch returns an error, as ONNX Runtime would;
//! - `fault:panic`: the planner call panics inside the engine;
//! - `fault:nan`: the planner's logits come back with a NaN (the release-path guard must catch it);
//! - `fault:sleep-<ms>`: each planner call of its batch sleeps that long first.
use std::time::Duration;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    OrtError,
    Panic,
    Nan,
    Sleep(Duration),
}

/// Scene-id prefix that asks for a fault.
pub const PREFIX: &str = "fault:";

impl Fault {
    /// The fault a scene id asks for, if any.
    pub fn from_scene_id(scene_id: &str) -> Option<Self> {
        let kind = scene_id.strip_prefix(PREFIX)?;
        match kind {
            "ort-error" => Some(Self::OrtError),
            "panic" => Some(Self::Panic),
            "nan" => Some(Self::Nan),
            _ => kind.strip_prefix("sleep-")?.parse().ok().map(|ms: u64| Self::Sleep(Duration::from_millis(ms.min(60_000)))),
        }
    }

    /// Applied before a planner call: an error, a panic or a sleep.
    pub fn before_call(self) -> Result<(), String> {
        match self {
            Self::OrtError => Err("planner: injected ONNX Runtime error".into()),
            Self::Panic => panic!("injected panic in the planner call"),
            Self::Sleep(d) => {
                std::thread::sleep(d);
                Ok(())
            }
            Self::Nan => Ok(()),
        }
    }

    /// Applied to the planner's logits before the finiteness guard.
    pub fn after_call(self, logits: &mut [f32]) {
        if let (Self::Nan, Some(x)) = (self, logits.first_mut()) {
            *x = f32::NAN;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_scene_ids() {
        assert_eq!(Fault::from_scene_id("fault:panic"), Some(Fault::Panic));
        assert_eq!(Fault::from_scene_id("fault:sleep-250"), Some(Fault::Sleep(Duration::from_millis(250))));
        assert_eq!(Fault::from_scene_id("fault:sleep-x"), None);
        assert_eq!(Fault::from_scene_id("scene-1"), None);
    }
}
