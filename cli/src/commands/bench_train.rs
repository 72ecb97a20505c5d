//! `legnav bench train`: end-to-end env-steps/s of the service (`legnav train`: learner +
//! orchestrator + N actor processes over shared memory and/or gRPC) against the single-process loop with the same
//! preset, the same number of environments and the same samples-per-insert ratio.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use legnav_policy::offpolicy::OffPolicy;
use legnav_policy::trainer::OffPolicyTrainer;
use legnav_service::preset::TrainPreset;
use legnav_sim::{SimModel, VecEnv};
use legnav_transport::TransportKind;
use serde::Serialize;

#[derive(Debug, Serialize)]
pub struct TrainBenchResult {
    /// `single-process` or `service`.
    pub mode: &'static str,
    pub actors: usize,
    /// Service only: the data plane.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub transport: Option<&'static str>,
    pub envs: usize,
    pub env_steps_per_s: f64,
    pub grad_steps_per_s: f64,
    /// Transitions collected and gradient steps taken in the timed window: the counts behind
    /// the rates (the service's ratio can be off its target by up to one chunk's updates plus
    /// twice the limiter's tolerance over any window).
    pub env_steps: u64,
    pub grad_steps: u64,
    pub seconds: f64,
    /// Service only: 1 − service / single-process env-steps/s at the same env count.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub overhead: Option<f64>,
}

#[derive(Debug, Serialize)]
pub struct TrainBench {
    pub bench: &'static str,
    pub preset: String,
    pub threads: usize,
    pub results: Vec<TrainBenchResult>,
}

/// What one timed window counted.
struct Window {
    env_steps: u64,
    grad_steps: u64,
    seconds: f64,
}

impl Window {
    fn rates(&self) -> (f64, f64) {
        (self.env_steps as f64 / self.seconds, self.grad_steps as f64 / self.seconds)
    }
}

/// The single-process loop with `envs` environments, timed for `seconds` after its warm-up.
fn single_process(preset: &TrainPreset, envs: usize, seconds: f64) -> Result<Window> {
    let sim = preset.sim.sim_config().map_err(anyhow::Error::msg)?;
    let learner = OffPolicy::new(preset.learner.clone(), sim.observation_len(), 2, preset.seed)
        .map_err(|e| anyhow::anyhow!("learner config: {e}"))?;
    let mut trainer = OffPolicyTrainer::like_service(learner, preset.seed, preset.run.replay_capacity);
    let model = SimModel::new(sim)?;
    let names: Vec<&str> = preset.sim.scenarios.iter().map(String::as_str).collect();
    let mut settings = model.settings_for(&names, preset.sim.max_goal_distance)?;
    settings.ghost_probability = preset.sim.ghost_probability;
    let env_seed = legnav_policy::trainer::actor_seeds(preset.seed, 0).0;
    let mut venv = VecEnv::with_model(model, envs, env_seed, settings)?;
    trainer.begin(&mut venv)?;
    while trainer.progress().env_steps <= preset.learner.learning_starts {
        trainer.step(&mut venv)?;
    }
    let (start, steps0, updates0) =
        (Instant::now(), trainer.progress().env_steps, trainer.progress().updates);
    while start.elapsed().as_secs_f64() < seconds {
        trainer.step(&mut venv)?;
    }
    let dt = start.elapsed().as_secs_f64();
    let p = trainer.progress();
    Ok(Window { env_steps: (p.env_steps - steps0) as u64, grad_steps: p.updates - updates0, seconds: dt })
}

/// `legnav train` with `actors` actors, timed for `seconds` once the warm-up is over.
fn service(
    preset: &TrainPreset,
    actors: usize,
    transport: TransportKind,
    seconds: f64,
    dir: &Path,
) -> Result<Window> {
    let run = dir.join(format!("service-{actors}-{}", transport.name()));
    std::fs::create_dir_all(dir)?;
    let config = dir.join(format!("preset-{actors}.toml"));
    std::fs::write(&config, preset.to_toml())?;
    let exe = std::env::current_exe().context("locating the legnav binary")?;
    let mut child = Command::new(exe)
        .args(["train", "--config"])
        .arg(&config)
        .arg("--run-dir")
        .arg(&run)
        .args(["--actors", &actors.to_string(), "--metrics-addr", "off"])
        .args(["--transport", transport.name()])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .context("starting `legnav train`")?;
    let measured = (|| -> Result<Window> {
        let started = Instant::now();
        let addr = loop {
            if let Ok(a) = std::fs::read_to_string(legnav_policy::run_dir::RunDir::new(&run).learner_addr()) {
                break format!("http://{}", a.trim());
            }
            if child.try_wait()?.is_some() {
                bail!("`legnav train` exited during start-up");
            }
            if started.elapsed() > Duration::from_secs(120) {
                bail!("the service did not start within 120 s");
            }
            std::thread::sleep(Duration::from_millis(100));
        };
        // The run's token: ours from the environment, else the one the run made for itself.
        let token = match legnav_transport::auth::load_token(None)? {
            Some(t) => Some(t),
            None => legnav_service::supervisor::saved_run_token(&legnav_policy::run_dir::RunDir::new(&run))?,
        };
        let warm = loop {
            if let Ok(s) = legnav_service::status_client::fetch_status(&addr, token.as_deref())
                && s.transitions_inserted > preset.learner.learning_starts as u64
                && s.actors.iter().filter(|a| a.alive).count() == actors
            {
                break s;
            }
            if started.elapsed() > Duration::from_secs(300) {
                bail!("the service never got past its warm-up");
            }
            std::thread::sleep(Duration::from_millis(200));
        };
        let t0 = Instant::now();
        std::thread::sleep(Duration::from_secs_f64(seconds));
        let s = legnav_service::status_client::fetch_status(&addr, token.as_deref())?;
        Ok(Window {
            env_steps: s.transitions_inserted - warm.transitions_inserted,
            grad_steps: s.learner_updates - warm.learner_updates,
            seconds: t0.elapsed().as_secs_f64(),
        })
    })();
    // SIGTERM: the supervisor asks the learner for its final checkpoint and stops the actors.
    let _ = nix::sys::signal::kill(nix::unistd::Pid::from_raw(child.id() as i32), nix::sys::signal::SIGTERM);
    let deadline = Instant::now() + Duration::from_secs(60);
    while child.try_wait()?.is_none() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(100));
    }
    let _ = child.kill();
    let _ = child.wait();
    measured
}

pub fn run(
    mut preset: TrainPreset,
    actor_counts: &[usize],
    transports: &[TransportKind],
    seconds: f64,
) -> Result<TrainBench> {
    if actor_counts.is_empty() || actor_counts.contains(&0) {
        bail!("--actors needs one or more positive actor counts");
    }
    if transports.is_empty() {
        bail!("--transport needs one or more of shm, grpc");
    }
    preset.service.total_env_steps = 0;
    let dir = tempfile::tempdir().context("a scratch directory for the service runs")?;
    let mut results = Vec::new();
    for &actors in actor_counts {
        let envs = actors * preset.service.envs_per_actor;
        let single = single_process(&preset, envs, seconds)?;
        let (single_steps, single_updates) = single.rates();
        results.push(TrainBenchResult {
            mode: "single-process",
            actors: 0,
            transport: None,
            envs,
            env_steps_per_s: single_steps,
            grad_steps_per_s: single_updates,
            env_steps: single.env_steps,
            grad_steps: single.grad_steps,
            seconds,
            overhead: None,
        });
        for &transport in transports {
            let window = service(&preset, actors, transport, seconds, dir.path())?;
            let (steps, updates) = window.rates();
            results.push(TrainBenchResult {
                mode: "service",
                actors,
                transport: Some(transport.name()),
                envs,
                env_steps_per_s: steps,
                grad_steps_per_s: updates,
                env_steps: window.env_steps,
                grad_steps: window.grad_steps,
                seconds,
                overhead: Some(1.0 - steps / single_steps.max(1e-9)),
            });
        }
    }
    Ok(TrainBench {
        bench: "train",
        preset: preset.name.clone(),
        threads: rayon::current_num_threads(),
        results,
    })
}
