//! TLS, mutual TLS and bearer-token authentication on the real server over loopback, with
//! certificates generated here (rcgen): a CA, a server certificate for localhost / 127.0.0.1 and
//! a client certificate.
mod common;
use std::path::{Path, PathBuf};

use common::{start, TempDir};
use dap::proto::{planner_client::PlannerClient, GetModelInfoRequest};
use rcgen::{BasicConstraints, CertificateParams, CertifiedIssuer, ExtendedKeyUsagePurpose, IsCa, KeyPair};
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Identity};
use tonic::Code;
use tonic_health::pb::{health_client::HealthClient, HealthCheckRequest};
use tonic_reflection::pb::v1::{
    server_reflection_client::ServerReflectionClient, server_reflection_request::MessageRequest,
    ServerReflectionRequest,
};

struct Pki {
    dir: TempDir,
    ca_pem: String,
    client_cert: String,
    client_key: String,
}

impl Pki {
    fn new() -> Self {
        let dir = TempDir::new("pki");
        let mut ca = CertificateParams::new(Vec::<String>::new()).unwrap();
        ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        let ca = CertifiedIssuer::self_signed(ca, KeyPair::generate().unwrap()).unwrap();
        let mut server = CertificateParams::new(vec!["localhost".to_string(), "127.0.0.1".to_string()]).unwrap();
        server.extended_key_usages = vec![ExtendedKeyUsagePurpose::ServerAuth];
        let server_key = KeyPair::generate().unwrap();
        let server_cert = server.signed_by(&server_key, &ca).unwrap();
        let mut client = CertificateParams::new(vec!["dap-client".to_string()]).unwrap();
        client.extended_key_usages = vec![ExtendedKeyUsagePurpose::ClientAuth];
        let client_key = KeyPair::generate().unwrap();
        let client_cert = client.signed_by(&client_key, &ca).unwrap();
        let write = |name: &str, text: &str| std::fs::write(dir.path().join(name), text).unwrap();
        write("ca.pem", &ca.pem());
        write("server.pem", &server_cert.pem());
        write("server.key", &server_key.serialize_pem());
        write("token", "s3cret-token\n");
        Self { ca_pem: ca.pem(), client_cert: client_cert.pem(), client_key: client_key.serialize_pem(), dir }
    }

    fn path(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }

    fn config(&self, mtls: bool, auth: bool) -> PathBuf {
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

    async fn channel(&self, addr: &str, with_client_cert: bool) -> Result<Channel, tonic::transport::Error> {
        let mut tls =
            ClientTlsConfig::new().ca_certificate(Certificate::from_pem(&self.ca_pem)).domain_name("localhost");
        if with_client_cert {
            tls = tls.identity(Identity::from_pem(&self.client_cert, &self.client_key));
        }
        Channel::from_shared(format!("https://{addr}")).unwrap().tls_config(tls)?.connect().await
    }
}

async fn health(ch: Channel) -> Result<i32, tonic::Status> {
    let r = HealthClient::new(ch).check(HealthCheckRequest { service: "dap.v1.Planner".into() }).await?;
    Ok(r.into_inner().status)
}

async fn info(ch: Channel, token: Option<&str>) -> Result<String, tonic::Status> {
    let mut req = tonic::Request::new(GetModelInfoRequest::default());
    if let Some(t) = token {
        req.metadata_mut().insert("authorization", t.parse().unwrap());
    }
    Ok(PlannerClient::new(ch).get_model_info(req).await?.into_inner().name)
}

async fn reflection(ch: Channel) -> Result<(), tonic::Status> {
    let req = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut stream =
        ServerReflectionClient::new(ch).server_reflection_info(tokio_stream::iter([req])).await?.into_inner();
    stream.message().await?;
    Ok(())
}

fn cfg_arg(p: &Path) -> [&str; 2] {
    ["--config", p.to_str().unwrap()]
}

/// A server with TLS and a token: the TLS handshake waits for health over TLS, so `start`
/// (plaintext health) cannot be used; this waits itself.
async fn start_tls(pki: &Pki, mtls: bool, auth: bool) -> common::Server {
    let file = pki.config(mtls, auth);
    let (mut cmd, addr, metrics_addr) = common::server_command(&common::model_dir(), &cfg_arg(&file));
    let child = cmd.stdout(std::process::Stdio::null()).spawn().expect("spawn dap-server");
    let mut server = common::Server { child, addr, metrics_addr };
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

#[tokio::test]
async fn tls_and_bearer_token() {
    let pki = Pki::new();
    let server = start_tls(&pki, false, true).await;

    // A plaintext client gets nowhere.
    let plain = Channel::from_shared(server.url()).unwrap().connect().await;
    if let Ok(ch) = plain {
        assert!(health(ch).await.is_err(), "a plaintext client was served by the TLS port");
    }

    let ch = pki.channel(&server.addr, false).await.expect("TLS without a client certificate (no mTLS)");
    // Health is open; the Planner and reflection need the token.
    assert_eq!(health(ch.clone()).await.unwrap(), 1);
    assert_eq!(info(ch.clone(), None).await.unwrap_err().code(), Code::Unauthenticated);
    assert_eq!(info(ch.clone(), Some("Bearer wrong")).await.unwrap_err().code(), Code::Unauthenticated);
    assert_eq!(info(ch.clone(), Some("s3cret-token")).await.unwrap_err().code(), Code::Unauthenticated);
    assert_eq!(info(ch.clone(), Some("Bearer s3cret-token")).await.unwrap(), "dap-fixture");
    assert_eq!(reflection(ch.clone()).await.unwrap_err().code(), Code::Unauthenticated);
    drop(server);
}

#[tokio::test]
async fn mutual_tls_requires_a_client_certificate() {
    let pki = Pki::new();
    let server = start_tls(&pki, true, false).await;
    // Without a client certificate the handshake (or the first call) fails.
    match pki.channel(&server.addr, false).await {
        Err(_) => {}
        Ok(ch) => assert!(health(ch).await.is_err(), "served a client without a certificate"),
    }
    let ch = pki.channel(&server.addr, true).await.expect("mTLS with the client certificate");
    assert_eq!(health(ch.clone()).await.unwrap(), 1);
    // No token configured: the Planner is open to authenticated peers.
    assert_eq!(info(ch.clone(), None).await.unwrap(), "dap-fixture");
    reflection(ch).await.unwrap();
}

#[tokio::test]
async fn plaintext_with_token() {
    let pki = Pki::new();
    let file = pki.path("auth-only.toml");
    std::fs::write(&file, format!("[auth]\ntoken_file = {:?}\n", pki.path("token").display().to_string())).unwrap();
    let server = start(&common::model_dir(), &cfg_arg(&file)).await;
    let ch = server.channel().await;
    assert_eq!(health(ch.clone()).await.unwrap(), 1);
    assert_eq!(info(ch.clone(), None).await.unwrap_err().code(), Code::Unauthenticated);
    assert_eq!(info(ch, Some("Bearer s3cret-token")).await.unwrap(), "dap-fixture");
}
