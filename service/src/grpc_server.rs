//! The gRPC server both roles run, and their readiness.

use std::sync::Arc;
use std::time::Duration;

use crate::{Doing, Result};

/// HTTP/2 streams one connection may have open at once (an actor needs two or three).
pub(crate) const MAX_STREAMS_PER_CONNECTION: u32 = 16;

/// Connections one role's gRPC server holds open at once: an actor holds one or two and the
/// cluster overlay runs 32 actors; the rest is headroom for status clients and restarts.
pub(crate) const MAX_CONNECTIONS: usize = 512;

/// The largest header block a client may send (bearer token, gRPC metadata: well under 1 KiB).
const MAX_HEADER_LIST_BYTES: u32 = 16 * 1024;

/// Streams a client may open and reset before the server reads them (HTTP/2 "rapid reset").
const MAX_PENDING_RESETS: usize = 32;

/// The gRPC server both roles run: keepalive, and bounds on one connection's streams, headers
/// and resets (the number of connections is bounded where they are accepted).
pub(crate) fn grpc_server(
    tls: Option<tonic::transport::ServerTlsConfig>,
) -> Result<tonic::transport::Server> {
    let server = tonic::transport::Server::builder()
        .http2_keepalive_interval(Some(Duration::from_secs(10)))
        .http2_keepalive_timeout(Some(Duration::from_secs(20)))
        .max_concurrent_streams(Some(MAX_STREAMS_PER_CONNECTION))
        .http2_max_header_list_size(MAX_HEADER_LIST_BYTES)
        .http2_max_pending_accept_reset_streams(Some(MAX_PENDING_RESETS));
    Ok(match tls {
        Some(cfg) => server.tls_config(cfg).doing(|| "the TLS certificate or key".into())?,
        None => server,
    })
}

/// Refuses to serve beyond loopback with neither a token nor TLS, unless told `insecure`:
/// anyone who can reach the port could then push chunks or fetch the weights.
pub fn check_exposure(listen: &str, token: bool, tls: bool, insecure: bool) -> Result<()> {
    if token || tls || insecure || is_loopback(listen) {
        return Ok(());
    }
    Err(crate::ServiceError::Run(format!(
        "refusing to serve {listen} beyond loopback without a token or TLS: give the run's token \
         (--token-file or $LEGNAV_TOKEN), certificates (--tls-cert, --tls-key, --tls-ca), or \
         --insecure to serve anyone who can reach it"
    )))
}

/// Whether `listen` (`IP:PORT` or `localhost:PORT`) is reachable from this host only.
fn is_loopback(listen: &str) -> bool {
    match listen.parse::<std::net::SocketAddr>() {
        Ok(addr) => addr.ip().is_loopback(),
        Err(_) => listen.rsplit_once(':').is_some_and(|(host, _)| host.eq_ignore_ascii_case("localhost")),
    }
}

/// Set once this process's gRPC server listens: the learner's and orchestrator's readiness.
pub(crate) static SERVING: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

pub(crate) fn serving() -> crate::http::Readiness {
    Arc::new(|| SERVING.load(std::sync::atomic::Ordering::Relaxed))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_loopback_is_served_without_a_token_or_tls() {
        for local in ["127.0.0.1:50051", "127.0.0.1:0", "[::1]:50051", "localhost:50051"] {
            assert!(check_exposure(local, false, false, false).is_ok(), "{local}");
        }
        for exposed in ["0.0.0.0:50051", "[::]:50051", "10.1.2.3:50051", "learner:50051"] {
            let e = check_exposure(exposed, false, false, false).unwrap_err().to_string();
            assert!(e.contains(exposed) && e.contains("--insecure"), "{e}");
            assert!(check_exposure(exposed, true, false, false).is_ok(), "{exposed} with a token");
            assert!(check_exposure(exposed, false, true, false).is_ok(), "{exposed} with TLS");
            assert!(check_exposure(exposed, false, false, true).is_ok(), "{exposed} --insecure");
        }
    }
}
