//! TLS for the gRPC port (rustls with ring, the library tonic uses): `tls.cert` + `tls.key` serve
//! TLS only; `tls.client_ca` also requires every client to present a certificate signed by that
//! CA (mutual TLS). The handshake runs in `transport::incoming`, under the handshake deadline.
//! The metrics port stays plaintext on its own address.
use std::path::Path;
use std::sync::Arc;

use rustls_pki_types::pem::PemObject;
use rustls_pki_types::{CertificateDer, PrivateKeyDer};
use tokio_rustls::rustls::server::WebPkiClientVerifier;
use tokio_rustls::rustls::{RootCertStore, ServerConfig};
use tokio_rustls::TlsAcceptor;

use crate::config::TlsConfig;

fn read(key: &str, p: &Path) -> Result<Vec<u8>, String> {
    std::fs::read(p).map_err(|e| format!("{key}: {}: {e}", p.display()))
}

fn certs(key: &str, p: &Path) -> Result<Vec<CertificateDer<'static>>, String> {
    let pem = read(key, p)?;
    let certs = CertificateDer::pem_slice_iter(&pem)
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| format!("{key}: {}: not PEM certificates: {e}", p.display()))?;
    if certs.is_empty() {
        return Err(format!("{key}: {}: no PEM certificate in the file", p.display()));
    }
    Ok(certs)
}

/// The server's TLS acceptor; None when `tls.cert` is empty (plaintext).
pub fn server_config(c: &TlsConfig) -> Result<Option<TlsAcceptor>, String> {
    if c.cert.as_os_str().is_empty() {
        return Ok(None);
    }
    let chain = certs("tls.cert", &c.cert)?;
    let key = PrivateKeyDer::from_pem_slice(&read("tls.key", &c.key)?)
        .map_err(|e| format!("tls.key: {}: not a PEM private key: {e}", c.key.display()))?;
    // The process's crypto provider: ring, the only one built in (tonic's own choice too).
    let builder = ServerConfig::builder();
    let builder = if c.client_ca.as_os_str().is_empty() {
        builder.with_no_client_auth()
    } else {
        let mut roots = RootCertStore::empty();
        for cert in certs("tls.client_ca", &c.client_ca)? {
            roots.add(cert).map_err(|e| format!("tls.client_ca: {}: {e}", c.client_ca.display()))?;
        }
        let verifier = WebPkiClientVerifier::builder(Arc::new(roots))
            .build()
            .map_err(|e| format!("tls.client_ca: {}: {e}", c.client_ca.display()))?;
        builder.with_client_cert_verifier(verifier)
    };
    let mut cfg = builder
        .with_single_cert(chain, key)
        .map_err(|e| format!("tls.cert and tls.key: {} and {}: {e}", c.cert.display(), c.key.display()))?;
    // gRPC is HTTP/2 only.
    cfg.alpn_protocols = vec![b"h2".to_vec()];
    Ok(Some(TlsAcceptor::from(Arc::new(cfg))))
}
