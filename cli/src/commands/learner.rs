//! `legnav learner`: the learner role (`legnav_service::learner_role`), with the orchestrator
//! embedded unless `--orchestrator` names one.

use std::path::PathBuf;

use anyhow::Result;
use legnav_transport::TransportKind;

#[derive(clap::Args)]
pub struct Args {
    #[arg(long, conflicts_with = "config")]
    pub preset: Option<String>,
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    #[arg(long, value_name = "DIR")]
    pub run_dir: PathBuf,
    /// Address to serve gRPC on (port 0 picks one; the bound address goes to DIR/learner.addr).
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub listen: String,
    /// Continue from DIR/checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Where the learner's networks run: `flex` (pure-Rust CPU), or with the `tch` / `cuda`
    /// cargo features `libtorch` and `cuda:N` (default: the preset's `run.device`).
    #[arg(long, value_name = "DEVICE")]
    pub device: Option<legnav_policy::device::ComputeDevice>,
    /// File holding the run's shared token (else $LEGNAV_TOKEN; never a command-line
    /// value, which every user can read in the process list).
    #[arg(long, value_name = "FILE")]
    pub token_file: Option<PathBuf>,
    /// `shm`: serve chunks and weights over iceoryx2 for actors on this host as well as
    /// over gRPC; `grpc`: gRPC only.
    #[arg(long, default_value = "shm")]
    pub transport: TransportKind,
    /// The orchestrator's address when it runs as a process of its own
    /// (`legnav orchestrator`); without it the orchestrator is embedded.
    #[arg(long, value_name = "URL")]
    pub orchestrator: Option<String>,
    #[command(flatten)]
    pub tls: crate::args::TlsArgs,
    /// Serve beyond loopback without a token or TLS (refused otherwise).
    #[arg(long)]
    pub insecure: bool,
    /// Prometheus `/metrics` (port 0: any free port, written to DIR/metrics.addr; `off`).
    #[arg(long, default_value = "127.0.0.1:0")]
    pub metrics_addr: String,
    /// Set by `legnav train`: stop (with a final checkpoint) when this process is no
    /// longer the parent.
    #[arg(long, hide = true)]
    pub supervisor_pid: Option<u32>,
}

pub fn run(args: Args) -> Result<()> {
    let Args {
        preset,
        config,
        run_dir,
        listen,
        resume,
        device,
        token_file,
        transport,
        orchestrator,
        tls,
        insecure,
        metrics_addr,
        supervisor_pid,
    } = args;
    let tls = tls.apply()?;
    let mut preset = if resume && config.is_none() && preset.is_none() {
        legnav_service::preset::TrainPreset::of_run(&run_dir)?
    } else {
        legnav_service::preset::TrainPreset::load(preset.as_deref(), config.as_deref())?
    };
    if let Some(d) = device {
        preset.run.device = d;
    }
    let metrics_addr = legnav_service::http::parse_addr(&metrics_addr)?;
    legnav_service::learner_role::run_learner(legnav_service::learner_role::LearnerOptions {
        preset,
        run_dir,
        listen,
        resume,
        token: legnav_transport::auth::load_token(token_file.as_deref())?,
        metrics_addr,
        supervisor_pid,
        transport,
        orchestrator,
        tls,
        insecure,
    })?;
    Ok(())
}
