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
use legnav_proto::v1::orchestrator_client::OrchestratorClient;
use legnav_sim::batch::BatchEnv;
use legnav_sim::config::{TerminalRewardOverrides, TerminalRewards};
use legnav_sim::reward::Outcome;
use legnav_sim::{EpisodeSettings, SimConfig, SimModel, VecEnv};
use legnav_transport::auth::Credentials;
use legnav_transport::grpc::{AuthChannel, GrpcDataPlane, connect_channel};
use legnav_transport::shm::{ShmDataPlane, ShmKey};
use legnav_transport::{DataPlane, TransportError, TransportKind};
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;

#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    #[error("simulator: {0}")]
    Sim(#[from] legnav_sim::SimError),
    #[error("{0}")]
    Transport(#[from] TransportError),
    #[error("{0}")]
    Rpc(#[from] tonic::Status),
    #[error("weights: {0}")]
    Weights(String),
    #[error(
        "the learner offers no shared-memory data plane (it is on another host, or serves gRPC only); use --transport grpc"
    )]
    NoSharedMemory,
    #[error("runtime: {0}")]
    Runtime(#[from] std::io::Error),
    #[error(
        "the run's terminal rewards changed while this actor was reconnecting (it registered under \
         {was:?}, the learner now hands out {now:?}); restart the actor to build its environments \
         with the new ones"
    )]
    TerminalRewardsChanged { was: Box<TerminalRewards>, now: Box<TerminalRewards> },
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
    /// The run's shared token, presented on every call (`None`: the run has none).
    pub token: Option<legnav_proto::Secret>,
    /// The data plane for chunks and weights; the control plane is always gRPC.
    pub transport: TransportKind,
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

async fn orchestrator_client(
    cfg: &ActorConfig,
    timeout: Duration,
) -> Result<OrchestratorClient<AuthChannel>, ActorError> {
    let addr = cfg.orchestrator.as_deref().unwrap_or(&cfg.learner);
    let channel = connect_channel(addr, timeout).await?;
    Ok(OrchestratorClient::with_interceptor(channel, Credentials::new(cfg.token.as_deref())))
}

/// The data plane the config asks for, as actor `id`, waiting up to `timeout` for the learner.
fn data_plane(
    cfg: &ActorConfig,
    rt: &tokio::runtime::Runtime,
    id: u32,
    reply: &pb::RegisterReply,
    timeout: Duration,
) -> Result<Box<dyn DataPlane>, ActorError> {
    Ok(match cfg.transport {
        TransportKind::Grpc => Box::new(GrpcDataPlane::connect(
            rt.handle().clone(),
            &cfg.learner,
            id,
            cfg.token.as_deref(),
            timeout,
        )?),
        TransportKind::Shm => {
            if reply.shm_prefix.is_empty() {
                return Err(ActorError::NoSharedMemory);
            }
            let key = ShmKey::from_bytes(&reply.shm_key)?;
            Box::new(ShmDataPlane::open(&reply.shm_prefix, key, id, timeout)?)
        }
    })
}

/// Whether reconnecting and trying again may cure `error`: the learner or the orchestrator
/// went away (killed, restarted, rescheduled, a link down), forgot this actor
/// (`PERMISSION_DENIED`: a restarted orchestrator reached over a channel that reconnected by
/// itself; registering again cures it), or cut it off for a while (`RESOURCE_EXHAUSTED`: its
/// call rate, or a stream closed after rejected chunks). A refusal (a wrong token, another
/// protocol version, a bad message) does not go away by trying again.
fn is_transient(error: &ActorError) -> bool {
    let code = match error {
        ActorError::Transport(TransportError::Disconnected(_)) => return true,
        ActorError::Transport(TransportError::Rpc(status)) | ActorError::Rpc(status) => status.code(),
        _ => return false,
    };
    matches!(
        code,
        tonic::Code::Unavailable
            | tonic::Code::Cancelled
            | tonic::Code::Unknown
            | tonic::Code::PermissionDenied
            | tonic::Code::ResourceExhausted
    )
}

/// The actor's connections: the orchestrator's client and the data plane to the learner, both
/// rebuilt (re-registering under the same id) when either is lost.
struct Link<'a> {
    cfg: &'a ActorConfig,
    rt: &'a tokio::runtime::Runtime,
    id: u32,
    orchestrator: OrchestratorClient<AuthChannel>,
    data: Box<dyn DataPlane>,
    /// The actor's profile, to read each registration's terminal rewards against.
    profile: &'a SimConfig,
    /// The terminal rewards the environments were built with, from the first registration.
    terminal_rewards: TerminalRewards,
}

impl<'a> Link<'a> {
    /// Registers (under the requested id, if any) and opens the data plane; also returns the
    /// simulator configuration the registration sets (the profile under the run's rewards).
    fn open(
        cfg: &'a ActorConfig,
        rt: &'a tokio::runtime::Runtime,
        profile: &'a SimConfig,
    ) -> Result<(Self, pb::RegisterReply, SimConfig), ActorError> {
        let mut orchestrator = rt.block_on(orchestrator_client(cfg, cfg.connect_timeout))?;
        let reply = register(rt, cfg, &mut orchestrator, cfg.requested_id)?;
        let sim = rewarded(profile, &reply)?;
        let data = data_plane(cfg, rt, reply.actor_id, &reply, cfg.connect_timeout)?;
        let terminal_rewards = sim.reward.terminal.clone();
        let link = Self { cfg, rt, id: reply.actor_id, orchestrator, data, profile, terminal_rewards };
        Ok((link, reply, sim))
    }

    /// Connects, registers under this actor's id and opens the data plane, waiting for the
    /// learner until `deadline`. A learner that now hands out other terminal rewards (its
    /// preset edited before a restart) is refused: the environments keep the rewards they
    /// were built with, and their transitions would silently train the run on the old ones.
    fn reconnect(&mut self, deadline: Instant) -> Result<(), ActorError> {
        let left = || deadline.saturating_duration_since(Instant::now());
        let mut orchestrator = self.rt.block_on(orchestrator_client(self.cfg, left()))?;
        let reply = register(self.rt, self.cfg, &mut orchestrator, Some(self.id))?;
        same_terminal_rewards(&self.terminal_rewards, &rewarded(self.profile, &reply)?.reward.terminal)?;
        self.data = data_plane(self.cfg, self.rt, self.id, &reply, left())?;
        self.orchestrator = orchestrator;
        Ok(())
    }

    /// `call` until it succeeds, reconnecting after each failure that reconnecting may cure,
    /// for as long as the connection timeout allows from the first failure. Whichever call the
    /// learner's restart interrupts (a push, an episode report, a heartbeat, the registration
    /// of the reconnection itself), the actor carries on.
    fn retrying<T>(
        &mut self,
        what: &str,
        mut call: impl FnMut(&mut Self) -> Result<T, ActorError>,
    ) -> Result<T, ActorError> {
        // The first failure's time plus the connection timeout.
        let mut give_up_at: Option<Instant> = None;
        let mut pause = Duration::from_millis(100);
        let mut back_off = || {
            std::thread::sleep(pause);
            pause = (pause * 2).min(Duration::from_secs(2));
        };
        loop {
            let error = match call(self) {
                Ok(value) => {
                    if give_up_at.is_some() {
                        tracing::info!(actor = self.id, "reconnected");
                    }
                    return Ok(value);
                }
                Err(e) if is_transient(&e) => e,
                Err(e) => return Err(e),
            };
            let deadline = match give_up_at {
                Some(deadline) => {
                    // Failed again on a fresh link (an old learner still shutting down, say).
                    back_off();
                    deadline
                }
                None => *give_up_at.insert(Instant::now() + self.cfg.connect_timeout),
            };
            if Instant::now() > deadline {
                return Err(error);
            }
            tracing::warn!(actor = self.id, error = %error, "{what} failed; reconnecting");
            metrics::counter!("legnav_actor_reconnects_total").increment(1);
            loop {
                match self.reconnect(deadline) {
                    Ok(()) => break,
                    Err(e) if is_transient(&e) && Instant::now() <= deadline => {
                        tracing::debug!(actor = self.id, error = %e, "reconnecting failed; trying again");
                        back_off();
                    }
                    Err(e) => return Err(e),
                }
            }
        }
    }
}

fn register(
    rt: &tokio::runtime::Runtime,
    cfg: &ActorConfig,
    orchestrator: &mut OrchestratorClient<AuthChannel>,
    id: Option<u32>,
) -> Result<pb::RegisterReply, ActorError> {
    let request = pb::RegisterRequest {
        protocol_version: legnav_proto::PROTOCOL_VERSION,
        name: cfg.name.clone(),
        requested_id: id.map_or(-1, i64::from),
        token: cfg.token.as_deref().unwrap_or_default().to_string(),
    };
    Ok(rt.block_on(orchestrator.register(request))?.into_inner())
}

/// The terminal rewards a registration reply hands out, as overrides of the profile's (their
/// values are checked when they are set).
fn terminal_rewards_from(message: Option<&pb::TerminalRewards>) -> TerminalRewardOverrides {
    message.map_or_else(TerminalRewardOverrides::default, |t| TerminalRewardOverrides {
        goal: t.goal,
        obstacle: t.obstacle,
        wall: t.wall,
        active: t.active,
        passive: t.passive,
        timeout: t.timeout,
    })
}

/// `profile` under the terminal rewards a registration reply hands out.
fn rewarded(profile: &SimConfig, reply: &pb::RegisterReply) -> Result<SimConfig, ActorError> {
    Ok(profile.clone().with_terminal_rewards(&terminal_rewards_from(reply.terminal_rewards.as_ref()))?)
}

/// The rewards a later registration hands out are those the environments were built with
/// (by value: an override equal to the profile's own reads the same as none).
fn same_terminal_rewards(was: &TerminalRewards, now: &TerminalRewards) -> Result<(), ActorError> {
    if was == now {
        return Ok(());
    }
    Err(ActorError::TerminalRewardsChanged { was: Box::new(was.clone()), now: Box::new(now.clone()) })
}

fn settings_for(model: &SimModel, c: &pb::CurriculumState) -> Result<EpisodeSettings, ActorError> {
    let names: Vec<&str> = c.unlocked_scenarios.iter().map(String::as_str).collect();
    let names = if names.is_empty() { vec!["random"] } else { names };
    let mut s = model.settings_for(&names, c.max_goal_distance.clamp(0.5, 30.0))?;
    s.ghost_probability = c.ghost_probability.clamp(0.0, 1.0);
    Ok(s)
}

static READY: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Whether this process's actor is registered and has had a chunk acknowledged (its
/// readiness probe).
pub fn is_ready() -> bool {
    READY.load(std::sync::atomic::Ordering::Relaxed)
}

/// Runs until `max_env_steps` or until the learner is gone for longer than the timeout.
pub fn run(cfg: &ActorConfig) -> Result<u64, ActorError> {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
    // A profile this binary does not know fails before anything is sent to the learner.
    let profile = SimConfig::profile(&cfg.profile)?;
    // The run's rewards come with the registration, so that the preset, not each actor's
    // command line, says how every actor is rewarded.
    let (mut link, reply, sim) = Link::open(cfg, &rt, &profile)?;
    let model = SimModel::new(sim.clone())?;
    let layout = Layout {
        observation_len: sim.observation_len(),
        global_len: sim.global_len(),
        frame_len: sim.lidar.rays,
    };
    let (o, n) = (layout.observation_len, cfg.envs);
    let id = link.id;
    let mut curriculum = reply.curriculum.unwrap_or_default();
    let (env_seed, act_seed) = legnav_policy::trainer::actor_seeds(reply.run_seed, id);
    let mut venv = VecEnv::with_model(model.clone(), n, env_seed, settings_for(&model, &curriculum)?)?;
    venv.reset()?;
    tracing::info!(
        actor = id,
        envs = n,
        transport = link.data.kind().name(),
        goal_distance = curriculum.max_goal_distance,
        ghost_probability = curriculum.ghost_probability,
        scenarios = curriculum.unlocked_scenarios.len(),
        terminal_rewards = ?sim.reward.terminal,
        "actor started"
    );

    let mut rng = Pcg64Mcg::seed_from_u64(act_seed);
    let mut policy: Option<Policy> = None;
    let mut weights_version = 0u64;
    // The newest version a learner's ack has named.
    let mut announced = 0u64;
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
    loop {
        // Newest weights, between chunks: at least the version the last ack announced (over
        // shared memory the publication may trail the ack by a moment).
        let deadline = Instant::now() + Duration::from_secs(2);
        loop {
            match link.data.newer_weights(weights_version) {
                Ok(Some(w)) => {
                    let (_, p) = legnav_policy::policy_file::load_policy(
                        &w.policy,
                        &format!("weights v{}", w.version),
                    )
                    .map_err(|e| ActorError::Weights(e.to_string()))?;
                    check_layout(&p, w.version, o, 2)?;
                    policy = Some(p);
                    weights_version = w.version;
                    cache.invalidate();
                    tracing::debug!(actor = id, version = w.version, "new weights");
                }
                Ok(None) => {}
                Err(e) => {
                    tracing::warn!(error = %e, "weights request failed");
                    break;
                }
            }
            if weights_version >= announced || Instant::now() > deadline {
                break;
            }
            std::thread::sleep(Duration::from_millis(1));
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
        // Send and wait for the ack (one chunk in flight: the learner's back-pressure); after
        // a reconnection the chunk the learner never acknowledged is sent again.
        let ack = link.retrying("sending a chunk", |l| Ok(l.data.push(&chunk)?))?;
        announced = announced.max(ack.weights_version);
        READY.store(true, std::sync::atomic::Ordering::Relaxed);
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
        // An orchestrator of its own may be rescheduled: the link finds it again, rejoins
        // under the same id, and the episodes are handed in once more.
        let state = link.retrying("reporting episodes", |l| {
            Ok(rt.block_on(l.orchestrator.report_episodes(report.clone()))?.into_inner())
        })?;
        let hb = pb::Heartbeat {
            actor_id: id,
            env_steps,
            weights_version,
            curriculum_version: state.version,
            env_steps_per_s: rate,
        };
        link.retrying("sending a heartbeat", |l| Ok(rt.block_on(l.orchestrator.send_heartbeat(hb))?))?;
        if state.version != curriculum.version {
            venv.set_settings(settings_for(&model, &state)?);
            tracing::info!(
                actor = id,
                version = state.version,
                goal_distance = state.max_goal_distance,
                ghost_probability = state.ghost_probability,
                scenarios = state.unlocked_scenarios.len(),
                "curriculum applied at the next resets"
            );
            curriculum = state;
        }
        if cfg.max_env_steps > 0 && env_steps >= cfg.max_env_steps {
            return Ok(env_steps);
        }
    }
}

/// Weights for the observations this actor's simulator writes and the actions it takes, or an
/// error naming both layouts (acting on others would read past the rows or mean nothing).
fn check_layout(
    policy: &legnav_policy::acting::Policy,
    version: u64,
    observation_len: usize,
    action_len: usize,
) -> Result<(), ActorError> {
    if policy.observation_len() == observation_len && policy.action_len() == action_len {
        return Ok(());
    }
    Err(ActorError::Weights(format!(
        "weights v{version} read {} observation values and write {} actions; this actor's \
         simulator makes {observation_len} and takes {action_len}",
        policy.observation_len(),
        policy.action_len()
    )))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Weights of another layout are refused before the actor acts on them.
    #[test]
    fn weights_of_another_layout_are_refused() {
        use legnav_policy::offpolicy::{OffPolicy, OffPolicyConfig};
        let mut learner = OffPolicy::new(OffPolicyConfig::sac(), 10, 2, 3).expect("a flat SAC learner");
        let policy = learner.policy();
        assert!(check_layout(policy, 1, 10, 2).is_ok());
        let refused = check_layout(policy, 4, 12, 2);
        assert!(
            matches!(&refused, Err(ActorError::Weights(m)) if m.contains("v4") && m.contains("10 observation") && m.contains("makes 12")),
            "{refused:?}"
        );
        assert!(check_layout(policy, 4, 10, 3).is_err(), "another action count");
    }

    /// A registration's terminal rewards are set over the profile's; a value no simulator can
    /// use (from a broken or hostile peer) is refused by name.
    #[test]
    fn the_registration_sets_the_terminal_rewards() {
        let paper = SimConfig::profile("paper").unwrap();
        let unchanged = paper.clone().with_terminal_rewards(&terminal_rewards_from(None)).unwrap();
        assert_eq!(unchanged.reward.terminal, paper.reward.terminal);
        let message = pb::TerminalRewards { passive: Some(-9.0), timeout: Some(-12.0), ..Default::default() };
        let set = paper.clone().with_terminal_rewards(&terminal_rewards_from(Some(&message))).unwrap();
        let t = &set.reward.terminal;
        assert_eq!((t.passive, t.timeout, t.active, t.goal), (-9.0, -12.0, -50.0, 20.0));
        let hostile = pb::TerminalRewards { goal: Some(f32::NAN), ..Default::default() };
        let refused = paper.with_terminal_rewards(&terminal_rewards_from(Some(&hostile))).unwrap_err();
        assert!(refused.to_string().contains("terminal_rewards.goal"), "{refused}");
    }

    /// A re-registration is compared by the rewards it sets, not by how its message spells
    /// them: the profile's own value given as an override is no change, another value is.
    #[test]
    fn a_reconnection_refuses_changed_terminal_rewards() {
        let paper = SimConfig::profile("paper").unwrap();
        let reply =
            |t: Option<pb::TerminalRewards>| pb::RegisterReply { terminal_rewards: t, ..Default::default() };
        let first = rewarded(&paper, &reply(None)).unwrap().reward.terminal;
        let spelled_out =
            pb::TerminalRewards { passive: Some(paper.reward.terminal.passive), ..Default::default() };
        let same = rewarded(&paper, &reply(Some(spelled_out))).unwrap().reward.terminal;
        assert!(same_terminal_rewards(&first, &same).is_ok());
        let edited = pb::TerminalRewards { passive: Some(-15.0), ..Default::default() };
        let now = rewarded(&paper, &reply(Some(edited))).unwrap().reward.terminal;
        let refused = same_terminal_rewards(&first, &now).unwrap_err();
        let message = refused.to_string();
        assert!(message.contains("passive: -15.0") && message.contains("restart the actor"), "{message}");
        assert!(!is_transient(&refused), "retrying cannot cure it");
    }

    #[test]
    fn only_what_registering_again_can_cure_is_retried() {
        let rpc = |code| ActorError::Rpc(tonic::Status::new(code, "x"));
        let data_rpc = |code| ActorError::Transport(TransportError::Rpc(tonic::Status::new(code, "x")));
        assert!(is_transient(&ActorError::Transport(TransportError::Disconnected("gone".into()))));
        for code in [
            tonic::Code::Unavailable,
            tonic::Code::Cancelled,
            tonic::Code::Unknown,
            tonic::Code::PermissionDenied,
            tonic::Code::ResourceExhausted,
        ] {
            assert!(is_transient(&rpc(code)) && is_transient(&data_rpc(code)), "{code:?}");
        }
        for code in
            [tonic::Code::Unauthenticated, tonic::Code::FailedPrecondition, tonic::Code::InvalidArgument]
        {
            assert!(!is_transient(&rpc(code)) && !is_transient(&data_rpc(code)), "{code:?}");
        }
        assert!(!is_transient(&ActorError::Weights("bad checksum".into())));
        assert!(!is_transient(&ActorError::Transport(TransportError::BadReply("x".into()))));
    }
}
