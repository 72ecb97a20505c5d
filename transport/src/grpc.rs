//! The gRPC data plane: chunks on one client-streaming call per connection (one ack back per
//! chunk, one chunk in flight), weights by a unary call. Keepalive detects a dead peer on an
//! idle connection; connecting retries with exponential backoff up to a deadline.

use std::path::PathBuf;
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use legnav_proto::v1 as pb;
use legnav_proto::v1::learner_client::LearnerClient;
use tokio::runtime::Handle;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity, ServerTlsConfig};

use crate::auth::Credentials;
use crate::{DataPlane, TransportError, TransportKind, verify_weights};

/// A client channel that presents the run's token on every call.
pub type AuthChannel = tonic::service::interceptor::InterceptedService<Channel, Credentials>;

/// A process's TLS material: its own certificate and key (PEM), and the CA (PEM) its peers'
/// certificates must be signed by. A server with a CA requires client certificates (mutual
/// TLS); a client uses the CA to check the server and presents its own certificate.
#[derive(Clone, Debug, Default)]
pub struct TlsFiles {
    pub ca: Option<PathBuf>,
    pub cert: Option<PathBuf>,
    pub key: Option<PathBuf>,
}

fn read_pem(path: &PathBuf, what: &str) -> Result<Vec<u8>, TransportError> {
    let bytes = std::fs::read(path)
        .map_err(|e| TransportError::Tls(format!("reading the {what} {}: {e}", path.display())))?;
    if !bytes.starts_with(b"-----BEGIN") {
        return Err(TransportError::Tls(format!("{} is not a PEM file ({what})", path.display())));
    }
    Ok(bytes)
}

impl TlsFiles {
    pub fn is_empty(&self) -> bool {
        self.ca.is_none() && self.cert.is_none() && self.key.is_none()
    }

    fn identity(&self) -> Result<Option<Identity>, TransportError> {
        match (&self.cert, &self.key) {
            (Some(c), Some(k)) => {
                Ok(Some(Identity::from_pem(read_pem(c, "certificate")?, read_pem(k, "private key")?)))
            }
            (None, None) => Ok(None),
            _ => Err(TransportError::Tls("--tls-cert and --tls-key go together".into())),
        }
    }

    /// The server side, if any TLS is configured: needs a certificate and key; with a CA,
    /// clients must present a certificate it signed.
    pub fn server(&self) -> Result<Option<ServerTlsConfig>, TransportError> {
        if self.is_empty() {
            return Ok(None);
        }
        let identity = self
            .identity()?
            .ok_or_else(|| TransportError::Tls("a TLS server needs --tls-cert and --tls-key".into()))?;
        let mut cfg = ServerTlsConfig::new().identity(identity);
        if let Some(ca) = &self.ca {
            cfg = cfg.client_ca_root(Certificate::from_pem(read_pem(ca, "CA certificate")?));
        }
        Ok(Some(cfg))
    }

    /// The client side, if any TLS is configured: needs the CA; presents the certificate if
    /// one is given.
    pub fn client(&self) -> Result<Option<ClientTlsConfig>, TransportError> {
        if self.is_empty() {
            return Ok(None);
        }
        let ca = self
            .ca
            .as_ref()
            .ok_or_else(|| TransportError::Tls("a TLS client needs --tls-ca to check the server".into()))?;
        let mut cfg =
            ClientTlsConfig::new().ca_certificate(Certificate::from_pem(read_pem(ca, "CA certificate")?));
        if let Some(identity) = self.identity()? {
            cfg = cfg.identity(identity);
        }
        Ok(Some(cfg))
    }
}

static CLIENT_TLS: OnceLock<ClientTlsConfig> = OnceLock::new();

/// Sets the TLS every `https://` connection of this process uses (once, at start-up: a
/// process has one identity, whichever role it calls).
pub fn use_client_tls(cfg: ClientTlsConfig) {
    let _ = CLIENT_TLS.set(cfg);
}

/// Connects to `addr` (`http://host:port`, or `https://` with [`use_client_tls`]), retrying
/// with backoff (0.1 s doubling to 2 s) until `timeout` has passed.
pub async fn connect_channel(addr: &str, timeout: Duration) -> Result<Channel, TransportError> {
    let start = Instant::now();
    let mut backoff = Duration::from_millis(100);
    let mut endpoint = Endpoint::from_shared(addr.to_string())
        .map_err(|e| TransportError::Disconnected(format!("{addr} is not a valid address: {e}")))?
        .connect_timeout(Duration::from_secs(5))
        .http2_keep_alive_interval(Duration::from_secs(10))
        .keep_alive_timeout(Duration::from_secs(20))
        .keep_alive_while_idle(true);
    if addr.starts_with("https://") {
        let tls = CLIENT_TLS
            .get()
            .cloned()
            .ok_or_else(|| TransportError::Tls(format!("{addr} is https but no --tls-ca was given")))?;
        endpoint = endpoint.tls_config(tls).map_err(|e| TransportError::Tls(e.to_string()))?;
    }
    loop {
        match endpoint.connect().await {
            Ok(c) => return Ok(c),
            Err(e) if start.elapsed() < timeout => {
                tracing::debug!(error = %e, ?backoff, addr, "not reachable yet");
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(Duration::from_secs(2));
            }
            Err(e) => {
                return Err(TransportError::Disconnected(format!(
                    "could not reach {addr} within {} s: {e}",
                    timeout.as_secs()
                )));
            }
        }
    }
}

/// The server side of a listener: with TCP_NODELAY, because Nagle's algorithm holding the
/// small ack back until the peer's delayed ACK adds about 40 ms to every chunk's round trip
/// (measured with `legnav bench transport`).
pub fn incoming(listener: tokio::net::TcpListener) -> tonic::transport::server::TcpIncoming {
    tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true))
}

/// A learner client with the message-size limits both ends agree on and the run's token.
pub fn learner_client(channel: Channel, token: Option<&str>) -> LearnerClient<AuthChannel> {
    let max = legnav_proto::MAX_MESSAGE_BYTES;
    LearnerClient::with_interceptor(channel, Credentials::new(token))
        .max_decoding_message_size(max)
        .max_encoding_message_size(max)
}

pub struct GrpcDataPlane {
    runtime: Handle,
    actor_id: u32,
    client: LearnerClient<AuthChannel>,
    stream: Option<(tokio::sync::mpsc::Sender<pb::TrajectoryChunk>, tonic::Streaming<pb::ChunkAck>)>,
}

impl GrpcDataPlane {
    /// Connects to the learner at `addr`, presenting `token` on every call. Must not be
    /// called from inside `runtime`.
    pub fn connect(
        runtime: Handle,
        addr: &str,
        actor_id: u32,
        token: Option<&str>,
        connect_timeout: Duration,
    ) -> Result<Self, TransportError> {
        let channel = runtime.block_on(connect_channel(addr, connect_timeout))?;
        Ok(Self { runtime, actor_id, client: learner_client(channel, token), stream: None })
    }

    fn open_stream(&mut self) -> Result<(), TransportError> {
        let (tx, rx) = tokio::sync::mpsc::channel(2);
        let acks = self
            .runtime
            .block_on(self.client.push_trajectories(tokio_stream::wrappers::ReceiverStream::new(rx)))?
            .into_inner();
        self.stream = Some((tx, acks));
        Ok(())
    }
}

fn gone(status: tonic::Status) -> TransportError {
    match status.code() {
        tonic::Code::Unavailable | tonic::Code::Cancelled | tonic::Code::Unknown => {
            TransportError::Disconnected(status.message().to_string())
        }
        _ => TransportError::Rpc(status),
    }
}

impl DataPlane for GrpcDataPlane {
    fn push(&mut self, chunk: &pb::TrajectoryChunk) -> Result<pb::ChunkAck, TransportError> {
        if self.stream.is_none() {
            self.open_stream()?;
        }
        let Some((tx, acks)) = self.stream.as_mut() else {
            return Err(TransportError::Disconnected("no trajectory stream".into()));
        };
        let result = self.runtime.block_on(async {
            tx.send(chunk.clone())
                .await
                .map_err(|_| TransportError::Disconnected("the trajectory stream closed".into()))?;
            match acks.message().await {
                Ok(Some(ack)) => Ok(ack),
                Ok(None) => Err(TransportError::Disconnected("the learner closed the stream".into())),
                Err(status) => Err(gone(status)),
            }
        });
        if result.is_err() {
            // A stream that failed once is finished; the next push opens a new one.
            self.stream = None;
        }
        result
    }

    fn newer_weights(&mut self, have: u64) -> Result<Option<pb::Weights>, TransportError> {
        let request = pb::WeightsRequest { actor_id: self.actor_id, have_version: have };
        let w = self.runtime.block_on(self.client.get_weights(request)).map_err(gone)?.into_inner();
        if w.policy.is_empty() || w.version <= have {
            return Ok(None);
        }
        verify_weights(&w)?;
        Ok(Some(w))
    }

    fn kind(&self) -> TransportKind {
        TransportKind::Grpc
    }
}
