//! `legnav bench transport`: the data plane alone, iceoryx2 against gRPC on loopback.
//!
//! - **chunks**: C actor threads push chunks of B envs × T steps (the actor's real encoding of
//!   random observations) to a learner whose thread only counts (`StandIn`): chunks/s, MB/s
//!   and the push→ack round trip (which includes decoding and validation, as in the learner);
//! - **weights**: the learner publishes a blob of the given size every 20 ms to N subscriber
//!   threads that look for new weights the way actors do (polling, here every 0.5 ms): the
//!   delay from publication until each subscriber holds a verified copy.
//!
//! Clients are threads of this process; the bytes still cross the kernel's loopback (gRPC)
//! or shared memory (iceoryx2) exactly as between processes.

use std::sync::{Arc, Barrier};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use legnav_learner::service::StandIn;
use legnav_proto::chunk::{ChunkBuilder, Expect, Layout};
use legnav_proto::v1 as pb;
use legnav_transport::grpc::GrpcDataPlane;
use legnav_transport::shm::{ShmDataPlane, ShmKey, ShmServer, service_prefix};
use legnav_transport::{DataPlane, TransportKind};
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;
use serde::Serialize;

#[derive(Debug, Serialize)]
#[serde(untagged)]
pub enum TransportResult {
    Chunks {
        transport: &'static str,
        test: &'static str,
        clients: usize,
        envs: usize,
        steps: usize,
        chunk_bytes: usize,
        chunks_per_s: f64,
        mb_per_s: f64,
        p50_ms: f64,
        p99_ms: f64,
    },
    Weights {
        transport: &'static str,
        test: &'static str,
        subscribers: usize,
        blob_bytes: usize,
        versions: usize,
        p50_ms: f64,
        p99_ms: f64,
    },
}

#[derive(Debug, Serialize)]
pub struct TransportBench {
    pub bench: &'static str,
    pub results: Vec<TransportResult>,
}

pub struct TransportBenchOptions {
    pub transports: Vec<TransportKind>,
    pub clients: Vec<usize>,
    pub subscribers: Vec<usize>,
    pub envs: usize,
    pub steps: usize,
    pub weights_bytes: usize,
    pub seconds: f64,
}

const LAYOUT: Layout = Layout { observation_len: 662, global_len: 14, frame_len: 216 };

/// Servers of both kinds on one stand-in learner.
struct Servers {
    rt: tokio::runtime::Runtime,
    stand_in: StandIn,
    grpc_addr: String,
    prefix: String,
    key: ShmKey,
    _shm: ShmServer,
    _dir: tempfile::TempDir,
}

impl Servers {
    fn start(max_transitions: usize) -> Result<Self> {
        let dir = tempfile::tempdir()?;
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
        let stand_in = StandIn::new(Expect { layout: LAYOUT, action_len: 2, max_transitions, ranges: None });
        let prefix = service_prefix("bench-transport", dir.path());
        let key = ShmKey::generate()?;
        let (grpc_addr, shm) = stand_in.serve_both(&rt, &prefix, key.clone())?;
        Ok(Self { rt, stand_in, grpc_addr, prefix, key, _shm: shm, _dir: dir })
    }

    fn client(&self, kind: TransportKind, actor: u32) -> Result<Box<dyn DataPlane>> {
        connect(kind, self.rt.handle().clone(), &self.grpc_addr, &self.prefix, &self.key, actor)
    }
}

fn connect(
    kind: TransportKind,
    rt: tokio::runtime::Handle,
    grpc_addr: &str,
    prefix: &str,
    key: &ShmKey,
    actor: u32,
) -> Result<Box<dyn DataPlane>> {
    let timeout = Duration::from_secs(10);
    Ok(match kind {
        TransportKind::Grpc => Box::new(GrpcDataPlane::connect(rt, grpc_addr, actor, None, timeout)?),
        TransportKind::Shm => Box::new(ShmDataPlane::open(prefix, key.clone(), actor, timeout)?),
    })
}

/// A chunk as an actor makes it: random observations, `envs` × `steps`.
fn make_chunk(actor: u32, envs: usize, steps: usize, seed: u64) -> pb::TrajectoryChunk {
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    let o = LAYOUT.observation_len;
    let mut obs: Vec<f32> = (0..envs * o).map(|_| rng.random_range(0.0f32..1.0)).collect();
    let mut b = ChunkBuilder::new(LAYOUT, 2, envs, pb::FloatEncoding::F32);
    b.start(&obs);
    let actions = vec![0.1f32; 2 * envs];
    let rewards = vec![0.01f32; envs];
    let flags = vec![false; envs];
    for _ in 0..steps {
        for x in obs.iter_mut() {
            *x = (*x + 0.013) % 1.0;
        }
        b.record(&actions, &rewards, &flags, &flags, &obs, &obs);
    }
    b.finish(actor, 0, 0, 1, &(0..envs as u32).collect::<Vec<_>>())
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn chunks(
    s: &Servers,
    kind: TransportKind,
    clients: usize,
    o: &TransportBenchOptions,
) -> Result<TransportResult> {
    let template = make_chunk(0, o.envs, o.steps, 7);
    let chunk_bytes = prost::Message::encoded_len(&template);
    let barrier = Arc::new(Barrier::new(clients));
    let deadline = Duration::from_secs_f64(o.seconds);
    let mut threads = Vec::new();
    for c in 0..clients {
        let actor = 1000 + c as u32;
        s.stand_in.register(actor);
        let chunk = pb::TrajectoryChunk { actor_id: actor, ..template.clone() };
        let (rt, addr, prefix, key, barrier) =
            (s.rt.handle().clone(), s.grpc_addr.clone(), s.prefix.clone(), s.key.clone(), barrier.clone());
        threads.push(std::thread::spawn(move || -> Result<(Vec<f64>, f64)> {
            let mut plane = connect(kind, rt, &addr, &prefix, &key, actor)?;
            plane.push(&chunk)?; // connection set-up is not timed
            barrier.wait();
            let start = Instant::now();
            let mut latencies = Vec::new();
            while start.elapsed() < deadline {
                let t = Instant::now();
                let ack = plane.push(&chunk)?;
                if !ack.accepted {
                    bail!("the learner rejected a benchmark chunk: {}", ack.reason);
                }
                latencies.push(t.elapsed().as_secs_f64() * 1e3);
            }
            Ok((latencies, start.elapsed().as_secs_f64()))
        }));
    }
    let mut all = Vec::new();
    let mut rate = 0.0;
    for t in threads {
        let (lat, secs) = t.join().map_err(|_| anyhow::anyhow!("a client thread panicked"))??;
        rate += lat.len() as f64 / secs;
        all.extend(lat);
    }
    all.sort_by(f64::total_cmp);
    Ok(TransportResult::Chunks {
        transport: kind.name(),
        test: "chunks",
        clients,
        envs: o.envs,
        steps: o.steps,
        chunk_bytes,
        chunks_per_s: rate,
        mb_per_s: rate * chunk_bytes as f64 / 1e6,
        p50_ms: percentile(&all, 0.5),
        p99_ms: percentile(&all, 0.99),
    })
}

fn weights(
    s: &Servers,
    kind: TransportKind,
    subscribers: usize,
    o: &TransportBenchOptions,
) -> Result<TransportResult> {
    let versions = ((o.seconds / 0.02) as usize).clamp(10, 500);
    let mut rng = Pcg64Mcg::seed_from_u64(11);
    let blob: Vec<u8> = (0..o.weights_bytes).map(|_| rng.random()).collect();
    // Versions continue across runs of this stand-in so that no subscriber mistakes an old one.
    let base = s.stand_in.shared.lock().map_or(0, |g| g.weights_version);
    let published: Arc<std::sync::Mutex<Vec<Option<Instant>>>> =
        Arc::new(std::sync::Mutex::new(vec![None; versions + 1]));
    let ready = Arc::new(Barrier::new(subscribers + 1));
    let done = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut threads = Vec::new();
    for i in 0..subscribers {
        let (rt, addr, prefix, key) =
            (s.rt.handle().clone(), s.grpc_addr.clone(), s.prefix.clone(), s.key.clone());
        let (published, ready, done) = (published.clone(), ready.clone(), done.clone());
        threads.push(std::thread::spawn(move || -> Result<Vec<f64>> {
            let mut plane = connect(kind, rt, &addr, &prefix, &key, 2000 + i as u32)?;
            let mut have = base;
            // Take the current version first so only new ones are timed.
            while let Some(w) = plane.newer_weights(have)? {
                have = w.version;
            }
            ready.wait();
            let mut delays = Vec::new();
            while !done.load(std::sync::atomic::Ordering::SeqCst) {
                if let Some(w) = plane.newer_weights(have)? {
                    let seen = Instant::now();
                    have = w.version;
                    let k = (w.version - base) as usize;
                    let at = published.lock().ok().and_then(|p| p.get(k).copied().flatten());
                    if let Some(t) = at {
                        delays.push(seen.duration_since(t).as_secs_f64() * 1e3);
                    }
                } else {
                    std::thread::sleep(Duration::from_micros(500));
                }
            }
            Ok(delays)
        }));
    }
    ready.wait();
    for k in 1..=versions {
        if let Ok(mut p) = published.lock() {
            p[k] = Some(Instant::now());
        }
        s.stand_in.publish(base + k as u64, blob.clone());
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(200));
    done.store(true, std::sync::atomic::Ordering::SeqCst);
    let mut all = Vec::new();
    for t in threads {
        all.extend(t.join().map_err(|_| anyhow::anyhow!("a subscriber thread panicked"))??);
    }
    if all.is_empty() {
        bail!("{} subscribers received no weights", kind.name());
    }
    all.sort_by(f64::total_cmp);
    Ok(TransportResult::Weights {
        transport: kind.name(),
        test: "weights",
        subscribers,
        blob_bytes: o.weights_bytes,
        versions,
        p50_ms: percentile(&all, 0.5),
        p99_ms: percentile(&all, 0.99),
    })
}

pub fn run(o: &TransportBenchOptions) -> Result<TransportBench> {
    if o.envs == 0 || o.steps == 0 || o.clients.contains(&0) || o.subscribers.contains(&0) {
        bail!("--envs, --steps, --clients and --subscribers must be positive");
    }
    if o.transports.is_empty() {
        bail!("--transport needs one or more of shm, grpc");
    }
    let servers = Servers::start(o.envs * o.steps).context("starting the benchmark servers")?;
    // Check both paths once before timing anything.
    for &kind in &o.transports {
        servers.stand_in.register(999);
        let ack = servers.client(kind, 999)?.push(&make_chunk(999, 1, 1, 1))?;
        if !ack.accepted {
            bail!("{}: the learner rejected a chunk: {}", kind.name(), ack.reason);
        }
    }
    let mut results = Vec::new();
    for &kind in &o.transports {
        for &c in &o.clients {
            results.push(chunks(&servers, kind, c, o)?);
        }
        for &n in &o.subscribers {
            results.push(weights(&servers, kind, n, o)?);
        }
    }
    Ok(TransportBench { bench: "transport", results })
}
