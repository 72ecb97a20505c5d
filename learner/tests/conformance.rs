//! The data-plane conformance suite: every case runs against the learner's gRPC server and its
//! iceoryx2 server at once (both serve one `LearnerService`), and both must give the same
//! answers. A stand-in learner thread inserts chunks by counting their transitions, so what is
//! tested is the transport and the service's handling, not the networks.

#![allow(clippy::unwrap_used)]

use std::sync::Mutex;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use legnav_learner::RateLimiter;
use legnav_learner::service::{LearnerService, StandIn};
use legnav_proto::chunk::{ChunkBuilder, Expect, Layout, ValueRanges};
use legnav_proto::v1 as pb;
use legnav_transport::grpc::GrpcDataPlane;
use legnav_transport::shm::{ShmDataPlane, ShmKey, ShmServer, service_prefix};
use legnav_transport::{DataPlane, TransportError, TransportKind};

const KINDS: [TransportKind; 2] = [TransportKind::Grpc, TransportKind::Shm];
const LAYOUT: Layout = Layout { observation_len: 662, global_len: 14, frame_len: 216 };

/// The layout, limits and value ranges the stand-in learner checks chunks against.
fn expect() -> Expect {
    let ranges = ValueRanges {
        observation: vec![[-1.0, 1.0]; LAYOUT.observation_len],
        action: [-1.0, 1.0],
        reward: [-100.0, 100.0],
    };
    Expect { layout: LAYOUT, action_len: 2, max_transitions: 1 << 16, ranges: Some(ranges.into()) }
}

struct Harness {
    rt: tokio::runtime::Runtime,
    stand_in: StandIn,
    grpc_addr: String,
    prefix: String,
    key: ShmKey,
    shm: Option<ShmServer>,
    _dir: tempfile::TempDir,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Harness {
    fn start() -> Self {
        let dir = tempfile::tempdir().unwrap();
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
        let stand_in = StandIn::new(expect());
        let prefix = service_prefix("conformance", dir.path());
        let key = ShmKey::generate().unwrap();
        let (grpc_addr, shm) = stand_in.serve_both(&rt, &prefix, key.clone()).unwrap();
        Self { rt, stand_in, grpc_addr, prefix, key, shm: Some(shm), _dir: dir }
    }

    fn client(&self, kind: TransportKind, actor: u32) -> Box<dyn DataPlane> {
        client(kind, self.rt.handle(), &self.grpc_addr, &self.prefix, &self.key, actor)
    }

    fn register(&self, actor: u32) {
        self.stand_in.register(actor);
    }

    fn publish(&self, version: u64) {
        self.stand_in.publish(version, format!("policy file of version {version}").into_bytes());
    }

    fn shared(&self) -> std::sync::MutexGuard<'_, legnav_learner::Shared> {
        lock(&self.stand_in.shared)
    }

    fn inserted(&self) -> u64 {
        self.stand_in.inserted.load(Ordering::SeqCst)
    }

    fn rejected(&self, reason: &str) -> u64 {
        self.shared().rejected.get(reason).copied().unwrap_or(0)
    }
}

fn client(
    kind: TransportKind,
    rt: &tokio::runtime::Handle,
    grpc_addr: &str,
    prefix: &str,
    key: &ShmKey,
    actor: u32,
) -> Box<dyn DataPlane> {
    match kind {
        TransportKind::Grpc => Box::new(
            GrpcDataPlane::connect(rt.clone(), grpc_addr, actor, None, Duration::from_secs(10)).unwrap(),
        ),
        TransportKind::Shm => {
            Box::new(ShmDataPlane::open(prefix, key.clone(), actor, Duration::from_secs(10)).unwrap())
        }
    }
}

/// A one-env, `steps`-step chunk of actor `actor`.
fn chunk(actor: u32, seq: u64, steps: usize) -> pb::TrajectoryChunk {
    let mut b = ChunkBuilder::new(LAYOUT, 2, 1, pb::FloatEncoding::F32);
    let obs = vec![0.5f32; LAYOUT.observation_len];
    b.start(&obs);
    for t in 0..steps {
        b.record(&[0.1, -0.2], &[t as f32], &[false], &[false], &obs, &obs);
    }
    b.finish(actor, seq, 0, 1, &[0])
}

#[test]
fn valid_chunks_are_acknowledged_once_inserted() {
    let h = Harness::start();
    for (k, kind) in KINDS.into_iter().enumerate() {
        let actor = k as u32;
        h.register(actor);
        let mut c = h.client(kind, actor);
        assert_eq!(c.kind(), kind);
        let before = h.inserted();
        for seq in 0..3 {
            let ack = c.push(&chunk(actor, seq, 4)).unwrap();
            assert!(ack.accepted, "{kind:?}: {}", ack.reason);
            assert_eq!(ack.seq, seq, "{kind:?}");
            // The ack comes only after the learner thread took the chunk.
            assert_eq!(h.inserted(), before + 4 * (seq + 1), "{kind:?}");
        }
    }
}

#[test]
fn bad_chunks_are_rejected_with_the_same_reasons_on_both() {
    let h = Harness::start();
    h.register(1);
    let good = chunk(1, 0, 2);
    let mut nan = good.rewards.to_vec();
    nan[..4].copy_from_slice(&f32::NAN.to_le_bytes());
    // Finite, but no simulator writes it: it made the critic's loss infinite.
    let mut huge = good.rewards.to_vec();
    huge[..4].copy_from_slice(&3e38f32.to_le_bytes());
    let bad = [
        ("version", pb::TrajectoryChunk { protocol_version: 7, ..good.clone() }),
        ("shape", pb::TrajectoryChunk { observation_len: 100, ..good.clone() }),
        ("non_finite", pb::TrajectoryChunk { rewards: nan.into(), ..good.clone() }),
        ("out_of_range", pb::TrajectoryChunk { rewards: huge.into(), ..good.clone() }),
        ("oversize", pb::TrajectoryChunk { num_envs: 5000, steps: 5000, ..good.clone() }),
        ("unknown_actor", pb::TrajectoryChunk { actor_id: 999, ..good.clone() }),
    ];
    let mut reasons: Vec<Vec<String>> = Vec::new();
    for kind in KINDS {
        let mut c = h.client(kind, 1);
        let mut r = Vec::new();
        for (_, chunk) in &bad {
            let ack = c.push(chunk).unwrap();
            assert!(!ack.accepted, "{kind:?} accepted a bad chunk");
            r.push(ack.reason);
        }
        // The same connection still carries good chunks.
        assert!(c.push(&good).unwrap().accepted, "{kind:?}");
        reasons.push(r);
    }
    assert_eq!(reasons[0], reasons[1], "the transports disagree on why");
    assert!(reasons[0][0].contains("protocol version"), "{}", reasons[0][0]);
    assert!(reasons[0][3].contains("outside [-100, 100]"), "{}", reasons[0][3]);
    assert!(reasons[0][5].contains("not registered"), "{}", reasons[0][5]);
    for (label, _) in &bad {
        assert_eq!(h.rejected(label), 2, "{label} counted once per transport");
    }
}

/// Bytes that are no protobuf message at all: refused and counted, and the server carries on.
#[test]
fn undecodable_messages_are_refused_and_counted() {
    let h = Harness::start();
    h.register(2);
    let garbage = [0xffu8; 64];
    let mut shm = ShmDataPlane::open(&h.prefix, h.key.clone(), 2, Duration::from_secs(10)).unwrap();
    let ack = shm.push_bytes(garbage.len(), |b| b.copy_from_slice(&garbage)).unwrap();
    assert!(!ack.accepted && ack.reason.contains("undecodable"), "{ack:?}");
    assert!(shm.push(&chunk(2, 1, 1)).unwrap().accepted);
    // Over gRPC the frame fails to decode inside tonic: the stream ends with an error.
    let status = h.rt.block_on(raw_grpc::push_bytes(&h.grpc_addr, garbage.to_vec()));
    assert!(status.is_err(), "gRPC accepted garbage");
    let mut grpc = h.client(TransportKind::Grpc, 2);
    assert!(grpc.push(&chunk(2, 2, 1)).unwrap().accepted);
    assert_eq!(h.rejected(legnav_transport::UNDECODABLE), 2);
}

#[test]
fn weights_newest_only_and_a_late_client_gets_them_at_once() {
    let h = Harness::start();
    for kind in KINDS {
        assert!(h.client(kind, 3).newer_weights(0).unwrap().is_none(), "{kind:?}: weights before any");
    }
    let mut early: Vec<_> = KINDS.iter().map(|&k| h.client(k, 3)).collect();
    h.publish(1);
    for c in &mut early {
        let w = poll_weights(c.as_mut(), 0).unwrap_or_else(|| panic!("{:?}: no weights", c.kind()));
        assert_eq!(w.version, 1);
        assert_eq!(&w.policy[..], b"policy file of version 1");
    }
    // Several versions while the clients do not look: one look later brings the newest only
    // (the shared-memory server republishes within a millisecond or so; 300 ms is ample).
    for v in 2..=6 {
        h.publish(v);
        std::thread::sleep(Duration::from_millis(5));
    }
    std::thread::sleep(Duration::from_millis(300));
    for c in &mut early {
        let w = c.newer_weights(1).unwrap().unwrap_or_else(|| panic!("{:?}: no new weights", c.kind()));
        assert_eq!(w.version, 6, "{:?}: only the newest counts", c.kind());
        assert!(c.newer_weights(6).unwrap().is_none(), "{:?}: up to date", c.kind());
    }
    for kind in KINDS {
        let mut late = h.client(kind, 4);
        let w = poll_weights(late.as_mut(), 0).unwrap_or_else(|| panic!("{kind:?}: late client saw nothing"));
        assert_eq!(w.version, 6, "{kind:?}");
    }
}

fn poll_weights(c: &mut dyn DataPlane, have: u64) -> Option<pb::Weights> {
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(5) {
        if let Some(w) = c.newer_weights(have).unwrap() {
            return Some(w);
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    None
}

/// While the limiter says the learner is behind, the ack is withheld; once it caught up the
/// ack comes. When the learner stops instead, the waiting actor is told so.
#[test]
fn back_pressure_withholds_the_ack_and_a_stopping_learner_says_so() {
    let h = Harness::start();
    h.register(5);
    for kind in KINDS {
        // Owes 10 updates, allows 1: inserting must wait.
        h.shared().limiter = RateLimiter { inserted: 10, ..RateLimiter::new(1.0, 0.0, 0) };
        let (tx, rx) = std::sync::mpsc::channel();
        let (handle, addr, prefix, key) =
            (h.rt.handle().clone(), h.grpc_addr.clone(), h.prefix.clone(), h.key.clone());
        let pusher = std::thread::spawn(move || {
            let mut c = client(kind, &handle, &addr, &prefix, &key, 5);
            for seq in 0..2 {
                let _ = tx.send(c.push(&chunk(5, seq, 1)));
            }
        });
        assert!(rx.recv_timeout(Duration::from_millis(500)).is_err(), "{kind:?}: the ack came while behind");
        h.shared().limiter.updates = 10;
        let ack = rx.recv_timeout(Duration::from_secs(5)).expect("no ack after catching up").unwrap();
        assert!(ack.accepted, "{kind:?}");
        // Behind again, then the learner stops: the second push fails instead of hanging.
        h.shared().limiter.updates = 0;
        std::thread::sleep(Duration::from_millis(200));
        h.shared().stopped = true;
        let second =
            rx.recv_timeout(Duration::from_secs(5)).expect("a stopping learner left the actor waiting");
        match second {
            Err(TransportError::Disconnected(m)) => assert!(m.contains("shutting down"), "{kind:?}: {m}"),
            other => panic!("{kind:?}: {other:?}"),
        }
        pusher.join().unwrap();
        let mut s = h.shared();
        s.stopped = false;
        s.limiter = RateLimiter::new(0.0, 0.0, u64::MAX);
    }
}

/// A shared-memory request that does not start with the run's key (none, or another run's) is
/// refused as `unauthenticated` before it is decoded, counted, and nothing reaches replay; the
/// same chunk behind the key is taken.
#[test]
fn shared_memory_requests_without_the_runs_key_are_refused() {
    let h = Harness::start();
    h.register(3);
    let honest = chunk(3, 0, 1);
    let encoded = prost::Message::encode_to_vec(&honest);
    let mut forger =
        ShmDataPlane::open(&h.prefix, ShmKey::generate().unwrap(), 3, Duration::from_secs(10)).unwrap();
    let ack = forger.push(&honest).unwrap();
    assert!(!ack.accepted && ack.reason.contains("unauthenticated"), "another key: {ack:?}");
    let ack = forger.push_raw(encoded.len(), |b| b.copy_from_slice(&encoded)).unwrap();
    assert!(!ack.accepted && ack.reason.contains("unauthenticated"), "no key: {ack:?}");
    assert_eq!(h.inserted(), 0, "a refused chunk reached replay");
    assert_eq!(h.rejected("unauthenticated"), 2);
    let mut actor = h.client(TransportKind::Shm, 3);
    assert!(actor.push(&honest).unwrap().accepted);
    assert_eq!(h.inserted(), 1);
}

/// A learner that goes away while an actor waits for its ack: the actor learns of it in
/// bounded time and, once a new server is up, reconnects and carries on.
#[test]
fn a_vanished_server_is_reported_and_a_new_one_reached() {
    let mut h = Harness::start();
    h.register(6);
    h.shared().limiter = RateLimiter { inserted: 10, ..RateLimiter::new(1.0, 0.0, 0) };
    let (tx, rx) = std::sync::mpsc::channel();
    let (prefix, key) = (h.prefix.clone(), h.key.clone());
    let pusher = std::thread::spawn(move || {
        let mut c = ShmDataPlane::open(&prefix, key, 6, Duration::from_secs(10)).unwrap();
        let _ = tx.send(c.push(&chunk(6, 0, 1)).map(|a| a.accepted));
        // Reconnects by itself on the next push.
        let _ = tx.send(c.push(&chunk(6, 1, 1)).map(|a| a.accepted));
    });
    std::thread::sleep(Duration::from_millis(300));
    if let Some(server) = h.shm.take() {
        server.stop();
    }
    let first = rx.recv_timeout(Duration::from_secs(5)).expect("the actor kept waiting on a stopped server");
    assert!(matches!(first, Err(TransportError::Disconnected(_))), "{first:?}");
    h.shared().limiter = RateLimiter::new(0.0, 0.0, u64::MAX);
    // A new server on the same services (a restarted learner).
    let service = restarted_service(&h);
    h.shm = Some(ShmServer::spawn(&h.prefix, h.key.clone(), service, h.rt.handle().clone()).unwrap());
    let second = rx.recv_timeout(Duration::from_secs(10)).expect("no answer from the new server");
    assert!(second.unwrap(), "the new server rejected the chunk");
    pusher.join().unwrap();
}

/// A client that asks for the whole policy file over and over gets a burst of them, then
/// `RESOURCE_EXHAUSTED` (counted as `rate_limited`), while an up-to-date actor's calls, which
/// carry no file, still pass; trajectory streams opened in a loop are refused likewise.
#[test]
fn weight_fetches_and_stream_openings_are_rate_limited_per_peer() {
    use legnav_learner::service::{STREAM_BURST, WEIGHT_CALL_BURST, WEIGHT_FILE_BURST};
    let h = Harness::start();
    h.publish(1);
    let mut client = h.rt.block_on(pb::learner_client::LearnerClient::connect(h.grpc_addr.clone())).unwrap();
    let ask = |have| pb::WeightsRequest { actor_id: 9, have_version: have };
    let (served, refused) = h.rt.block_on(async {
        let mut served = 0usize;
        loop {
            match client.get_weights(ask(0)).await {
                Ok(_) => served += 1,
                Err(status) => break (served, status),
            }
            assert!(served < 10 * WEIGHT_FILE_BURST as usize, "never refused");
        }
    });
    assert_eq!(refused.code(), tonic::Code::ResourceExhausted, "{refused:?}");
    // The burst, plus what refilled at 32/s while the loop ran.
    assert!(served >= WEIGHT_FILE_BURST as usize && served < 2 * WEIGHT_FILE_BURST as usize, "{served}");
    assert!(h.rt.block_on(client.get_weights(ask(1))).is_ok(), "an up-to-date call was refused");
    // Calls without a file have their own, larger allowance.
    let light = h.rt.block_on(async {
        let mut served = 0usize;
        loop {
            match client.get_weights(ask(1)).await {
                Ok(_) => served += 1,
                Err(status) => {
                    assert_eq!(status.code(), tonic::Code::ResourceExhausted, "{status:?}");
                    break served;
                }
            }
            assert!(served < 10 * WEIGHT_CALL_BURST as usize, "never refused");
        }
    });
    assert!(light >= WEIGHT_CALL_BURST as usize / 2, "{light}");

    let opened = h.rt.block_on(async {
        let mut opened = 0usize;
        loop {
            match client.push_trajectories(tokio_stream::empty()).await {
                Ok(_) => opened += 1,
                Err(status) => {
                    assert_eq!(status.code(), tonic::Code::ResourceExhausted, "{status:?}");
                    break opened;
                }
            }
            assert!(opened < 10 * STREAM_BURST as usize, "never refused");
        }
    });
    assert!(opened >= STREAM_BURST as usize && opened < STREAM_BURST as usize + 16, "{opened}");
    assert_eq!(h.rejected("rate_limited"), 3);
}

fn restarted_service(h: &Harness) -> LearnerService {
    let s = &h.stand_in;
    StandIn::sharing(expect(), s.shared.clone(), s.registered.clone(), s.inserted.clone()).service
}

/// A gRPC client that sends arbitrary bytes as a `TrajectoryChunk` frame.
mod raw_grpc {
    use bytes::{Buf, BufMut};
    use legnav_proto::v1 as pb;
    use prost::Message;
    use tonic::codec::{Codec, DecodeBuf, Decoder, EncodeBuf, Encoder};

    struct Raw;
    struct RawEncoder;
    struct AckDecoder;

    impl Encoder for RawEncoder {
        type Item = Vec<u8>;
        type Error = tonic::Status;
        fn encode(&mut self, item: Vec<u8>, dst: &mut EncodeBuf<'_>) -> Result<(), tonic::Status> {
            dst.put_slice(&item);
            Ok(())
        }
    }

    impl Decoder for AckDecoder {
        type Item = pb::ChunkAck;
        type Error = tonic::Status;
        fn decode(&mut self, src: &mut DecodeBuf<'_>) -> Result<Option<pb::ChunkAck>, tonic::Status> {
            let bytes = src.copy_to_bytes(src.remaining());
            pb::ChunkAck::decode(bytes).map(Some).map_err(|e| tonic::Status::internal(e.to_string()))
        }
    }

    impl Codec for Raw {
        type Encode = Vec<u8>;
        type Decode = pb::ChunkAck;
        type Encoder = RawEncoder;
        type Decoder = AckDecoder;
        fn encoder(&mut self) -> RawEncoder {
            RawEncoder
        }
        fn decoder(&mut self) -> AckDecoder {
            AckDecoder
        }
    }

    /// Streams one frame of `bytes` to `PushTrajectories`; the first reply or the error.
    pub async fn push_bytes(addr: &str, bytes: Vec<u8>) -> Result<pb::ChunkAck, tonic::Status> {
        let channel = tonic::transport::Endpoint::from_shared(addr.to_string())
            .map_err(|e| tonic::Status::internal(e.to_string()))?
            .connect()
            .await
            .map_err(|e| tonic::Status::unavailable(e.to_string()))?;
        let mut grpc = tonic::client::Grpc::new(channel);
        grpc.ready().await.map_err(|e| tonic::Status::unavailable(e.to_string()))?;
        let path =
            tonic::codegen::http::uri::PathAndQuery::from_static("/legnav.v1.Learner/PushTrajectories");
        let request = tonic::Request::new(tokio_stream::iter(vec![bytes]));
        let mut replies = grpc.streaming(request, path, Raw).await?.into_inner();
        match replies.message().await? {
            Some(ack) => Ok(ack),
            None => Err(tonic::Status::aborted("the stream ended without a reply")),
        }
    }
}
