//! `legnav model summary` and `legnav bench learner`: parameter counts of the networks and the
//! speed of CALF's gradient steps and acting passes.

use std::time::{Duration, Instant};

use anyhow::{Result, bail};
use legnav_policy::acting::{ActMode, TokenCache};
use legnav_policy::calf::{CalfConfig, ScanPadding};
use legnav_policy::device::ComputeDevice;
use legnav_policy::encoder::EncoderSpec;
use legnav_policy::offpolicy::{OffPolicy, OffPolicyConfig, UpdatePhases};
use legnav_policy::ppo::{Ppo, PpoConfig};
use legnav_policy::replay::{Batch, ReplayBuffer};
use legnav_policy::tagd::TagdConfig;
use legnav_policy::trainer::OffPolicyTrainer;
use legnav_sim::observation::ObservationScale;
use legnav_sim::{SimConfig, VecEnv};
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use serde::Serialize;

/// The encoder in front of the heads.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ModelKind {
    /// CALF (the paper's network).
    Calf,
    /// VanillaE2E: MLP heads on the flat 662-d observation.
    Mlp,
    /// TAGD: sector descriptors with spatial and temporal attention (SAC head).
    Tagd,
}

impl ModelKind {
    pub fn name(self) -> &'static str {
        match self {
            Self::Calf => "calf",
            Self::Mlp => "mlp",
            Self::Tagd => "tagd",
        }
    }
}

pub use super::bench_rl::RlAlgo;

/// The learner configuration for a model and algorithm on this simulator configuration.
pub fn learner_config(
    model: ModelKind,
    algo: RlAlgo,
    sim: &SimConfig,
    padding: ScanPadding,
) -> OffPolicyConfig {
    let frames = sim.observation.frames;
    let calf = CalfConfig { padding, ..CalfConfig::paper(sim.lidar.rays, frames, 3 * frames + 5) };
    let base = match algo {
        RlAlgo::Sac => OffPolicyConfig::calf_sac(calf),
        RlAlgo::Tqc => OffPolicyConfig::calf_tqc(calf),
    };
    match model {
        ModelKind::Calf => base,
        // The VanillaE2E trunk (128-128) on the raw observation, the same heads after it.
        ModelKind::Mlp => OffPolicyConfig {
            encoder: EncoderSpec::Flat,
            actor_hidden: vec![128, 128],
            critic_hidden: vec![128, 128],
            ..base
        },
        ModelKind::Tagd => {
            let tagd = TagdConfig::public_code(ObservationScale::of(sim));
            match algo {
                RlAlgo::Sac => OffPolicyConfig::tagd_sac(tagd),
                RlAlgo::Tqc => OffPolicyConfig {
                    critic: OffPolicyConfig::tqc().critic,
                    target_entropy: Some(-2.0),
                    ..OffPolicyConfig::tagd_sac(tagd)
                },
            }
        }
    }
}

#[derive(Debug, Serialize)]
pub struct ModelSummary {
    pub model: &'static str,
    pub algo: &'static str,
    pub observation_len: usize,
    pub encoder: usize,
    pub actor_head: usize,
    pub critics: usize,
    pub per_critic: usize,
    /// Trainable parameters without the target copies.
    pub total: usize,
}

/// PPO with the paper's heads on `model`: CALF's public settings, the VanillaE2E trunk or TAGD.
fn ppo_config(model: ModelKind, sim: &SimConfig) -> PpoConfig {
    let base = PpoConfig::calf(CalfConfig::paper(
        sim.lidar.rays,
        sim.observation.frames,
        3 * sim.observation.frames + 5,
    ));
    match model {
        ModelKind::Calf => base,
        ModelKind::Mlp => PpoConfig {
            encoder: EncoderSpec::Flat,
            policy_hidden: vec![128, 128],
            value_hidden: vec![128, 128],
            ..base
        },
        ModelKind::Tagd => PpoConfig {
            encoder: EncoderSpec::Tagd(TagdConfig::public_code(ObservationScale::of(sim))),
            policy_hidden: vec![128, 64, 64],
            value_hidden: vec![128, 64, 64],
            ..base
        },
    }
}

pub fn summary(
    model: ModelKind,
    algo: super::bench_rl::RlBenchAlgo,
    sim: &SimConfig,
) -> Result<ModelSummary> {
    use super::bench_rl::RlBenchAlgo;
    let obs = sim.observation_len();
    let algo = match algo {
        RlBenchAlgo::Sac => RlAlgo::Sac,
        RlBenchAlgo::Tqc => RlAlgo::Tqc,
        RlBenchAlgo::Ppo => {
            let ppo = Ppo::new(ppo_config(model, sim), obs, 2, 0).map_err(anyhow::Error::msg)?;
            let (encoder, actor, value) = ppo.parameter_counts();
            return Ok(ModelSummary {
                model: model.name(),
                algo: "ppo",
                observation_len: obs,
                encoder,
                actor_head: actor,
                critics: 1,
                per_critic: value,
                total: encoder + actor + value,
            });
        }
    };
    let cfg = learner_config(model, algo, sim, ScanPadding::Zero);
    let learner = OffPolicy::new(cfg, obs, 2, 0).map_err(anyhow::Error::msg)?;
    let (encoder, actor, per_critic) = learner.parameter_counts();
    let critics = learner.critic_count();
    Ok(ModelSummary {
        model: model.name(),
        algo: algo.name(),
        observation_len: obs,
        encoder,
        actor_head: actor,
        critics,
        per_critic,
        total: encoder + actor + critics * per_critic + 1,
    })
}

#[derive(Debug, Serialize)]
#[serde(untagged)]
pub enum LearnerResult {
    /// `grad_steps_per_s` is the median of `rounds` (one rate per timed window); `phases`,
    /// each part's share of the update's wall time over every update timed.
    Update {
        algo: &'static str,
        model: &'static str,
        batch: usize,
        grad_steps_per_s: f64,
        rounds: Vec<f64>,
        timed: u64,
        phases: UpdatePhases,
    },
    /// `obs_per_s` is the median of `rounds`.
    Act { act_batch: usize, token_cache: bool, obs_per_s: f64, rounds: Vec<f64>, timed: u64 },
}

#[derive(Debug, Serialize)]
pub struct LearnerBench {
    pub bench: &'static str,
    pub backend: String,
    pub threads: usize,
    pub results: Vec<LearnerResult>,
}

/// Real observations for the timing: random-action rollouts of the Random scenario.
fn fill_replay(
    sim: &SimConfig,
    cfg: &OffPolicyConfig,
    transitions: usize,
    seed: u64,
) -> Result<ReplayBuffer> {
    // The training loop itself, with a warm-up that never ends: uniform random actions and no
    // gradient steps.
    let cfg = OffPolicyConfig { learning_starts: usize::MAX, ..cfg.clone() };
    let learner = OffPolicy::new(cfg, sim.observation_len(), 2, seed).map_err(anyhow::Error::msg)?;
    let mut trainer = OffPolicyTrainer::new(learner, seed, transitions);
    let model = legnav_sim::SimModel::new(sim.clone())?;
    let settings = model.settings_for(&["random"], 9.0)?;
    let mut venv = VecEnv::with_model(model, 64, seed, settings)?;
    trainer.begin(&mut venv)?;
    while trainer.state.buffer.len() < transitions {
        trainer.step(&mut venv)?;
    }
    Ok(trainer.state.buffer)
}

/// One measurement: the rate of each window, their median, the calls timed in all.
struct Timing {
    median: f64,
    per_round: Vec<f64>,
    iterations: u64,
}

/// How long each measurement is timed: `rounds` windows of `seconds`.
#[derive(Debug, Clone, Copy)]
pub struct Windows {
    pub seconds: f64,
    pub rounds: usize,
}

/// Rates of back-to-back windows (after one untimed warm-up call: first-use initialisation and
/// allocator growth), with their median: on a shared machine one window can land in a burst of
/// someone else's load, the median of several rarely does.
fn time<F: FnMut() -> Result<()>>(windows: Windows, min_iterations: u64, mut f: F) -> Result<Timing> {
    f()?;
    let budget = Duration::from_secs_f64(windows.seconds);
    let rounds = windows.rounds.max(1);
    let mut per_round = Vec::with_capacity(rounds);
    let mut iterations = 0;
    for _ in 0..rounds {
        let start = Instant::now();
        let mut n = 0;
        while n < min_iterations || start.elapsed() < budget {
            f()?;
            n += 1;
        }
        per_round.push(n as f64 / start.elapsed().as_secs_f64());
        iterations += n;
    }
    Ok(Timing { median: median(&per_round), per_round, iterations })
}

/// The middle value (the mean of the two middle ones for an even count); 0 for none.
pub fn median(values: &[f64]) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => 0.0,
        n if n % 2 == 1 => v[n / 2],
        n => (v[n / 2 - 1] + v[n / 2]) / 2.0,
    }
}

pub fn bench(
    model: ModelKind,
    algos: &[RlAlgo],
    batches: &[usize],
    act_batches: &[usize],
    windows: Windows,
    device: ComputeDevice,
    sim: &SimConfig,
) -> Result<LearnerBench> {
    let on = device.device()?;
    if batches.is_empty() && act_batches.is_empty() {
        bail!("nothing to time: give --batch and/or --act-batch sizes");
    }
    let mut results = Vec::new();
    let model_name = model.name();
    let obs_len = sim.observation_len();
    for &algo in algos {
        for &b in batches {
            let cfg =
                OffPolicyConfig { batch_size: b, ..learner_config(model, algo, sim, ScanPadding::Zero) };
            let buffer = fill_replay(sim, &cfg, 4096, 1)?;
            let mut learner =
                OffPolicy::new_on(cfg, obs_len, 2, 1, on.clone()).map_err(anyhow::Error::msg)?;
            let mut rng = Pcg64Mcg::seed_from_u64(2);
            let mut batch = Batch::default();
            let timing = time(windows, 3, || {
                buffer.sample(b, &mut rng, &mut batch);
                let losses = learner.update(&batch);
                if !losses.critic.is_finite() {
                    bail!("the critic loss diverged during the benchmark");
                }
                Ok(())
            })?;
            results.push(LearnerResult::Update {
                algo: algo.name(),
                model: model_name,
                batch: b,
                grad_steps_per_s: timing.median,
                rounds: timing.per_round,
                timed: timing.iterations,
                phases: learner.phases().shares(),
            });
        }
    }
    if !act_batches.is_empty() {
        let cfg = learner_config(model, RlAlgo::Sac, sim, ScanPadding::Zero);
        let buffer = fill_replay(sim, &cfg, 512, 3)?;
        let mut learner = OffPolicy::new_on(cfg, obs_len, 2, 1, on.clone()).map_err(anyhow::Error::msg)?;
        let policy = learner.policy().clone();
        let mut rng = Pcg64Mcg::seed_from_u64(4);
        for &rows in act_batches {
            let mut batch = Batch::default();
            buffer.sample(rows, &mut rng, &mut batch);
            let cached = [false, true];
            for use_cache in cached {
                if use_cache && model != ModelKind::Calf {
                    continue;
                }
                let mut cache = TokenCache::default();
                let starts = vec![false; rows];
                let mut first = true;
                let timing = time(windows, 3, || {
                    let a = if use_cache {
                        // The first call fills the cache; the timed ones encode one frame per row.
                        let s = if first { vec![true; rows] } else { starts.clone() };
                        first = false;
                        policy.act_cached(&mut cache, &batch.obs, &s, ActMode::Stochastic, &mut rng)
                    } else {
                        policy.act(&batch.obs, rows, ActMode::Stochastic, &mut rng)
                    };
                    if a.len() != 2 * rows {
                        bail!("acting returned {} values for {rows} rows", a.len());
                    }
                    Ok(())
                })?;
                results.push(LearnerResult::Act {
                    act_batch: rows,
                    token_cache: use_cache,
                    obs_per_s: timing.median * rows as f64,
                    rounds: timing.per_round.iter().map(|r| r * rows as f64).collect(),
                    timed: timing.iterations,
                });
            }
        }
    }
    Ok(LearnerBench { bench: "learner", backend: device.to_string(), threads: device.threads(), results })
}

#[cfg(test)]
mod tests {
    use super::median;

    #[test]
    fn median_by_hand() {
        assert_eq!(median(&[]), 0.0);
        assert_eq!(median(&[7.0]), 7.0);
        assert_eq!(median(&[5.0, 1.0, 3.0]), 3.0);
        assert_eq!(median(&[4.0, 1.0, 3.0, 10.0]), 3.5);
    }
}
