//! Optional bearer-token authentication, as a tonic interceptor on the Planner and reflection
//! services. grpc.health.v1 is served without it, so that probes and load balancers need no
//! secret; reflection needs the token (it describes the API). With no token configured every
//! request passes.
use std::path::Path;
use std::sync::Arc;

use sha2::{Digest, Sha256};
use tonic::{Request, Status};

/// Checks `authorization: Bearer <token>`; cheap to clone.
#[derive(Clone, Default)]
pub struct BearerAuth {
    /// sha256 of the expected token; None: authentication off.
    want: Option<Arc<[u8; 32]>>,
}

impl BearerAuth {
    /// No authentication.
    pub fn off() -> Self {
        Self::default()
    }

    pub fn new(token: &str) -> Result<Self, String> {
        let token = token.trim();
        if token.is_empty() {
            return Err("empty token".into());
        }
        if !token.bytes().all(|b| b.is_ascii_graphic()) {
            return Err("the token must be printable ASCII without spaces".into());
        }
        Ok(Self { want: Some(Arc::new(Sha256::digest(token.as_bytes()).into())) })
    }

    /// From `auth.token_file`; an empty path turns authentication off.
    pub fn from_file(path: &Path) -> Result<Self, String> {
        if path.as_os_str().is_empty() {
            return Ok(Self::off());
        }
        let text = std::fs::read_to_string(path).map_err(|e| format!("auth.token_file: {}: {e}", path.display()))?;
        Self::new(&text).map_err(|e| format!("auth.token_file: {}: {e}", path.display()))
    }

    pub fn enabled(&self) -> bool {
        self.want.is_some()
    }

    /// Ok when authentication is off or the request carries the token.
    pub fn check(&self, header: Option<&[u8]>) -> Result<(), Status> {
        let Some(want) = &self.want else { return Ok(()) };
        let token = header
            .and_then(|h| h.strip_prefix(b"Bearer ").or_else(|| h.strip_prefix(b"bearer ")))
            .ok_or_else(|| Status::unauthenticated("missing bearer token (authorization: Bearer <token>)"))?;
        // Compare digests, in time independent of where they differ.
        let got: [u8; 32] = Sha256::digest(token).into();
        if got.iter().zip(want.iter()).fold(0u8, |acc, (a, b)| acc | (a ^ b)) != 0 {
            return Err(Status::unauthenticated("invalid bearer token"));
        }
        Ok(())
    }
}

impl tonic::service::Interceptor for BearerAuth {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        self.check(request.metadata().get("authorization").map(|v| v.as_bytes()))?;
        Ok(request)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens() {
        assert!(BearerAuth::off().check(None).is_ok());
        let a = BearerAuth::new("s3cret\n").unwrap();
        assert_eq!(a.check(None).unwrap_err().code(), tonic::Code::Unauthenticated);
        assert_eq!(a.check(Some(b"Bearer nope")).unwrap_err().code(), tonic::Code::Unauthenticated);
        assert_eq!(a.check(Some(b"s3cret")).unwrap_err().code(), tonic::Code::Unauthenticated);
        assert!(a.check(Some(b"Bearer s3cret")).is_ok());
        assert!(BearerAuth::new("  ").is_err());
    }
}
