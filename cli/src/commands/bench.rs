//! `legnav bench sim`: environment steps per second of the batched simulator.

use std::time::{Duration, Instant};

use anyhow::{Result, bail};
use legnav_sim::{SimConfig, VecEnv};
use serde::Serialize;

use super::step::{ActionMode, ActionSampler};

#[derive(Debug, Serialize)]
pub struct SimBenchResult {
    pub envs: usize,
    pub threads: usize,
    pub env_steps_per_s: f64,
    pub steps_timed: u64,
    pub seconds: f64,
    pub pedestrians: usize,
}

#[derive(Debug, Serialize)]
pub struct SimBench {
    pub bench: &'static str,
    pub profile: String,
    pub scenario: String,
    pub results: Vec<SimBenchResult>,
}

/// Number of pre-drawn action batches cycled through, so that drawing actions is not timed.
const ACTION_BATCHES: usize = 16;

pub fn run_sim(
    cfg: &SimConfig,
    scenarios: &crate::profile::ScenarioArgs,
    env_counts: &[usize],
    seconds: f64,
    seed: u64,
) -> Result<SimBench> {
    if env_counts.is_empty() {
        bail!("--envs needs at least one batch size");
    }
    let mut results = Vec::new();
    let (model, scenario) = scenarios.model(cfg.clone())?;
    for &n in env_counts {
        let settings = model.settings_for(&[scenario.as_str()], 9.0)?;
        let model = model.clone();
        let mut venv = VecEnv::with_model(model, n, seed, settings)?;
        venv.reset()?;
        let omega_max = cfg.robot.omega_max;
        let batches: Vec<Vec<f32>> = (0..ACTION_BATCHES)
            .map(|b| {
                let mut a = Vec::with_capacity(2 * n);
                for (i, env) in venv.envs().iter().enumerate() {
                    let mut s = ActionSampler::new(ActionMode::Random, seed + b as u64, i as u64);
                    a.extend_from_slice(&s.sample(env.robot().v_max, omega_max));
                }
                a
            })
            .collect();
        for b in batches.iter().take(4) {
            venv.step(b)?;
        }
        let pedestrians = venv.envs().iter().map(|e| e.crowd().n).max().unwrap_or(0);
        let budget = Duration::from_secs_f64(seconds);
        let start = Instant::now();
        let mut iterations = 0u64;
        while iterations < 3 || start.elapsed() < budget {
            venv.step(&batches[iterations as usize % ACTION_BATCHES])?;
            iterations += 1;
        }
        let elapsed = start.elapsed().as_secs_f64();
        let steps = iterations * n as u64;
        results.push(SimBenchResult {
            envs: n,
            threads: rayon::current_num_threads(),
            env_steps_per_s: steps as f64 / elapsed,
            steps_timed: steps,
            seconds: elapsed,
            pedestrians,
        });
    }
    Ok(SimBench { bench: "sim", profile: cfg.profile.clone(), scenario, results })
}

/// Which learner `legnav bench rl` runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum RlAlgo {
    Sac,
    Tqc,
}

impl RlAlgo {
    pub fn name(self) -> &'static str {
        match self {
            Self::Sac => "sac",
            Self::Tqc => "tqc",
        }
    }
}

/// Which learner `legnav bench rl` trains.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum RlBenchAlgo {
    Sac,
    Tqc,
    Ppo,
}

impl RlBenchAlgo {
    pub fn name(self) -> &'static str {
        match self {
            Self::Sac => "sac",
            Self::Tqc => "tqc",
            Self::Ppo => "ppo",
        }
    }
}

/// Environments `legnav bench rl` knows.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum RlEnv {
    Pendulum,
}

#[derive(Debug, Serialize)]
pub struct RlBench {
    pub bench: &'static str,
    pub env: &'static str,
    pub algo: &'static str,
    pub steps: usize,
    pub seed: u64,
    pub mean_return: f32,
    pub std_return: f32,
    pub episodes: usize,
    /// Env steps per second of training, each with its gradient step (wall clock).
    pub env_steps_per_s: f64,
    /// Gradient steps (PPO: minibatches).
    pub updates: u64,
    /// SAC / TQC: the entropy coefficient at the end.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub final_alpha: Option<f32>,
}

/// Trains from scratch for `steps` env steps, then evaluates the deterministic policy.
pub fn run_rl(env: RlEnv, algo: RlBenchAlgo, steps: usize, seed: u64, episodes: usize) -> Result<RlBench> {
    use legnav_policy::offpolicy::{OffPolicy, OffPolicyConfig};
    use legnav_policy::train::{evaluate_policy, train_off_policy};
    use legnav_sim::pendulum::{PendulumBatch, TIME_LIMIT};
    if steps <= 100 || episodes == 0 {
        bail!("--steps must exceed the 100 warm-up steps and --episodes must be at least 1");
    }
    let RlEnv::Pendulum = env;
    let start = Instant::now();
    let (policy, env_steps, updates, final_alpha) = match algo {
        RlBenchAlgo::Sac | RlBenchAlgo::Tqc => {
            let cfg = if algo == RlBenchAlgo::Sac { OffPolicyConfig::sac() } else { OffPolicyConfig::tqc() };
            let learner = OffPolicy::new(cfg, 3, 1, seed).map_err(anyhow::Error::msg)?;
            let mut train_env = PendulumBatch::new(1, seed);
            let (mut learner, progress) = train_off_policy(&mut train_env, learner, steps, seed)?;
            let alpha = learner.alpha();
            (learner.policy().clone(), progress.env_steps, progress.updates, Some(alpha))
        }
        RlBenchAlgo::Ppo => {
            let ppo = legnav_policy::ppo::train_pendulum(steps, seed)?;
            (ppo.policy(), ppo.env_steps, ppo.grad_steps(), None)
        }
    };
    let elapsed = start.elapsed().as_secs_f64();
    let mut eval_env = PendulumBatch::new(episodes, seed.wrapping_add(1_000_003));
    let returns = evaluate_policy(&mut eval_env, &policy, TIME_LIMIT as usize)?;
    let mean = returns.iter().sum::<f32>() / returns.len() as f32;
    let var = returns.iter().map(|r| (r - mean).powi(2)).sum::<f32>() / returns.len() as f32;
    Ok(RlBench {
        bench: "rl",
        env: "pendulum",
        algo: algo.name(),
        steps,
        seed,
        mean_return: mean,
        std_return: var.sqrt(),
        episodes,
        env_steps_per_s: env_steps as f64 / elapsed,
        updates,
        final_alpha,
    })
}
