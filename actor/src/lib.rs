//! An actor: a `VecEnv` of B environments, an inference copy of the newest policy, and a
//! client of the learner and the orchestrator. It acts for all envs in one batched pass
//! (CALF's token cache encodes only the newest frame), cuts the stream into chunks of T steps,
//! applies the newest weights between chunks and the newest curriculum settings at episode
//! resets, and reports every finished episode. Before the first weights arrive it acts
//! uniformly at random (the learner's warm-up).

use std::time::{Duration, Instant};

use legnav_policy::acting::{ActMode, Policy, TokenCache};
use legnav_proto::chunk::{ChunkBuilder, Layout};
use legnav_proto::v1 as pb;
use legnav_proto::v1::learner_client::LearnerClient;
use legnav_proto::v1::orchestrator_client::OrchestratorClient;
use legnav_sim::batch::BatchEnv;
use legnav_sim::reward::Outcome;
use legnav_sim::{EpisodeSettings, SimConfig, SimModel, VecEnv};
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;
use tonic::transport::{Channel, Endpoint};

#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    #[error("simulator: {0}")]
    Sim(#[from] legnav_sim::SimError),
    #[error("could not reach the learner at {addr} within {secs} s: {reason}")]
    Unreachable { addr: String, secs: u64, reason: String },
    #[error("{0}")]
    Rpc(#[from] tonic::Status),
    #[error("weights: {0}")]
    Weights(String),
    #[error("runtime: {0}")]
    Runtime(#[from] std::io::Error),
}

#[derive(Clone, Debug)]
pub struct ActorConfig {
    /// `http://host:port` of the learner (which also serves the orchestrator in local mode).
    pub learner: String,
    pub orchestrator: Option<String>,
    pub name: String,
    pub requested_id: Option<u32>,
    pub envs: usize,
    pub chunk_steps: usize,
    pub profile: String,
    pub token: String,
    /// Give up when the learner has been unreachable this long.
    pub connect_timeout: Duration,
    /// Stop after this many env steps (0: until the learner goes away).
    pub max_env_steps: u64,
}

fn outcome_to_proto(o: Outcome) -> pb::Outcome {
    match o {
        Outcome::Goal => pb::Outcome::Goal,
        Outcome::Obstacle => pb::Outcome::Obstacle,
        Outcome::Wall => pb::Outcome::Wall,
        Outcome::ActiveCollision => pb::Outcome::ActiveCollision,
        Outcome::PassiveCollision => pb::Outcome::PassiveCollision,
        Outcome::Timeout => pb::Outcome::Timeout,
    }
}

struct Clients {
    learner: LearnerClient<Channel>,
    orchestrator: OrchestratorClient<Channel>,
}

async fn connect(addr: &str, timeout: Duration) -> Result<Channel, ActorError> {
    let start = Instant::now();
    let mut backoff = Duration::from_millis(100);
    loop {
        let endpoint = Endpoint::from_shared(addr.to_string())
            .map_err(|e| ActorError::Unreachable { addr: addr.into(), secs: 0, reason: e.to_string() })?
            .connect_timeout(Duration::from_secs(5))
            .http2_keep_alive_interval(Duration::from_secs(10))
            .keep_alive_timeout(Duration::from_secs(20))
            .keep_alive_while_idle(true);
        match endpoint.connect().await {
            Ok(c) => return Ok(c),
            Err(e) if start.elapsed() < timeout => {
                tracing::debug!(error = %e, ?backoff, "learner not reachable yet");
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(Duration::from_secs(2));
            }
            Err(e) => {
                return Err(ActorError::Unreachable {
                    addr: addr.into(),
                    secs: timeout.as_secs(),
                    reason: e.to_string(),
                });
            }
        }
    }
}

async fn clients(cfg: &ActorConfig) -> Result<Clients, ActorError> {
    let channel = connect(&cfg.learner, cfg.connect_timeout).await?;
    let orchestrator = match &cfg.orchestrator {
        Some(a) => connect(a, cfg.connect_timeout).await?,
        None => channel.clone(),
    };
    let max = legnav_proto::MAX_MESSAGE_BYTES;
    Ok(Clients {
        learner: LearnerClient::new(channel).max_decoding_message_size(max).max_encoding_message_size(max),
        orchestrator: OrchestratorClient::new(orchestrator),
    })
}

fn settings_for(model: &SimModel, c: &pb::CurriculumState) -> Result<EpisodeSettings, ActorError> {
    let names: Vec<&str> = c.unlocked_scenarios.iter().map(String::as_str).collect();
    let names = if names.is_empty() { vec!["random"] } else { names };
    let mut s = model.settings_for(&names, c.max_goal_distance.clamp(0.5, 30.0))?;
    s.ghost_probability = c.ghost_probability.clamp(0.0, 1.0);
    Ok(s)
}

/// Runs until `max_env_steps` or until the learner is gone for longer than the timeout.
pub fn run(cfg: &ActorConfig) -> Result<u64, ActorError> {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
    let sim = SimConfig::profile(&cfg.profile)?;
    let model = SimModel::new(sim.clone())?;
    let frames = sim.observation.frames;
    let layout = Layout {
        observation_len: sim.observation_len(),
        global_len: 3 * frames + 5,
        frame_len: sim.lidar.rays,
    };
    let (o, n) = (layout.observation_len, cfg.envs);

    let mut actor_id = cfg.requested_id;
    let mut c = rt.block_on(clients(cfg))?;
    let register = |c: &mut Clients, id: Option<u32>| {
        rt.block_on(c.orchestrator.register(pb::RegisterRequest {
            protocol_version: legnav_proto::PROTOCOL_VERSION,
            name: cfg.name.clone(),
            requested_id: id.map_or(-1, i64::from),
            token: cfg.token.clone(),
        }))
        .map(|r| r.into_inner())
    };
    let reply = register(&mut c, actor_id)?;
    actor_id = Some(reply.actor_id);
    let id = reply.actor_id;
    let mut curriculum = reply.curriculum.unwrap_or_default();
    let env_seed = reply.run_seed ^ (u64::from(id) + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15);
    let mut venv = VecEnv::with_model(model.clone(), n, env_seed, settings_for(&model, &curriculum)?)?;
    venv.reset()?;
    tracing::info!(actor = id, envs = n, "actor started");

    let mut rng = Pcg64Mcg::seed_from_u64(env_seed ^ 0xac7);
    let mut policy: Option<Policy> = None;
    let mut weights_version = 0u64;
    let mut cache = TokenCache::default();
    let mut starts = vec![true; n];
    let mut builder = ChunkBuilder::new(layout, 2, n, pb::FloatEncoding::F32);
    let env_ids: Vec<u32> = (0..n as u32).collect();
    let mut returns = vec![0.0f32; n];
    let mut lengths = vec![0u32; n];
    let mut v_max: Vec<f32> = venv.envs().iter().map(|e| e.robot().v_max).collect();
    let mut scenario: Vec<String> = venv.envs().iter().map(|e| e.scenario_name().to_string()).collect();
    let mut seq = 0u64;
    let mut env_steps = 0u64;
    let started = Instant::now();
    let mut episodes = Vec::new();

    // Step buffers, reused: the observations acted on and the next ones (final ones at ends).
    let (mut obs, mut next) = (vec![0.0f32; n * o], vec![0.0f32; n * o]);
    // One outbound stream of chunks, one inbound stream of acks.
    let (mut chunk_tx, mut acks) = open_stream(&rt, &mut c)?;
    loop {
        // Newest weights, between chunks.
        match rt.block_on(
            c.learner.get_weights(pb::WeightsRequest { actor_id: id, have_version: weights_version }),
        ) {
            Ok(w) => {
                let w = w.into_inner();
                if !w.policy.is_empty() {
                    if crc32fast::hash(&w.policy) != w.crc32 {
                        return Err(ActorError::Weights(format!("version {}: checksum mismatch", w.version)));
                    }
                    let (_, p) =
                        legnav_policy::checkpoint::load_policy(&w.policy, &format!("weights v{}", w.version))
                            .map_err(|e| ActorError::Weights(e.to_string()))?;
                    policy = Some(p);
                    weights_version = w.version;
                    cache.invalidate();
                    tracing::debug!(actor = id, version = w.version, "new weights");
                }
            }
            Err(e) => tracing::warn!(error = %e, "weights request failed"),
        }
        builder.start(venv.observations());
        for _ in 0..cfg.chunk_steps {
            obs.copy_from_slice(venv.observations());
            let actions = match &policy {
                Some(p) => p.act_cached(&mut cache, &obs, &starts, ActMode::Stochastic, &mut rng),
                None => (0..2 * n).map(|_| rng.random_range(-1.0f32..1.0)).collect(),
            };
            venv.step_normalised(&actions)?;
            next.copy_from_slice(venv.observations());
            for i in 0..n {
                returns[i] += venv.rewards()[i];
                lengths[i] += 1;
                let ended = venv.terminated()[i] || venv.truncated()[i];
                starts[i] = ended;
                if ended {
                    next[i * o..(i + 1) * o].copy_from_slice(&venv.final_observations()[i * o..(i + 1) * o]);
                    if let Some(outcome) = venv.infos()[i].outcome {
                        episodes.push(pb::EpisodeReport {
                            env_id: i as u32,
                            outcome: outcome_to_proto(outcome) as i32,
                            scenario: scenario[i].clone(),
                            v_max: v_max[i],
                            length: lengths[i],
                            episode_return: returns[i],
                            curriculum_version: curriculum.version,
                        });
                    }
                    returns[i] = 0.0;
                    lengths[i] = 0;
                    v_max[i] = venv.envs()[i].robot().v_max;
                    scenario[i] = venv.envs()[i].scenario_name().to_string();
                }
            }
            builder.record(
                &actions,
                venv.rewards(),
                venv.terminated(),
                venv.truncated(),
                &next,
                venv.observations(),
            );
        }
        env_steps += (n * cfg.chunk_steps) as u64;
        metrics::counter!("legnav_actor_env_steps_total").increment((n * cfg.chunk_steps) as u64);
        metrics::gauge!("legnav_actor_weights_version").set(weights_version as f64);
        let chunk = builder.finish(id, seq, weights_version, curriculum.version, &env_ids);
        seq += 1;
        // Send and wait for the ack (one chunk in flight: the learner's back-pressure).
        let sent = rt.block_on(async {
            chunk_tx.send(chunk.clone()).await.map_err(|_| tonic::Status::unavailable("stream closed"))?;
            match acks.message().await? {
                Some(ack) => Ok(ack),
                None => Err(tonic::Status::unavailable("the learner closed the stream")),
            }
        });
        let ack = match sent {
            Ok(a) => a,
            Err(e) => {
                tracing::warn!(actor = id, error = %e, "lost the learner; reconnecting");
                c = rt.block_on(clients(cfg))?;
                register(&mut c, actor_id)?;
                (chunk_tx, acks) = open_stream(&rt, &mut c)?;
                // Resend the chunk the learner never acknowledged.
                rt.block_on(async {
                    chunk_tx.send(chunk).await.map_err(|_| tonic::Status::unavailable("stream closed"))?;
                    acks.message().await?.ok_or_else(|| tonic::Status::unavailable("stream closed"))
                })?
            }
        };
        if !ack.accepted {
            metrics::counter!("legnav_actor_chunks_rejected_total").increment(1);
            tracing::warn!(actor = id, seq = ack.seq, reason = %ack.reason, "chunk rejected");
        }
        let rate = env_steps as f64 / started.elapsed().as_secs_f64();
        let report = pb::EpisodeBatch {
            protocol_version: legnav_proto::PROTOCOL_VERSION,
            actor_id: id,
            episodes: std::mem::take(&mut episodes),
        };
        let state = rt.block_on(c.orchestrator.report_episodes(report))?.into_inner();
        let hb = pb::Heartbeat {
            actor_id: id,
            env_steps,
            weights_version,
            curriculum_version: state.version,
            env_steps_per_s: rate,
        };
        rt.block_on(c.orchestrator.send_heartbeat(hb))?;
        if state.version != curriculum.version {
            venv.set_settings(settings_for(&model, &state)?);
            tracing::info!(
                actor = id,
                version = state.version,
                goal_distance = state.max_goal_distance,
                "curriculum applied at the next resets"
            );
            curriculum = state;
        }
        if cfg.max_env_steps > 0 && env_steps >= cfg.max_env_steps {
            return Ok(env_steps);
        }
    }
}

type ChunkSender = tokio::sync::mpsc::Sender<pb::TrajectoryChunk>;

fn open_stream(
    rt: &tokio::runtime::Runtime,
    c: &mut Clients,
) -> Result<(ChunkSender, tonic::Streaming<pb::ChunkAck>), ActorError> {
    let (tx, rx) = tokio::sync::mpsc::channel(2);
    let acks = rt
        .block_on(c.learner.push_trajectories(tokio_stream::wrappers::ReceiverStream::new(rx)))?
        .into_inner();
    Ok((tx, acks))
}
