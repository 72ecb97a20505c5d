//! `legnav learner`: the learner thread, its gRPC and shared-memory servers, and the
//! orchestrator embedded in the same process unless one elsewhere is named.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use crate::preset::TrainPreset;
use crate::{Doing, Result, ServiceError, write_file};
use legnav_learner::service::LearnerService;
use legnav_learner::{LearnerCore, LearnerSettings, Shared};
use legnav_orchestrator::{Curriculum, LearnerSnapshot, Orchestrator, OrchestratorService};
use legnav_policy::run_dir::RunDir;
use legnav_proto::chunk::{Expect, Layout, ValueRanges};
use legnav_proto::v1 as pb;
use legnav_sim::SimConfig;
use legnav_transport::TransportKind;
use tracing::info;

use crate::checkpoint_present;
use crate::grpc_server::{SERVING, grpc_server, serving};
use crate::lock;
use crate::run_loop::{StatsSource, Ticks, run_ticks};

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
    /// Serve beyond loopback without a token or TLS (`check_exposure` refuses it otherwise).
    pub insecure: bool,
}

/// Runs the learner and the orchestrator until a shutdown request, Ctrl-C or SIGTERM (each
/// writes a final checkpoint), or until the preset's env-step budget is spent.
pub fn run_learner(opts: LearnerOptions) -> Result<()> {
    crate::grpc_server::check_exposure(
        &opts.listen,
        opts.token.is_some(),
        opts.tls.is_some(),
        opts.insecure,
    )?;
    let preset = &opts.preset;
    std::fs::create_dir_all(&opts.run_dir).doing(|| format!("creating {}", opts.run_dir.display()))?;
    let sim = preset.sim.sim_config().map_err(ServiceError::Run)?;
    let run = RunDir::new(&opts.run_dir);
    for (path, text) in [(run.config(), preset.to_toml()), (run.sim_config(), sim.to_toml_string())] {
        write_file(&path, text.as_bytes())?;
    }
    let run_id = run.run_id();
    // The orchestrator lives in this process unless one elsewhere is named.
    let embedded = opts.orchestrator.is_none().then(|| {
        let mut orchestrator = Orchestrator::new(
            run_id.clone(),
            preset.seed,
            opts.token.clone(),
            Curriculum::new(preset.curriculum_config()),
        );
        orchestrator.terminal_rewards = preset.sim.terminal_rewards_message();
        Arc::new(Mutex::new(orchestrator))
    });
    let _ = std::fs::remove_file(RunDir::new(&opts.run_dir).metrics_addr());
    let dashboard = crate::live_dashboard::DashboardState::new();
    if let Some(addr) = opts.metrics_addr {
        // The dashboard shows the run, so it goes with the orchestrator.
        let extra = embedded.is_some().then(|| crate::live_dashboard::router(dashboard.clone()));
        let bound = crate::http::serve(addr, extra, serving())?;
        legnav_learner::describe_metrics();
        if embedded.is_some() {
            legnav_orchestrator::describe_metrics();
        }
        write_file(&RunDir::new(&opts.run_dir).metrics_addr(), bound.to_string().as_bytes())?;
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
    let core = learner_core(&opts, shared.clone(), run_state, embedded.as_ref())?;
    let layout = core.learner.config().replay_layout(sim.observation_len());
    let expect = chunk_expectations(&layout, &sim);
    if let (Some(o), Some(_)) = (&embedded, opts.metrics_addr) {
        let (w, o) = (shared.clone(), o.clone());
        let sources = crate::live_dashboard::ViewerSources {
            weights: Arc::new(move || lock(&w).weights.as_ref().map(|w| (w.version, w.policy.to_vec()))),
            curriculum: Arc::new(move || {
                let o = lock(&o);
                (o.curriculum.unlocked(), o.curriculum.goal_distance as f32)
            }),
        };
        crate::live_dashboard::spawn_viewer(dashboard.clone(), sim.clone(), sources)
            .doing(|| "starting the dashboard's viewer".into())?;
    }
    let (commands, learner_thread) =
        legnav_learner::spawn(core).doing(|| "starting the learner thread".into())?;
    // Watched by the server loop: a learner thread that ends on its own (a panic) ends the
    // process with an error, so that the supervisor restarts it from its checkpoint.
    let learner_thread = Arc::new(learner_thread);
    let learner_died = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .doing(|| "starting the runtime".into())?;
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
        peer_limits: Default::default(),
    };
    let shm_server = match opts.transport {
        TransportKind::Shm => {
            let prefix = legnav_transport::shm::service_prefix(&run_id, &opts.run_dir);
            // A fresh key per learner process: a restarted learner's actors register again
            // (the orchestrator forgets them with it) and receive the new one.
            let key =
                legnav_transport::shm::ShmKey::generate().doing(|| "drawing the shared-memory key".into())?;
            let access = legnav_proto::ShmAccess { prefix: prefix.clone(), key: key.as_bytes().to_vec() };
            let server = legnav_transport::shm::ShmServer::spawn(
                &prefix,
                key,
                learner_service.clone(),
                rt.handle().clone(),
            )
            .doing(|| "opening the shared-memory data plane (use --transport grpc to go without)".into())?;
            if let Some(o) = &embedded {
                lock(o).shm = Some(access.clone());
            }
            lock(&shared).shm = Some(access);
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
            .doing(|| format!("binding the learner to {}", opts.listen))?;
        let addr = listener.local_addr().doing(|| "the learner's socket".into())?;
        write_file(&RunDir::new(&run_dir).learner_addr(), addr.to_string().as_bytes())?;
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
            .serve_with_incoming_shutdown(
                legnav_transport::limits::incoming(listener, crate::grpc_server::MAX_CONNECTIONS, "learner"),
                shutdown,
            )
            .await
            .doing(|| "serving gRPC".into())?;
        Ok(())
    });
    if let Some(server) = shm_server {
        server.stop();
    }
    drop(commands);
    if let Ok(handle) = Arc::try_unwrap(learner_thread) {
        let _ = handle.join();
    }
    let _ = std::fs::remove_file(RunDir::new(&opts.run_dir).learner_addr());
    if learner_died.load(std::sync::atomic::Ordering::SeqCst) {
        return Err(ServiceError::Run(
            "the learner thread panicked (see the log above); the last checkpoint is intact".into(),
        ));
    }
    result
}

/// The learner's state: resumed from the run's checkpoint (with the embedded orchestrator's
/// curriculum), or new; refuses a resume without a checkpoint and a fresh start over one.
fn learner_core(
    opts: &LearnerOptions,
    shared: Arc<Mutex<Shared>>,
    run_state: Arc<dyn Fn() -> String + Send + Sync>,
    embedded: Option<&Arc<Mutex<Orchestrator>>>,
) -> Result<LearnerCore> {
    let preset = &opts.preset;
    let settings = LearnerSettings {
        run_dir: opts.run_dir.clone(),
        profile: preset.sim.profile.clone(),
        tolerance_updates: preset.service.tolerance_updates,
        publish_every_updates: preset.service.publish_every_updates,
        checkpoint_every_updates: preset.service.checkpoint_every_updates,
        keep_policy_snapshots: preset.run.keep_policy_snapshots,
        max_policy_lag: preset.service.max_policy_lag,
        replay_capacity: preset.run.replay_capacity,
        seed: preset.seed,
        token: opts.token.clone().map(legnav_proto::Secret::new),
        schedule: preset.resolved_schedule().learner,
    };
    let has_checkpoint = checkpoint_present(&opts.run_dir)?;
    if opts.resume && !has_checkpoint {
        return Err(ServiceError::Run(format!(
            "{} holds no learner checkpoint to resume ({} is missing)",
            opts.run_dir.display(),
            legnav_learner::checkpoint_dir(&opts.run_dir).join("state.postcard").display()
        )));
    }
    let device = preset.run.device.device()?;
    info!(device = %preset.run.device, "learner networks on this device");
    Ok(if opts.resume {
        let (core, saved) = LearnerCore::resume(settings, &preset.learner, device, shared, run_state)
            .doing(|| format!("resuming the learner from {}", opts.run_dir.display()))?;
        if let Some(o) = embedded
            && !saved.is_empty()
        {
            let cfg = lock(o).curriculum.cfg.clone();
            let c = Curriculum::resumed_under(&saved, cfg).map_err(|e| {
                ServiceError::Run(format!(
                    "the curriculum saved in {}: {e}",
                    legnav_learner::checkpoint_dir(&opts.run_dir).display()
                ))
            })?;
            lock(o).curriculum = c;
        }
        if let Some(o) = embedded {
            // The ghost probability in force at the resumed count from the first reset on,
            // not the preset's `[sim]` value until the first tick.
            lock(o).curriculum.follow_schedule(core.learner.updates());
        }
        core
    } else {
        if has_checkpoint {
            return Err(ServiceError::Run(format!(
                "{} already holds a checkpoint; pass --resume to continue it",
                opts.run_dir.display()
            )));
        }
        let learner = preset.new_learner(device).map_err(ServiceError::Run)?;
        let mut core = LearnerCore::new(learner, settings, shared, run_state);
        if preset.run.init_policy.is_some() {
            core.publish_initial_weights();
            info!("the warm-started policy published: the actors act with it from their first step");
        }
        core
    })
}

/// What every chunk must be: this learner's replay layout, two actions, and only values the
/// simulator can write (a finite but absurd reward of 3e38 would make the critic's loss
/// infinite).
fn chunk_expectations(layout: &legnav_policy::replay::ObsLayout, sim: &SimConfig) -> Expect {
    Expect {
        layout: Layout {
            observation_len: layout.observation_len(),
            global_len: layout.global,
            frame_len: layout.frame_len,
        },
        action_len: 2,
        max_transitions: 1 << 16,
        ranges: Some(Arc::new(ValueRanges {
            observation: legnav_sim::envelope::observation_ranges(sim),
            action: legnav_sim::envelope::action_range(),
            reward: legnav_sim::envelope::reward_range(sim),
        })),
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
