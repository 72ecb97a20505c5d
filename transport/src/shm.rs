//! The iceoryx2 data plane for actors on the learner's host.
//!
//! Two services per run, named from the run's shared-memory prefix ([`service_prefix`]):
//! - `PREFIX/chunks`, request-response with `[u8]` slices both ways: the request is a
//!   `TrajectoryChunk` encoded straight into the loaned shared-memory sample, the response is
//!   the reply envelope ([`encode_reply`]): the `ChunkAck`, or an error when the learner is
//!   stopping. The server answers only once the chunk is in replay, so an actor waiting for
//!   its response is being held back exactly as a gRPC actor waiting for its ack.
//! - `PREFIX/weights`, publish-subscribe with `[u8]`, history 1, a buffer of 1 and safe
//!   overflow: the newest `Weights` message replaces older ones, and an actor that subscribes
//!   late is handed the current version on connection.
//!
//! Authentication: the run's [`ShmKey`] (32 random bytes the learner draws at start) leads every
//! request, and the server compares it in constant time before decoding anything; a request
//! without it is refused (reason `unauthenticated`, counted) and never reaches replay. Actors
//! learn the key only from the token-authenticated `Register` reply, so a process that cannot
//! present the run's token cannot feed the learner, although iceoryx2's service names are
//! visible to every process of the user. The weights service admits one publisher, which the
//! learner holds for its lifetime: nobody else can publish weights while it runs. (A process of
//! the same user that reads the actors' memory, or the run's token file, is beyond this: it
//! could read the key as well.)
//!
//! Every participant must open a service with identical settings or the open fails as
//! incompatible, so [`chunk_service`] and [`weights_service`] are the only places they are
//! written. Ports of `ipc::Service` are not `Send`: the server lives on its own thread and
//! reaches the async learner through a runtime handle. Nothing here busy-spins: idle loops
//! sleep with a backoff from 50 µs to 1–2 ms.
//!
//! Crash handling: a process killed with SIGKILL leaves its node's files and segments behind;
//! the server removes dead nodes' resources on start (and both sides do again while waiting),
//! so a restarted learner opens its services fresh and a waiting actor sees the dead server
//! disconnect instead of waiting forever.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use iceoryx2::config::Config;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use legnav_proto::v1 as pb;
use prost::Message;
use tokio::runtime::Handle;

use crate::{
    DataPlane, LearnerEndpoint, OVERSIZE, TransportError, TransportKind, UNAUTHENTICATED, UNDECODABLE,
    verify_weights,
};

/// At most this many actors per host share one learner's services (it sizes the segments,
/// which are sparse: only touched pages cost memory).
pub const MAX_ACTORS_PER_HOST: usize = 64;

/// How long an actor waits for the ack of a chunk the learner took: far beyond the longest
/// back-pressure wait of a healthy learner (it holds acks while it catches up on updates), so
/// that only a learner that stopped answering without dropping the request runs into it.
pub const ACK_DEADLINE: Duration = Duration::from_secs(120);

/// Bytes of the run's shared-memory key.
pub const SHM_KEY_BYTES: usize = 32;

/// The run's shared-memory key: leads every chunk request (module docs). Its `Debug` does not
/// print it.
#[derive(Clone, PartialEq, Eq)]
pub struct ShmKey([u8; SHM_KEY_BYTES]);

impl std::fmt::Debug for ShmKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ShmKey(<redacted>)")
    }
}

impl ShmKey {
    /// A fresh key from the kernel's random source.
    pub fn generate() -> Result<Self, TransportError> {
        legnav_proto::random_secret()
            .map(Self)
            .map_err(|e| shm_error("drawing the shared-memory key from /dev/urandom", e))
    }

    /// The key as it travels in `RegisterReply` and `LearnerStats`.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, TransportError> {
        let key: [u8; SHM_KEY_BYTES] = bytes.try_into().map_err(|_| {
            TransportError::BadReply(format!(
                "a shared-memory key of {} bytes (expected {SHM_KEY_BYTES}; a learner older than this actor?)",
                bytes.len()
            ))
        })?;
        Ok(Self(key))
    }

    pub fn as_bytes(&self) -> &[u8] {
        &self.0
    }

    /// Whether `request` starts with this key (constant time in the key's bytes).
    fn leads(&self, request: &[u8]) -> bool {
        request.len() >= SHM_KEY_BYTES && legnav_proto::same_secret(&request[..SHM_KEY_BYTES], &self.0)
    }
}

/// First request slice reserved per actor; segments grow by powers of two beyond it.
const INITIAL_CHUNK_BYTES: usize = 1 << 20;
const INITIAL_WEIGHTS_BYTES: usize = 4 << 20;

type ChunkService =
    iceoryx2::service::port_factory::request_response::PortFactory<ipc::Service, [u8], (), [u8], ()>;
type WeightsService = iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [u8], ()>;

fn shm_error(what: &str, e: impl std::fmt::Debug) -> TransportError {
    TransportError::Shm(format!("{what}: {e:?}"))
}

/// The services' name prefix for a run: `legnav/<run id>-<hash of the run directory>`, so two
/// runs with the same directory name (e.g. `run`) never share segments while a learner that
/// restarts in the same directory finds its actors' services again.
pub fn service_prefix(run_id: &str, run_dir: &std::path::Path) -> String {
    let dir = run_dir.canonicalize().unwrap_or_else(|_| run_dir.to_path_buf());
    let hash = crc32fast::hash(dir.as_os_str().as_encoded_bytes());
    let id: String = run_id
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' })
        .take(64)
        .collect();
    format!("legnav/{id}-{hash:08x}")
}

/// The environment variable that replaces iceoryx2's file prefix (`iox2_`) for every node,
/// service and segment this process opens. Processes with different prefixes do not see each
/// other at all, dead nodes included: a learner starting under one prefix cleans up only what
/// died under it. Every process of a run must share it (children inherit it).
pub const SHM_PREFIX_ENV: &str = "LEGNAV_SHM_PREFIX";

fn config() -> Result<Config, TransportError> {
    config_with_prefix(std::env::var_os(SHM_PREFIX_ENV).as_deref())
}

/// Where this process's [`SHM_PREFIX_ENV`] is set, the words that say so, for errors about a
/// learner not found: one started without it (or with another) cannot be seen from here.
fn prefix_hint() -> String {
    match std::env::var_os(SHM_PREFIX_ENV) {
        Some(prefix) => format!(" (under {SHM_PREFIX_ENV}={prefix:?}: the learner must have the same)"),
        None => String::new(),
    }
}

/// Built-in defaults, not a config file found by chance in the working directory or home,
/// with `prefix` (from [`SHM_PREFIX_ENV`]) as the file prefix where one is given.
fn config_with_prefix(prefix: Option<&std::ffi::OsStr>) -> Result<Config, TransportError> {
    let mut config = Config::default();
    if let Some(prefix) = prefix {
        config.global.prefix = FileName::new(prefix.as_encoded_bytes()).map_err(|e| {
            TransportError::Shm(format!(
                "{SHM_PREFIX_ENV}={prefix:?} is not a usable file-name prefix \
                 (non-empty, at most 255 bytes, no '/' or NUL): {e:?}"
            ))
        })?;
    }
    Ok(config)
}

fn node(name: &str) -> Result<Node<ipc::Service>, TransportError> {
    // iceoryx2's own warnings go to `tracing` (feature); errors only unless IOX2_LOG_LEVEL says.
    set_log_level_from_env_or(LogLevel::Error);
    let name = NodeName::new(name).map_err(|e| shm_error("node name", e))?;
    NodeBuilder::new()
        .name(&name)
        .config(&config()?)
        // Ctrl-C and SIGTERM belong to the process (its final checkpoint), not to iceoryx2.
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| shm_error("creating the node", e))
}

fn service_name(prefix: &str, leaf: &str) -> Result<ServiceName, TransportError> {
    ServiceName::new(&format!("{prefix}/{leaf}")).map_err(|e| shm_error("service name", e))
}

/// The chunk service, opened or created with the one set of settings every side uses.
pub fn chunk_service(node: &Node<ipc::Service>, prefix: &str) -> Result<ChunkService, TransportError> {
    node.service_builder(&service_name(prefix, "chunks")?)
        .request_response::<[u8], [u8]>()
        // Two servers: a restarted learner may meet its dead predecessor before cleanup.
        .max_servers(2)
        .max_clients(MAX_ACTORS_PER_HOST)
        .max_nodes(MAX_ACTORS_PER_HOST + 4)
        .max_active_requests_per_client(2)
        .max_response_buffer_size(2)
        .max_borrowed_responses_per_pending_response(1)
        .enable_safe_overflow_for_requests(false)
        .enable_safe_overflow_for_responses(false)
        .open_or_create()
        .map_err(|e| shm_error("opening the chunk service", e))
}

/// The weights service: newest value only, kept for late subscribers.
pub fn weights_service(node: &Node<ipc::Service>, prefix: &str) -> Result<WeightsService, TransportError> {
    node.service_builder(&service_name(prefix, "weights")?)
        .publish_subscribe::<[u8]>()
        // One publisher: the learner. A dead predecessor's is removed before it opens
        // (`remove_dead_nodes`), so a restart does not need a second slot.
        .max_publishers(1)
        .max_subscribers(MAX_ACTORS_PER_HOST)
        .max_nodes(MAX_ACTORS_PER_HOST + 4)
        .history_size(1)
        .subscriber_max_buffer_size(1)
        .subscriber_max_borrowed_samples(1)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| shm_error("opening the weights service", e))
}

/// Tag of the reply envelope's first byte.
const REPLY_ACK: u8 = 0;
const REPLY_ERROR: u8 = 1;

/// The server's answer to one request: the ack, or why the learner could not take the chunk
/// (it is stopping; the actor reconnects and sends it again, as after a gRPC error).
pub fn encode_reply(reply: &Result<pb::ChunkAck, String>) -> Vec<u8> {
    match reply {
        Ok(ack) => {
            let mut v = Vec::with_capacity(1 + ack.encoded_len());
            v.push(REPLY_ACK);
            ack.encode(&mut v).expect("a Vec grows as needed");
            v
        }
        Err(message) => {
            let mut v = vec![REPLY_ERROR];
            v.extend_from_slice(message.as_bytes());
            v
        }
    }
}

pub fn decode_reply(bytes: &[u8]) -> Result<pb::ChunkAck, TransportError> {
    match bytes.split_first() {
        Some((&REPLY_ACK, rest)) => {
            pb::ChunkAck::decode(rest).map_err(|e| TransportError::BadReply(format!("undecodable ack: {e}")))
        }
        Some((&REPLY_ERROR, rest)) => Err(TransportError::Disconnected(String::from_utf8_lossy(rest).into())),
        Some((tag, _)) => Err(TransportError::BadReply(format!("unknown reply tag {tag}"))),
        None => Err(TransportError::BadReply("empty reply".into())),
    }
}

/// An idle-loop sleep that starts short (a reply is usually close) and backs off to `max`.
struct Backoff {
    now: Duration,
    max: Duration,
}

impl Backoff {
    fn new(max: Duration) -> Self {
        Self { now: Duration::from_micros(50), max }
    }
    fn reset(&mut self) {
        self.now = Duration::from_micros(50);
    }
    fn sleep(&mut self) {
        std::thread::sleep(self.now);
        self.now = (self.now * 2).min(self.max);
    }
}

/// Removes the nodes (files, segments) of processes that died without cleaning up, as a
/// learner starting after a SIGKILL finds them; says how many.
fn remove_dead_nodes() -> Result<(), TransportError> {
    let mut dead = Vec::new();
    let listed = Node::<ipc::Service>::list(&config()?, |state| {
        if let NodeState::Dead(view) = state {
            dead.push(view);
        }
        CallbackProgression::Continue
    });
    if let Err(e) = listed {
        tracing::warn!(error = ?e, "could not list shared-memory nodes");
        return Ok(());
    }
    let found = dead.len();
    let removed = dead.into_iter().map(|v| v.try_remove_stale_resources()).filter(Result::is_ok).count();
    if found > 0 {
        tracing::info!(
            removed,
            failed = found - removed,
            "removed shared-memory resources of dead processes"
        );
    }
    Ok(())
}

/// The learner's shared-memory server thread.
pub struct ShmServer {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl ShmServer {
    /// Opens the run's services (removing what dead processes left behind) and serves them
    /// on a new thread until [`ShmServer::stop`]. `runtime` runs the endpoint's async ingest.
    pub fn spawn<E: LearnerEndpoint>(
        prefix: &str,
        key: ShmKey,
        endpoint: E,
        runtime: Handle,
    ) -> Result<Self, TransportError> {
        let stop = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready_rx) = std::sync::mpsc::sync_channel(1);
        let prefix = prefix.to_string();
        let flag = stop.clone();
        let thread = std::thread::Builder::new()
            .name("shm-server".into())
            .spawn(move || {
                let ports = ServerPorts::open(&prefix, key);
                match ports {
                    Ok(ports) => {
                        let _ = ready_tx.send(Ok(()));
                        ports.serve(&endpoint, &runtime, &flag);
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                    }
                }
            })
            .map_err(|e| shm_error("starting the server thread", e))?;
        match ready_rx.recv() {
            Ok(Ok(())) => Ok(Self { stop, thread: Some(thread) }),
            Ok(Err(e)) => {
                let _ = thread.join();
                Err(e)
            }
            Err(_) => Err(TransportError::Shm("the server thread ended during setup".into())),
        }
    }

    /// Stops serving: requests in flight are dropped (their actors see the disconnect).
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for ShmServer {
    fn drop(&mut self) {
        self.shutdown();
    }
}

struct ServerPorts {
    node: Node<ipc::Service>,
    key: ShmKey,
    // The factories keep the services open for the ports' lifetime.
    _chunks: ChunkService,
    _weights: WeightsService,
    server: iceoryx2::port::server::Server<ipc::Service, [u8], (), [u8], ()>,
    publisher: iceoryx2::port::publisher::Publisher<ipc::Service, [u8], ()>,
}

type Active = iceoryx2::active_request::ActiveRequest<ipc::Service, [u8], (), [u8], ()>;

impl ServerPorts {
    fn open(prefix: &str, key: ShmKey) -> Result<Self, TransportError> {
        remove_dead_nodes()?;
        let node = node(&format!("legnav-learner-{}", std::process::id()))?;
        let chunks = chunk_service(&node, prefix)?;
        let weights = weights_service(&node, prefix)?;
        let server = chunks
            .server_builder()
            .initial_max_slice_len(256)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| shm_error("creating the chunk server", e))?;
        let publisher = weights
            .publisher_builder()
            .initial_max_slice_len(INITIAL_WEIGHTS_BYTES)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(1)
            .create()
            .map_err(|e| shm_error("creating the weights publisher", e))?;
        tracing::info!(prefix, "shared-memory data plane open");
        Ok(Self { node, key, _chunks: chunks, _weights: weights, server, publisher })
    }

    fn respond(request: &Active, reply: &Result<pb::ChunkAck, String>) {
        let bytes = encode_reply(reply);
        let sent = request
            .loan_slice_uninit(bytes.len())
            .map_err(|e| format!("{e:?}"))
            .and_then(|r| r.write_from_slice(&bytes).send().map_err(|e| format!("{e:?}")));
        if let Err(e) = sent {
            tracing::warn!(error = %e, "could not answer a chunk request (the actor is gone?)");
        }
    }

    fn serve<E: LearnerEndpoint>(self, endpoint: &E, runtime: &Handle, stop: &AtomicBool) {
        type Ingest = tokio::task::JoinHandle<Result<pb::ChunkAck, tonic::Status>>;
        let mut in_flight: Vec<(Active, Ingest)> = Vec::new();
        let mut published = 0u64;
        let mut backoff = Backoff::new(Duration::from_millis(1));
        let mut last_maintenance = Instant::now();
        while !stop.load(Ordering::SeqCst) {
            let mut busy = false;
            loop {
                let request = match self.server.receive() {
                    Ok(Some(r)) => r,
                    Ok(None) => break,
                    Err(e) => {
                        tracing::warn!(error = ?e, "receiving a chunk request failed");
                        break;
                    }
                };
                busy = true;
                let bytes = request.payload();
                if !self.key.leads(bytes) {
                    endpoint.refuse(UNAUTHENTICATED, "a shared-memory request without the run's key");
                    Self::respond(&request, &Ok(rejected(0, "unauthenticated: not the run's key".into())));
                    continue;
                }
                let bytes = &bytes[SHM_KEY_BYTES..];
                if bytes.len() > legnav_proto::MAX_MESSAGE_BYTES {
                    let detail = format!("{} bytes, limit {}", bytes.len(), legnav_proto::MAX_MESSAGE_BYTES);
                    endpoint.refuse(OVERSIZE, &detail);
                    Self::respond(&request, &Ok(rejected(0, format!("message of {detail}"))));
                    continue;
                }
                match pb::TrajectoryChunk::decode(bytes) {
                    Ok(chunk) => {
                        let task = runtime.spawn(endpoint.ingest(chunk));
                        in_flight.push((request, task));
                    }
                    Err(e) => {
                        endpoint.refuse(UNDECODABLE, &e.to_string());
                        Self::respond(&request, &Ok(rejected(0, format!("undecodable chunk: {e}"))));
                    }
                }
            }
            let mut i = 0;
            while i < in_flight.len() {
                if !in_flight[i].1.is_finished() {
                    i += 1;
                    continue;
                }
                busy = true;
                let (request, task) = in_flight.swap_remove(i);
                let reply = match runtime.block_on(task) {
                    Ok(Ok(ack)) => Ok(ack),
                    Ok(Err(status)) => Err(status.message().to_string()),
                    Err(e) => Err(format!("the ingest task failed: {e}")),
                };
                Self::respond(&request, &reply);
            }
            if let Some(w) = endpoint.newest_weights()
                && w.version > published
            {
                busy = true;
                match self.publish(&w) {
                    Ok(()) => published = w.version,
                    Err(e) => tracing::warn!(error = %e, version = w.version, "publishing weights failed"),
                }
            }
            if last_maintenance.elapsed() > Duration::from_millis(100) {
                // Late subscribers get the history (the newest weights) on connection.
                let _ = self.publisher.update_connections();
                last_maintenance = Instant::now();
            }
            if busy {
                backoff.reset();
            } else {
                backoff.sleep();
            }
        }
        drop(in_flight);
        drop(self.node);
    }

    fn publish(&self, w: &pb::Weights) -> Result<(), TransportError> {
        let mut sample = self
            .publisher
            .loan_slice(w.encoded_len())
            .map_err(|e| shm_error("loaning a weights sample", e))?;
        // Encoded in place: the only copy of the blob is the one into shared memory.
        w.encode(&mut sample.payload_mut()).map_err(|e| shm_error("encoding weights", e))?;
        sample.send().map_err(|e| shm_error("sending weights", e))?;
        Ok(())
    }
}

fn rejected(seq: u64, reason: String) -> pb::ChunkAck {
    pb::ChunkAck { seq, accepted: false, reason, weights_version: 0 }
}

/// An actor's side of the shared-memory data plane.
pub struct ShmDataPlane {
    prefix: String,
    key: ShmKey,
    actor_id: u32,
    timeout: Duration,
    ports: Option<ClientPorts>,
}

struct ClientPorts {
    node: Node<ipc::Service>,
    _chunks: ChunkService,
    _weights: WeightsService,
    client: iceoryx2::port::client::Client<ipc::Service, [u8], (), [u8], ()>,
    subscriber: iceoryx2::port::subscriber::Subscriber<ipc::Service, [u8], ()>,
}

impl ClientPorts {
    fn open(prefix: &str, actor_id: u32) -> Result<Self, TransportError> {
        let node = node(&format!("legnav-actor-{actor_id}-{}", std::process::id()))?;
        let chunks = chunk_service(&node, prefix)?;
        let weights = weights_service(&node, prefix)?;
        let client = chunks
            .client_builder()
            .initial_max_slice_len(INITIAL_CHUNK_BYTES)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_active_requests(1)
            .create()
            .map_err(|e| shm_error("creating the chunk client", e))?;
        let subscriber = weights
            .subscriber_builder()
            .create()
            .map_err(|e| shm_error("creating the weights subscriber", e))?;
        Ok(Self { node, _chunks: chunks, _weights: weights, client, subscriber })
    }
}

impl ShmDataPlane {
    /// Opens the run's services as actor `actor_id`. `timeout` bounds how long a push waits
    /// for a server to appear (a learner that is starting or restarting).
    pub fn open(prefix: &str, key: ShmKey, actor_id: u32, timeout: Duration) -> Result<Self, TransportError> {
        let ports = ClientPorts::open(prefix, actor_id)?;
        Ok(Self { prefix: prefix.to_string(), key, actor_id, timeout, ports: Some(ports) })
    }

    fn ports(&mut self) -> Result<&mut ClientPorts, TransportError> {
        if self.ports.is_none() {
            self.ports = Some(ClientPorts::open(&self.prefix, self.actor_id)?);
        }
        self.ports.as_mut().ok_or_else(|| TransportError::Shm("ports".into()))
    }

    /// Sends raw bytes after the run's key as one request and waits for the reply: what
    /// [`DataPlane::push`] does with an encoded chunk (public so tests can send what no honest
    /// actor would).
    pub fn push_bytes(
        &mut self,
        len: usize,
        fill: impl Fn(&mut [u8]),
    ) -> Result<pb::ChunkAck, TransportError> {
        let key = self.key.clone();
        self.push_raw(SHM_KEY_BYTES + len, |request| {
            let (lead, rest) = request.split_at_mut(SHM_KEY_BYTES);
            lead.copy_from_slice(key.as_bytes());
            fill(rest);
        })
    }

    /// Sends exactly these bytes as one request, key or not (tests: a request without the key).
    pub fn push_raw(&mut self, len: usize, fill: impl Fn(&mut [u8])) -> Result<pb::ChunkAck, TransportError> {
        let timeout = self.timeout;
        let ports = self.ports()?;
        let start = Instant::now();
        let mut backoff = Backoff::new(Duration::from_millis(20));
        let pending = loop {
            let mut request =
                ports.client.loan_slice(len).map_err(|e| shm_error("loaning a request sample", e))?;
            fill(request.payload_mut());
            let pending = request.send().map_err(|e| shm_error("sending a chunk", e))?;
            if pending.number_of_server_connections() > 0 {
                break pending;
            }
            // Nobody received it: the learner is not (yet, or no longer) serving.
            drop(pending);
            if start.elapsed() > timeout {
                return Err(TransportError::Disconnected(format!(
                    "no learner served {} for {} s{}",
                    self.prefix,
                    timeout.as_secs(),
                    prefix_hint()
                )));
            }
            let _ = ports.node.try_cleanup_dead_nodes();
            let _ = ports.client.update_connections();
            backoff.sleep();
        };
        let node = &ports.node;
        let receive = || match pending.receive() {
            Ok(Some(response)) => Ok(Some(decode_reply(response.payload()))),
            Ok(None) => Ok(None),
            Err(e) => Err(TransportError::Disconnected(format!("receiving the ack: {e:?}"))),
        };
        let cleanup = || {
            // A learner killed with SIGKILL stays "connected" until its node is cleaned up.
            let _ = node.try_cleanup_dead_nodes();
        };
        wait_for_reply(|| pending.is_connected(), receive, cleanup, ACK_DEADLINE)?
    }
}

/// Waits for the reply to one request, at most `deadline`. `connected` says whether the server
/// still holds the request, `receive` looks for the reply, `maintenance` runs about once a second.
///
/// The state is read *before* each look: the server sends its reply and only then lets go of
/// the request, so a reply can land between a look and a state read. Read in this order,
/// "not connected" means every reply that will ever come is already there to be found.
fn wait_for_reply<R>(
    connected: impl Fn() -> bool,
    receive: impl Fn() -> Result<Option<R>, TransportError>,
    maintenance: impl Fn(),
    deadline: Duration,
) -> Result<R, TransportError> {
    let mut backoff = Backoff::new(Duration::from_millis(2));
    let start = Instant::now();
    let mut last_maintenance = start;
    loop {
        let still_connected = connected();
        if let Some(reply) = receive()? {
            return Ok(reply);
        }
        if !still_connected {
            return Err(TransportError::Disconnected("the learner dropped the request".into()));
        }
        if start.elapsed() > deadline {
            return Err(TransportError::Disconnected(format!(
                "no ack within {} s of a chunk the learner holds",
                deadline.as_secs()
            )));
        }
        if last_maintenance.elapsed() > Duration::from_secs(1) {
            maintenance();
            last_maintenance = Instant::now();
        }
        backoff.sleep();
    }
}

impl DataPlane for ShmDataPlane {
    fn push(&mut self, chunk: &pb::TrajectoryChunk) -> Result<pb::ChunkAck, TransportError> {
        let result = self.push_bytes(chunk.encoded_len(), |mut buf| {
            // The slice is exactly `encoded_len` long, so encoding cannot run out of room.
            let _ = chunk.encode(&mut buf);
        });
        if matches!(result, Err(TransportError::Disconnected(_))) {
            self.ports = None;
        }
        result
    }

    fn newer_weights(&mut self, have: u64) -> Result<Option<pb::Weights>, TransportError> {
        let ports = self.ports()?;
        let mut newest: Option<pb::Weights> = None;
        loop {
            match ports.subscriber.receive() {
                Ok(Some(sample)) => {
                    let w = pb::Weights::decode(sample.payload())
                        .map_err(|e| TransportError::BadReply(format!("undecodable weights: {e}")))?;
                    if w.version > newest.as_ref().map_or(have, |n| n.version) {
                        newest = Some(w);
                    }
                }
                Ok(None) => break,
                Err(e) => return Err(TransportError::Shm(format!("receiving weights: {e:?}"))),
            }
        }
        if let Some(w) = &newest {
            verify_weights(w)?;
        }
        Ok(newest)
    }

    fn kind(&self) -> TransportKind {
        TransportKind::Shm
    }
}

#[cfg(test)]
mod tests {
    use std::cell::Cell;

    use iceoryx2::node::NodeView;

    use super::*;

    /// A server that answers and lets go of the request while the client is between its look
    /// for the reply and its read of the connection state: the reply is still taken.
    #[test]
    fn a_reply_sent_just_before_the_server_lets_go_is_received() {
        let looks = Cell::new(0);
        let answered = Cell::new(false);
        let receive = || {
            looks.set(looks.get() + 1);
            if answered.get() {
                return Ok(Some("ack"));
            }
            // The server answers and finishes right after this (empty) look.
            answered.set(true);
            Ok(None)
        };
        let reply = wait_for_reply(|| !answered.get(), receive, || {}, ACK_DEADLINE);
        assert_eq!(reply.ok(), Some("ack"));
        assert_eq!(looks.get(), 2);
    }

    /// A server that lets go without answering is a disconnect, not a wait without end.
    #[test]
    fn a_request_dropped_without_a_reply_is_a_disconnect() {
        let looks = Cell::new(0);
        let receive = || {
            looks.set(looks.get() + 1);
            Ok(None::<()>)
        };
        let reply = wait_for_reply(|| looks.get() < 3, receive, || {}, ACK_DEADLINE);
        assert!(
            matches!(&reply, Err(TransportError::Disconnected(m)) if m.contains("dropped the request")),
            "{reply:?}"
        );
        assert_eq!(looks.get(), 4);
    }

    /// A server that keeps the request and never answers (a wedged learner) is a disconnect
    /// once the deadline passes: the actor reconnects instead of waiting for ever.
    #[test]
    fn an_ack_that_never_comes_ends_at_the_deadline() {
        let start = Instant::now();
        let reply = wait_for_reply(|| true, || Ok(None::<()>), || {}, Duration::from_millis(50));
        assert!(
            matches!(&reply, Err(TransportError::Disconnected(m)) if m.contains("no ack within")),
            "{reply:?}"
        );
        assert!(start.elapsed() >= Duration::from_millis(50));
    }

    /// The key leads a request or the request is refused; its `Debug` keeps it secret; a key
    /// of the wrong length from a reply is an error that says so.
    #[test]
    fn the_key_must_lead_the_request() {
        let key = ShmKey::generate().expect("a key from /dev/urandom");
        let other = ShmKey::generate().expect("a key from /dev/urandom");
        assert_ne!(key, other, "two draws of 256 bits");
        let mut request = key.as_bytes().to_vec();
        request.extend_from_slice(b"chunk");
        assert!(key.leads(&request));
        assert!(!other.leads(&request));
        assert!(!key.leads(&request[..SHM_KEY_BYTES - 1]), "a request shorter than the key");
        assert!(!key.leads(b"chunk"));
        assert_eq!(format!("{key:?}"), "ShmKey(<redacted>)");
        assert_eq!(ShmKey::from_bytes(key.as_bytes()).ok(), Some(key));
        let short = ShmKey::from_bytes(&[0; 16]);
        assert!(matches!(&short, Err(TransportError::BadReply(m)) if m.contains("16 bytes")), "{short:?}");
    }

    /// While a learner serves a run, no other process can publish weights on its service.
    #[test]
    fn the_learner_is_the_only_weights_publisher() {
        let prefix =
            service_prefix(&format!("one-publisher-{}", std::process::id()), std::path::Path::new("/"));
        let ports =
            ServerPorts::open(&prefix, ShmKey::generate().expect("a key")).expect("the learner's ports");
        let rogue = node("legnav-test-rogue").expect("a node");
        let weights = weights_service(&rogue, &prefix).expect("the service opens for subscribers");
        assert!(weights.publisher_builder().create().is_err(), "a second weights publisher was created");
        assert!(weights.subscriber_builder().create().is_ok(), "subscribers are still welcome");
        drop(ports);
    }

    /// A node made under one file prefix is invisible under another (so a learner cleans up only
    /// what died under its own prefix), and a prefix iceoryx2 cannot use is named, not accepted.
    #[test]
    fn the_prefix_separates_nodes_and_a_bad_one_is_named() {
        let mine = format!("legnav_prefix_test_{}_", std::process::id());
        let other = format!("{mine}other_");
        let config = config_with_prefix(Some(mine.as_ref())).unwrap();
        let name = NodeName::new("legnav-prefix-test").unwrap();
        let node = NodeBuilder::new().name(&name).config(&config).create::<ipc::Service>().unwrap();
        let listed = |config: &Config| {
            let mut names = Vec::new();
            Node::<ipc::Service>::list(config, |state| {
                if let NodeState::Alive(view) = state
                    && let Some(details) = view.details()
                {
                    names.push(details.name().to_string());
                }
                CallbackProgression::Continue
            })
            .unwrap();
            names
        };
        assert!(listed(&config).iter().any(|n| n == "legnav-prefix-test"));
        let elsewhere = config_with_prefix(Some(other.as_ref())).unwrap();
        assert!(!listed(&elsewhere).iter().any(|n| n == "legnav-prefix-test"));
        drop(node);
        for bad in ["", "a/b"] {
            let err = config_with_prefix(Some(bad.as_ref())).unwrap_err().to_string();
            assert!(err.contains(SHM_PREFIX_ENV), "{err}");
        }
        assert_eq!(config_with_prefix(None).unwrap().global.prefix, Config::default().global.prefix);
    }
}
