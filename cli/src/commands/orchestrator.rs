//! `legnav orchestrator`: the orchestrator role on its own (`legnav_service::orchestrator_role`).

use std::path::PathBuf;

use anyhow::Result;

#[derive(clap::Args)]
pub struct Args {
    #[arg(long, conflicts_with = "config")]
    pub preset: Option<String>,
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Where its state (the curriculum), its address and the TensorBoard scalars go.
    #[arg(long, value_name = "DIR")]
    pub run_dir: PathBuf,
    #[arg(long, default_value = "127.0.0.1:50052")]
    pub listen: String,
    /// The learner's gRPC address, e.g. http://learner:50051.
    #[arg(long, value_name = "URL")]
    pub learner: String,
    /// File holding the run's shared token (else $LEGNAV_TOKEN).
    #[arg(long, value_name = "FILE")]
    pub token_file: Option<PathBuf>,
    /// Prometheus `/metrics` and the dashboard (port 0: any free port; `off`).
    #[arg(long, default_value = "127.0.0.1:0")]
    pub metrics_addr: String,
    #[command(flatten)]
    pub tls: crate::args::TlsArgs,
    /// Serve beyond loopback without a token or TLS (refused otherwise).
    #[arg(long)]
    pub insecure: bool,
}

pub fn run(args: Args) -> Result<()> {
    let Args { preset, config, run_dir, listen, learner, token_file, metrics_addr, tls, insecure } = args;
    let tls = tls.apply()?;
    let preset = match (&preset, &config) {
        (None, None) if legnav_policy::run_dir::RunDir::new(&run_dir).config().exists() => {
            legnav_service::preset::TrainPreset::of_run(&run_dir)?
        }
        _ => legnav_service::preset::TrainPreset::load(preset.as_deref(), config.as_deref())?,
    };
    legnav_service::orchestrator_role::run_orchestrator(
        legnav_service::orchestrator_role::OrchestratorOptions {
            preset,
            run_dir,
            listen,
            learner,
            token: legnav_transport::auth::load_token(token_file.as_deref())?,
            metrics_addr: legnav_service::http::parse_addr(&metrics_addr)?,
            tls,
            insecure,
        },
    )?;
    Ok(())
}
