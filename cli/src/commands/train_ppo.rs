//! `legnav train --single-process` with a PPO preset: CALF + PPO on LegNav in one process.
//!
//! The run directory is laid out as for SAC / TQC (`config.toml`, `sim.toml`,
//! `progress.jsonl`, `checkpoint/`, `policy.safetensors`, `tensorboard/`). Checkpoints are
//! taken between rollouts; a resumed run continues the same schedule (learning-rate decay,
//! counters, generator) on fresh episodes.

use std::io::Write;
use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use legnav_policy::device::ComputeDevice;
use legnav_policy::ppo::{Ppo, PpoStats};
use legnav_policy::run_dir::RunDir;
use legnav_service::preset::PpoPreset;
use legnav_sim::{SimConfig, VecEnv};
use serde::Serialize;
use tracing::info;

use super::single_run::{OutcomeCounts, TrainOptions, default_run_dir, prepare_run_dir, refuse_existing_run};

#[derive(Debug, Serialize)]
struct PpoProgressLine<'a> {
    env_steps: usize,
    /// PPO updates (one per rollout) and the gradient steps (minibatches) they took.
    updates: u64,
    grad_steps: u64,
    episodes: usize,
    env_steps_per_s: f64,
    grad_steps_per_s: f64,
    success_rate: f64,
    outcomes: &'a OutcomeCounts,
    mean_train_return: f32,
    #[serde(flatten)]
    stats: PpoStats,
}

/// The PPO preset of `opts`, if it names one (a built-in PPO preset, or a file with `[ppo]`).
pub fn ppo_preset(opts: &TrainOptions) -> Result<Option<PpoPreset>> {
    let mut preset = match (&opts.config, &opts.preset) {
        (Some(path), _) => {
            let text =
                std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
            if !legnav_service::preset::is_ppo_toml(&text) {
                return Ok(None);
            }
            PpoPreset::from_toml(&text, &path.display().to_string())?
        }
        (None, Some(name)) => match PpoPreset::builtin(name) {
            Some(p) => p?,
            None => return Ok(None),
        },
        (None, None) => return Ok(None),
    };
    apply_overrides(&mut preset, opts)?;
    Ok(Some(preset))
}

/// The command line's overrides on a fresh run's preset or a resumed run's config.
fn apply_overrides(preset: &mut PpoPreset, opts: &TrainOptions) -> Result<()> {
    opts.override_fields(
        &mut preset.run.total_env_steps,
        &mut preset.run.keep_policy_snapshots,
        &mut preset.seed,
        &mut preset.sim.envs,
    );
    preset.validate().map_err(anyhow::Error::msg)
}

/// Whether the run in `dir` trains PPO.
pub fn is_ppo_run(dir: &Path) -> bool {
    std::fs::read_to_string(RunDir::new(dir).config()).is_ok_and(|t| legnav_service::preset::is_ppo_toml(&t))
}

fn check_device(device: Option<ComputeDevice>) -> Result<()> {
    match device {
        None | Some(ComputeDevice::Flex) => Ok(()),
        Some(other) => bail!("PPO trains on the flex backend only (asked for --device {other})"),
    }
}

pub fn run(opts: &TrainOptions, fresh: Option<PpoPreset>) -> Result<()> {
    check_device(opts.device)?;
    if let Some(path) = &opts.init_policy {
        bail!(
            "--init-policy {}: a warm start is for SAC/TQC presets (it takes an off-policy actor and \
             encoder); PPO runs start from scratch",
            path.display()
        );
    }
    let (preset, run_dir, mut ppo) = match (&opts.resume, fresh) {
        (Some(dir), _) => {
            let path = RunDir::new(dir).config();
            let text =
                std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
            let mut preset = PpoPreset::from_toml(&text, &path.display().to_string())?;
            apply_overrides(&mut preset, opts)?;
            let mut ppo = Ppo::load_trainer(&RunDir::new(dir).checkpoint())
                .with_context(|| format!("resuming from {}", dir.display()))?;
            // The run's config.toml is what it uses: settings read at every iteration may
            // have been edited since the checkpoint; the others are refused, by name.
            let changes = ppo.retune(&preset.ppo).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
            for change in changes {
                info!(%change, "ppo setting from config.toml");
            }
            info!(dir = %dir.display(), env_steps = ppo.env_steps, updates = ppo.updates(), "resumed");
            (preset, dir.clone(), ppo)
        }
        (None, Some(preset)) => {
            let dir = opts.run_dir.clone().unwrap_or_else(|| default_run_dir(&preset.name));
            refuse_existing_run(&dir)?;
            let sim = SimConfig::profile(&preset.sim.profile)?;
            let ppo = Ppo::new(preset.ppo.clone(), sim.observation_len(), 2, preset.seed)
                .map_err(|e| anyhow::anyhow!("ppo config: {e}"))?;
            (preset, dir, ppo)
        }
        (None, None) => bail!("no PPO preset given"),
    };
    // Whole rollouts: the budget is rounded up to the next one.
    let rollout = preset.rollout_env_steps();
    let total = preset.run.total_env_steps.div_ceil(rollout) * rollout;
    let sim = preset.sim.sim_config().map_err(anyhow::Error::msg)?;
    let mut progress_file = prepare_run_dir(&run_dir, &preset.to_toml(), &sim)?;

    let model = legnav_sim::SimModel::new(sim)?;
    let names: Vec<&str> = preset.sim.scenarios.iter().map(String::as_str).collect();
    let mut settings = model.settings_for(&names, preset.sim.max_goal_distance)?;
    settings.ghost_probability = preset.sim.ghost_probability;
    // A resumed run starts fresh episodes on streams of its own.
    let env_seed = preset.seed.wrapping_add(u64::from(ppo.resumes) << 32);
    let mut venv = VecEnv::with_model(model, preset.sim.envs, env_seed, settings)?;
    ppo.begin(&mut venv)?;
    info!(
        preset = %preset.name,
        model = preset.ppo.encoder.name(),
        algo = "ppo",
        run_dir = %run_dir.display(),
        envs = preset.sim.envs,
        rollout_steps = preset.ppo.rollout_steps,
        steps = total,
        "training single-process"
    );
    let profile = Some(preset.sim.profile.as_str());
    let mut tb = legnav_service::http::open_tensorboard(&run_dir);
    let mut window = OutcomeCounts::default();
    let mut window_start = (Instant::now(), ppo.env_steps, ppo.grad_steps());
    let next_multiple = |now: usize, every: usize| (now / every + 1) * every;
    let mut next_log = next_multiple(ppo.env_steps, preset.run.log_every_env_steps);
    let mut next_checkpoint = next_multiple(ppo.env_steps, preset.run.checkpoint_every_env_steps);
    let bar = crate::progress::bar(total as u64, "env steps");
    bar.set_message(preset.name.clone());
    bar.set_position(ppo.env_steps as u64);
    while ppo.env_steps < total {
        let stats = ppo.iterate_observed(&mut venv, total, |env: &VecEnv| {
            for info in env.infos() {
                if let Some(outcome) = info.outcome {
                    window.add(outcome);
                }
            }
        })?;
        bar.set_position(ppo.env_steps as u64);
        let done = ppo.env_steps >= total;
        if ppo.env_steps >= next_log || done {
            let dt = window_start.0.elapsed().as_secs_f64().max(1e-9);
            let line = PpoProgressLine {
                env_steps: ppo.env_steps,
                updates: ppo.updates(),
                grad_steps: ppo.grad_steps(),
                episodes: ppo.episodes,
                env_steps_per_s: (ppo.env_steps - window_start.1) as f64 / dt,
                grad_steps_per_s: (ppo.grad_steps() - window_start.2) as f64 / dt,
                success_rate: window.success_rate(),
                outcomes: &window,
                mean_train_return: ppo.mean_train_return(),
                stats,
            };
            info!(
                env_steps = line.env_steps,
                updates = line.updates,
                env_steps_per_s = format!("{:.0}", line.env_steps_per_s),
                success = format!("{:.3}", line.success_rate),
                episodes = window.episodes,
                mean_return = format!("{:.2}", line.mean_train_return),
                approx_kl = format!("{:.4}", stats.approx_kl),
                explained_variance = format!("{:.3}", stats.explained_variance),
                "progress"
            );
            writeln!(progress_file, "{}", serde_json::to_string(&line)?)?;
            let mut scalars = window.scalars(line.mean_train_return);
            scalars.extend([
                ("loss/policy", f64::from(stats.policy_loss)),
                ("loss/value", f64::from(stats.value_loss)),
                ("train/entropy", f64::from(stats.entropy)),
                ("train/approx_kl", f64::from(stats.approx_kl)),
                ("train/clip_fraction", f64::from(stats.clip_fraction)),
                ("train/explained_variance", f64::from(stats.explained_variance)),
                ("train/learning_rate", stats.learning_rate),
                ("throughput/env_steps_per_s", line.env_steps_per_s),
                ("throughput/grad_steps_per_s", line.grad_steps_per_s),
                ("train/gradient_steps", line.grad_steps as f64),
            ]);
            legnav_service::http::write_scalars(&mut tb, ppo.env_steps as u64, &scalars);
            window = OutcomeCounts::default();
            window_start = (Instant::now(), ppo.env_steps, ppo.grad_steps());
            next_log = next_multiple(ppo.env_steps, preset.run.log_every_env_steps);
        }
        if ppo.env_steps >= next_checkpoint || done {
            save(&ppo, &run_dir, profile, preset.run.keep_policy_snapshots)?;
            next_checkpoint = next_multiple(ppo.env_steps, preset.run.checkpoint_every_env_steps);
        }
    }
    bar.finish_and_clear();
    info!(run_dir = %run_dir.display(), "done");
    Ok(())
}

fn save(ppo: &Ppo, run_dir: &Path, profile: Option<&str>, keep_snapshot: bool) -> Result<()> {
    let run = RunDir::new(run_dir);
    ppo.save_trainer(&run.checkpoint(), profile)?;
    let bytes = ppo.policy_bytes(ppo.updates(), profile).map_err(anyhow::Error::msg)?;
    legnav_policy::durable::write_atomically(&run.policy(), &bytes)?;
    // A snapshot is a copy for later study: failing to keep one is logged, not fatal.
    if keep_snapshot && let Err(e) = run.keep_snapshot(ppo.updates(), ppo.env_steps as u64, &bytes) {
        tracing::error!(error = %e, "could not keep the policy snapshot; the checkpoint is written");
    }
    info!(updates = ppo.updates(), "checkpoint written");
    Ok(())
}
