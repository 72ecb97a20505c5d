//! PPO for continuous actions (Schulman et al. 2017) with GAE (2015), as SB3 and CleanRL do it
//! (and the bug checklist of their comparisons): a Gaussian policy with a state-independent
//! log σ whose unclipped samples are stored and scored (only the copy sent to the environment
//! is clipped), a separate value head, TD(λ) returns computed before the per-minibatch
//! advantage normalisation, a fresh permutation per epoch covering every sample once, the
//! clipped surrogate, an optionally clipped value loss, and one **global** gradient-norm clip
//! over all parameters (burn's own clipping is per tensor) before each Adam step.
//!
//! The encoder (none, CALF or TAGD) is shared by the policy and value heads and trained by the
//! whole loss.

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_distr::{Distribution, StandardNormal};
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};

use crate::acting::{Policy, PolicyHead};
use crate::calf::CalfConfig;
use crate::encoder::{Encoder, EncoderSpec};
use crate::grads::clip_global_norm;
use crate::nets::{Activation, GaussianActor, Mlp, linear, log_2pi};
use crate::policy_file::{FORMAT, FORMAT_VERSION, PolicyHeader, policy_file_bytes};
use crate::tensors::{matrix, to_vec};
use legnav_sim::batch::BatchEnv;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PpoConfig {
    pub encoder: EncoderSpec,
    pub policy_hidden: Vec<usize>,
    pub value_hidden: Vec<usize>,
    pub activation: Activation,
    /// Orthogonal initialisation: hidden gain √2, policy mean 0.01, value 1, zero biases.
    pub orthogonal_init: bool,
    pub log_std_init: f32,
    pub learning_rate: f64,
    /// Decay the learning rate linearly to 0 over the run (CleanRL); constant otherwise (SB3).
    pub anneal_learning_rate: bool,
    /// Steps per environment in each rollout.
    pub rollout_steps: usize,
    pub epochs: usize,
    pub minibatch_size: usize,
    pub gamma: f32,
    pub gae_lambda: f32,
    pub clip_range: f32,
    /// CleanRL's clipped value loss with this range; plain MSE when absent (SB3).
    pub value_clip_range: Option<f32>,
    /// The entropy bonus at the curriculum's highest exploration level.
    pub entropy_coef: f32,
    /// The entropy bonus at the lowest exploration level; in between it moves linearly with the
    /// level (the public code: 0.02 → 0.005). None: `entropy_coef` throughout.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub final_entropy_coef: Option<f32>,
    /// Weight of the value loss, an MSE without the ½ (SB3's form).
    pub value_coef: f32,
    pub max_grad_norm: f32,
    pub adam_epsilon: f64,
    pub normalize_advantage: bool,
    /// Time-limit truncations add γ·V(final observation) to the last reward (SB3); when false
    /// they are cut like terminations (CleanRL, the public LegNav code).
    pub bootstrap_truncation: bool,
}

impl PpoConfig {
    /// The RL Zoo's Pendulum-v1 settings without gSDE: 1024 steps per
    /// env (with 4 envs), γ 0.9, λ 0.95, lr 1e-3, 10 epochs, minibatch 64, clip 0.2, ent 0,
    /// tanh 64-64 with orthogonal init. The initial σ is 1 N·m in Pendulum's [−2, 2] units as in
    /// SB3, which is 0.5 in the normalised actions this learner emits.
    pub fn pendulum() -> Self {
        Self {
            encoder: EncoderSpec::Flat,
            policy_hidden: vec![64, 64],
            value_hidden: vec![64, 64],
            activation: Activation::Tanh,
            orthogonal_init: true,
            log_std_init: -std::f32::consts::LN_2,
            learning_rate: 1e-3,
            anneal_learning_rate: false,
            rollout_steps: 1024,
            epochs: 10,
            minibatch_size: 64,
            gamma: 0.9,
            gae_lambda: 0.95,
            clip_range: 0.2,
            value_clip_range: None,
            entropy_coef: 0.0,
            final_entropy_coef: None,
            value_coef: 0.5,
            max_grad_norm: 0.5,
            adam_epsilon: 1e-5,
            normalize_advantage: true,
            bootstrap_truncation: true,
        }
    }

    /// CALF with the paper's PPO heads (state-independent log σ, value MLP 64) and the public
    /// code's settings except its rollout size, which is a
    /// configuration of the run: γ 0.99, λ 0.95, clip 0.2, 6 epochs, value coefficient 0.25,
    /// entropy 0.02 → 0.005 with the curriculum's exploration level, global clip 0.5, Adam
    /// ε 1e-5, lr 2.5e-4 decaying, timeouts cut.
    pub fn calf(calf: CalfConfig) -> Self {
        Self {
            encoder: EncoderSpec::Calf(calf),
            policy_hidden: Vec::new(),
            value_hidden: vec![64],
            activation: Activation::Relu,
            orthogonal_init: true,
            log_std_init: 0.0,
            learning_rate: 2.5e-4,
            anneal_learning_rate: true,
            rollout_steps: 128,
            epochs: 6,
            minibatch_size: 512,
            gamma: 0.99,
            gae_lambda: 0.95,
            clip_range: 0.2,
            value_clip_range: None,
            entropy_coef: 0.02,
            final_entropy_coef: Some(0.005),
            value_coef: 0.25,
            max_grad_norm: 0.5,
            adam_epsilon: 1e-5,
            normalize_advantage: true,
            bootstrap_truncation: false,
        }
    }

    /// The settings a resumed run may change ([`Ppo::retune`]): each is read afresh at every
    /// iteration. Not the networks, their initialisation or Adam's ε, and not `rollout_steps`,
    /// which sets the rollout a budget is rounded to and the learning-rate schedule's steps.
    pub const TUNABLE_ON_RESUME: [&'static str; 14] = [
        "learning_rate",
        "anneal_learning_rate",
        "epochs",
        "minibatch_size",
        "gamma",
        "gae_lambda",
        "clip_range",
        "value_clip_range",
        "entropy_coef",
        "final_entropy_coef",
        "value_coef",
        "max_grad_norm",
        "normalize_advantage",
        "bootstrap_truncation",
    ];

    pub fn validate(&self, obs_len: usize) -> Result<(), String> {
        self.encoder.validate(obs_len)?;
        if self.rollout_steps == 0 || self.epochs == 0 || self.minibatch_size < 2 {
            return Err("ppo: rollout_steps and epochs must be positive and minibatch_size at least 2 \
                        (one sample has no advantage spread)"
                .into());
        }
        if !(0.0..=1.0).contains(&self.gamma) || !(0.0..=1.0).contains(&self.gae_lambda) {
            return Err(format!(
                "ppo: gamma {} and gae_lambda {} must lie in [0, 1]",
                self.gamma, self.gae_lambda
            ));
        }
        if !(self.clip_range > 0.0 && self.max_grad_norm > 0.0 && self.learning_rate > 0.0) {
            return Err("ppo: clip_range, max_grad_norm and learning_rate must be positive".into());
        }
        Ok(())
    }
}

/// Everything PPO trains, as one module so that one Adam state and one gradient norm cover it.
#[derive(Module, Debug)]
pub struct PpoModel {
    pub encoder: Encoder,
    pub actor: GaussianActor,
    value_trunk: Mlp,
    value: burn::nn::Linear,
}

impl PpoModel {
    fn new(cfg: &PpoConfig, obs_len: usize, action_len: usize, device: &Device) -> Self {
        let features = cfg.encoder.feature_len(obs_len);
        let gain = |g: f64| cfg.orthogonal_init.then_some(g);
        let mut sizes = vec![features];
        sizes.extend_from_slice(&cfg.value_hidden);
        let h = *sizes.last().unwrap_or(&features);
        Self {
            encoder: Encoder::new(&cfg.encoder, device),
            actor: GaussianActor::new(
                features,
                &cfg.policy_hidden,
                cfg.activation,
                action_len,
                cfg.log_std_init,
                cfg.orthogonal_init,
                device,
            ),
            value_trunk: Mlp::with(&sizes, cfg.activation, gain(std::f64::consts::SQRT_2), device),
            value: linear(h, 1, gain(1.0), device),
        }
    }

    /// (μ [B, A], log σ [A], V [B, 1]).
    fn forward(&self, obs: Tensor<2>) -> (Tensor<2>, Tensor<1>, Tensor<2>) {
        let features = self.encoder.forward(obs);
        let (mean, log_std) = self.actor.distribution(features.clone());
        (mean, log_std, self.value.forward(self.value_trunk.trunk(features)))
    }
}

/// The scalars of one PPO update (means over its minibatches).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PpoStats {
    pub policy_loss: f32,
    pub value_loss: f32,
    pub entropy: f32,
    /// mean((ρ − 1) − log ρ), the low-variance KL estimator.
    pub approx_kl: f32,
    /// Share of samples whose ratio left [1 − ε, 1 + ε].
    pub clip_fraction: f32,
    /// 1 − Var(returns − V) / Var(returns) before the update.
    pub explained_variance: f32,
    pub learning_rate: f64,
}

/// One rollout, time-major ([step][env]).
#[derive(Default)]
struct Rollout {
    obs: Vec<f32>,
    /// Unclipped Gaussian samples.
    actions: Vec<f32>,
    log_probs: Vec<f32>,
    values: Vec<f32>,
    rewards: Vec<f32>,
    /// The episode ended with this step (termination, or truncation after its bootstrap).
    ended: Vec<bool>,
}

pub struct Ppo {
    cfg: PpoConfig,
    device: Device,
    plain: Device,
    pub(crate) obs_len: usize,
    pub(crate) action_len: usize,
    pub(crate) model: PpoModel,
    pub(crate) optimiser: ModuleOptimizer,
    pub(crate) rng: Pcg64Mcg,
    pub(crate) updates: u64,
    /// Gradient steps (minibatches) taken.
    pub(crate) grad_steps: u64,
    /// Times this trainer was restored from a checkpoint (fresh episodes get streams of their own).
    pub resumes: u32,
    obs: Vec<f32>,
    rollout: Rollout,
    returns: Vec<f32>,
    pub env_steps: usize,
    pub episodes: usize,
    /// Returns of the last ten finished training episodes.
    pub recent_returns: std::collections::VecDeque<f32>,
    /// The curriculum's exploration level in [0, 1] (1: the most exploration).
    exploration: f32,
}

impl Ppo {
    pub fn new(cfg: PpoConfig, obs_len: usize, action_len: usize, seed: u64) -> Result<Self, String> {
        cfg.validate(obs_len)?;
        let plain = crate::cpu_device();
        plain.seed(seed);
        let device = plain.clone().autodiff();
        let model = PpoModel::new(&cfg, obs_len, action_len, &device);
        // Parameters are drawn lazily: touch them once so that the seed fixes them.
        let _ = model.forward(Tensor::<2>::zeros([1, obs_len], &device));
        Ok(Self {
            optimiser: AdamConfig::new().with_epsilon(cfg.adam_epsilon as f32).init(),
            model,
            rng: Pcg64Mcg::seed_from_u64(seed ^ 0x9e37_79b9_7f4a_7c15),
            cfg,
            device,
            plain,
            obs_len,
            action_len,
            updates: 0,
            grad_steps: 0,
            resumes: 0,
            obs: Vec::new(),
            rollout: Rollout::default(),
            returns: Vec::new(),
            env_steps: 0,
            episodes: 0,
            recent_returns: Default::default(),
            exploration: 1.0,
        })
    }

    /// Sets the curriculum's exploration level (clamped to [0, 1]).
    pub fn set_exploration(&mut self, level: f32) {
        if level.is_finite() {
            self.exploration = level.clamp(0.0, 1.0);
        }
    }

    /// The entropy coefficient at the current exploration level.
    pub fn entropy_coef(&self) -> f32 {
        let start = self.cfg.entropy_coef;
        let end = self.cfg.final_entropy_coef.unwrap_or(start);
        end + self.exploration * (start - end)
    }

    pub fn config(&self) -> &PpoConfig {
        &self.cfg
    }

    /// Takes the training settings of `new` (a resumed run's `config.toml`) over the ones the
    /// checkpoint was saved with: the [`PpoConfig::TUNABLE_ON_RESUME`] fields may change
    /// between sessions, a change in any other is refused, naming it, and nothing changes.
    /// Returns each change as `field: old → new`.
    pub fn retune(&mut self, new: &PpoConfig) -> Result<Vec<String>, String> {
        new.validate(self.obs_len)?;
        let changes = crate::retune::tunable_changes(
            &self.cfg,
            new,
            &PpoConfig::TUNABLE_ON_RESUME,
            "ppo",
            "it shapes the networks, their initialisation, the optimiser or the rollout",
        )?;
        self.cfg = new.clone();
        Ok(changes)
    }
    pub fn updates(&self) -> u64 {
        self.updates
    }
    pub fn grad_steps(&self) -> u64 {
        self.grad_steps
    }

    /// Parameters of (the encoder, the policy head with its log σ, the value head).
    pub fn parameter_counts(&self) -> (usize, usize, usize) {
        let m = &self.model;
        (m.encoder.num_params(), m.actor.num_params(), m.value_trunk.num_params() + m.value.num_params())
    }

    /// The current policy as an inference copy.
    pub fn policy(&self) -> Policy {
        let m = self.model.valid();
        Policy::with_head(
            m.encoder,
            PolicyHead::Clipped(m.actor),
            self.obs_len,
            self.action_len,
            self.plain.clone(),
        )
    }

    /// The current policy as a policy file.
    pub fn policy_bytes(&self, weights_version: u64, profile: Option<&str>) -> Result<Vec<u8>, String> {
        let header = PolicyHeader {
            format: FORMAT.into(),
            version: FORMAT_VERSION,
            model: self.cfg.encoder.clone(),
            actor_hidden: self.cfg.policy_hidden.clone(),
            algo: "ppo".into(),
            observation_len: self.obs_len,
            action_len: self.action_len,
            profile: profile.map(str::to_string),
            observation_layout: None,
            action_squashing: "clipped-gaussian".into(),
            actor_activation: self.cfg.activation,
            updates: self.updates,
            weights_version,
            averaged_from: None,
        };
        let m = self.model.valid();
        policy_file_bytes(&header, &m.encoder, &m.actor)
    }

    /// Starts every environment's episode.
    pub fn begin(&mut self, env: &mut dyn BatchEnv) -> Result<(), legnav_sim::SimError> {
        if env.observation_len() != self.obs_len || env.action_len() != self.action_len {
            return Err(legnav_sim::SimError::Shape(format!(
                "ppo was built for {} observation values and {} actions, the environment has {} and {}",
                self.obs_len,
                self.action_len,
                env.observation_len(),
                env.action_len()
            )));
        }
        env.reset_all()?;
        self.obs = env.observations().to_vec();
        self.returns = vec![0.0; env.num_envs()];
        Ok(())
    }

    /// (μ, σ, V) of `rows` observations on the plain device, no graph.
    fn evaluate(&self, obs: &[f32], rows: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let m = self.model.valid();
        let (mean, log_std, value) = m.forward(matrix(obs, rows, self.obs_len, &self.plain));
        let std = log_std.exp().into_data().try_to_vec::<f32>().unwrap_or_default();
        (to_vec(mean), std, to_vec(value))
    }

    /// Collects one rollout of `rollout_steps` steps in every environment and runs the update
    /// on it. `total_env_steps` drives the learning-rate schedule.
    pub fn iterate(
        &mut self,
        env: &mut dyn BatchEnv,
        total_env_steps: usize,
    ) -> Result<PpoStats, legnav_sim::SimError> {
        self.iterate_observed(env, total_env_steps, |_| {})
    }

    /// [`Ppo::iterate`], showing the environment to `after_step` after each of its steps (to
    /// count episode outcomes, say).
    pub fn iterate_observed<E: BatchEnv + ?Sized>(
        &mut self,
        env: &mut E,
        total_env_steps: usize,
        mut after_step: impl FnMut(&E),
    ) -> Result<PpoStats, legnav_sim::SimError> {
        let (n, o, a, t_len) = (env.num_envs(), self.obs_len, self.action_len, self.cfg.rollout_steps);
        let r = &mut self.rollout;
        for v in [&mut r.obs, &mut r.actions, &mut r.log_probs, &mut r.values, &mut r.rewards] {
            v.clear();
        }
        r.ended.clear();
        let norm_const = 0.5 * log_2pi();
        for _ in 0..t_len {
            let (mean, std, value) = self.evaluate(&self.obs, n);
            let mut actions = vec![0.0f32; n * a];
            let mut clipped = vec![0.0f32; n * a];
            let mut log_probs = vec![0.0f32; n];
            for i in 0..n {
                for j in 0..a {
                    let eps: f32 = StandardNormal.sample(&mut self.rng);
                    let u = mean[i * a + j] + std[j] * eps;
                    actions[i * a + j] = u;
                    clipped[i * a + j] = u.clamp(-1.0, 1.0);
                    log_probs[i] += -0.5 * eps * eps - std[j].ln() - norm_const;
                }
            }
            env.step_normalised(&clipped)?;
            after_step(env);
            let mut rewards = env.rewards().to_vec();
            let truncated: Vec<usize> =
                (0..n).filter(|&i| env.truncated()[i] && !env.terminated()[i]).collect();
            if self.cfg.bootstrap_truncation && !truncated.is_empty() {
                let rows: Vec<f32> = truncated
                    .iter()
                    .flat_map(|&i| env.final_observations()[i * o..(i + 1) * o].to_vec())
                    .collect();
                let (_, _, final_values) = self.evaluate(&rows, truncated.len());
                for (k, &i) in truncated.iter().enumerate() {
                    rewards[i] += self.cfg.gamma * final_values[k];
                }
            }
            let r = &mut self.rollout;
            r.obs.extend_from_slice(&self.obs);
            r.actions.extend_from_slice(&actions);
            r.log_probs.extend_from_slice(&log_probs);
            r.values.extend_from_slice(&value);
            r.rewards.extend_from_slice(&rewards);
            for i in 0..n {
                let ended = env.terminated()[i] || env.truncated()[i];
                r.ended.push(ended);
                self.returns[i] += env.rewards()[i];
                if ended {
                    self.recent_returns.push_back(self.returns[i]);
                    if self.recent_returns.len() > 10 {
                        self.recent_returns.pop_front();
                    }
                    self.episodes += 1;
                    self.returns[i] = 0.0;
                }
            }
            self.obs.copy_from_slice(env.observations());
            self.env_steps += n;
        }
        let (_, _, last_values) = self.evaluate(&self.obs, n);
        let (advantages, returns) = gae(
            &self.rollout.rewards,
            &self.rollout.values,
            &self.rollout.ended,
            &last_values,
            n,
            self.cfg.gamma,
            self.cfg.gae_lambda,
        );
        Ok(self.update(&advantages, &returns, total_env_steps))
    }

    fn update(&mut self, advantages: &[f32], returns: &[f32], total_env_steps: usize) -> PpoStats {
        let cfg = self.cfg.clone();
        let (o, a) = (self.obs_len, self.action_len);
        let samples = advantages.len();
        // The share of the budget spent before this rollout (CleanRL's `1 − (i − 1)/N`): the first
        // rollout trains at the full rate and the last at 1/N of it, never at 0.
        let spent = self.env_steps.saturating_sub(samples);
        let progress = if total_env_steps == 0 { 0.0 } else { spent as f64 / total_env_steps as f64 };
        let entropy_coef = self.entropy_coef();
        let lr = if cfg.anneal_learning_rate {
            cfg.learning_rate * (1.0 - progress).max(0.0)
        } else {
            cfg.learning_rate
        };
        let mut stats = PpoStats {
            explained_variance: explained_variance(&self.rollout.values, returns),
            learning_rate: lr,
            ..PpoStats::default()
        };
        let mut batches = 0usize;
        let mut order: Vec<usize> = (0..samples).collect();
        for _ in 0..cfg.epochs {
            order.shuffle(&mut self.rng);
            for chunk in order.chunks(cfg.minibatch_size) {
                // A trailing minibatch of one sample has no advantage spread.
                if chunk.len() < 2 {
                    continue;
                }
                let m = chunk.len();
                let gather = |src: &[f32], width: usize| -> Vec<f32> {
                    chunk.iter().flat_map(|&k| src[k * width..(k + 1) * width].iter().copied()).collect()
                };
                let mut adv = gather(advantages, 1);
                if cfg.normalize_advantage {
                    normalise(&mut adv);
                }
                let r = &self.rollout;
                let obs = matrix(&gather(&r.obs, o), m, o, &self.device);
                let act = matrix(&gather(&r.actions, a), m, a, &self.device);
                let old_logp = matrix(&gather(&r.log_probs, 1), m, 1, &self.device);
                let old_values = matrix(&gather(&r.values, 1), m, 1, &self.device);
                let ret = matrix(&gather(returns, 1), m, 1, &self.device);
                let adv = matrix(&adv, m, 1, &self.device);

                let (mean, log_std, value) = self.model.forward(obs);
                let logp = GaussianActor::log_prob(mean, log_std.clone(), act);
                let log_ratio = logp - old_logp;
                let ratio = log_ratio.clone().exp();
                let surrogate = ratio.clone() * adv.clone();
                let clipped = ratio.clone().clamp(1.0 - cfg.clip_range, 1.0 + cfg.clip_range) * adv;
                let policy_loss = surrogate.min_pair(clipped).mean().neg();
                let value_loss = match cfg.value_clip_range {
                    None => (value - ret).powf_scalar(2.0).mean(),
                    Some(eps) => {
                        let clipped_v = old_values.clone() + (value.clone() - old_values).clamp(-eps, eps);
                        let a = (value - ret.clone()).powf_scalar(2.0);
                        let b = (clipped_v - ret).powf_scalar(2.0);
                        a.max_pair(b).mean()
                    }
                };
                // Gaussian entropy Σ_i (½ log 2πe + log σ_i).
                let entropy = log_std.add_scalar(0.5 * (1.0 + log_2pi())).sum();
                let loss = policy_loss.clone() + value_loss.clone().mul_scalar(cfg.value_coef)
                    - entropy.clone().mul_scalar(entropy_coef);

                let mut grads = loss.backward();
                let mut params = GradientsParams::from_module(&mut grads, &self.model);
                clip_global_norm(&self.model, &mut params, cfg.max_grad_norm);
                self.model = self.optimiser.step(lr, self.model.clone(), params);
                self.grad_steps += 1;

                let ratio_v = to_vec(ratio.detach());
                let log_ratio_v = to_vec(log_ratio.detach());
                let kl = ratio_v.iter().zip(&log_ratio_v).map(|(r, l)| (r - 1.0) - l).sum::<f32>() / m as f32;
                let clip_share =
                    ratio_v.iter().filter(|r| (**r - 1.0).abs() > cfg.clip_range).count() as f32 / m as f32;
                stats.policy_loss += scalar(policy_loss);
                stats.value_loss += scalar(value_loss);
                stats.entropy += scalar(entropy);
                stats.approx_kl += kl;
                stats.clip_fraction += clip_share;
                batches += 1;
            }
        }
        let k = batches.max(1) as f32;
        stats.policy_loss /= k;
        stats.value_loss /= k;
        stats.entropy /= k;
        stats.approx_kl /= k;
        stats.clip_fraction /= k;
        self.updates += 1;
        stats
    }

    pub fn mean_train_return(&self) -> f32 {
        if self.recent_returns.is_empty() {
            f32::NAN
        } else {
            self.recent_returns.iter().sum::<f32>() / self.recent_returns.len() as f32
        }
    }
}

/// Envs of the RL Zoo's PPO on Pendulum.
pub const PENDULUM_ENVS: usize = 4;

/// PPO with [`PpoConfig::pendulum`] on 4 Pendulum-v1 environments for at least `steps` env
/// steps (whole rollouts).
pub fn train_pendulum(steps: usize, seed: u64) -> Result<Ppo, legnav_sim::SimError> {
    let cfg = PpoConfig::pendulum();
    let per_rollout = cfg.rollout_steps * PENDULUM_ENVS;
    let mut ppo = Ppo::new(cfg, 3, 1, seed).map_err(legnav_sim::SimError::Shape)?;
    let mut env = legnav_sim::pendulum::PendulumBatch::new(PENDULUM_ENVS, seed);
    ppo.begin(&mut env)?;
    let total = steps.div_ceil(per_rollout) * per_rollout;
    while ppo.env_steps < total {
        let stats = ppo.iterate(&mut env, total)?;
        tracing::debug!(
            env_steps = ppo.env_steps,
            mean_return = ppo.mean_train_return(),
            ?stats,
            "ppo update"
        );
    }
    Ok(ppo)
}

fn scalar(t: Tensor<1>) -> f32 {
    t.into_data().try_to_vec::<f32>().ok().and_then(|v| v.first().copied()).unwrap_or(f32::NAN)
}

/// Generalised advantage estimation over a time-major rollout of `envs` environments:
/// δ_t = r_t + γ·V(s_{t+1})·(1 − end_t) − V(s_t), A_t = δ_t + γλ·(1 − end_t)·A_{t+1}, with
/// V(s_T) = `last_values`; returns (value targets) = A + V.
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    ended: &[bool],
    last_values: &[f32],
    envs: usize,
    gamma: f32,
    lambda: f32,
) -> (Vec<f32>, Vec<f32>) {
    let steps = rewards.len() / envs;
    let mut advantages = vec![0.0f32; rewards.len()];
    for (i, &last) in last_values.iter().enumerate().take(envs) {
        let mut next_advantage = 0.0f32;
        let mut next_value = last;
        for t in (0..steps).rev() {
            let k = t * envs + i;
            let live = if ended[k] { 0.0 } else { 1.0 };
            let delta = rewards[k] + gamma * next_value * live - values[k];
            next_advantage = delta + gamma * lambda * live * next_advantage;
            advantages[k] = next_advantage;
            next_value = values[k];
        }
    }
    let returns = advantages.iter().zip(values).map(|(a, v)| a + v).collect();
    (advantages, returns)
}

/// (x − mean)/(std + 1e-8) in place, population std as numpy's default.
fn normalise(x: &mut [f32]) {
    let n = x.len() as f32;
    let mean = x.iter().sum::<f32>() / n;
    let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
    let std = var.sqrt();
    for v in x.iter_mut() {
        *v = (*v - mean) / (std + 1e-8);
    }
}

/// 1 − Var(y − ŷ)/Var(y); NaN when the targets have no variance.
pub fn explained_variance(predicted: &[f32], targets: &[f32]) -> f32 {
    let var = |x: &mut dyn Iterator<Item = f32>, n: usize| {
        let v: Vec<f32> = x.collect();
        let mean = v.iter().sum::<f32>() / n as f32;
        v.iter().map(|a| (a - mean) * (a - mean)).sum::<f32>() / n as f32
    };
    let n = targets.len();
    let vy = var(&mut targets.iter().copied(), n);
    if vy == 0.0 {
        return f32::NAN;
    }
    1.0 - var(&mut targets.iter().zip(predicted).map(|(y, p)| y - p), n) / vy
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::{ModuleVisitor, Param};

    #[test]
    fn gae_by_hand() {
        // One env, three steps, γ = 0.9, λ = 0.5, the second step ends an episode.
        let rewards = [1.0, 2.0, 3.0];
        let values = [0.5, 1.0, 1.5];
        let ended = [false, true, false];
        let (adv, ret) = gae(&rewards, &values, &ended, &[2.0], 1, 0.9, 0.5);
        // t = 2: δ = 3 + 0.9·2 − 1.5 = 3.3, A = 3.3.
        // t = 1: ended, δ = 2 − 1 = 1, A = 1.
        // t = 0: δ = 1 + 0.9·1.0 − 0.5 = 1.4, A = 1.4 + 0.45·1 = 1.85.
        let expected = [1.85, 1.0, 3.3];
        for (a, e) in adv.iter().zip(expected) {
            assert!((a - e).abs() < 1e-6, "{adv:?}");
        }
        for ((r, a), v) in ret.iter().zip(adv).zip(values) {
            assert!((r - (a + v)).abs() < 1e-6);
        }
        // Two envs interleaved time-major give each env its own recursion.
        let (adv2, _) = gae(
            &[1.0, 0.0, 2.0, 0.0, 3.0, 0.0],
            &[0.5, 0.0, 1.0, 0.0, 1.5, 0.0],
            &[false, false, true, false, false, false],
            &[2.0, 0.0],
            2,
            0.9,
            0.5,
        );
        assert!(
            (adv2[0] - 1.85).abs() < 1e-6 && (adv2[2] - 1.0).abs() < 1e-6 && (adv2[4] - 3.3).abs() < 1e-6
        );
        assert!(adv2[1].abs() < 1e-6);
    }

    #[test]
    fn explained_variance_and_normalisation_by_hand() {
        assert!((explained_variance(&[1.0, 2.0, 3.0], &[1.0, 2.0, 3.0]) - 1.0).abs() < 1e-6);
        // Residuals [1, −1, 1, −1] (var 1) against targets [0, 0, 2, 2] (var 1): 0.
        assert!(explained_variance(&[-1.0, 1.0, 1.0, 3.0], &[0.0, 0.0, 2.0, 2.0]).abs() < 1e-6);
        let mut x = [1.0, 3.0];
        normalise(&mut x);
        assert!((x[0] + 1.0).abs() < 1e-6 && (x[1] - 1.0).abs() < 1e-6, "{x:?}");
    }

    #[test]
    fn gaussian_log_prob_by_hand() {
        let device = crate::cpu_device();
        // μ = (0, 1), log σ = (0, ln 2), a = (1, 0): −½·1 − 0 − ½ln2π + (−½·(1/2)² − ln 2 − ½ln2π).
        let mean = Tensor::<2>::from_data(TensorData::new(vec![0.0f32, 1.0], [1, 2]), &device);
        let log_std = Tensor::<1>::from_data(TensorData::new(vec![0.0f32, 2f32.ln()], [2]), &device);
        let a = Tensor::<2>::from_data(TensorData::new(vec![1.0f32, 0.0], [1, 2]), &device);
        let got = to_vec(GaussianActor::log_prob(mean, log_std, a))[0];
        let expected = -0.5 - 0.125 - 2f32.ln() - log_2pi();
        assert!((got - expected).abs() < 1e-5, "{got} vs {expected}");
    }

    #[test]
    fn orthogonal_init_and_state_independent_sigma() {
        let ppo = Ppo::new(PpoConfig::pendulum(), 3, 1, 0).unwrap();
        let m = ppo.model.valid();
        let std = m.actor.log_std.val().exp().into_data().try_to_vec::<f32>().unwrap();
        assert!((std[0] - 0.5).abs() < 1e-6, "σ0 = 0.5 in normalised units");
        // The first hidden layer 3 → 64 has orthonormal columns times √2: WᵀW = 2·I.
        let mut weights = Vec::new();
        struct First<'a>(&'a mut Vec<(Vec<usize>, Vec<f32>)>);
        impl ModuleVisitor for First<'_> {
            fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
                let t = p.val();
                self.0.push((t.dims().to_vec(), t.into_data().try_to_vec::<f32>().unwrap()));
            }
        }
        m.actor.visit(&mut First(&mut weights));
        let (dims, w) = weights.iter().find(|(d, _)| d == &vec![3, 64]).unwrap();
        assert_eq!(dims, &vec![3, 64]);
        for i in 0..3 {
            for j in 0..3 {
                let dot: f32 = (0..64).map(|k| w[i * 64 + k] * w[j * 64 + k]).sum();
                let want = if i == j { 2.0 } else { 0.0 };
                assert!((dot - want).abs() < 1e-4, "row {i}·row {j} = {dot}");
            }
        }
    }

    /// 15 rollouts (61 440 steps) take a working PPO from about −1200 to about −200 (seeds 1
    /// and 2 give −167 and −207 in release builds); a broken one (sign, ratio, GAE index,
    /// clipping) stays near −1200. −600 is the 200 k-step acceptance line.
    #[test]
    fn ppo_learns_pendulum() {
        let ppo = train_pendulum(61_440, 1).unwrap();
        let mut env = legnav_sim::pendulum::PendulumBatch::new(30, 1_000_004);
        let returns = crate::trainer::evaluate_policy(
            &mut env,
            &ppo.policy(),
            legnav_sim::pendulum::TIME_LIMIT as usize,
        )
        .unwrap();
        let mean = returns.iter().sum::<f32>() / returns.len() as f32;
        assert!(mean > -600.0, "PPO reached only {mean} on Pendulum after 61 440 steps");
    }

    /// A small CALF-PPO (8-step rollouts, minibatch 16) begun on 4 Random envs of the paper profile.
    fn small_calf_ppo_on_legnav(epochs: usize) -> (Ppo, legnav_sim::VecEnv) {
        let sim = legnav_sim::SimConfig::profile("paper").unwrap();
        let calf = CalfConfig { mlp: vec![32, 16], token: 8, heads: 2, ..CalfConfig::paper(216, 3, 14) };
        let cfg = PpoConfig { rollout_steps: 8, minibatch_size: 16, epochs, ..PpoConfig::calf(calf) };
        let mut ppo = Ppo::new(cfg, sim.observation_len(), 2, 3).unwrap();
        let model = legnav_sim::SimModel::new(sim).unwrap();
        let settings = model.settings_for(&["random"], 3.0).unwrap();
        let mut env = legnav_sim::VecEnv::with_model(model, 4, 9, settings).unwrap();
        ppo.begin(&mut env).unwrap();
        (ppo, env)
    }

    /// CALF under PPO on LegNav: a rollout with episode ends, one update with finite
    /// statistics that moves the policy.
    #[test]
    fn calf_ppo_updates_on_legnav() {
        let (mut ppo, mut env) = small_calf_ppo_on_legnav(2);
        let obs = ppo.obs.clone();
        let mut rng = Pcg64Mcg::seed_from_u64(0);
        let before = ppo.policy().act(&obs, 4, crate::acting::ActMode::Deterministic, &mut rng);
        let stats = ppo.iterate(&mut env, 1000).unwrap();
        assert!(
            stats.policy_loss.is_finite() && stats.value_loss.is_finite() && stats.approx_kl >= 0.0,
            "{stats:?}"
        );
        assert_eq!((ppo.env_steps, ppo.grad_steps()), (32, 4));
        let after = ppo.policy().act(&obs, 4, crate::acting::ActMode::Deterministic, &mut rng);
        assert_ne!(before, after);
    }

    /// CleanRL's anneal: the rollout after `spent` of `total` env steps trains at
    /// lr·(1 − spent/total). Over a budget of two rollouts of 32 steps that is the full rate,
    /// then half of it (it was one rollout late: 1/2, then 0).
    #[test]
    fn the_learning_rate_anneals_from_the_full_rate() {
        let (mut ppo, mut env) = small_calf_ppo_on_legnav(1);
        let rates: Vec<f64> = (0..2).map(|_| ppo.iterate(&mut env, 64).unwrap().learning_rate).collect();
        assert_eq!(rates, vec![2.5e-4, 1.25e-4]);
    }

    /// The entropy bonus follows the exploration level: 0.02 at level 1, 0.005 at 0, halfway
    /// at 0.5; without a final value it stays put.
    #[test]
    fn the_exploration_level_sets_the_entropy_bonus() {
        let calf = CalfConfig { mlp: vec![32, 16], token: 8, heads: 2, ..CalfConfig::paper(216, 3, 14) };
        let mut ppo = Ppo::new(PpoConfig::calf(calf), 662, 2, 3).unwrap();
        let mut coefs = Vec::new();
        for level in [1.0, 0.5, 0.0, -3.0] {
            ppo.set_exploration(level);
            coefs.push(ppo.entropy_coef());
        }
        assert!((coefs[0] - 0.02).abs() < 1e-7 && (coefs[1] - 0.0125).abs() < 1e-7, "{coefs:?}");
        assert!((coefs[2] - 0.005).abs() < 1e-7 && coefs[3] == coefs[2], "{coefs:?}");
        let mut fixed = Ppo::new(PpoConfig::pendulum(), 3, 1, 0).unwrap();
        fixed.set_exploration(0.0);
        assert_eq!(fixed.entropy_coef(), 0.0);
    }

    /// A PPO learner retuned to new iteration settings (learning rate, epochs, clip range,
    /// entropy bonus) then iterates bit for bit as one built with them; a change to the
    /// rollout or a network is refused by name and leaves the settings as they were.
    #[test]
    fn a_retuned_ppo_iterates_with_the_new_settings() {
        let sim = legnav_sim::SimConfig::profile("paper").unwrap();
        let calf = CalfConfig { mlp: vec![32, 16], token: 8, heads: 2, ..CalfConfig::paper(216, 3, 14) };
        let before = PpoConfig { rollout_steps: 4, minibatch_size: 8, epochs: 2, ..PpoConfig::calf(calf) };
        let after = PpoConfig {
            learning_rate: 1e-4,
            epochs: 3,
            clip_range: 0.1,
            entropy_coef: 0.01,
            ..before.clone()
        };
        let model = legnav_sim::SimModel::new(sim.clone()).unwrap();
        let settings = model.settings_for(&["random"], 3.0).unwrap();
        let env = || legnav_sim::VecEnv::with_model(model.clone(), 4, 5, settings.clone()).unwrap();
        let mut retuned = Ppo::new(before.clone(), sim.observation_len(), 2, 3).unwrap();
        let changes = retuned.retune(&after).unwrap();
        assert_eq!(
            changes,
            [
                "clip_range: 0.2 → 0.1",
                "entropy_coef: 0.02 → 0.01",
                "epochs: 2 → 3",
                "learning_rate: 0.00025 → 0.0001"
            ]
        );
        let mut built = Ppo::new(after.clone(), sim.observation_len(), 2, 3).unwrap();
        let (mut a, mut b) = (env(), env());
        retuned.begin(&mut a).unwrap();
        built.begin(&mut b).unwrap();
        assert_eq!(retuned.iterate(&mut a, 100).unwrap(), built.iterate(&mut b, 100).unwrap());
        assert_eq!(retuned.policy_bytes(1, None).unwrap(), built.policy_bytes(1, None).unwrap());
        assert_eq!(retuned.grad_steps(), 3 * (4 * 4 / 8));

        for (fixed, field) in [
            (PpoConfig { rollout_steps: 8, ..after.clone() }, "ppo.rollout_steps: 4 → 8"),
            (PpoConfig { value_hidden: vec![32], ..after.clone() }, "ppo.value_hidden: [64] → [32]"),
            (PpoConfig { adam_epsilon: 1e-8, ..after.clone() }, "ppo.adam_epsilon"),
        ] {
            let e = retuned.retune(&fixed).unwrap_err();
            assert!(e.starts_with(field) && e.contains("fixed when a run starts"), "{e}");
            assert_eq!(retuned.config(), &after);
        }
        let invalid = PpoConfig { clip_range: -1.0, ..after.clone() };
        assert!(retuned.retune(&invalid).unwrap_err().contains("clip_range"));
        assert_eq!(retuned.config(), &after);
    }

    /// A trainer saved after two updates and loaded again takes the third exactly as the one
    /// that went on: same parameters, Adam moments, generator and counters (a CALF encoder, so
    /// every kind of layer is restored).
    #[test]
    fn ppo_trainer_resumes_bit_for_bit() {
        let sim = legnav_sim::SimConfig::profile("paper").unwrap();
        let calf = CalfConfig { mlp: vec![32, 16], token: 8, heads: 2, ..CalfConfig::paper(216, 3, 14) };
        let cfg = PpoConfig { rollout_steps: 4, minibatch_size: 8, epochs: 2, ..PpoConfig::calf(calf) };
        let model = legnav_sim::SimModel::new(sim.clone()).unwrap();
        let settings = model.settings_for(&["random"], 3.0).unwrap();
        let env = |seed| legnav_sim::VecEnv::with_model(model.clone(), 4, seed, settings.clone()).unwrap();
        let mut ppo = Ppo::new(cfg, sim.observation_len(), 2, 3).unwrap();
        let mut first = env(1);
        ppo.begin(&mut first).unwrap();
        for _ in 0..2 {
            ppo.iterate(&mut first, 100).unwrap();
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("checkpoint");
        ppo.save_trainer(&path, Some("paper")).unwrap();
        // Saving again replaces the checkpoint in place.
        ppo.save_trainer(&path, Some("paper")).unwrap();
        let mut resumed = Ppo::load_trainer(&path).unwrap();
        assert_eq!(
            (resumed.resumes, resumed.env_steps, resumed.updates(), resumed.grad_steps()),
            (1, 32, 2, 8)
        );
        let (mut a, mut b) = (env(2), env(2));
        ppo.begin(&mut a).unwrap();
        resumed.begin(&mut b).unwrap();
        let sa = ppo.iterate(&mut a, 100).unwrap();
        let sb = resumed.iterate(&mut b, 100).unwrap();
        assert_eq!(sa, sb);
        assert_eq!(ppo.policy_bytes(3, None).unwrap(), resumed.policy_bytes(3, None).unwrap());
        // A corrupt state file is a named error, and nothing is loaded.
        std::fs::write(path.join("state.postcard"), b"junk").unwrap();
        let e = Ppo::load_trainer(&path).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("corrupt trainer state") && e.contains("checkpoint"), "{e}");
    }

    /// A PPO policy file loads back to the same deterministic actions (clip(μ)).
    #[test]
    fn ppo_policy_file_round_trips() {
        use crate::acting::ActMode;
        let ppo = Ppo::new(PpoConfig::pendulum(), 3, 1, 5).unwrap();
        let bytes = ppo.policy_bytes(1, None).unwrap();
        let (header, loaded) = crate::policy_file::load_policy(&bytes, "mem").unwrap();
        assert_eq!((header.algo.as_str(), header.action_squashing.as_str()), ("ppo", "clipped-gaussian"));
        let obs = [0.3, -0.2, 0.7, 1.0, 0.0, -1.0];
        let mut rng = Pcg64Mcg::seed_from_u64(0);
        let a = ppo.policy().act(&obs, 2, ActMode::Deterministic, &mut rng);
        assert_eq!(a, loaded.act(&obs, 2, ActMode::Deterministic, &mut rng));
        assert!(a.iter().all(|x| x.abs() <= 1.0));
    }
}
