//! The one place where errors become gRPC status codes.
use tonic::{Code, Status};

use crate::error::PlanError;
use crate::proto::TickError;

pub fn code(e: &PlanError) -> Code {
    match e {
        PlanError::InvalidArgument { .. } => Code::InvalidArgument,
        PlanError::ModelNotFound(_) => Code::NotFound,
        PlanError::Overloaded(_) => Code::ResourceExhausted,
        PlanError::FailedPrecondition(_) => Code::FailedPrecondition,
        PlanError::DeadlineExceeded(_) => Code::DeadlineExceeded,
        PlanError::Cancelled => Code::Cancelled,
        PlanError::Unavailable(_) => Code::Unavailable,
        PlanError::Internal(_) => Code::Internal,
    }
}

pub fn to_status(e: &PlanError) -> Status {
    Status::new(code(e), e.to_string())
}

/// The in-band form of a refused PlanStream tick: the code the unary call would have returned,
/// the message, and the field at fault where there is one.
pub fn tick_error(e: &PlanError) -> TickError {
    let field = match e {
        PlanError::InvalidArgument { field, .. } => field.clone(),
        _ => String::new(),
    };
    TickError { code: code(e) as u32, message: e.to_string(), field }
}

/// The `code` label of the request metrics: the canonical gRPC code name, e.g. "INVALID_ARGUMENT".
pub fn label(c: Code) -> &'static str {
    match c {
        Code::Ok => "OK",
        Code::Cancelled => "CANCELLED",
        Code::Unknown => "UNKNOWN",
        Code::InvalidArgument => "INVALID_ARGUMENT",
        Code::DeadlineExceeded => "DEADLINE_EXCEEDED",
        Code::NotFound => "NOT_FOUND",
        Code::AlreadyExists => "ALREADY_EXISTS",
        Code::PermissionDenied => "PERMISSION_DENIED",
        Code::ResourceExhausted => "RESOURCE_EXHAUSTED",
        Code::FailedPrecondition => "FAILED_PRECONDITION",
        Code::Aborted => "ABORTED",
        Code::OutOfRange => "OUT_OF_RANGE",
        Code::Unimplemented => "UNIMPLEMENTED",
        Code::Internal => "INTERNAL",
        Code::Unavailable => "UNAVAILABLE",
        Code::DataLoss => "DATA_LOSS",
        Code::Unauthenticated => "UNAUTHENTICATED",
    }
}
