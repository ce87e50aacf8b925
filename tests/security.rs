//! TLS, mutual TLS and bearer-token authentication on the real server over loopback, with
//! certificates generated here (rcgen, `common::pki`): a CA, a server certificate for
//! localhost / 127.0.0.1 and a client certificate.
mod common;
use std::path::Path;

use common::pki::{health, start_tls, Pki};
use common::start;
use dap::proto::{planner_client::PlannerClient, GetModelInfoRequest};
use tonic::transport::Channel;
use tonic::Code;
use tonic_reflection::pb::v1::{
    server_reflection_client::ServerReflectionClient, server_reflection_request::MessageRequest,
    ServerReflectionRequest,
};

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
