//! `legnav bench rl`: a learner trained from scratch on a small problem (Pendulum), then
//! evaluated: the check that an algorithm learns at all.

use std::time::Instant;

use anyhow::{Result, bail};
use serde::Serialize;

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
    /// TQC: its critics.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub critics: Option<usize>,
    /// SAC / TQC: the entropy coefficient at the end.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub final_alpha: Option<f32>,
}

/// Trains from scratch for `steps` env steps, then evaluates the deterministic policy; TQC with
/// `critics` critics.
pub fn run_rl(
    env: RlEnv,
    algo: RlBenchAlgo,
    steps: usize,
    seed: u64,
    episodes: usize,
    critics: usize,
) -> Result<RlBench> {
    use legnav_policy::offpolicy::{CriticKind, OffPolicy, OffPolicyConfig};
    use legnav_policy::trainer::{evaluate_policy, train_off_policy};
    use legnav_sim::pendulum::{PendulumBatch, TIME_LIMIT};
    if steps <= 100 || episodes == 0 || critics == 0 {
        bail!("--steps must exceed the 100 warm-up steps; --episodes and --critics must be at least 1");
    }
    let RlEnv::Pendulum = env;
    let start = Instant::now();
    let (policy, env_steps, updates, final_alpha) = match algo {
        RlBenchAlgo::Sac | RlBenchAlgo::Tqc => {
            let cfg = match algo {
                RlBenchAlgo::Tqc => OffPolicyConfig {
                    critic: CriticKind::Quantile { critics, quantiles: 25, drop_per_critic: 2 },
                    ..OffPolicyConfig::tqc()
                },
                _ => OffPolicyConfig::sac(),
            };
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
        critics: (algo == RlBenchAlgo::Tqc).then_some(critics),
        final_alpha,
    })
}
