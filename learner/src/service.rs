//! The learner's gRPC service.

use std::pin::Pin;
use std::sync::mpsc::{SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use legnav_proto::chunk::{Expect, validate};
use legnav_proto::rate::PeerBuckets;
use legnav_proto::v1 as pb;
use legnav_proto::v1::learner_server::Learner;
use legnav_transport::{LearnerEndpoint, UNDECODABLE};
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

use crate::{Command, Shared, locked};

/// A `LearnerService` whose learner thread only counts what it inserts, for measuring and
/// testing transports without the networks (`legnav bench transport`, the conformance suite).
pub struct StandIn {
    pub service: LearnerService,
    pub shared: Arc<Mutex<Shared>>,
    /// Actors the service accepts chunks from.
    pub registered: Arc<Mutex<std::collections::BTreeSet<u32>>>,
    /// Transitions the stand-in learner thread took.
    pub inserted: Arc<std::sync::atomic::AtomicU64>,
}

impl StandIn {
    /// A fresh stand-in whose limiter never holds chunks back.
    pub fn new(expect: Expect) -> Self {
        let shared = Arc::new(Mutex::new(Shared::default()));
        locked(&shared).limiter = crate::RateLimiter::new(0.0, 0.0, u64::MAX);
        Self::sharing(expect, shared, Arc::default(), Arc::default())
    }

    /// Another service (a restarted learner) over the same counters and registry.
    pub fn sharing(
        expect: Expect,
        shared: Arc<Mutex<Shared>>,
        registered: Arc<Mutex<std::collections::BTreeSet<u32>>>,
        inserted: Arc<std::sync::atomic::AtomicU64>,
    ) -> Self {
        let (tx, rx) = std::sync::mpsc::sync_channel::<Command>(4);
        let (s, i) = (shared.clone(), inserted.clone());
        std::thread::spawn(move || {
            while let Ok(command) = rx.recv() {
                match command {
                    Command::Chunk(chunk, ack) => {
                        let n = (chunk.num_envs * chunk.steps) as u64;
                        i.fetch_add(n, std::sync::atomic::Ordering::SeqCst);
                        locked(&s).limiter.inserted(n);
                        let _ = ack.send(());
                    }
                    Command::Shutdown(reply) => {
                        let _ = reply.send(Ok(()));
                        return;
                    }
                }
            }
        });
        let r = registered.clone();
        let service = LearnerService {
            shared: shared.clone(),
            commands: tx,
            expect,
            max_policy_lag: u64::MAX,
            is_registered: Arc::new(move |id| r.lock().unwrap_or_else(|p| p.into_inner()).contains(&id)),
            registration_grace: Duration::ZERO,
            token: None,
            stopped: Arc::new(tokio::sync::Notify::new()),
            peer_limits: Default::default(),
        };
        Self { service, shared, registered, inserted }
    }

    /// Serves this stand-in on both data planes: gRPC on a free port of 127.0.0.1 (spawned on
    /// `rt`) and iceoryx2 under `prefix` with `key`. Returns the gRPC URL and the shared-memory
    /// server.
    pub fn serve_both(
        &self,
        rt: &tokio::runtime::Runtime,
        prefix: &str,
        key: legnav_transport::shm::ShmKey,
    ) -> Result<(String, legnav_transport::shm::ShmServer), legnav_transport::TransportError> {
        let listener = rt.block_on(tokio::net::TcpListener::bind("127.0.0.1:0")).map_err(|e| {
            legnav_transport::TransportError::Disconnected(format!("binding 127.0.0.1:0: {e}"))
        })?;
        let addr = listener
            .local_addr()
            .map_err(|e| legnav_transport::TransportError::Disconnected(e.to_string()))?;
        let max = legnav_proto::MAX_MESSAGE_BYTES;
        let grpc = pb::learner_server::LearnerServer::new(self.service.clone())
            .max_decoding_message_size(max)
            .max_encoding_message_size(max);
        rt.spawn(
            tonic::transport::Server::builder()
                .add_service(grpc)
                .serve_with_incoming(legnav_transport::grpc::incoming(listener)),
        );
        let shm =
            legnav_transport::shm::ShmServer::spawn(prefix, key, self.service.clone(), rt.handle().clone())?;
        Ok((format!("http://{addr}"), shm))
    }

    pub fn register(&self, actor: u32) {
        self.registered.lock().unwrap_or_else(|p| p.into_inner()).insert(actor);
    }

    /// Publishes `policy` as weights `version`, as the learner thread does.
    pub fn publish(&self, version: u64, policy: Vec<u8>) {
        let w = pb::Weights {
            version,
            algo: "sac".into(),
            model: "calf".into(),
            crc32: crc32fast::hash(&policy),
            policy: policy.into(),
        };
        let mut s = locked(&self.shared);
        s.weights = Some(Arc::new(w));
        s.weights_version = version;
    }
}

#[derive(Clone)]
pub struct LearnerService {
    pub shared: Arc<Mutex<Shared>>,
    pub commands: SyncSender<Command>,
    pub expect: Expect,
    pub max_policy_lag: u64,
    pub is_registered: Arc<dyn Fn(u32) -> bool + Send + Sync>,
    /// How long a chunk from an actor not (yet) known waits for the registry to learn of it:
    /// zero with the orchestrator in this process, a moment when the registry is a copy
    /// refreshed from an orchestrator elsewhere.
    pub registration_grace: Duration,
    pub token: Option<String>,
    /// Notified once the learner has written its final checkpoint on a shutdown request.
    pub stopped: Arc<tokio::sync::Notify>,
    /// Rate limits per peer address on weight fetches and trajectory streams.
    pub peer_limits: Arc<Mutex<PeerLimits>>,
}

/// Weight replies that carry the policy file (about 1 MB each) from one peer address: a burst of
/// this many (a host's actors starting at once), then this many per second. An actor fetches
/// the file once per published version.
pub const WEIGHT_FILE_BURST: f64 = 128.0;
pub const WEIGHT_FILES_PER_SECOND: f64 = 32.0;
/// Every weights call from one peer address. An actor asks once per chunk, and while the
/// version its last ack announced has not reached it, every millisecond for up to 2 s; 64
/// actors on one host stay well inside this, a client in a tight loop does not.
pub const WEIGHT_CALL_BURST: f64 = 4096.0;
pub const WEIGHT_CALLS_PER_SECOND: f64 = 2048.0;
/// Trajectory streams opened from one peer address (an actor opens one per connection).
pub const STREAM_BURST: f64 = 64.0;
pub const STREAMS_PER_SECOND: f64 = 4.0;

/// The learner's per-peer-address rate limits; a call beyond them is refused with
/// `RESOURCE_EXHAUSTED` and counted as `rate_limited`.
#[derive(Debug)]
pub struct PeerLimits {
    weight_files: PeerBuckets,
    weight_calls: PeerBuckets,
    streams: PeerBuckets,
}

impl Default for PeerLimits {
    fn default() -> Self {
        Self {
            weight_files: PeerBuckets::new(WEIGHT_FILE_BURST, WEIGHT_FILES_PER_SECOND),
            weight_calls: PeerBuckets::new(WEIGHT_CALL_BURST, WEIGHT_CALLS_PER_SECOND),
            streams: PeerBuckets::new(STREAM_BURST, STREAMS_PER_SECOND),
        }
    }
}

fn rejected(seq: u64, reason: String, version: u64) -> pb::ChunkAck {
    pb::ChunkAck { seq, accepted: false, reason, weights_version: version }
}

impl LearnerService {
    /// Takes one call of `peer` from `pick`'s buckets, or the refusal (counted, logged).
    fn admit<T>(
        &self,
        request: &Request<T>,
        pick: impl Fn(&mut PeerLimits) -> &mut PeerBuckets,
        what: &str,
    ) -> Result<(), Status> {
        let Some(peer) = request.remote_addr().map(|a| a.ip()) else {
            return Ok(());
        };
        let admitted = {
            let mut limits = locked(&self.peer_limits);
            pick(&mut limits).admit(peer)
        };
        if admitted {
            return Ok(());
        }
        locked(&self.shared).reject("rate_limited");
        tracing::warn!(%peer, "{what} from one address beyond its rate; refused");
        Err(Status::resource_exhausted(format!("{peer}: too many {what}")))
    }

    /// Validates, applies back-pressure, hands the chunk to the learner thread and waits until
    /// it is in replay.
    async fn ingest_chunk(self, chunk: pb::TrajectoryChunk) -> Result<pb::ChunkAck, Status> {
        let seq = chunk.seq;
        let version = locked(&self.shared).weights_version;
        let decoded = match validate(&chunk, &self.expect) {
            Ok(d) => d,
            Err(e) => {
                locked(&self.shared).reject(e.label());
                tracing::warn!(actor = chunk.actor_id, seq, reason = %e, "rejected a chunk");
                return Ok(rejected(seq, e.to_string(), version));
            }
        };
        let deadline = tokio::time::Instant::now() + self.registration_grace;
        while !(self.is_registered)(decoded.actor_id) && tokio::time::Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        if !(self.is_registered)(decoded.actor_id) {
            locked(&self.shared).reject("unknown_actor");
            tracing::warn!(actor = decoded.actor_id, "rejected a chunk from an unregistered actor");
            return Ok(rejected(seq, format!("actor {} is not registered", decoded.actor_id), version));
        }
        let lag = version.saturating_sub(decoded.weights_version);
        metrics::histogram!("legnav_policy_lag_versions").record(lag as f64);
        if lag > self.max_policy_lag {
            locked(&self.shared).reject("stale");
            return Ok(rejected(
                seq,
                format!("made by weights {} while the newest are {version}", decoded.weights_version),
                version,
            ));
        }
        loop {
            let (may, stopped) = {
                let s = locked(&self.shared);
                (s.limiter.may_insert(), s.stopped)
            };
            if stopped {
                return Err(Status::unavailable("the learner is shutting down"));
            }
            if may {
                break;
            }
            tokio::time::sleep(Duration::from_millis(2)).await;
        }
        let (tx, rx) = tokio::sync::oneshot::channel();
        let mut command = Command::Chunk(Box::new(decoded), tx);
        loop {
            match self.commands.try_send(command) {
                Ok(()) => break,
                Err(TrySendError::Full(c)) => {
                    command = c;
                    tokio::time::sleep(Duration::from_millis(1)).await;
                }
                Err(TrySendError::Disconnected(_)) => {
                    return Err(Status::unavailable("the learner has stopped"));
                }
            }
        }
        rx.await.map_err(|_| Status::unavailable("the learner stopped before inserting the chunk"))?;
        Ok(pb::ChunkAck {
            seq,
            accepted: true,
            reason: String::new(),
            weights_version: locked(&self.shared).weights_version,
        })
    }
}

impl LearnerEndpoint for LearnerService {
    fn ingest(
        &self,
        chunk: pb::TrajectoryChunk,
    ) -> impl Future<Output = Result<pb::ChunkAck, Status>> + Send + 'static {
        self.clone().ingest_chunk(chunk)
    }

    fn refuse(&self, reason: &'static str, detail: &str) {
        locked(&self.shared).reject(reason);
        tracing::warn!(reason, detail, "refused a message before decoding");
    }

    fn newest_weights(&self) -> Option<Arc<pb::Weights>> {
        locked(&self.shared).weights.clone()
    }
}

/// Consecutive rejected chunks after which a gRPC trajectory stream is closed.
pub const MAX_STRIKES: u32 = 8;

type AckStream = Pin<Box<dyn Stream<Item = Result<pb::ChunkAck, Status>> + Send>>;

#[tonic::async_trait]
impl Learner for LearnerService {
    type PushTrajectoriesStream = AckStream;

    async fn push_trajectories(
        &self,
        request: Request<Streaming<pb::TrajectoryChunk>>,
    ) -> Result<Response<Self::PushTrajectoriesStream>, Status> {
        self.admit(&request, |l| &mut l.streams, "trajectory streams")?;
        let mut inbound = request.into_inner();
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        let this = self.clone();
        tokio::spawn(async move {
            let mut strikes = 0u32;
            while let Some(message) = inbound.next().await {
                let reply = match message {
                    Ok(chunk) => match this.clone().ingest_chunk(chunk).await {
                        Ok(ack) if !ack.accepted => {
                            strikes += 1;
                            if strikes >= MAX_STRIKES {
                                // A client that only sends what it must not is cut off; the
                                // others' streams are untouched.
                                locked(&this.shared).reject("disconnected");
                                tracing::warn!(
                                    strikes,
                                    "closing a trajectory stream that sent only bad chunks"
                                );
                                let _ = tx.send(Ok(ack)).await;
                                let _ = tx
                                    .send(Err(Status::resource_exhausted(format!(
                                        "{strikes} rejected chunks in a row: disconnected"
                                    ))))
                                    .await;
                                break;
                            }
                            Ok(ack)
                        }
                        Ok(ack) => {
                            strikes = 0;
                            Ok(ack)
                        }
                        Err(status) => Err(status),
                    },
                    Err(status) => {
                        // Undecodable or oversize messages end the stream; the actor reconnects.
                        this.refuse(UNDECODABLE, status.message());
                        Err(status)
                    }
                };
                let failed = reply.is_err();
                if tx.send(reply).await.is_err() || failed {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))))
    }

    async fn get_weights(
        &self,
        request: Request<pb::WeightsRequest>,
    ) -> Result<Response<pb::Weights>, Status> {
        self.admit(&request, |l| &mut l.weight_calls, "weights calls")?;
        let have = request.get_ref().have_version;
        let (newer, version) = {
            let s = locked(&self.shared);
            (s.weights.as_ref().filter(|w| w.version > have).cloned(), s.weights_version)
        };
        match newer {
            Some(w) => {
                self.admit(&request, |l| &mut l.weight_files, "weight files")?;
                Ok(Response::new((*w).clone()))
            }
            None => Ok(Response::new(pb::Weights { version, ..Default::default() })),
        }
    }

    async fn get_stats(
        &self,
        _request: Request<pb::LearnerStatsRequest>,
    ) -> Result<Response<pb::LearnerStats>, Status> {
        Ok(Response::new(locked(&self.shared).stats()))
    }

    async fn shutdown(
        &self,
        request: Request<pb::ShutdownRequest>,
    ) -> Result<Response<pb::ShutdownReply>, Status> {
        if let Some(t) = &self.token
            && !legnav_proto::same_secret(request.get_ref().token.as_bytes(), t.as_bytes())
        {
            locked(&self.shared).reject("auth");
            return Err(Status::unauthenticated("wrong or missing run token"));
        }
        let (tx, rx) = tokio::sync::oneshot::channel();
        self.commands
            .try_send(Command::Shutdown(tx))
            .map_err(|_| Status::unavailable("the learner has stopped"))?;
        let result = rx.await.map_err(|_| Status::internal("the learner thread ended without replying"))?;
        self.stopped.notify_waiters();
        self.stopped.notify_one();
        match result {
            Ok(()) => Ok(Response::new(pb::ShutdownReply { checkpoint_written: true })),
            Err(e) => Err(Status::internal(format!("final checkpoint failed: {e}"))),
        }
    }
}
