//! `legnav orchestrator`: the orchestrator as a process of its own, with the learner's counters
//! polled from its `GetStats`.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use crate::preset::TrainPreset;
use crate::{Doing, Result, ServiceError, write_file};
use legnav_orchestrator::{Curriculum, LearnerSnapshot, Orchestrator, OrchestratorService};
use legnav_policy::run_dir::RunDir;
use legnav_proto::v1 as pb;
use tracing::info;

use crate::grpc_server::{SERVING, grpc_server, serving};
use crate::lock;
use crate::run_loop::{StatsSource, Ticks, run_ticks};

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
    /// Serve beyond loopback without a token or TLS (`check_exposure` refuses it otherwise).
    pub insecure: bool,
}

/// The orchestrator as a process of its own (clusters): the curriculum, the actor registry,
/// the run status, `/metrics` with the dashboard, and TensorBoard scalars, with the learner's
/// counters polled from its `GetStats` once a second. Its state is saved every 5 s and on
/// SIGTERM / Ctrl-C and restored on start, so a rescheduled orchestrator keeps the curriculum.
/// When the preset's env-step budget is spent it asks the learner to stop (final checkpoint).
pub fn run_orchestrator(opts: OrchestratorOptions) -> Result<()> {
    crate::grpc_server::check_exposure(
        &opts.listen,
        opts.token.is_some(),
        opts.tls.is_some(),
        opts.insecure,
    )?;
    let preset = opts.preset;
    std::fs::create_dir_all(&opts.run_dir).doing(|| format!("creating {}", opts.run_dir.display()))?;
    write_file(&RunDir::new(&opts.run_dir).config(), preset.to_toml().as_bytes())?;
    let sim = preset.sim.sim_config().map_err(ServiceError::Run)?;
    let mut orchestrator = Orchestrator::new(
        RunDir::new(&opts.run_dir).run_id(),
        preset.seed,
        opts.token.clone(),
        Curriculum::new(preset.curriculum_config()),
    );
    orchestrator.terminal_rewards = preset.sim.terminal_rewards_message();
    let state_file = RunDir::new(&opts.run_dir).orchestrator_state();
    let saved_state = match std::fs::read_to_string(&state_file) {
        Ok(text) => Some(text),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
        Err(source) => {
            return Err(ServiceError::Io {
                what: format!("reading the orchestrator state {}", state_file.display()),
                source,
            });
        }
    };
    if let Some(text) = saved_state {
        let c = Curriculum::resumed_under(&text, orchestrator.curriculum.cfg.clone()).map_err(|e| {
            ServiceError::Run(format!(
                "{} is not a usable orchestrator state file: {e}",
                state_file.display()
            ))
        })?;
        info!(version = c.version, "curriculum restored");
        orchestrator.curriculum = c;
    }
    let orchestrator = Arc::new(Mutex::new(orchestrator));
    let dashboard = crate::live_dashboard::DashboardState::new();
    let latest: Arc<Mutex<pb::LearnerStats>> = Arc::default();
    let weights: NewestWeights = Arc::default();
    if let Some(addr) = opts.metrics_addr {
        let bound =
            crate::http::serve(addr, Some(crate::live_dashboard::router(dashboard.clone())), serving())?;
        legnav_orchestrator::describe_metrics();
        write_file(&RunDir::new(&opts.run_dir).metrics_addr(), bound.to_string().as_bytes())?;
        let (w, o) = (weights.clone(), orchestrator.clone());
        let sources = crate::live_dashboard::ViewerSources {
            weights: Arc::new(move || lock(&w).clone()),
            curriculum: Arc::new(move || {
                let o = lock(&o);
                (o.curriculum.unlocked(), o.curriculum.goal_distance as f32)
            }),
        };
        crate::live_dashboard::spawn_viewer(dashboard.clone(), sim, sources)
            .doing(|| "starting the dashboard's viewer".into())?;
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .doing(|| "starting the runtime".into())?;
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
            .doing(|| format!("binding the orchestrator to {}", opts.listen))?;
        let addr = listener.local_addr().doing(|| "the orchestrator's socket".into())?;
        write_file(&RunDir::new(&run_dir).orchestrator_addr(), addr.to_string().as_bytes())?;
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
            .serve_with_incoming_shutdown(
                legnav_transport::limits::incoming(
                    listener,
                    crate::grpc_server::MAX_CONNECTIONS,
                    "orchestrator",
                ),
                shutdown,
            )
            .await
            .doing(|| "serving gRPC".into())?;
        Ok::<(), ServiceError>(())
    })?;
    let _ = std::fs::remove_file(RunDir::new(&opts.run_dir).orchestrator_addr());
    Ok(())
}

/// The newest weights (version, policy file) a separate orchestrator has fetched.
type NewestWeights = Arc<Mutex<Option<(u64, Vec<u8>)>>>;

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
                    lock(&orchestrator).shm = (!s.shm_prefix.is_empty()).then(|| legnav_proto::ShmAccess {
                        prefix: s.shm_prefix.clone(),
                        key: s.shm_key.to_vec(),
                    });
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
