//! The single-process off-policy loop over any [`BatchEnv`], and deterministic evaluation.

use legnav_sim::batch::BatchEnv;
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;

use crate::offpolicy::{Losses, OffPolicy};
use crate::replay::{Batch, ReplayBuffer};

#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct TrainProgress {
    pub env_steps: usize,
    pub updates: u64,
    pub episodes: usize,
    /// Mean return of the training episodes finished so far (stochastic policy).
    pub mean_train_return: f32,
    pub last_losses: Losses,
}

/// Collects `steps` env steps (counted over the whole batch), one gradient step per env step
/// after the warm-up of uniform random actions.
pub fn train_off_policy(
    env: &mut dyn BatchEnv,
    learner: &mut OffPolicy,
    steps: usize,
    seed: u64,
) -> Result<TrainProgress, legnav_sim::SimError> {
    let (n, o, a) = (env.num_envs(), env.observation_len(), env.action_len());
    let cfg = learner.config().clone();
    let mut buffer = ReplayBuffer::new(cfg.buffer_size.min(steps.max(1)), o, a);
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    let mut batch = Batch::default();
    env.reset_all()?;
    let mut obs = env.observations().to_vec();
    let mut returns = vec![0.0f32; n];
    let mut finished: Vec<f32> = Vec::new();
    let mut progress = TrainProgress::default();
    while progress.env_steps < steps {
        let actions: Vec<f32> = if progress.env_steps < cfg.learning_starts {
            (0..n * a).map(|_| rng.random_range(-1.0f32..1.0)).collect()
        } else {
            learner.act(&obs, n, false)
        };
        env.step_normalised(&actions)?;
        let (next, fin) = (env.observations(), env.final_observations());
        for i in 0..n {
            let ended = env.terminated()[i] || env.truncated()[i];
            let next_row = if ended { &fin[i * o..(i + 1) * o] } else { &next[i * o..(i + 1) * o] };
            buffer.push(
                &obs[i * o..(i + 1) * o],
                &actions[i * a..(i + 1) * a],
                env.rewards()[i],
                next_row,
                env.terminated()[i],
            );
            returns[i] += env.rewards()[i];
            if ended {
                finished.push(returns[i]);
                returns[i] = 0.0;
            }
        }
        obs.copy_from_slice(env.observations());
        progress.env_steps += n;
        if progress.env_steps > cfg.learning_starts {
            for _ in 0..n {
                buffer.sample(cfg.batch_size, &mut rng, &mut batch);
                progress.last_losses = learner.update(&batch);
            }
        }
    }
    progress.updates = learner.updates();
    progress.episodes = finished.len();
    let recent = &finished[finished.len().saturating_sub(10)..];
    progress.mean_train_return =
        if recent.is_empty() { f32::NAN } else { recent.iter().sum::<f32>() / recent.len() as f32 };
    Ok(progress)
}

/// Runs every environment of `env` for exactly one episode with the deterministic policy and
/// returns the episode returns (at most `max_steps` steps each).
pub fn evaluate(
    env: &mut dyn BatchEnv,
    learner: &mut OffPolicy,
    max_steps: usize,
) -> Result<Vec<f32>, legnav_sim::SimError> {
    let n = env.num_envs();
    env.reset_all()?;
    let mut returns = vec![0.0f32; n];
    let mut done = vec![false; n];
    for _ in 0..max_steps {
        let actions = learner.act(env.observations(), n, true);
        env.step_normalised(&actions)?;
        for i in 0..n {
            if !done[i] {
                returns[i] += env.rewards()[i];
                done[i] = env.terminated()[i] || env.truncated()[i];
            }
        }
        if done.iter().all(|&d| d) {
            break;
        }
    }
    Ok(returns)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::offpolicy::{CriticKind, OffPolicyConfig, quantile_huber_loss};
    use burn::prelude::*;
    use legnav_sim::pendulum::PendulumBatch;

    /// The quantile Huber loss by hand: one critic, two atoms at τ = 0.25 and 0.75, one target.
    #[test]
    fn quantile_huber_by_hand() {
        let dev = crate::cpu_device();
        let current = Tensor::<3>::from_data(TensorData::new(vec![0.0f32, 3.0], [1, 1, 2]), &dev);
        let target = Tensor::<2>::from_data(TensorData::new(vec![1.5f32], [1, 1]), &dev);
        // δ = 1.5 − 0 = 1.5 → H = 1.0, weight |0.25 − 0| = 0.25 → 0.25;
        // δ = 1.5 − 3 = −1.5 → H = 1.0, weight |0.75 − 1| = 0.25 → 0.25. Mean = 0.25.
        let loss = quantile_huber_loss(current, target, 1, 2, 1, &dev);
        let v = loss.into_data().try_to_vec::<f32>().unwrap()[0];
        assert!((v - 0.25).abs() < 1e-6, "{v}");
        let current = Tensor::<3>::from_data(TensorData::new(vec![0.0f32, 0.0], [1, 1, 2]), &dev);
        let target = Tensor::<2>::from_data(TensorData::new(vec![0.5f32], [1, 1]), &dev);
        // δ = 0.5 inside the quadratic zone: H = 0.125; weights 0.25 and 0.75: mean 0.0625.
        let v =
            quantile_huber_loss(current, target, 1, 2, 1, &dev).into_data().try_to_vec::<f32>().unwrap()[0];
        assert!((v - 0.0625).abs() < 1e-6, "{v}");
    }

    /// A learner too short to be good still has to beat an untrained one by a wide margin: a
    /// broken update (wrong sign, no bootstrap, frozen actor) stays near −1200.
    fn learns(kind: CriticKind, steps: usize) -> f32 {
        let cfg = OffPolicyConfig { critic: kind, ..OffPolicyConfig::sac() };
        let mut learner = OffPolicy::new(cfg, 3, 1, 1);
        let mut env = PendulumBatch::new(1, 1);
        let p = train_off_policy(&mut env, &mut learner, steps, 1).unwrap();
        assert_eq!(p.updates as usize, steps - 100);
        let mut eval = PendulumBatch::new(10, 99);
        let r = evaluate(&mut eval, &mut learner, 200).unwrap();
        r.iter().sum::<f32>() / r.len() as f32
    }

    #[test]
    fn sac_learns_pendulum_quickly() {
        let mean = learns(CriticKind::Twin, 6000);
        assert!(mean > -700.0, "SAC after 6k steps: mean return {mean}");
    }

    #[test]
    fn tqc_learns_pendulum_quickly() {
        // sb3-contrib's 2 critics × 25 atoms keep this test short; the bench uses the paper's 5.
        let mean = learns(CriticKind::Quantile { critics: 2, quantiles: 25, drop_per_critic: 2 }, 6000);
        assert!(mean > -700.0, "TQC after 6k steps: mean return {mean}");
    }
}
