//! The single-process off-policy loop over any [`BatchEnv`], resumable from a trainer
//! checkpoint, and deterministic evaluation.

use std::collections::VecDeque;
use std::path::Path;

use legnav_sim::batch::BatchEnv;
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};

use crate::acting::{ActMode, TokenCache};
use crate::offpolicy::{Losses, OffPolicy, OffPolicyConfig};
use crate::policy_file::CheckpointError;
use crate::replay::{Batch, ReplayBuffer};

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct TrainProgress {
    pub env_steps: usize,
    pub updates: u64,
    pub episodes: usize,
    /// Mean return of the last ten training episodes (stochastic policy).
    pub mean_train_return: f32,
    pub last_losses: Losses,
}

/// How the service's actor `actor_id` seeds itself for run seed `run_seed`: its `VecEnv` and
/// its generator of warm-up actions and acting noise.
pub fn actor_seeds(run_seed: u64, actor_id: u32) -> (u64, u64) {
    let env_seed = run_seed ^ (u64::from(actor_id) + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15);
    (env_seed, env_seed ^ 0xac7)
}

/// What the loop carries between steps and across a checkpoint. The environments are not in
/// it: a resumed run starts fresh episodes (seeded from the run seed and the resume count).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LoopState {
    pub buffer: ReplayBuffer,
    /// Warm-up actions and acting noise, and mini-batch sampling unless `sample_rng` is set
    /// (Pcg64Mcg).
    pub rng: Pcg64Mcg,
    /// Mini-batch sampling on a generator of its own, as the service's learner does (its
    /// actors draw actions on theirs): see [`OffPolicyTrainer::like_service`].
    #[serde(default)]
    pub sample_rng: Option<Pcg64Mcg>,
    pub progress: TrainProgress,
    recent_returns: VecDeque<f32>,
    /// Gradient steps earned by collected transitions but not yet taken.
    owed_updates: f64,
    pub resumes: u32,
}

/// SAC / TQC over a batch of environments: act, step, store, then the gradient steps the
/// configured replay ratio asks for.
pub struct OffPolicyTrainer {
    pub learner: OffPolicy,
    pub state: LoopState,
    batch: Batch,
    obs: Vec<f32>,
    returns: Vec<f32>,
    episode_start: Vec<bool>,
    cache: TokenCache,
    /// Uniform actions until `learning_starts` (the paper's warm-up); off for a warm-started
    /// learner, whose policy acts from the first step.
    uniform_warmup: bool,
}

impl OffPolicyTrainer {
    /// A trainer whose replay buffer holds at most `replay_cap` transitions (the config's
    /// buffer size if smaller).
    pub fn new(learner: OffPolicy, seed: u64, replay_cap: usize) -> Self {
        let cfg = learner.config();
        let buffer = cfg.replay_buffer(learner.observation_len(), learner.action_len(), replay_cap);
        let state = LoopState {
            buffer,
            rng: Pcg64Mcg::seed_from_u64(seed),
            progress: TrainProgress::default(),
            recent_returns: VecDeque::new(),
            owed_updates: 0.0,
            resumes: 0,
            sample_rng: None,
        };
        Self::from_parts(learner, state)
    }

    /// A trainer that draws exactly what the service does with one actor (id 0) for run seed
    /// `run_seed`: actions from that actor's generator, mini-batches from the learner's. Step
    /// it on a `VecEnv` seeded with [`actor_seeds`]`(run_seed, 0).0`; with the service in
    /// strict lock-step, chunks of one step and weights published after every update, both
    /// make the same updates.
    pub fn like_service(learner: OffPolicy, run_seed: u64, replay_cap: usize) -> Self {
        let mut t = Self::new(learner, actor_seeds(run_seed, 0).1, replay_cap);
        t.state.sample_rng = Some(Pcg64Mcg::seed_from_u64(run_seed));
        t
    }

    fn from_parts(learner: OffPolicy, state: LoopState) -> Self {
        Self {
            learner,
            state,
            batch: Batch::default(),
            obs: Vec::new(),
            returns: Vec::new(),
            episode_start: Vec::new(),
            cache: TokenCache::default(),
            uniform_warmup: true,
        }
    }

    /// Acts with the learner's policy from the first step instead of uniformly until
    /// `learning_starts` (updates still wait for it): for a learner warm-started from a policy
    /// file, whose first transitions should be its policy's.
    pub fn acting_from_the_start(mut self) -> Self {
        self.uniform_warmup = false;
        self
    }

    /// Resets every environment and starts collecting.
    pub fn begin(&mut self, env: &mut dyn BatchEnv) -> Result<(), legnav_sim::SimError> {
        let (o, a) = (self.learner.observation_len(), self.learner.action_len());
        if env.observation_len() != o || env.action_len() != a {
            return Err(legnav_sim::SimError::Shape(format!(
                "the learner expects {o} observation and {a} action values, the environment has {} and {}",
                env.observation_len(),
                env.action_len()
            )));
        }
        env.reset_all()?;
        self.obs = env.observations().to_vec();
        self.returns = vec![0.0; env.num_envs()];
        self.episode_start = vec![true; env.num_envs()];
        self.cache.invalidate();
        Ok(())
    }

    pub fn progress(&self) -> &TrainProgress {
        &self.state.progress
    }

    /// One step of every environment, then the gradient steps it pays for. Returns the
    /// returns of the episodes that ended.
    pub fn step(&mut self, env: &mut dyn BatchEnv) -> Result<Vec<f32>, legnav_sim::SimError> {
        let (n, o, a) = (env.num_envs(), self.learner.observation_len(), self.learner.action_len());
        let cfg = self.learner.config().clone();
        let st = &mut self.state;
        let actions: Vec<f32> = if self.uniform_warmup && st.progress.env_steps < cfg.learning_starts {
            (0..n * a).map(|_| st.rng.random_range(-1.0f32..1.0)).collect()
        } else {
            let policy = self.learner.policy();
            policy.act_cached(
                &mut self.cache,
                &self.obs,
                &self.episode_start,
                ActMode::Stochastic,
                &mut st.rng,
            )
        };
        env.step_normalised(&actions)?;
        let (next, fin) = (env.observations(), env.final_observations());
        let mut ended_returns = Vec::new();
        for i in 0..n {
            let ended = env.terminated()[i] || env.truncated()[i];
            let next_row = if ended { &fin[i * o..(i + 1) * o] } else { &next[i * o..(i + 1) * o] };
            st.buffer.push(
                i as u64,
                &self.obs[i * o..(i + 1) * o],
                &actions[i * a..(i + 1) * a],
                env.rewards()[i],
                next_row,
                env.terminated()[i],
            );
            self.returns[i] += env.rewards()[i];
            self.episode_start[i] = ended;
            if ended {
                ended_returns.push(self.returns[i]);
                st.recent_returns.push_back(self.returns[i]);
                if st.recent_returns.len() > 10 {
                    st.recent_returns.pop_front();
                }
                st.progress.episodes += 1;
                self.returns[i] = 0.0;
            }
        }
        self.obs.copy_from_slice(env.observations());
        st.progress.env_steps += n;
        if st.progress.env_steps > cfg.learning_starts {
            st.owed_updates += n as f64 * cfg.updates_per_transition;
            while st.owed_updates >= 1.0 {
                let rng = st.sample_rng.as_mut().unwrap_or(&mut st.rng);
                self.learner.sample_batch(&st.buffer, rng, &mut self.batch);
                st.progress.last_losses = self.learner.update(&self.batch);
                st.owed_updates -= 1.0;
                // The cached tokens of older frames came from the CNN before this update.
                self.cache.invalidate();
            }
        }
        st.progress.updates = self.learner.updates();
        st.progress.mean_train_return = if st.recent_returns.is_empty() {
            f32::NAN
        } else {
            st.recent_returns.iter().sum::<f32>() / st.recent_returns.len() as f32
        };
        Ok(ended_returns)
    }

    /// Writes a trainer checkpoint (networks, optimisers, α, generators, counters, replay).
    pub fn save(&self, dir: &Path, profile: Option<&str>) -> Result<(), CheckpointError> {
        self.learner.save_trainer(dir, &self.state, self.learner.updates(), profile)
    }

    /// Continues from a trainer checkpoint under the run's learner settings of now
    /// ([`OffPolicy::load_trainer_under`]); call [`OffPolicyTrainer::begin`] next.
    pub fn resume(dir: &Path, config: &OffPolicyConfig) -> Result<Self, CheckpointError> {
        Self::resume_on(dir, crate::cpu_device(), config)
    }

    /// The same with the learner on `device`.
    pub fn resume_on(
        dir: &Path,
        device: crate::device::Device,
        config: &OffPolicyConfig,
    ) -> Result<Self, CheckpointError> {
        let (learner, mut state): (OffPolicy, LoopState) =
            OffPolicy::load_trainer_under(dir, device, config)?;
        if state.buffer.layout().observation_len() != learner.observation_len() {
            return Err(CheckpointError::Mismatch(
                dir.display().to_string(),
                "the replay buffer's observation size differs from the networks'".into(),
            ));
        }
        state.resumes += 1;
        Ok(Self::from_parts(learner, state))
    }
}

/// Collects `steps` env steps (counted over the whole batch) with the configured replay ratio,
/// after the warm-up of uniform random actions.
pub fn train_off_policy(
    env: &mut dyn BatchEnv,
    learner: OffPolicy,
    steps: usize,
    seed: u64,
) -> Result<(OffPolicy, TrainProgress), legnav_sim::SimError> {
    let mut trainer = OffPolicyTrainer::new(learner, seed, steps.max(1));
    trainer.begin(env)?;
    while trainer.progress().env_steps < steps {
        trainer.step(env)?;
    }
    let progress = trainer.progress().clone();
    Ok((trainer.learner, progress))
}

/// Runs every environment of `env` for exactly one episode with the deterministic policy and
/// returns the episode returns (at most `max_steps` steps each).
pub fn evaluate(
    env: &mut dyn BatchEnv,
    learner: &mut OffPolicy,
    max_steps: usize,
) -> Result<Vec<f32>, legnav_sim::SimError> {
    evaluate_policy(env, learner.policy(), max_steps)
}

/// [`evaluate`] for any policy (PPO's, or one loaded from a policy file).
pub fn evaluate_policy(
    env: &mut dyn BatchEnv,
    policy: &crate::acting::Policy,
    max_steps: usize,
) -> Result<Vec<f32>, legnav_sim::SimError> {
    let n = env.num_envs();
    env.reset_all()?;
    let mut returns = vec![0.0f32; n];
    let mut done = vec![false; n];
    let mut unused = Pcg64Mcg::seed_from_u64(0);
    for _ in 0..max_steps {
        let actions = policy.act(env.observations(), n, ActMode::Deterministic, &mut unused);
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
    use crate::offpolicy::{CriticKind, OffPolicyConfig};
    use legnav_sim::pendulum::PendulumBatch;

    /// The quantile Huber loss by hand: one critic, two atoms at τ = 0.25 and 0.75, one target.
    /// A learner too short to be good still has to beat an untrained one by a wide margin: a
    /// broken update (wrong sign, no bootstrap, frozen actor) stays near −1200.
    fn learns(kind: CriticKind, steps: usize) -> f32 {
        let cfg = OffPolicyConfig { critic: kind, ..OffPolicyConfig::sac() };
        let learner = OffPolicy::new(cfg, 3, 1, 1).unwrap();
        let mut env = PendulumBatch::new(1, 1);
        let (mut learner, p) = train_off_policy(&mut env, learner, steps, 1).unwrap();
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

#[cfg(test)]
mod resume_tests {
    use super::*;
    use crate::offpolicy::OffPolicyConfig;
    use legnav_sim::pendulum::PendulumBatch;

    fn small() -> OffPolicyConfig {
        OffPolicyConfig {
            actor_hidden: vec![32, 32],
            critic_hidden: vec![32, 32],
            batch_size: 32,
            learning_starts: 40,
            ..OffPolicyConfig::tqc()
        }
    }

    /// `acting_from_the_start` acts with the policy during the warm-up: the same episodes as
    /// a trainer whose warm-up is over (no update in either yet), unlike the uniform warm-up.
    #[test]
    fn a_trainer_acting_from_the_start_skips_the_uniform_warm_up() {
        let run = |learning_starts: usize, acting: bool| {
            let cfg = OffPolicyConfig { learning_starts, updates_per_transition: 0.001, ..small() };
            let trainer = OffPolicyTrainer::new(OffPolicy::new(cfg, 3, 1, 9).unwrap(), 5, 1000);
            let mut trainer = if acting { trainer.acting_from_the_start() } else { trainer };
            let mut env = PendulumBatch::new(2, 1);
            trainer.begin(&mut env).unwrap();
            for _ in 0..5 {
                trainer.step(&mut env).unwrap();
            }
            assert_eq!(trainer.progress().updates, 0);
            env.observations().to_vec()
        };
        let policy_from_the_start = run(0, false);
        assert_eq!(run(1000, true), policy_from_the_start);
        assert_ne!(run(1000, false), policy_from_the_start);
    }

    /// Save mid-run, continue; load the checkpoint, continue the same way: every weight,
    /// loss and counter agrees bit for bit.
    #[test]
    fn trainer_resumes_bit_for_bit() {
        let dir = tempfile::tempdir().unwrap();
        let ckpt = dir.path().join("trainer");
        let learner = OffPolicy::new(small(), 3, 1, 9).unwrap();
        let mut trainer = OffPolicyTrainer::new(learner, 9, 10_000);
        let mut env = PendulumBatch::new(2, 1);
        trainer.begin(&mut env).unwrap();
        for _ in 0..60 {
            trainer.step(&mut env).unwrap();
        }
        trainer.save(&ckpt, None).unwrap();
        let continue_run = |t: &mut OffPolicyTrainer| {
            // Both continuations start fresh episodes from the same seed.
            let mut env = PendulumBatch::new(2, 77);
            t.begin(&mut env).unwrap();
            let mut losses = Vec::new();
            for _ in 0..40 {
                t.step(&mut env).unwrap();
                losses.push(t.progress().last_losses);
            }
            (losses, t.learner.policy_bytes(0, None).unwrap(), t.progress().updates)
        };
        let mut resumed = OffPolicyTrainer::resume(&ckpt, &small()).unwrap();
        assert_eq!(resumed.progress().env_steps, 120);
        let a = continue_run(&mut trainer);
        let b = continue_run(&mut resumed);
        assert_eq!(a.2, b.2);
        assert_eq!(a.0, b.0, "losses after resume");
        assert!(a.1 == b.1, "weights after resume differ");
        assert!(a.2 > 100, "the run took gradient steps: {}", a.2);
    }
}
