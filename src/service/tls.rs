//! TLS for the gRPC port (rustls with ring, through tonic): `tls.cert` + `tls.key` serve TLS
//! only; `tls.client_ca` also requires every client to present a certificate signed by that CA
//! (mutual TLS). The metrics port stays plaintext on its own address.
use tonic::transport::{Certificate, Identity, ServerTlsConfig};

use crate::config::TlsConfig;

/// The server's TLS settings; None when `tls.cert` is empty (plaintext).
pub fn server_config(c: &TlsConfig) -> Result<Option<ServerTlsConfig>, String> {
    if c.cert.as_os_str().is_empty() {
        return Ok(None);
    }
    let read = |k: &str, p: &std::path::Path| std::fs::read(p).map_err(|e| format!("{k}: {}: {e}", p.display()));
    let identity = Identity::from_pem(read("tls.cert", &c.cert)?, read("tls.key", &c.key)?);
    let mut tls = ServerTlsConfig::new().identity(identity);
    if !c.client_ca.as_os_str().is_empty() {
        tls =
            tls.client_ca_root(Certificate::from_pem(read("tls.client_ca", &c.client_ca)?)).client_auth_optional(false);
    }
    Ok(Some(tls))
}
