//! The gRPC server both roles run, and their readiness.

use std::sync::Arc;
use std::time::Duration;

use crate::{Doing, Result};

/// HTTP/2 streams one connection may have open at once (an actor needs two or three).
pub(crate) const MAX_STREAMS_PER_CONNECTION: u32 = 16;

/// The gRPC server both roles run: keepalive, and a bound on the streams of one connection.
pub(crate) fn grpc_server(
    tls: Option<tonic::transport::ServerTlsConfig>,
) -> Result<tonic::transport::Server> {
    let server = tonic::transport::Server::builder()
        .http2_keepalive_interval(Some(Duration::from_secs(10)))
        .http2_keepalive_timeout(Some(Duration::from_secs(20)))
        .max_concurrent_streams(Some(MAX_STREAMS_PER_CONNECTION));
    Ok(match tls {
        Some(cfg) => server.tls_config(cfg).doing(|| "the TLS certificate or key".into())?,
        None => server,
    })
}

/// Set once this process's gRPC server listens: the learner's and orchestrator's readiness.
pub(crate) static SERVING: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

pub(crate) fn serving() -> crate::http::Readiness {
    Arc::new(|| SERVING.load(std::sync::atomic::Ordering::Relaxed))
}
