//! Serving the coordinator: the service plus gRPC health and reflection, on a listener with
//! TCP no-delay (STACK-NOTES: `Server::tcp_nodelay` is ignored by `serve_with_incoming`, and
//! without no-delay every unary call takes ~40 ms on loopback).

use crate::http::{Metrics, RpcMetricsLayer};
use crate::service::CoordinatorService;
use std::net::SocketAddr;
use std::sync::Arc;
use tokio::net::TcpListener;
use tonic::transport::server::TcpIncoming;
use tonic::transport::{Server, ServerTlsConfig};
use tpsp_proto::v1::coordinator_server::CoordinatorServer;

/// Most open streams, and requests in flight, per connection.
pub const MAX_STREAMS_PER_CONNECTION: u32 = 64;

/// Bind `addr` (port 0 picks a free port) and return the listener and its real address.
pub async fn bind(addr: SocketAddr) -> std::io::Result<(TcpListener, SocketAddr)> {
    let l = TcpListener::bind(addr).await?;
    let a = l.local_addr()?;
    Ok((l, a))
}

/// Serve until `shutdown` resolves; every request is counted and timed into `metrics`. With
/// `tls`, only TLS (and, when it names a client CA, only clients with a certificate it signed).
pub async fn serve(
    listener: TcpListener,
    svc: CoordinatorService,
    metrics: Arc<Metrics>,
    tls: Option<ServerTlsConfig>,
    shutdown: impl std::future::Future<Output = ()> + Send,
) -> anyhow::Result<()> {
    let (health_reporter, health_service) = tonic_health::server::health_reporter();
    health_reporter.set_serving::<CoordinatorServer<CoordinatorService>>().await;
    // Reflection names only what this server serves (the descriptor set also holds
    // tpsp.v1.Perturber, which the perturber serves), in both protocol versions: older grpcurl
    // and other clients ask v1alpha.
    let reflection = |version: &str| {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(tpsp_proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
            .with_service_name("tpsp.v1.Coordinator")
            .with_service_name("grpc.health.v1.Health")
            .with_service_name(format!("grpc.reflection.{version}.ServerReflection"))
    };
    let (reflection_v1, reflection_v1alpha) = (reflection("v1").build_v1()?, reflection("v1alpha").build_v1alpha()?);
    let incoming = TcpIncoming::from(listener).with_nodelay(Some(true));
    let mut builder = Server::builder();
    if let Some(c) = tls {
        builder = builder.tls_config(c)?;
    }
    builder
        // Per connection (a worker holds one): at most 64 open streams (HTTP/2's
        // SETTINGS_MAX_CONCURRENT_STREAMS; a worker uses two or three) and 64 requests in
        // flight, so one caller cannot hold the server's tasks.
        .max_concurrent_streams(Some(MAX_STREAMS_PER_CONNECTION))
        .concurrency_limit_per_connection(MAX_STREAMS_PER_CONNECTION as usize)
        .layer(RpcMetricsLayer(metrics))
        .layer(tpsp_proto::size_limit::SizeStatusLayer)
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(CoordinatorServer::new(svc).max_decoding_message_size(8 << 20))
        .serve_with_incoming_shutdown(incoming, shutdown)
        .await?;
    Ok(())
}
