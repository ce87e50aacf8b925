//! Certificates generated here (rcgen) for the TLS tests: a CA, a server certificate for
//! localhost / 127.0.0.1 and a client certificate, written with the server's key and a token
//! into a temporary directory; and the real server started with them.
use std::path::PathBuf;

use rcgen::{BasicConstraints, CertificateParams, CertifiedIssuer, ExtendedKeyUsagePurpose, IsCa, KeyPair};
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Identity};
use tonic_health::pb::{health_client::HealthClient, HealthCheckRequest};

use super::{Server, TempDir};

/// The token the server of `Pki::config(_, true)` expects.
pub const TOKEN: &str = "s3cret-token";

/// Files in `dir`: ca.pem (what verifies the server), server.pem, server.key, client.pem,
/// client.key, token.
pub struct Pki {
    pub dir: TempDir,
    pub ca_pem: String,
    pub client_cert: String,
    pub client_key: String,
}

impl Pki {
    /// A CA that signs the server's and the client's certificates.
    pub fn new() -> Self {
        Self::generate(false)
    }

    /// A self-signed server certificate, which is its own CA (ca.pem is server.pem); the client
    /// certificate is signed by a CA the server does not know.
    pub fn self_signed() -> Self {
        Self::generate(true)
    }

    fn generate(self_signed: bool) -> Self {
        let dir = TempDir::new("pki");
        let mut ca = CertificateParams::new(Vec::<String>::new()).unwrap();
        ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        let ca = CertifiedIssuer::self_signed(ca, KeyPair::generate().unwrap()).unwrap();
        let mut server = CertificateParams::new(vec!["localhost".to_string(), "127.0.0.1".to_string()]).unwrap();
        server.extended_key_usages = vec![ExtendedKeyUsagePurpose::ServerAuth];
        let server_key = KeyPair::generate().unwrap();
        let server_cert =
            if self_signed { server.self_signed(&server_key) } else { server.signed_by(&server_key, &ca) }.unwrap();
        let mut client = CertificateParams::new(vec!["dap-client".to_string()]).unwrap();
        client.extended_key_usages = vec![ExtendedKeyUsagePurpose::ClientAuth];
        let client_key = KeyPair::generate().unwrap();
        let client_cert = client.signed_by(&client_key, &ca).unwrap();
        let ca_pem = if self_signed { server_cert.pem() } else { ca.pem() };
        let write = |name: &str, text: &str| std::fs::write(dir.path().join(name), text).unwrap();
        write("ca.pem", &ca_pem);
        write("server.pem", &server_cert.pem());
        write("server.key", &server_key.serialize_pem());
        write("client.pem", &client_cert.pem());
        write("client.key", &client_key.serialize_pem());
        write("token", &format!("{TOKEN}\n"));
        Self { ca_pem, client_cert: client_cert.pem(), client_key: client_key.serialize_pem(), dir }
    }

    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }

    /// A server configuration: TLS, with mutual TLS (`mtls`, clients signed by ca.pem) and the
    /// token (`auth`).
    pub fn config(&self, mtls: bool, auth: bool) -> PathBuf {
        let p = |n: &str| self.path(n).display().to_string();
        let mut text = format!("[tls]\ncert = {:?}\nkey = {:?}\n", p("server.pem"), p("server.key"));
        if mtls {
            text += &format!("client_ca = {:?}\n", p("ca.pem"));
        }
        if auth {
            text += &format!("[auth]\ntoken_file = {:?}\n", p("token"));
        }
        let file = self.path(&format!("dap-{mtls}-{auth}.toml"));
        std::fs::write(&file, text).unwrap();
        file
    }

    pub async fn channel(&self, addr: &str, with_client_cert: bool) -> Result<Channel, tonic::transport::Error> {
        let mut tls =
            ClientTlsConfig::new().ca_certificate(Certificate::from_pem(&self.ca_pem)).domain_name("localhost");
        if with_client_cert {
            tls = tls.identity(Identity::from_pem(&self.client_cert, &self.client_key));
        }
        Channel::from_shared(format!("https://{addr}")).unwrap().tls_config(tls)?.connect().await
    }
}

/// Health's status of `dap.v1.Planner` over `ch`.
pub async fn health(ch: Channel) -> Result<i32, tonic::Status> {
    let r = HealthClient::new(ch).check(HealthCheckRequest { service: "dap.v1.Planner".into() }).await?;
    Ok(r.into_inner().status)
}

/// A server with TLS (and mutual TLS, and the token): the TLS handshake waits for health over
/// TLS, so `start` (plaintext health) cannot be used; this waits itself.
pub async fn start_tls(pki: &Pki, mtls: bool, auth: bool) -> Server {
    start_tls_with(pki, &pki.config(mtls, auth)).await
}

/// As `start_tls`, with the configuration file `file` (a client certificate is offered).
pub async fn start_tls_with(pki: &Pki, file: &std::path::Path) -> Server {
    let (mut cmd, pending) = super::server_command(&super::model_dir(), &["--config", file.to_str().unwrap()]);
    let mut child = cmd.stdout(std::process::Stdio::null()).spawn().expect("spawn dap-server");
    let (addr, metrics_addr) = pending.addresses(&mut child).await;
    let mut server = Server { child, addr, metrics_addr };
    let t0 = std::time::Instant::now();
    loop {
        assert!(server.child.try_wait().unwrap().is_none(), "dap-server exited early");
        if let Ok(ch) = pki.channel(&server.addr, true).await {
            if matches!(health(ch).await, Ok(1)) {
                return server;
            }
        }
        assert!(t0.elapsed().as_secs() < 60, "dap-server did not become SERVING over TLS");
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
}
