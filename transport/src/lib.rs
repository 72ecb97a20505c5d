//! The data plane between actors and the learner, in two transports with one meaning:
//!
//! - [`grpc`]: a client-streaming gRPC call for chunks (one ack per chunk) and a unary call for
//!   weights, for actors on other hosts;
//! - [`shm`]: iceoryx2 shared memory on the same host: request-response for chunks (the
//!   response is the ack, so back-pressure works exactly as over gRPC) and publish-subscribe
//!   with a history of one for weights, so a late actor gets the newest version at once.
//!
//! Both carry the `legnav.v1` messages; over shared memory they travel as their protobuf
//! encoding written straight into the loaned sample. An actor sees a [`DataPlane`]; the
//! learner implements [`LearnerEndpoint`] once and serves it over both. The conformance suite
//! (`learner/tests/conformance.rs`) runs the same cases against both.
//!
//! The control plane (registration, heartbeats, episode reports, status) is always gRPC.
//! This crate knows messages and transports, nothing of learning or simulation.

pub mod auth;
pub mod grpc;
pub mod limits;
pub mod shm;

use std::future::Future;
use std::sync::Arc;

use legnav_proto::v1 as pb;

/// Which data plane an actor and the learner use.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum TransportKind {
    /// iceoryx2 shared memory (same host; the default of local runs).
    #[default]
    Shm,
    /// gRPC over TCP (any host).
    Grpc,
}

impl TransportKind {
    pub fn name(self) -> &'static str {
        match self {
            Self::Shm => "shm",
            Self::Grpc => "grpc",
        }
    }
}

impl std::str::FromStr for TransportKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "shm" => Ok(Self::Shm),
            "grpc" => Ok(Self::Grpc),
            other => Err(format!("unknown transport {other:?} (expected shm or grpc)")),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    /// The learner is gone (killed, restarted, unreachable); reconnecting may help.
    #[error("the learner is unreachable: {0}")]
    Disconnected(String),
    /// A reply that does not decode, or weights whose checksum does not match.
    #[error("bad reply from the learner: {0}")]
    BadReply(String),
    /// Shared-memory setup failed (names, segments, permissions).
    #[error("shared memory: {0}")]
    Shm(String),
    /// Certificates or keys that cannot be read or used.
    #[error("TLS: {0}")]
    Tls(String),
    #[error("{0}")]
    Rpc(#[from] tonic::Status),
}

/// What an actor needs from the learner, over whichever transport.
pub trait DataPlane {
    /// Sends one chunk and blocks until the learner acknowledges it (accepted, or rejected
    /// with a reason). The ack is withheld while the learner is behind its samples-per-insert
    /// target: that wait is the back-pressure that slows actors down.
    fn push(&mut self, chunk: &pb::TrajectoryChunk) -> Result<pb::ChunkAck, TransportError>;
    /// The newest weights if they are newer than `have` (checksum verified).
    fn newer_weights(&mut self, have: u64) -> Result<Option<pb::Weights>, TransportError>;
    fn kind(&self) -> TransportKind;
}

/// Why a message was refused before it reached validation (both transports count these).
pub const UNDECODABLE: &str = "malformed";
pub const OVERSIZE: &str = "oversize";
/// A shared-memory request without the run's key.
pub const UNAUTHENTICATED: &str = "unauthenticated";

/// What both servers call: the learner implements this once.
pub trait LearnerEndpoint: Clone + Send + Sync + 'static {
    /// Validates, waits while the limiter says the learner is behind, inserts; the ack.
    /// `Err` only when the learner is stopping. The future owns what it needs (servers spawn
    /// it as a task).
    fn ingest(
        &self,
        chunk: pb::TrajectoryChunk,
    ) -> impl Future<Output = Result<pb::ChunkAck, tonic::Status>> + Send + 'static;
    /// Counts (and logs) a message refused before decoding: [`UNDECODABLE`], [`OVERSIZE`] or
    /// [`UNAUTHENTICATED`].
    fn refuse(&self, reason: &'static str, detail: &str);
    /// The newest published weights, if any.
    fn newest_weights(&self) -> Option<Arc<pb::Weights>>;
}

/// Checks a weights message's checksum.
pub fn verify_weights(w: &pb::Weights) -> Result<(), TransportError> {
    let crc = crc32fast::hash(&w.policy);
    if crc != w.crc32 {
        return Err(TransportError::BadReply(format!(
            "weights version {}: checksum {crc:08x}, message says {:08x}",
            w.version, w.crc32
        )));
    }
    Ok(())
}
