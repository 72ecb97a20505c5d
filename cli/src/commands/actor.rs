//! `legnav actor`: one actor process (`legnav_actor`), its `/metrics` and its supervisor watch.

use std::path::PathBuf;

use anyhow::Result;
use legnav_transport::TransportKind;

#[derive(clap::Args)]
pub struct Args {
    /// The learner's gRPC address, e.g. http://127.0.0.1:50051.
    #[arg(long)]
    pub learner: String,
    /// The orchestrator's address if it runs apart from the learner.
    #[arg(long)]
    pub orchestrator: Option<String>,
    #[arg(long)]
    pub id: Option<u32>,
    #[arg(long, default_value = "actor")]
    pub name: String,
    /// The run's preset (TOML): its envs per actor, chunk steps and simulator profile are
    /// this actor's defaults (the flags below override them).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Environments (default: the preset's envs per actor, else 16).
    #[arg(long)]
    pub envs: Option<usize>,
    /// Steps per chunk (default: the preset's, else 16).
    #[arg(long)]
    pub chunk_steps: Option<usize>,
    /// Simulator profile (default: the preset's, else `paper`).
    #[arg(long)]
    pub profile: Option<String>,
    /// File holding the run's shared token (else $LEGNAV_TOKEN; never a command-line
    /// value, which every user can read in the process list).
    #[arg(long, value_name = "FILE")]
    pub token_file: Option<PathBuf>,
    /// Data plane: `grpc` (any host) or `shm` (iceoryx2, on the learner's host).
    #[arg(long, default_value = "grpc")]
    pub transport: TransportKind,
    #[command(flatten)]
    pub tls: crate::args::TlsArgs,
    /// Stop after this many env steps (0: until the learner goes away).
    #[arg(long, default_value_t = 0)]
    pub max_steps: u64,
    /// Give up after the learner has been unreachable this many seconds.
    #[arg(long, default_value_t = 60)]
    pub connect_timeout: u64,
    /// Prometheus `/metrics` (port 0: any free port, logged; `off`).
    #[arg(long, default_value = "127.0.0.1:0")]
    pub metrics_addr: String,
    /// Set by `legnav train`: stop when this process is no longer the parent.
    #[arg(long, hide = true)]
    pub supervisor_pid: Option<u32>,
}

pub fn run(args: Args) -> Result<()> {
    let Args {
        learner,
        orchestrator,
        id,
        name,
        config,
        envs,
        chunk_steps,
        profile,
        token_file,
        transport,
        tls,
        max_steps,
        connect_timeout,
        metrics_addr,
        supervisor_pid,
    } = args;
    let preset =
        config.as_deref().map(|c| legnav_service::preset::TrainPreset::load(None, Some(c))).transpose()?;
    let envs = envs.or(preset.as_ref().map(|p| p.service.envs_per_actor)).unwrap_or(16);
    let chunk_steps = chunk_steps.or(preset.as_ref().map(|p| p.service.chunk_steps)).unwrap_or(16);
    let profile = profile.or(preset.map(|p| p.sim.profile)).unwrap_or_else(|| "paper".into());
    if envs == 0 || chunk_steps == 0 {
        anyhow::bail!("--envs and --chunk-steps must be at least 1");
    }
    if let Some(problem) = legnav_orchestrator::actor_name_problem(&name) {
        anyhow::bail!("--name: {problem}");
    }
    // An actor only dials out: the client side of its TLS.
    tls.apply()?;
    if let Some(addr) = legnav_service::http::parse_addr(&metrics_addr)? {
        legnav_service::http::serve(addr, None, std::sync::Arc::new(legnav_actor::is_ready))?;
    }
    if let Some(pid) = supervisor_pid {
        // An actor holds nothing the run needs (the learner has it all), so it simply
        // exits once its supervisor is gone, wherever its loop happens to be waiting.
        std::thread::Builder::new().name("supervisor-watch".into()).spawn(move || {
            while std::os::unix::process::parent_id() == pid {
                std::thread::sleep(std::time::Duration::from_millis(500));
            }
            tracing::warn!(supervisor = pid, "the supervisor is gone; the actor stops");
            std::process::exit(0);
        })?;
    }
    let steps = legnav_actor::run(&legnav_actor::ActorConfig {
        learner,
        orchestrator,
        name,
        requested_id: id,
        envs,
        chunk_steps,
        profile,
        token: legnav_transport::auth::load_token(token_file.as_deref())?.map(legnav_proto::Secret::new),
        transport,
        connect_timeout: std::time::Duration::from_secs(connect_timeout),
        max_env_steps: max_steps,
    })?;
    tracing::info!(env_steps = steps, "actor done");
    Ok(())
}
