//! The distributed service's roles: `legnav learner` (with the orchestrator embedded),
//! `legnav actor`, `legnav status`, and the local supervisor behind `legnav train`.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use legnav_learner::service::LearnerService;
use legnav_learner::{LearnerCore, LearnerSettings, Shared};
use legnav_orchestrator::{Curriculum, CurriculumConfig, LearnerSnapshot, Orchestrator, OrchestratorService};
use legnav_policy::offpolicy::OffPolicy;
use legnav_policy::preset::TrainPreset;
use legnav_proto::chunk::{Expect, Layout, ValueRanges};
use legnav_proto::v1 as pb;
use legnav_sim::SimConfig;
use legnav_transport::TransportKind;
use tracing::info;

/// HTTP/2 streams one connection may have open at once (an actor needs two or three).
const MAX_STREAMS_PER_CONNECTION: u32 = 16;

/// File in the run directory holding the learner's bound address.
pub const ADDR_FILE: &str = "learner.addr";

pub struct LearnerOptions {
    pub preset: TrainPreset,
    pub run_dir: PathBuf,
    pub listen: String,
    pub resume: bool,
    pub token: Option<String>,
    pub metrics_addr: Option<std::net::SocketAddr>,
    /// Stop with a final checkpoint when this process is no longer the parent.
    pub supervisor_pid: Option<u32>,
    /// `Shm`: also serve the data plane over iceoryx2 for actors on this host.
    pub transport: TransportKind,
    /// `http://host:port` of an orchestrator in another process (`None`: embedded).
    pub orchestrator: Option<String>,
    /// TLS of the gRPC server (`None`: plain TCP).
    pub tls: Option<tonic::transport::ServerTlsConfig>,
}

/// Directory of the run's TensorBoard event files (`tensorboard --logdir RUN_DIR/tensorboard`).
pub const TENSORBOARD_DIR: &str = "tensorboard";

/// File in the run directory holding the `legnav train` supervisor's `/metrics` address.
pub const SUPERVISOR_METRICS_ADDR_FILE: &str = "supervisor-metrics.addr";

/// File in the run directory holding the learner's `/metrics` address.
pub const METRICS_ADDR_FILE: &str = "metrics.addr";

pub fn load_preset(preset: Option<&str>, config: Option<&Path>) -> Result<TrainPreset> {
    Ok(match (config, preset) {
        (Some(path), _) => {
            let text =
                std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
            TrainPreset::from_toml(&text, &path.display().to_string())?
        }
        (None, Some(name)) => TrainPreset::builtin(name)?,
        (None, None) => TrainPreset::builtin("smoke")?,
    })
}

/// The resolved preset a run directory was started with.
pub fn run_preset(dir: &Path) -> Result<TrainPreset> {
    let path = dir.join("config.toml");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("{} is not a run directory (no config.toml)", dir.display()))?;
    Ok(TrainPreset::from_toml(&text, &path.display().to_string())?)
}

fn curriculum_config(p: &TrainPreset) -> CurriculumConfig {
    CurriculumConfig {
        enabled: p.curriculum.enabled,
        window_episodes: p.curriculum.window_episodes,
        max_distance_step: p.curriculum.max_distance_step,
        ghost_follows_curriculum: p.ghost_follows_curriculum(),
        fixed_ghost_probability: f64::from(p.sim.ghost_probability),
        fixed_goal_distance: f64::from(p.sim.max_goal_distance),
        fixed_scenarios: p.sim.scenarios.clone(),
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// Runs the learner and the orchestrator until a shutdown request, Ctrl-C or SIGTERM (each
/// writes a final checkpoint), or until the preset's env-step budget is spent.
pub fn run_learner(opts: LearnerOptions) -> Result<()> {
    let preset = opts.preset;
    std::fs::create_dir_all(&opts.run_dir).with_context(|| format!("creating {}", opts.run_dir.display()))?;
    let sim = SimConfig::profile(&preset.sim.profile)?;
    for (name, text) in [("config.toml", preset.to_toml()), ("sim.toml", sim.to_toml_string())] {
        legnav_policy::durable::write_atomically(&opts.run_dir.join(name), text.as_bytes())?;
    }
    let run_id = run_id_of(&opts.run_dir);
    // The orchestrator lives in this process unless one elsewhere is named.
    let embedded = opts.orchestrator.is_none().then(|| {
        Arc::new(Mutex::new(Orchestrator::new(
            run_id.clone(),
            preset.seed,
            opts.token.clone(),
            Curriculum::new(curriculum_config(&preset)),
        )))
    });
    let _ = std::fs::remove_file(opts.run_dir.join(METRICS_ADDR_FILE));
    let dashboard = crate::dashboard::DashboardState::new();
    if let Some(addr) = opts.metrics_addr {
        // The dashboard shows the run, so it goes with the orchestrator.
        let extra = embedded.is_some().then(|| crate::dashboard::router(dashboard.clone()));
        let bound = crate::telemetry::serve(addr, extra, serving())?;
        legnav_learner::describe_metrics();
        if embedded.is_some() {
            legnav_orchestrator::describe_metrics();
        }
        legnav_policy::durable::write_atomically(
            &opts.run_dir.join(METRICS_ADDR_FILE),
            bound.to_string().as_bytes(),
        )?;
    }
    let shared = Arc::new(Mutex::new(Shared::default()));
    let run_state: Arc<dyn Fn() -> String + Send + Sync> = match &embedded {
        Some(o) => {
            let o = o.clone();
            Arc::new(move || lock(&o).curriculum_json())
        }
        // A separate orchestrator keeps its own state file.
        None => Arc::new(String::new),
    };
    let settings = LearnerSettings {
        run_dir: opts.run_dir.clone(),
        profile: preset.sim.profile.clone(),
        tolerance_updates: preset.service.tolerance_updates,
        publish_every_updates: preset.service.publish_every_updates,
        checkpoint_every_updates: preset.service.checkpoint_every_updates,
        max_policy_lag: preset.service.max_policy_lag,
        replay_capacity: preset.run.replay_capacity,
        seed: preset.seed,
        token: opts.token.clone().map(legnav_proto::Secret::new),
    };
    let has_checkpoint = checkpoint_present(&opts.run_dir)?;
    if opts.resume && !has_checkpoint {
        bail!(
            "{} holds no learner checkpoint to resume ({} is missing)",
            opts.run_dir.display(),
            legnav_learner::checkpoint_dir(&opts.run_dir).join("state.postcard").display()
        );
    }
    let device = preset.run.device.device()?;
    info!(device = %preset.run.device, "learner networks on this device");
    let core = if opts.resume {
        let (core, saved) = LearnerCore::resume(settings, device, shared.clone(), run_state)
            .with_context(|| format!("resuming the learner from {}", opts.run_dir.display()))?;
        if let Some(o) = &embedded
            && !saved.is_empty()
        {
            let c = Curriculum::restore(&saved).map_err(|e| {
                anyhow::anyhow!(
                    "the curriculum saved in {}: {e}",
                    legnav_learner::checkpoint_dir(&opts.run_dir).display()
                )
            })?;
            lock(o).curriculum = c;
        }
        core
    } else {
        if has_checkpoint {
            bail!("{} already holds a checkpoint; pass --resume to continue it", opts.run_dir.display());
        }
        let learner =
            OffPolicy::new_on(preset.learner.clone(), sim.observation_len(), 2, preset.seed, device)
                .map_err(|e| anyhow::anyhow!("learner config: {e}"))?;
        LearnerCore::new(learner, settings, shared.clone(), run_state)
    };
    let layout = core.learner.config().replay_layout(sim.observation_len());
    lock(&shared).batch_size = core.learner.config().batch_size;
    let expect = Expect {
        layout: Layout {
            observation_len: layout.observation_len(),
            global_len: layout.global,
            frame_len: layout.frame_len,
        },
        action_len: 2,
        max_transitions: 1 << 16,
        // Only what the simulator can write is accepted: a finite but absurd value (a reward of
        // 3e38) would make the critic's loss infinite.
        ranges: Some(Arc::new(ValueRanges {
            observation: legnav_sim::envelope::observation_ranges(&sim),
            action: legnav_sim::envelope::action_range(),
            reward: legnav_sim::envelope::reward_range(&sim),
        })),
    };
    if let (Some(o), Some(_)) = (&embedded, opts.metrics_addr) {
        let (w, o) = (shared.clone(), o.clone());
        let sources = crate::dashboard::ViewerSources {
            weights: Arc::new(move || lock(&w).weights.as_ref().map(|w| (w.version, w.policy.to_vec()))),
            curriculum: Arc::new(move || {
                let o = lock(&o);
                (o.curriculum.unlocked(), o.curriculum.goal_distance as f32)
            }),
        };
        crate::dashboard::spawn_viewer(dashboard.clone(), sim.clone(), sources)?;
    }
    let (commands, learner_thread) = legnav_learner::spawn(core)?;
    // Watched by the server loop: a learner thread that ends on its own (a panic) ends the
    // process with an error, so that the supervisor restarts it from its checkpoint.
    let learner_thread = Arc::new(learner_thread);
    let learner_died = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let stopped = Arc::new(tokio::sync::Notify::new());
    let (registered, registration_grace): (Arc<dyn Fn(u32) -> bool + Send + Sync>, Duration) = match &embedded
    {
        Some(o) => {
            let o = o.clone();
            (Arc::new(move |id| lock(&o).is_registered(id)), Duration::ZERO)
        }
        None => {
            let addr = opts.orchestrator.clone().unwrap_or_default();
            let copy = Arc::new(Mutex::new(std::collections::BTreeSet::new()));
            rt.spawn(refresh_registry(addr, opts.token.clone(), copy.clone()));
            (Arc::new(move |id| lock(&copy).contains(&id)), Duration::from_secs(3))
        }
    };
    let learner_service = LearnerService {
        shared: shared.clone(),
        commands: commands.clone(),
        expect,
        max_policy_lag: preset.service.max_policy_lag,
        is_registered: registered,
        registration_grace,
        token: opts.token.clone(),
        stopped: stopped.clone(),
    };
    let shm_server = match opts.transport {
        TransportKind::Shm => {
            let prefix = legnav_transport::shm::service_prefix(&run_id, &opts.run_dir);
            let server = legnav_transport::shm::ShmServer::spawn(
                &prefix,
                learner_service.clone(),
                rt.handle().clone(),
            )
            .context("opening the shared-memory data plane (use --transport grpc to go without)")?;
            if let Some(o) = &embedded {
                lock(o).shm_prefix = Some(prefix.clone());
            }
            lock(&shared).shm_prefix = Some(prefix);
            Some(server)
        }
        TransportKind::Grpc => None,
    };
    let s = shared.clone();
    let stats: StatsSource = Arc::new(move || lock(&s).stats());
    let shared_for_ticks = shared.clone();
    let run_dir = opts.run_dir.clone();
    let budget = preset.service.total_env_steps;
    let supervisor = opts.supervisor_pid;
    let stop_commands = commands.clone();
    let (thread_watch, died_watch) = (learner_thread.clone(), learner_died.clone());
    let result: Result<()> = rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind(&opts.listen)
            .await
            .with_context(|| format!("binding the learner to {}", opts.listen))?;
        let addr = listener.local_addr()?;
        legnav_policy::durable::write_atomically(&run_dir.join(ADDR_FILE), addr.to_string().as_bytes())?;
        SERVING.store(true, std::sync::atomic::Ordering::Relaxed);
        info!(%addr, run_dir = %run_dir.display(), embedded_orchestrator = embedded.is_some(), "learner listening");
        let max = legnav_proto::MAX_MESSAGE_BYTES;
        let shutdown = {
            let stopped = stopped.clone();
            let commands = stop_commands;
            let (thread, died, learner_state) = (thread_watch, died_watch, shared.clone());
            let thread_ended = async move {
                while !thread.is_finished() {
                    tokio::time::sleep(Duration::from_millis(200)).await;
                }
                // A thread that ran to its end marks the shared state stopped; one that
                // panicked never gets there.
                let mut state = lock(&learner_state);
                if !state.stopped {
                    // Stopped from now on: chunk handlers waiting for room give up.
                    state.stopped = true;
                    died.store(true, std::sync::atomic::Ordering::SeqCst);
                    SERVING.store(false, std::sync::atomic::Ordering::Relaxed);
                    tracing::error!("the learner thread stopped unexpectedly (it panicked): ending the process");
                }
            };
            let ticks = Ticks {
                orchestrator: embedded.clone(),
                stats: stats.clone(),
                dashboard: dashboard.clone(),
                run_dir: run_dir.clone(),
                budget,
                supervisor,
                state_file: None,
                learner: Some(shared_for_ticks),
            };
            async move {
                let reason = tokio::select! {
                    _ = stopped.notified() => None,
                    reason = run_ticks(ticks) => Some(reason),
                    () = thread_ended => None,
                };
                if let Some(reason) = reason {
                    info!(reason, "stopping: writing the final checkpoint");
                    let (tx, rx) = tokio::sync::oneshot::channel();
                    if commands.send(legnav_learner::Command::Shutdown(tx)).is_ok() {
                        match rx.await {
                            Ok(Ok(())) => {}
                            Ok(Err(e)) => tracing::error!(error = %e, "final checkpoint failed"),
                            Err(_) => tracing::error!("the learner thread ended without a final checkpoint"),
                        }
                    }
                }
            }
        };
        let auth = server_auth(opts.token.as_deref(), &shared);
        let mut router = grpc_server(opts.tls)?.add_service(tonic::service::interceptor::InterceptedService::new(
            pb::learner_server::LearnerServer::new(learner_service)
                .max_decoding_message_size(max)
                .max_encoding_message_size(max),
            auth.clone(),
        ));
        if let Some(o) = &embedded {
            let learner: Arc<dyn Fn() -> LearnerSnapshot + Send + Sync> =
                Arc::new(move || LearnerSnapshot::from_stats(&stats()));
            let service = OrchestratorService { state: o.clone(), learner };
            router = router.add_service(tonic::service::interceptor::InterceptedService::new(
                pb::orchestrator_server::OrchestratorServer::new(service),
                auth,
            ));
        }
        router
            .serve_with_incoming_shutdown(legnav_transport::grpc::incoming(listener), shutdown)
            .await
            .context("serving gRPC")?;
        Ok(())
    });
    if let Some(server) = shm_server {
        server.stop();
    }
    drop(commands);
    if let Ok(handle) = Arc::try_unwrap(learner_thread) {
        let _ = handle.join();
    }
    let _ = std::fs::remove_file(opts.run_dir.join(ADDR_FILE));
    if learner_died.load(std::sync::atomic::Ordering::SeqCst) {
        bail!("the learner thread panicked (see the log above); the last checkpoint is intact");
    }
    result
}

/// Set once this process's gRPC server listens: the learner's and orchestrator's readiness.
static SERVING: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

fn serving() -> crate::telemetry::Readiness {
    Arc::new(|| SERVING.load(std::sync::atomic::Ordering::Relaxed))
}

/// The run's id: its directory's name.
fn run_id_of(run_dir: &Path) -> String {
    run_dir.file_name().map_or_else(|| "run".into(), |n| n.to_string_lossy().into_owned())
}

type StatsSource = Arc<dyn Fn() -> pb::LearnerStats + Send + Sync>;

/// The newest weights (version, policy file) a separate orchestrator has fetched.
type NewestWeights = Arc<Mutex<Option<(u64, Vec<u8>)>>>;

/// The gRPC server both roles run: keepalive, and a bound on the streams of one connection.
fn grpc_server(tls: Option<tonic::transport::ServerTlsConfig>) -> Result<tonic::transport::Server> {
    let server = tonic::transport::Server::builder()
        .http2_keepalive_interval(Some(Duration::from_secs(10)))
        .http2_keepalive_timeout(Some(Duration::from_secs(20)))
        .max_concurrent_streams(Some(MAX_STREAMS_PER_CONNECTION));
    Ok(match tls {
        Some(cfg) => server.tls_config(cfg).context("the TLS certificate or key")?,
        None => server,
    })
}

/// TLS for a role: its certificate and key, and the CA of its peers. With all three, every
/// connection is mutual TLS; addresses of peers then start with `https://`.
#[derive(Clone, Debug, Default, clap::Args)]
pub struct TlsArgs {
    /// PEM CA certificate that peers' certificates must be signed by (a server with it
    /// requires client certificates: mutual TLS).
    #[arg(long, value_name = "FILE")]
    pub tls_ca: Option<PathBuf>,
    /// PEM certificate of this process (server certificate, and client certificate for mTLS).
    #[arg(long, value_name = "FILE")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of `--tls-cert`.
    #[arg(long, value_name = "FILE")]
    pub tls_key: Option<PathBuf>,
}

impl TlsArgs {
    pub fn files(&self) -> legnav_transport::grpc::TlsFiles {
        legnav_transport::grpc::TlsFiles {
            ca: self.tls_ca.clone(),
            cert: self.tls_cert.clone(),
            key: self.tls_key.clone(),
        }
    }

    /// Installs the client side for this process; returns the server side.
    pub fn apply(&self) -> Result<Option<tonic::transport::ServerTlsConfig>> {
        let files = self.files();
        if let Some(client) = files.client()? {
            legnav_transport::grpc::use_client_tls(client);
        }
        Ok(files.server()?)
    }
}

/// The token check of a server whose refusals count in `shared`.
fn server_auth(token: Option<&str>, shared: &Arc<Mutex<Shared>>) -> legnav_transport::auth::RequireToken {
    let shared = shared.clone();
    legnav_transport::auth::require(token, Arc::new(move || lock(&shared).reject("auth")))
}

/// Keeps `copy` equal to the registry of the orchestrator at `addr` (every 0.5 s; a failed
/// poll keeps the last copy, so a restarting orchestrator does not stop training).
async fn refresh_registry(
    addr: String,
    token: Option<String>,
    copy: Arc<Mutex<std::collections::BTreeSet<u32>>>,
) {
    let mut client = None;
    loop {
        if client.is_none() {
            client =
                legnav_transport::grpc::connect_channel(&addr, Duration::from_secs(1)).await.ok().map(|c| {
                    pb::orchestrator_client::OrchestratorClient::with_interceptor(
                        c,
                        legnav_transport::auth::Credentials::new(token.as_deref()),
                    )
                });
        }
        if let Some(c) = client.as_mut() {
            match c.get_status(pb::StatusRequest {}).await {
                Ok(s) => *lock(&copy) = s.into_inner().actors.iter().map(|a| a.actor_id).collect(),
                Err(e) => {
                    tracing::debug!(error = %e, "the orchestrator did not answer; keeping the registry");
                    client = None;
                }
            }
        }
        tokio::time::sleep(Duration::from_millis(500)).await;
    }
}

/// What the once-a-second loop of a run needs.
struct Ticks {
    /// The orchestrator, when this process holds it: then the loop also exports its gauges,
    /// appends to the dashboard's history and writes TensorBoard scalars every 5 s.
    orchestrator: Option<Arc<Mutex<Orchestrator>>>,
    stats: StatsSource,
    dashboard: Arc<crate::dashboard::DashboardState>,
    run_dir: PathBuf,
    /// Env-step budget (0: none).
    budget: u64,
    supervisor: Option<u32>,
    /// Where a separate orchestrator saves its state every 5 s.
    state_file: Option<PathBuf>,
    /// The learner's counters when the learner and the orchestrator share this process: the
    /// curriculum's exploration level goes there once a second.
    learner: Option<Arc<Mutex<Shared>>>,
}

/// Runs until a signal, the budget or the supervisor's departure; says which.
async fn run_ticks(t: Ticks) -> &'static str {
    let started = Instant::now();
    let mut tb = t.orchestrator.as_ref().map(|_| crate::telemetry::open_tensorboard(&t.run_dir));
    let mut last = (Instant::now(), 0u64);
    let mut tick = tokio::time::interval(Duration::from_secs(1));
    let mut ticks = 0u64;
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
    loop {
        tokio::select! {
            _ = tokio::signal::ctrl_c() => return "interrupt",
            Some(()) = async { match term.as_mut() { Some(t) => t.recv().await, None => std::future::pending().await } } => return "terminate",
            _ = tick.tick() => {}
        }
        let stats = (t.stats)();
        ticks += 1;
        if t.budget > 0 && stats.inserted >= t.budget {
            return "budget spent";
        }
        if t.supervisor.is_some_and(|p| std::os::unix::process::parent_id() != p) {
            return "the supervisor is gone";
        }
        let Some(orchestrator) = &t.orchestrator else { continue };
        let l = LearnerSnapshot::from_stats(&stats);
        let losses = legnav_policy::offpolicy::Losses {
            critic: stats.critic_loss,
            actor: stats.actor_loss,
            alpha_loss: stats.alpha_loss,
            alpha: stats.alpha,
            entropy: stats.entropy,
            skipped: None,
        };
        let status = {
            let o = lock(orchestrator);
            o.export_metrics();
            o.status(&l)
        };
        record_history(&t.dashboard, &status, &l, &losses, started);
        if let (Some(shared), Some(c)) = (&t.learner, &status.curriculum) {
            lock(shared).exploration = Some(c.exploration_scale);
        }
        if !ticks.is_multiple_of(5) {
            continue;
        }
        if let Some(path) = &t.state_file {
            let state = lock(orchestrator).curriculum_json();
            if let Err(e) = legnav_policy::durable::write_atomically(path, state.as_bytes()) {
                tracing::error!(error = %e, path = %path.display(), "could not save the orchestrator state");
            }
        }
        let c = status.curriculum.clone().unwrap_or_default();
        let r = status.recent_outcomes.unwrap_or_default();
        let rate = (l.inserted.saturating_sub(last.1)) as f64 / last.0.elapsed().as_secs_f64();
        last = (Instant::now(), l.inserted);
        info!(
            env_steps = l.inserted,
            env_steps_per_s = format!("{rate:.0}"),
            updates = l.updates,
            grad_steps_per_s = format!("{:.2}", l.grad_steps_per_s),
            success = format!("{:.3}", r.goal),
            episodes = r.episodes,
            level = c.level,
            goal_distance = c.max_goal_distance,
            weights_version = l.weights_version,
            actors = status.actors.iter().filter(|a| a.alive).count(),
            "progress"
        );
        let scalars = [
            ("episode/return_mean", r.mean_return),
            ("episode/success_rate", r.goal),
            ("episode/outcome/obstacle", r.obstacle),
            ("episode/outcome/wall", r.wall),
            ("episode/outcome/active_collision", r.active_collision),
            ("episode/outcome/passive_collision", r.passive_collision),
            ("episode/outcome/timeout", r.timeout),
            ("curriculum/level", f64::from(c.level)),
            ("curriculum/rolling_success", c.rolling_success),
            ("curriculum/goal_distance_max_m", f64::from(c.max_goal_distance)),
            ("curriculum/exploration", f64::from(c.exploration_scale)),
            ("loss/critic", f64::from(losses.critic)),
            ("loss/actor", f64::from(losses.actor)),
            ("loss/alpha", f64::from(losses.alpha_loss)),
            ("train/alpha", f64::from(losses.alpha)),
            ("train/entropy", f64::from(losses.entropy)),
            ("throughput/env_steps_per_s", rate),
            ("throughput/grad_steps_per_s", l.grad_steps_per_s),
        ];
        if let Some(tb) = tb.as_mut() {
            crate::telemetry::write_scalars(tb, l.inserted, &scalars);
        }
    }
}

/// File in a separate orchestrator's run directory holding its state (the curriculum).
pub const ORCHESTRATOR_STATE_FILE: &str = "orchestrator-state.json";

/// File in a separate orchestrator's run directory holding its bound address.
pub const ORCHESTRATOR_ADDR_FILE: &str = "orchestrator.addr";

pub struct OrchestratorOptions {
    pub preset: TrainPreset,
    pub run_dir: PathBuf,
    pub listen: String,
    /// `http://host:port` of the learner.
    pub learner: String,
    pub token: Option<String>,
    pub metrics_addr: Option<std::net::SocketAddr>,
    /// TLS of the gRPC server (`None`: plain TCP).
    pub tls: Option<tonic::transport::ServerTlsConfig>,
}

/// The orchestrator as a process of its own (clusters): the curriculum, the actor registry,
/// the run status, `/metrics` with the dashboard, and TensorBoard scalars, with the learner's
/// counters polled from its `GetStats` once a second. Its state is saved every 5 s and on
/// SIGTERM / Ctrl-C and restored on start, so a rescheduled orchestrator keeps the curriculum.
/// When the preset's env-step budget is spent it asks the learner to stop (final checkpoint).
pub fn run_orchestrator(opts: OrchestratorOptions) -> Result<()> {
    let preset = opts.preset;
    std::fs::create_dir_all(&opts.run_dir).with_context(|| format!("creating {}", opts.run_dir.display()))?;
    legnav_policy::durable::write_atomically(&opts.run_dir.join("config.toml"), preset.to_toml().as_bytes())?;
    let sim = SimConfig::profile(&preset.sim.profile)?;
    let mut orchestrator = Orchestrator::new(
        run_id_of(&opts.run_dir),
        preset.seed,
        opts.token.clone(),
        Curriculum::new(curriculum_config(&preset)),
    );
    let state_file = opts.run_dir.join(ORCHESTRATOR_STATE_FILE);
    let saved_state = match std::fs::read_to_string(&state_file) {
        Ok(text) => Some(text),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
        Err(e) => bail!("reading the orchestrator state {}: {e}", state_file.display()),
    };
    if let Some(text) = saved_state {
        let c = Curriculum::restore(&text).map_err(|e| {
            anyhow::anyhow!("{} is not a usable orchestrator state file: {e}", state_file.display())
        })?;
        info!(version = c.version, "curriculum restored");
        orchestrator.curriculum = c;
    }
    let orchestrator = Arc::new(Mutex::new(orchestrator));
    let dashboard = crate::dashboard::DashboardState::new();
    let latest: Arc<Mutex<pb::LearnerStats>> = Arc::default();
    let weights: NewestWeights = Arc::default();
    if let Some(addr) = opts.metrics_addr {
        let bound =
            crate::telemetry::serve(addr, Some(crate::dashboard::router(dashboard.clone())), serving())?;
        legnav_orchestrator::describe_metrics();
        legnav_policy::durable::write_atomically(
            &opts.run_dir.join(METRICS_ADDR_FILE),
            bound.to_string().as_bytes(),
        )?;
        let (w, o) = (weights.clone(), orchestrator.clone());
        let sources = crate::dashboard::ViewerSources {
            weights: Arc::new(move || lock(&w).clone()),
            curriculum: Arc::new(move || {
                let o = lock(&o);
                (o.curriculum.unlocked(), o.curriculum.goal_distance as f32)
            }),
        };
        crate::dashboard::spawn_viewer(dashboard.clone(), sim, sources)?;
    }
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    rt.spawn(poll_learner(
        opts.learner.clone(),
        opts.token.clone(),
        latest.clone(),
        weights.clone(),
        orchestrator.clone(),
    ));
    let l = latest.clone();
    let stats: StatsSource = Arc::new(move || lock(&l).clone());
    let run_dir = opts.run_dir.clone();
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind(&opts.listen)
            .await
            .with_context(|| format!("binding the orchestrator to {}", opts.listen))?;
        let addr = listener.local_addr()?;
        legnav_policy::durable::write_atomically(
            &run_dir.join(ORCHESTRATOR_ADDR_FILE),
            addr.to_string().as_bytes(),
        )?;
        SERVING.store(true, std::sync::atomic::Ordering::Relaxed);
        info!(%addr, learner = %opts.learner, "orchestrator listening");
        let ticks = Ticks {
            orchestrator: Some(orchestrator.clone()),
            stats: stats.clone(),
            dashboard,
            run_dir: run_dir.clone(),
            budget: preset.service.total_env_steps,
            supervisor: None,
            state_file: Some(state_file.clone()),
            learner: None,
        };
        let (learner_addr, token, o) = (opts.learner.clone(), opts.token.clone(), orchestrator.clone());
        let shutdown = async move {
            let reason = run_ticks(ticks).await;
            info!(reason, "orchestrator stopping");
            if let Err(e) =
                legnav_policy::durable::write_atomically(&state_file, lock(&o).curriculum_json().as_bytes())
            {
                tracing::error!(error = %e, "could not save the orchestrator state");
            }
            if reason == "budget spent" {
                stop_learner(&learner_addr, token.as_deref()).await;
            }
        };
        let learner: Arc<dyn Fn() -> LearnerSnapshot + Send + Sync> =
            Arc::new(move || LearnerSnapshot::from_stats(&stats()));
        // Refusals count with the orchestrator's own rejections (its status and /metrics).
        let o = orchestrator.clone();
        let auth =
            legnav_transport::auth::require(opts.token.as_deref(), Arc::new(move || lock(&o).reject("auth")));
        let service = OrchestratorService { state: orchestrator, learner };
        grpc_server(opts.tls)?
            .add_service(tonic::service::interceptor::InterceptedService::new(
                pb::orchestrator_server::OrchestratorServer::new(service),
                auth,
            ))
            .serve_with_incoming_shutdown(legnav_transport::grpc::incoming(listener), shutdown)
            .await
            .context("serving gRPC")?;
        anyhow::Ok(())
    })?;
    let _ = std::fs::remove_file(opts.run_dir.join(ORCHESTRATOR_ADDR_FILE));
    Ok(())
}

/// Once a second: the learner's counters (and its shared-memory prefix, for registering
/// actors); every 5 s the newest weights for the dashboard's viewer.
async fn poll_learner(
    addr: String,
    token: Option<String>,
    latest: Arc<Mutex<pb::LearnerStats>>,
    weights: NewestWeights,
    orchestrator: Arc<Mutex<Orchestrator>>,
) {
    let mut client = None;
    let mut polls = 0u64;
    loop {
        if client.is_none() {
            client = legnav_transport::grpc::connect_channel(&addr, Duration::from_secs(1))
                .await
                .ok()
                .map(|c| legnav_transport::grpc::learner_client(c, token.as_deref()));
        }
        if let Some(c) = client.as_mut() {
            match c.get_stats(pb::LearnerStatsRequest {}).await {
                Ok(s) => {
                    let s = s.into_inner();
                    lock(&orchestrator).shm_prefix = (!s.shm_prefix.is_empty()).then(|| s.shm_prefix.clone());
                    *lock(&latest) = s;
                }
                Err(e) => {
                    tracing::debug!(error = %e, "the learner did not answer");
                    client = None;
                }
            }
            let have = lock(&weights).as_ref().map_or(0, |w| w.0);
            if polls.is_multiple_of(5)
                && let Some(c) = client.as_mut()
                && let Ok(w) =
                    c.get_weights(pb::WeightsRequest { actor_id: u32::MAX, have_version: have }).await
            {
                let w = w.into_inner();
                if !w.policy.is_empty() {
                    *lock(&weights) = Some((w.version, w.policy.to_vec()));
                }
            }
        }
        polls += 1;
        tokio::time::sleep(Duration::from_secs(1)).await;
    }
}

/// Asks the learner to write its final checkpoint and stop.
async fn stop_learner(addr: &str, token: Option<&str>) {
    let Ok(channel) = legnav_transport::grpc::connect_channel(addr, Duration::from_secs(5)).await else {
        tracing::warn!(addr, "the learner is gone; nothing to stop");
        return;
    };
    let mut c = legnav_transport::grpc::learner_client(channel, token);
    let request = pb::ShutdownRequest { token: token.unwrap_or_default().to_string() };
    match c.shutdown(request).await {
        Ok(r) => info!(checkpoint = r.into_inner().checkpoint_written, "the learner stopped"),
        Err(e) => tracing::warn!(error = %e, "the learner did not stop"),
    }
}

/// The run status from the orchestrator at `addr`.
pub fn fetch_status(addr: &str, token: Option<&str>) -> Result<pb::RunStatus> {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    rt.block_on(async {
        let channel = legnav_transport::grpc::connect_channel(addr, Duration::from_secs(3))
            .await
            .with_context(|| format!("connecting to {addr}"))?;
        let mut c = pb::orchestrator_client::OrchestratorClient::with_interceptor(
            channel,
            legnav_transport::auth::Credentials::new(token),
        );
        anyhow::Ok(c.get_status(pb::StatusRequest {}).await?.into_inner())
    })
}

pub fn status(addr: &str, json: bool, token: Option<&str>) -> Result<()> {
    let s = fetch_status(addr, token)?;
    if json {
        println!("{}", serde_json::to_string(&status_json(&s))?);
        return Ok(());
    }
    let c = s.curriculum.clone().unwrap_or_default();
    let r = s.recent_outcomes.unwrap_or_default();
    println!(
        "run {}  env steps {}  updates {}  weights v{}",
        s.run_id, s.transitions_inserted, s.learner_updates, s.weights_version
    );
    println!(
        "env steps/s {:.0}  gradient steps/s {:.2}  samples/insert {:.2}  replay {}",
        s.env_steps_per_s, s.grad_steps_per_s, s.samples_per_insert, s.replay_size
    );
    println!(
        "curriculum v{}: level {} {:?}, goal ≤ {:.1} m, ghost {:.2}, rolling success {:.3} (highest {:.3})",
        c.version,
        c.level,
        c.unlocked_scenarios,
        c.max_goal_distance,
        c.ghost_probability,
        c.rolling_success,
        c.highest_success
    );
    println!(
        "last {} episodes: goal {:.3} obstacle {:.3} wall {:.3} active {:.3} passive {:.3} timeout {:.3}",
        r.episodes, r.goal, r.obstacle, r.wall, r.active_collision, r.passive_collision, r.timeout
    );
    for a in &s.actors {
        println!(
            "actor {:>3} {:<20} {} {:>6.1}s ago  env steps {:>8}  weights v{} (lag {})  {:.0}/s",
            a.actor_id,
            a.name,
            if a.alive { "alive" } else { "DEAD " },
            a.seconds_since_heartbeat,
            a.env_steps,
            a.weights_version,
            a.policy_lag,
            a.env_steps_per_s
        );
    }
    if s.rejected_messages > 0 {
        println!("rejected messages: {} {:?}", s.rejected_messages, s.rejected_by_reason);
    }
    Ok(())
}

fn status_json(s: &pb::RunStatus) -> serde_json::Value {
    let c = s.curriculum.clone().unwrap_or_default();
    let r = s.recent_outcomes.unwrap_or_default();
    serde_json::json!({
        "run_id": s.run_id,
        "env_steps": s.transitions_inserted,
        "learner_updates": s.learner_updates,
        "replay_size": s.replay_size,
        "weights_version": s.weights_version,
        "env_steps_per_s": s.env_steps_per_s,
        "grad_steps_per_s": s.grad_steps_per_s,
        "samples_per_insert": s.samples_per_insert,
        "curriculum": {"version": c.version, "level": c.level, "unlocked": c.unlocked_scenarios,
            "max_goal_distance": c.max_goal_distance, "ghost_probability": c.ghost_probability,
            "rolling_success": c.rolling_success, "highest_success": c.highest_success},
        "recent_outcomes": {"episodes": r.episodes, "goal": r.goal, "obstacle": r.obstacle, "wall": r.wall,
            "active_collision": r.active_collision, "passive_collision": r.passive_collision, "timeout": r.timeout,
            "mean_return": r.mean_return},
        "actors": s.actors.iter().map(|a| serde_json::json!({"actor_id": a.actor_id, "name": a.name, "alive": a.alive,
            "env_steps": a.env_steps, "env_steps_per_s": a.env_steps_per_s, "weights_version": a.weights_version,
            "policy_lag": a.policy_lag})).collect::<Vec<_>>(),
        "rejected_messages": s.rejected_messages,
        "rejected_by_reason": s.rejected_by_reason,
    })
}

pub struct TrainServiceOptions {
    pub preset: TrainPreset,
    pub run_dir: PathBuf,
    pub resume: bool,
    pub token: Option<String>,
    pub metrics_addr: Option<std::net::SocketAddr>,
    pub transport: TransportKind,
}

/// One second of the run for the dashboard: a history sample and the status it shows.
fn record_history(
    dashboard: &crate::dashboard::DashboardState,
    status: &pb::RunStatus,
    l: &LearnerSnapshot,
    losses: &legnav_policy::offpolicy::Losses,
    started: Instant,
) {
    let c = status.curriculum.clone().unwrap_or_default();
    let r = status.recent_outcomes.unwrap_or_default();
    let t = started.elapsed().as_secs_f64();
    let mut history = dashboard.history.lock().unwrap_or_else(|p| p.into_inner());
    let rate = match history.samples.last() {
        Some(prev) if t > prev.t => l.inserted.saturating_sub(prev.env_steps) as f64 / (t - prev.t),
        _ => 0.0,
    };
    history.push(
        legnav_orchestrator::history::Sample {
            t,
            env_steps: l.inserted,
            updates: l.updates,
            env_steps_per_s: rate,
            grad_steps_per_s: l.grad_steps_per_s,
            episodes: r.episodes,
            outcomes: [r.goal, r.obstacle, r.wall, r.active_collision, r.passive_collision, r.timeout],
            mean_return: r.mean_return,
            rolling_success: c.rolling_success,
            level: c.level,
            goal_distance: f64::from(c.max_goal_distance),
            critic_loss: f64::from(losses.critic),
            actor_loss: f64::from(losses.actor),
            alpha: f64::from(losses.alpha),
            weights_version: l.weights_version,
        },
        &c.unlocked_scenarios,
    );
    drop(history);
    *dashboard.status.lock().unwrap_or_else(|p| p.into_inner()) = status_json(status);
}

fn exe() -> Result<PathBuf> {
    std::env::current_exe().context("locating the legnav binary")
}

/// Whether the run directory holds a learner checkpoint, after a swap a crash interrupted is
/// put back in order (each step logged).
fn checkpoint_present(run_dir: &std::path::Path) -> Result<bool> {
    let dir = legnav_learner::checkpoint_dir(run_dir);
    legnav_policy::checkpoint::checkpoint_present(&dir).with_context(|| format!("checking {}", dir.display()))
}

fn spawn_learner(o: &TrainServiceOptions, resume: bool) -> Result<Child> {
    let _ = std::fs::remove_file(o.run_dir.join(ADDR_FILE));
    let mut cmd = Command::new(exe()?);
    cmd.arg("learner")
        .arg("--config")
        .arg(o.run_dir.join("config.toml"))
        .arg("--run-dir")
        .arg(&o.run_dir)
        .arg("--listen")
        .arg("127.0.0.1:0")
        .arg("--metrics-addr")
        .arg(o.metrics_addr.map_or_else(|| "off".to_string(), |a| a.to_string()))
        .arg("--supervisor-pid")
        .arg(std::process::id().to_string())
        .args(["--transport", o.transport.name()]);
    if resume {
        cmd.arg("--resume");
    }
    if let Some(t) = &o.token {
        // Secrets go through the environment: a command line is readable by every user.
        cmd.env("LEGNAV_TOKEN", t);
    }
    cmd.stdin(Stdio::null()).spawn().context("starting the learner process")
}

fn wait_for_addr(run_dir: &Path, learner: &mut Child) -> Result<String> {
    let start = Instant::now();
    loop {
        if let Ok(a) = std::fs::read_to_string(run_dir.join(ADDR_FILE)) {
            return Ok(format!("http://{}", a.trim()));
        }
        if let Some(status) = learner.try_wait()? {
            bail!("the learner exited during start-up ({status})");
        }
        if start.elapsed() > Duration::from_secs(120) {
            bail!("the learner did not start listening within 120 s");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn spawn_actor(o: &TrainServiceOptions, addr: &str, id: usize) -> Result<Child> {
    let s = &o.preset.service;
    let mut cmd = Command::new(exe()?);
    cmd.args(["actor", "--learner", addr, "--id", &id.to_string(), "--name", &format!("actor-{id}")])
        .args(["--envs", &s.envs_per_actor.to_string(), "--chunk-steps", &s.chunk_steps.to_string()])
        .args(["--profile", &o.preset.sim.profile])
        .args(["--metrics-addr", &actor_metrics_addr(o.metrics_addr, id)])
        .args(["--supervisor-pid", &std::process::id().to_string()])
        .args(["--transport", o.transport.name()]);
    if let Some(t) = &o.token {
        cmd.env("LEGNAV_TOKEN", t);
    }
    cmd.stdin(Stdio::null()).spawn().with_context(|| format!("starting actor {id}"))
}

/// Actor i's `/metrics`: beside the learner's fixed port P at P + 1 + i, any free port when
/// the learner's is 0, none when it has none.
fn actor_metrics_addr(learner: Option<std::net::SocketAddr>, id: usize) -> String {
    match learner {
        None => "off".into(),
        Some(a) if a.port() == 0 => a.to_string(),
        Some(mut a) => {
            a.set_port(a.port().saturating_add(1 + id as u16));
            a.to_string()
        }
    }
}

struct Supervised {
    child: Option<Child>,
    restarts: u32,
    next_start: Instant,
}

/// `legnav train`: the learner (orchestrator embedded) and N actors as child processes.
/// Crashed actors restart with exponential backoff and rejoin with their id; a crashed
/// learner restarts from its checkpoint and the actors reconnect by themselves. Ctrl-C or
/// SIGTERM asks the learner for a final checkpoint, then stops everything.
pub fn run_train(o: TrainServiceOptions) -> Result<()> {
    std::fs::create_dir_all(&o.run_dir).with_context(|| format!("creating {}", o.run_dir.display()))?;
    let has_checkpoint = checkpoint_present(&o.run_dir)?;
    if has_checkpoint && !o.resume {
        bail!("{} already holds a run; continue it with --resume {0}", o.run_dir.display());
    }
    if o.resume && !has_checkpoint {
        bail!(
            "{} holds no checkpoint to resume: the run stopped before its first one; start it \
             again without --resume",
            o.run_dir.display()
        );
    }
    if !o.resume {
        legnav_policy::durable::write_atomically(
            &o.run_dir.join("config.toml"),
            o.preset.to_toml().as_bytes(),
        )?;
    }
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    {
        let stop = stop.clone();
        rt.spawn(async move {
            let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                Some(()) = async { match term.as_mut() { Some(t) => t.recv().await, None => std::future::pending().await } } => {}
            }
            stop.store(true, std::sync::atomic::Ordering::SeqCst);
        });
    }
    // The supervisor's own /metrics (restarts, liveness of its children), on a free port.
    let _ = std::fs::remove_file(o.run_dir.join(SUPERVISOR_METRICS_ADDR_FILE));
    if let Some(mut a) = o.metrics_addr {
        a.set_port(0);
        let bound = crate::telemetry::serve(a, None, Arc::new(|| true))?;
        legnav_policy::durable::write_atomically(
            &o.run_dir.join(SUPERVISOR_METRICS_ADDR_FILE),
            bound.to_string().as_bytes(),
        )?;
        metrics::describe_counter!("legnav_supervisor_restarts_total", "child processes restarted, by role");
        metrics::describe_gauge!("legnav_supervised_up", "1 while the child process runs");
        for role in ["learner", "actor"] {
            metrics::counter!("legnav_supervisor_restarts_total", "process" => role).absolute(0);
        }
    }
    let mut learner = spawn_learner(&o, o.resume)?;
    let mut addr = wait_for_addr(&o.run_dir, &mut learner)?;
    let served = std::fs::read_to_string(o.run_dir.join(METRICS_ADDR_FILE)).ok();
    let metrics =
        served.as_ref().map_or_else(|| "off".to_string(), |a| format!("http://{}/metrics", a.trim()));
    let dashboard = served.as_ref().map_or_else(|| "off".to_string(), |a| format!("http://{}/", a.trim()));
    info!(%addr, %dashboard, %metrics, actors = o.preset.service.actors, "service up");
    let mut actors: Vec<Supervised> = (0..o.preset.service.actors)
        .map(|id| {
            Ok(Supervised {
                child: Some(spawn_actor(&o, &addr, id)?),
                restarts: 0,
                next_start: Instant::now(),
            })
        })
        .collect::<Result<_>>()?;
    let outcome = loop {
        rt.block_on(async { tokio::time::sleep(Duration::from_millis(200)).await });
        if stop.load(std::sync::atomic::Ordering::SeqCst) {
            info!("stopping: asking the learner for a final checkpoint");
            let reply = rt.block_on(async {
                let channel = legnav_transport::grpc::connect_channel(&addr, Duration::from_secs(5)).await?;
                // The call carries the run's token like every other (it was refused without).
                let mut c = legnav_transport::grpc::learner_client(channel, o.token.as_deref());
                anyhow::Ok(
                    c.shutdown(pb::ShutdownRequest { token: o.token.clone().unwrap_or_default() })
                        .await?
                        .into_inner(),
                )
            });
            match reply {
                Ok(r) => {
                    info!(checkpoint = r.checkpoint_written, "learner stopped");
                    break Ok(());
                }
                Err(e) => {
                    tracing::error!(error = %e, "the learner did not confirm its final checkpoint");
                    break Err(anyhow::anyhow!(
                        "stopping: the learner did not confirm its final checkpoint ({e}); the run \
                         resumes from its last periodic one"
                    ));
                }
            }
        }
        if let Some(status) = learner.try_wait()? {
            if status.success() {
                info!("the learner finished");
                break Ok(());
            }
            tracing::warn!(%status, "the learner died; restarting it from its checkpoint");
            metrics::counter!("legnav_supervisor_restarts_total", "process" => "learner").increment(1);
            // A learner that died before its first checkpoint starts afresh.
            learner = spawn_learner(&o, checkpoint_present(&o.run_dir)?)?;
            addr = wait_for_addr(&o.run_dir, &mut learner)?;
            // Actors reconnect on their own, but to the new port: restart them against it.
            for a in &mut actors {
                if let Some(mut c) = a.child.take() {
                    let _ = c.kill();
                    let _ = c.wait();
                }
                a.next_start = Instant::now();
            }
        }
        metrics::gauge!("legnav_supervised_up", "process" => "learner").set(1.0);
        for (id, a) in actors.iter_mut().enumerate() {
            let up = if a.child.is_some() { 1.0 } else { 0.0 };
            metrics::gauge!("legnav_supervised_up", "process" => format!("actor-{id}")).set(up);
            if let Some(c) = &mut a.child
                && let Some(status) = c.try_wait()?
            {
                a.restarts += 1;
                let backoff = Duration::from_millis(500) * 2u32.saturating_pow(a.restarts.min(5));
                tracing::warn!(actor = id, %status, restarts = a.restarts, ?backoff, "actor exited; restarting");
                metrics::counter!("legnav_supervisor_restarts_total", "process" => "actor").increment(1);
                a.child = None;
                a.next_start = Instant::now() + backoff;
            }
            if a.child.is_none() && Instant::now() >= a.next_start {
                a.child = Some(spawn_actor(&o, &addr, id)?);
            }
        }
    };
    for a in &mut actors {
        if let Some(mut c) = a.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
    let deadline = Instant::now() + Duration::from_secs(30);
    while learner.try_wait()?.is_none() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(100));
    }
    if learner.try_wait()?.is_none() {
        let _ = learner.kill();
    }
    outcome
}
