//! `legnav train`: the service (a learner and N actors under the local supervisor) or, with
//! `--single-process`, the reference loop in this process (`train_offpolicy.rs`, `train_ppo.rs`).

use std::path::PathBuf;

use anyhow::{Context, Result};
use legnav_transport::TransportKind;

use super::single_run::TrainOptions;
use super::{train_offpolicy, train_ppo};

#[derive(clap::Args)]
pub struct Args {
    /// Run everything in this process (the reference the service is checked against).
    #[arg(long)]
    pub single_process: bool,
    /// A built-in preset: smoke, sac-quick, tqc-quick, tagd-sac-quick, sac-2core, sac-2core-half-ghost, sac-2core-shipped, sac, tqc
    /// (service and single process), ppo-quick (single process).
    #[arg(long, conflicts_with = "config")]
    pub preset: Option<String>,
    /// A preset file (TOML; see `service/presets/`).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Where checkpoints, logs and the resolved config go (default runs/<preset>-<time>).
    #[arg(long, value_name = "DIR")]
    pub run_dir: Option<PathBuf>,
    /// Continue the run in DIR from its checkpoint; the overrides given with it (`--steps`,
    /// `--seed`, `--device`, `--actors`, ...) go into the run's `config.toml`.
    #[arg(long, value_name = "DIR", conflicts_with_all = ["preset", "config", "run_dir"])]
    pub resume: Option<PathBuf>,
    /// Start the new run from this policy file's encoder and actor (a warm start; its critics
    /// start untrained: see `learner.critic_warmup_updates`). Sets the preset's
    /// `run.init_policy`; SAC/TQC presets only.
    #[arg(long, value_name = "FILE", conflicts_with = "resume")]
    pub init_policy: Option<PathBuf>,
    /// Override the preset's total env steps.
    #[arg(long)]
    pub steps: Option<usize>,
    /// Keep every checkpoint's policy in RUN_DIR/snapshots/ (the preset's
    /// `run.keep_policy_snapshots`; with `--resume`, from this point of the run on).
    #[arg(long)]
    pub keep_policy_snapshots: bool,
    /// Override the preset's seed (with `--resume`: the streams of the episodes from now on).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Single-process: override the number of environments (also on a resume).
    #[arg(long)]
    pub envs: Option<usize>,
    /// Where the learner's networks run: `flex` (pure-Rust CPU), or with the `tch` / `cuda`
    /// cargo features `libtorch` and `cuda:N` (default: the preset's `run.device`).
    #[arg(long, value_name = "DEVICE")]
    pub device: Option<legnav_policy::device::ComputeDevice>,
    /// Service: number of actor processes.
    #[arg(long)]
    pub actors: Option<usize>,
    /// Service: environments per actor.
    #[arg(long)]
    pub envs_per_actor: Option<usize>,
    /// Service data plane for chunks and weights: `shm` (iceoryx2 shared memory, the local
    /// default) or `grpc`. The control plane is gRPC either way.
    #[arg(long, default_value = "shm")]
    pub transport: TransportKind,
    /// File holding the run's shared token (else $LEGNAV_TOKEN; never a command-line
    /// value, which every user can read in the process list).
    #[arg(long, value_name = "FILE")]
    pub token_file: Option<PathBuf>,
    /// The learner's Prometheus `/metrics` (port 0: any free port, written to
    /// RUN_DIR/metrics.addr; `off`: none). With a fixed port P, actor i serves on P + 1 + i.
    #[arg(long, default_value = "127.0.0.1:0")]
    pub metrics_addr: String,
}

pub fn run(args: Args) -> Result<()> {
    let Args {
        single_process,
        preset,
        config,
        run_dir,
        resume,
        init_policy,
        steps,
        keep_policy_snapshots,
        seed,
        envs,
        device,
        actors,
        envs_per_actor,
        transport,
        token_file,
        metrics_addr,
    } = args;
    // Absolute, so that the learner finds it whatever directory it runs in.
    let init_policy = init_policy
        .map(|path| std::fs::canonicalize(&path).with_context(|| format!("--init-policy {}", path.display())))
        .transpose()?;
    if single_process {
        return in_this_process(&TrainOptions {
            preset,
            config,
            run_dir,
            resume,
            init_policy,
            steps,
            keep_policy_snapshots,
            seed,
            envs,
            device,
        });
    }
    let (mut p, run_dir, resume) = match &resume {
        Some(dir) => (legnav_service::preset::TrainPreset::of_run(dir)?, dir.clone(), true),
        None => {
            let p = legnav_service::preset::TrainPreset::load(preset.as_deref(), config.as_deref())?;
            let dir = run_dir.unwrap_or_else(|| super::single_run::default_run_dir(&p.name));
            (p, dir, false)
        }
    };
    if let Some(n) = actors {
        p.service.actors = n;
    }
    if let Some(b) = envs_per_actor {
        p.service.envs_per_actor = b;
    }
    if let Some(s) = steps {
        p.service.total_env_steps = s as u64;
    }
    p.run.keep_policy_snapshots |= keep_policy_snapshots;
    if let Some(s) = seed {
        p.seed = s;
    }
    if let Some(d) = device {
        p.run.device = d;
    }
    if init_policy.is_some() {
        p.run.init_policy = init_policy;
    }
    p.validate().map_err(anyhow::Error::msg)?;
    let metrics_addr = legnav_service::http::parse_addr(&metrics_addr)?;
    legnav_service::supervisor::run_train(legnav_service::supervisor::TrainServiceOptions {
        preset: p,
        run_dir,
        resume,
        token: legnav_transport::auth::load_token(token_file.as_deref())?,
        metrics_addr,
        transport,
    })?;
    Ok(())
}

/// The reference loop in this process: PPO presets (and runs) take their own.
fn in_this_process(opts: &TrainOptions) -> Result<()> {
    if opts.resume.as_deref().is_some_and(train_ppo::is_ppo_run) {
        return train_ppo::run(opts, None);
    }
    if opts.resume.is_none()
        && let Some(preset) = train_ppo::ppo_preset(opts)?
    {
        return train_ppo::run(opts, Some(preset));
    }
    train_offpolicy::run(opts)
}
