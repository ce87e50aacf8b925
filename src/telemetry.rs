//! `tracing` set-up and the per-request span.
//!
//! The level comes from RUST_LOG (default `info`, ONNX Runtime at `warn`); the format is text or
//! JSON (`--log-format`, `[log] format`). Each Plan runs in one `plan` span carrying
//! `scene_id`, `request_id` (the caller's `x-request-id`, else one made here) and `batch_id`
//! (recorded once the scheduler has placed the request); every event inside it carries them.
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::OnceLock;

use tonic::metadata::{MetadataMap, MetadataValue};
use tonic::{Response, Status};
use tracing::Span;
use tracing_subscriber::EnvFilter;

use crate::error::PlanError;
use crate::proto::PlanResponse;

/// The gRPC metadata key of the request id, read from requests and set on replies.
pub const REQUEST_ID_HEADER: &str = "x-request-id";
const MAX_REQUEST_ID_LEN: usize = 128;
/// The filter used when RUST_LOG is unset or unparsable.
pub const DEFAULT_FILTER: &str = "info,ort=warn";

/// Installs the global subscriber, writing to stderr.
pub fn init(format: &str) {
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(DEFAULT_FILTER));
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    // A second init keeps the first subscriber, so the results are ignored.
    let _ = if format == "json" {
        builder.json().with_current_span(true).with_span_list(false).try_init()
    } else {
        // Colours only on a terminal, not in files and log collectors.
        builder.with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr())).try_init()
    };
}

/// A caller's request id is kept when it is 1 to 128 visible ASCII characters.
fn valid_request_id(v: &str) -> bool {
    !v.is_empty() && v.len() <= MAX_REQUEST_ID_LEN && v.bytes().all(|b| b.is_ascii_graphic())
}

/// A new id: a per-process prefix (start time and pid) and a counter, e.g. `5f3a9c01-42`.
pub fn new_request_id() -> String {
    static PREFIX: OnceLock<u32> = OnceLock::new();
    static NEXT: AtomicU64 = AtomicU64::new(1);
    let prefix = PREFIX.get_or_init(|| {
        let nanos =
            std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.subsec_nanos()).unwrap_or(0);
        nanos ^ std::process::id().rotate_left(16)
    });
    format!("{prefix:08x}-{}", NEXT.fetch_add(1, Ordering::Relaxed))
}

/// The request's id: the caller's `x-request-id` when valid, else a new one.
pub fn request_id(md: &MetadataMap) -> String {
    md.get(REQUEST_ID_HEADER)
        .and_then(|v| v.to_str().ok())
        .filter(|v| valid_request_id(v))
        .map_or_else(new_request_id, str::to_string)
}

/// The span of one Plan; `batch_id` is recorded by [`record_batch`].
pub fn plan_span(scene_id: &str, request_id: &str) -> Span {
    tracing::info_span!("plan", scene_id = %scene_id, request_id = %request_id, batch_id = tracing::field::Empty)
}

/// Records the batch the current request ran in into its span.
pub fn record_batch(batch_id: u64) {
    Span::current().record("batch_id", batch_id);
}

/// One debug event per finished Plan, inside its span.
pub fn log_plan(r: &Result<PlanResponse, PlanError>) {
    match r {
        Ok(p) => {
            let t = p.timing.unwrap_or_default();
            tracing::debug!(target: "dap::service", total_s = t.total_s, queue_s = t.queue_s, batch_size = t.batch_size, "plan done");
        }
        Err(e) => tracing::debug!(target: "dap::service", error = %e, "plan refused"),
    }
}

/// Echoes the request id on the reply, success or error.
pub fn tag_reply<T>(r: Result<Response<T>, Status>, request_id: &str) -> Result<Response<T>, Status> {
    let Ok(v) = MetadataValue::try_from(request_id) else { return r };
    match r {
        Ok(mut resp) => {
            resp.metadata_mut().insert(REQUEST_ID_HEADER, v);
            Ok(resp)
        }
        Err(mut st) => {
            st.metadata_mut().insert(REQUEST_ID_HEADER, v);
            Err(st)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_valid_caller_id_is_kept_and_a_bad_one_replaced() {
        let mut md = MetadataMap::new();
        md.insert(REQUEST_ID_HEADER, MetadataValue::from_static("abc-123"));
        assert_eq!(request_id(&md), "abc-123");
        let mut md = MetadataMap::new();
        md.insert(REQUEST_ID_HEADER, MetadataValue::try_from("x".repeat(129)).unwrap());
        let made = request_id(&md);
        assert_ne!(made.len(), 129);
        assert!(valid_request_id(&made), "{made}");
        assert!(!valid_request_id("has space") && !valid_request_id(""));
    }

    #[test]
    fn new_ids_are_unique() {
        let a = new_request_id();
        let b = new_request_id();
        assert_ne!(a, b);
        assert_eq!(a.split('-').next(), b.split('-').next(), "same process prefix");
    }

    #[test]
    fn replies_carry_the_request_id() {
        let ok = tag_reply(Ok(Response::new(())), "r-1").unwrap();
        assert_eq!(ok.metadata().get(REQUEST_ID_HEADER).unwrap(), "r-1");
        let err = tag_reply::<()>(Err(Status::invalid_argument("x")), "r-2").unwrap_err();
        assert_eq!(err.metadata().get(REQUEST_ID_HEADER).unwrap(), "r-2");
    }
}
