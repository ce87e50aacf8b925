//! grpc.reflection.v1alpha beside v1 (for the clients that speak only v1alpha, such as
//! grpcio-reflection's Python client), behind the same bearer token as v1 and the Planner.
mod common;

use common::pki::{Pki, TOKEN};
use common::{model_dir, start};
use tonic::transport::Channel;
use tonic::Code;
use tonic_reflection::pb::v1alpha::server_reflection_client::ServerReflectionClient;
use tonic_reflection::pb::v1alpha::server_reflection_request::MessageRequest;
use tonic_reflection::pb::v1alpha::server_reflection_response::MessageResponse;
use tonic_reflection::pb::v1alpha::ServerReflectionRequest;

/// One v1alpha reflection request, with the token when given; the reply's message.
async fn ask(ch: Channel, token: Option<&str>, m: MessageRequest) -> Result<MessageResponse, tonic::Status> {
    let mut req = tonic::Request::new(tokio_stream::iter([ServerReflectionRequest {
        host: String::new(),
        message_request: Some(m),
    }]));
    if let Some(t) = token {
        req.metadata_mut().insert("authorization", format!("Bearer {t}").parse().expect("ASCII token"));
    }
    let mut stream = ServerReflectionClient::new(ch).server_reflection_info(req).await?.into_inner();
    let reply = stream.message().await?.ok_or_else(|| tonic::Status::internal("no reflection reply"))?;
    reply.message_response.ok_or_else(|| tonic::Status::internal("empty reflection reply"))
}

#[tokio::test]
async fn v1alpha_lists_the_planner_with_the_token_only() {
    let pki = Pki::new();
    let file = pki.path("auth-only.toml");
    std::fs::write(&file, format!("[auth]\ntoken_file = {:?}\n", pki.path("token").display().to_string())).unwrap();
    let server = start(&model_dir(), &["--config", file.to_str().unwrap()]).await;
    let ch = server.channel().await;

    let list = || MessageRequest::ListServices(String::new());
    assert_eq!(ask(ch.clone(), None, list()).await.unwrap_err().code(), Code::Unauthenticated);
    assert_eq!(ask(ch.clone(), Some("wrong"), list()).await.unwrap_err().code(), Code::Unauthenticated);
    let names: Vec<String> = match ask(ch.clone(), Some(TOKEN), list()).await.expect("v1alpha with the token") {
        MessageResponse::ListServicesResponse(l) => l.service.into_iter().map(|s| s.name).collect(),
        other => panic!("unexpected reflection reply {other:?}"),
    };
    assert!(names.iter().any(|n| n == "dap.v1.Planner"), "{names:?}");
    assert!(names.iter().any(|n| n == "grpc.health.v1.Health"), "{names:?}");

    // The Planner's file descriptor comes back by symbol, as a client that builds stubs needs it.
    let sym = MessageRequest::FileContainingSymbol("dap.v1.Planner".into());
    match ask(ch, Some(TOKEN), sym).await.expect("file containing dap.v1.Planner") {
        MessageResponse::FileDescriptorResponse(f) => assert!(!f.file_descriptor_proto.is_empty()),
        other => panic!("unexpected reflection reply {other:?}"),
    }
}
