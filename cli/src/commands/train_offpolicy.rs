//! `legnav train --single-process`: CALF + SAC/TQC on LegNav in one process, the reference
//! loop the distributed service has to reproduce (PPO presets: `train_ppo.rs`).
//!
//! A run directory holds `config.toml` (the resolved preset), `sim.toml` (the resolved
//! simulator configuration), `progress.jsonl` (one line per log interval), `checkpoint/`
//! (the latest trainer checkpoint) and `policy.safetensors` (the latest policy).

use std::io::Write;
use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};
use legnav_policy::run_dir::RunDir;
use legnav_policy::trainer::OffPolicyTrainer;
use legnav_service::preset::TrainPreset;
use legnav_sim::VecEnv;
use serde::Serialize;
use tracing::info;

use super::single_run::{OutcomeCounts, TrainOptions, default_run_dir, prepare_run_dir, refuse_existing_run};

#[derive(Debug, Serialize)]
struct ProgressLine<'a> {
    env_steps: usize,
    updates: u64,
    episodes: usize,
    env_steps_per_s: f64,
    grad_steps_per_s: f64,
    success_rate: f64,
    outcomes: &'a OutcomeCounts,
    mean_train_return: f32,
    critic_loss: f32,
    actor_loss: f32,
    alpha: f32,
    entropy: f32,
    replay: usize,
}

fn load_preset(opts: &TrainOptions) -> Result<TrainPreset> {
    let mut preset = match (&opts.config, &opts.preset) {
        (None, None) => TrainPreset::builtin("sac-quick")?,
        (config, preset) => legnav_service::preset::TrainPreset::load(preset.as_deref(), config.as_deref())?,
    };
    if opts.init_policy.is_some() {
        preset.run.init_policy = opts.init_policy.clone();
    }
    apply_overrides(&mut preset, opts)?;
    Ok(preset)
}

/// The command line's overrides on a fresh run's preset or a resumed run's config.
fn apply_overrides(preset: &mut TrainPreset, opts: &TrainOptions) -> Result<()> {
    opts.override_fields(
        &mut preset.run.total_env_steps,
        &mut preset.run.keep_policy_snapshots,
        &mut preset.seed,
        &mut preset.sim.envs,
    );
    if let Some(device) = opts.device {
        preset.run.device = device;
    }
    preset.validate().map_err(anyhow::Error::msg)
}

pub fn run(opts: &TrainOptions) -> Result<()> {
    let (preset, run_dir, mut trainer) = match &opts.resume {
        Some(dir) => {
            let mut preset = legnav_service::preset::TrainPreset::of_run(dir)?;
            apply_overrides(&mut preset, opts)?;
            let checkpoint = RunDir::new(dir).checkpoint();
            let trainer =
                OffPolicyTrainer::resume_on(&checkpoint, preset.run.device.device()?, &preset.learner)
                    .with_context(|| format!("resuming from {}", dir.display()))?;
            info!(dir = %dir.display(), env_steps = trainer.progress().env_steps, updates = trainer.progress().updates, "resumed");
            (preset, dir.clone(), trainer)
        }
        None => {
            let preset = load_preset(opts)?;
            let dir = opts.run_dir.clone().unwrap_or_else(|| default_run_dir(&preset.name));
            refuse_existing_run(&dir)?;
            let learner = preset.new_learner(preset.run.device.device()?).map_err(anyhow::Error::msg)?;
            let cap = preset.run.replay_capacity;
            let trainer = OffPolicyTrainer::like_service(learner, preset.seed, cap);
            let trainer =
                if preset.run.init_policy.is_some() { trainer.acting_from_the_start() } else { trainer };
            (preset.clone(), dir, trainer)
        }
    };
    let sim = preset.sim.sim_config().map_err(anyhow::Error::msg)?;
    let mut progress_file = prepare_run_dir(&run_dir, &preset.to_toml(), &sim)?;

    let model = legnav_sim::SimModel::new(sim.clone())?;
    let names: Vec<&str> = preset.sim.scenarios.iter().map(String::as_str).collect();
    let mut settings = model.settings_for(&names, preset.sim.max_goal_distance)?;
    settings.ghost_probability = preset.sim.ghost_probability;
    // Seeded as the service's first actor; a resumed run starts fresh episodes on streams of
    // its own.
    let env_seed = legnav_policy::trainer::actor_seeds(preset.seed, 0)
        .0
        .wrapping_add(u64::from(trainer.state.resumes) << 32);
    let mut venv = VecEnv::with_model(model, preset.sim.envs, env_seed, settings)?;
    let schedule = preset.resolved_schedule();
    follow_schedule(&mut trainer, &mut venv, &schedule, preset.sim.ghost_probability)?;
    trainer.begin(&mut venv)?;
    info!(
        preset = %preset.name,
        model = preset.learner.encoder.name(),
        algo = preset.learner.critic.algo_name(),
        run_dir = %run_dir.display(),
        envs = preset.sim.envs,
        steps = preset.run.total_env_steps,
        device = %preset.run.device,
        "training single-process"
    );
    let profile = Some(preset.sim.profile.as_str());
    let mut tb = legnav_service::http::open_tensorboard(&run_dir);
    let mut window = OutcomeCounts::default();
    let mut window_start = (Instant::now(), trainer.progress().env_steps, trainer.progress().updates);
    let mut next_log = trainer.progress().env_steps + preset.run.log_every_env_steps;
    let mut next_checkpoint = trainer.progress().env_steps + preset.run.checkpoint_every_env_steps;
    let bar = crate::progress::bar(preset.run.total_env_steps as u64, "env steps");
    bar.set_message(preset.name.clone());
    bar.set_position(trainer.progress().env_steps as u64);
    while trainer.progress().env_steps < preset.run.total_env_steps {
        trainer.step(&mut venv)?;
        follow_schedule(&mut trainer, &mut venv, &schedule, preset.sim.ghost_probability)?;
        bar.set_position(trainer.progress().env_steps as u64);
        for info in venv.infos() {
            if let Some(outcome) = info.outcome {
                window.add(outcome);
            }
        }
        let p = trainer.progress().clone();
        let done = p.env_steps >= preset.run.total_env_steps;
        if p.env_steps >= next_log || done {
            let dt = window_start.0.elapsed().as_secs_f64().max(1e-9);
            let line = ProgressLine {
                env_steps: p.env_steps,
                updates: p.updates,
                episodes: p.episodes,
                env_steps_per_s: (p.env_steps - window_start.1) as f64 / dt,
                grad_steps_per_s: (p.updates - window_start.2) as f64 / dt,
                success_rate: window.success_rate(),
                outcomes: &window,
                mean_train_return: p.mean_train_return,
                critic_loss: p.last_losses.critic,
                actor_loss: p.last_losses.actor,
                alpha: p.last_losses.alpha,
                entropy: p.last_losses.entropy,
                replay: trainer.state.buffer.len(),
            };
            info!(
                env_steps = line.env_steps,
                updates = line.updates,
                env_steps_per_s = format!("{:.0}", line.env_steps_per_s),
                grad_steps_per_s = format!("{:.2}", line.grad_steps_per_s),
                success = format!("{:.3}", line.success_rate),
                episodes = window.episodes,
                mean_return = format!("{:.2}", line.mean_train_return),
                alpha = format!("{:.4}", line.alpha),
                "progress"
            );
            writeln!(progress_file, "{}", serde_json::to_string(&line)?)?;
            let mut scalars = window.scalars(line.mean_train_return);
            scalars.extend([
                ("loss/critic", f64::from(line.critic_loss)),
                ("loss/actor", f64::from(line.actor_loss)),
                ("train/alpha", f64::from(line.alpha)),
                ("train/entropy", f64::from(line.entropy)),
                ("train/init_policy_kl", f64::from(p.last_losses.init_policy_kl)),
                ("throughput/env_steps_per_s", line.env_steps_per_s),
                ("throughput/grad_steps_per_s", line.grad_steps_per_s),
                ("train/gradient_steps", p.updates as f64),
            ]);
            legnav_service::http::write_scalars(&mut tb, p.env_steps as u64, &scalars);
            window = OutcomeCounts::default();
            window_start = (Instant::now(), p.env_steps, p.updates);
            next_log = p.env_steps + preset.run.log_every_env_steps;
        }
        if p.env_steps >= next_checkpoint || done {
            save(&trainer, &run_dir, profile, preset.run.keep_policy_snapshots)?;
            next_checkpoint = p.env_steps + preset.run.checkpoint_every_env_steps;
        }
    }
    bar.finish_and_clear();
    info!(run_dir = %run_dir.display(), "done");
    Ok(())
}

/// The preset's `[[schedule]]` at the learner's update count: its learner settings (checked
/// after every env step, so an entry applies within the few updates one step pays for) and its
/// ghost probability for the next resets.
fn follow_schedule(
    trainer: &mut OffPolicyTrainer,
    venv: &mut VecEnv,
    schedule: &legnav_service::schedule::ResolvedSchedule,
    base_ghost: f32,
) -> Result<()> {
    // The learner logs its own changes.
    trainer.learner.follow_schedule(&schedule.learner).map_err(anyhow::Error::msg)?;
    let ghost = schedule.ghost_at(base_ghost, trainer.learner.updates());
    if ghost != venv.settings().ghost_probability {
        info!(
            updates = trainer.learner.updates(),
            ghost_probability = ghost,
            "schedule: the ghost probability changed"
        );
        let mut settings = venv.settings().clone();
        settings.ghost_probability = ghost;
        venv.set_settings(settings);
    }
    Ok(())
}

fn save(
    trainer: &OffPolicyTrainer,
    run_dir: &Path,
    profile: Option<&str>,
    keep_snapshot: bool,
) -> Result<()> {
    let run = RunDir::new(run_dir);
    trainer.save(&run.checkpoint(), profile)?;
    let bytes =
        trainer.learner.policy_bytes(trainer.learner.updates(), profile).map_err(anyhow::Error::msg)?;
    legnav_policy::durable::write_atomically(&run.policy(), &bytes)?;
    // A snapshot is a copy for later study: failing to keep one is logged, not fatal.
    if keep_snapshot
        && let Err(e) =
            run.keep_snapshot(trainer.learner.updates(), trainer.progress().env_steps as u64, &bytes)
    {
        tracing::error!(error = %e, "could not keep the policy snapshot; the checkpoint is written");
    }
    info!(updates = trainer.learner.updates(), "checkpoint written");
    Ok(())
}
