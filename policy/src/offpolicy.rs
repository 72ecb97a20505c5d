//! SAC (twin critics, automatic entropy tuning) and TQC (N critics × M quantiles, truncation
//! of the top atoms of the pooled target) as one learner: the critic head is the only
//! difference. The update order is SB3's: α, then critics, then actor, then polyak.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use burn::tensor::Distribution;
use serde::{Deserialize, Serialize};

use crate::nets::{Actor, Critic, Critics, LogAlpha};
use crate::replay::Batch;

/// Which critics the learner trains.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub enum CriticKind {
    /// SAC: two Q networks, the minimum is used for the target and the actor.
    Twin,
    /// TQC: `critics` networks of `quantiles` atoms; the target drops the top
    /// `drop_per_critic × critics` atoms of the pooled, sorted set.
    Quantile { critics: usize, quantiles: usize, drop_per_critic: usize },
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OffPolicyConfig {
    pub critic: CriticKind,
    pub hidden: Vec<usize>,
    pub learning_rate: f64,
    pub gamma: f32,
    pub tau: f32,
    pub batch_size: usize,
    pub buffer_size: usize,
    /// Uniform random actions before this many env steps; updates start after it.
    pub learning_starts: usize,
    pub initial_alpha: f32,
    /// Default −dim(A).
    pub target_entropy: Option<f32>,
    pub adam_epsilon: f64,
}

impl OffPolicyConfig {
    /// SAC with the RL Zoo's Pendulum-v1 settings (lr 1e-3, SB3 defaults otherwise).
    pub fn sac() -> Self {
        Self {
            critic: CriticKind::Twin,
            hidden: vec![256, 256],
            learning_rate: 1e-3,
            gamma: 0.99,
            tau: 0.005,
            batch_size: 256,
            buffer_size: 1_000_000,
            learning_starts: 100,
            initial_alpha: 1.0,
            target_entropy: None,
            adam_epsilon: 1e-8,
        }
    }
    /// TQC with the TQC paper's critics (5 × 25 atoms, drop 2 per critic) and the same
    /// settings otherwise.
    pub fn tqc() -> Self {
        Self { critic: CriticKind::Quantile { critics: 5, quantiles: 25, drop_per_critic: 2 }, ..Self::sac() }
    }
}

/// Scalars of one update, for logging.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Losses {
    pub critic: f32,
    pub actor: f32,
    pub alpha_loss: f32,
    pub alpha: f32,
    /// −mean log π of the batch: the policy's entropy estimate.
    pub entropy: f32,
}

pub struct OffPolicy {
    cfg: OffPolicyConfig,
    device: Device,
    plain: Device,
    obs_len: usize,
    action_len: usize,
    target_entropy: f32,
    actor: Actor,
    critics: Critics,
    targets: Critics,
    log_alpha: LogAlpha,
    actor_opt: burn::optim::ModuleOptimizer,
    critic_opt: burn::optim::ModuleOptimizer,
    alpha_opt: burn::optim::ModuleOptimizer,
    acting: Option<Actor>,
    updates: u64,
}

fn scalar(t: Tensor<1>) -> f32 {
    t.into_data().try_to_vec::<f32>().ok().and_then(|v| v.first().copied()).unwrap_or(f32::NAN)
}

fn matrix(values: &[f32], rows: usize, cols: usize, device: &Device) -> Tensor<2> {
    Tensor::<2>::from_data(TensorData::new(values.to_vec(), [rows, cols]), device)
}

impl OffPolicy {
    /// A learner for `obs_len`-dimensional observations and `action_len` actions in [−1, 1].
    pub fn new(cfg: OffPolicyConfig, obs_len: usize, action_len: usize, seed: u64) -> Self {
        let plain = crate::cpu_device();
        plain.seed(seed);
        let device = plain.clone().autodiff();
        let outputs = match cfg.critic {
            CriticKind::Twin => 1,
            CriticKind::Quantile { quantiles, .. } => quantiles,
        };
        let n_critics = match cfg.critic {
            CriticKind::Twin => 2,
            CriticKind::Quantile { critics, .. } => critics,
        };
        let actor = Actor::new(obs_len, &cfg.hidden, action_len, &device);
        let critics = Critics {
            nets: (0..n_critics)
                .map(|_| Critic::new(obs_len, action_len, &cfg.hidden, outputs, &device))
                .collect(),
        };
        // Parameters are drawn lazily on first use: touch every network now, in a fixed order,
        // so the seed fixes them and the targets copy initialised weights.
        let probe_obs = Tensor::<2>::zeros([1, obs_len], &device);
        let probe_act = Tensor::<2>::zeros([1, action_len], &device);
        let _ = actor.distribution(probe_obs.clone());
        let _ = critics.forward_all(probe_obs, probe_act);
        let targets = critics.valid();
        let adam = AdamConfig::new().with_epsilon(cfg.adam_epsilon as f32);
        Self {
            target_entropy: cfg.target_entropy.unwrap_or(-(action_len as f32)),
            log_alpha: LogAlpha::new(cfg.initial_alpha, &device),
            actor_opt: adam.init(),
            critic_opt: adam.init(),
            alpha_opt: adam.init(),
            actor,
            critics,
            targets,
            cfg,
            device,
            plain,
            obs_len,
            action_len,
            acting: None,
            updates: 0,
        }
    }

    pub fn config(&self) -> &OffPolicyConfig {
        &self.cfg
    }
    pub fn updates(&self) -> u64 {
        self.updates
    }
    pub fn alpha(&self) -> f32 {
        scalar(self.log_alpha.value.val().exp())
    }

    /// Actions in [−1, 1] for `rows` observations: tanh(μ) when deterministic, else a sample.
    pub fn act(&mut self, obs: &[f32], rows: usize, deterministic: bool) -> Vec<f32> {
        let actor = self.acting.get_or_insert_with(|| self.actor.valid());
        let x = matrix(obs, rows, self.obs_len, &self.plain);
        let a = if deterministic {
            actor.deterministic(x)
        } else {
            let noise =
                Tensor::<2>::random([rows, self.action_len], Distribution::Normal(0.0, 1.0), &self.plain);
            actor.sample(x, noise).action
        };
        a.into_data().try_to_vec::<f32>().unwrap_or_else(|_| vec![0.0; rows * self.action_len])
    }

    /// One gradient step on `batch`.
    pub fn update(&mut self, batch: &Batch) -> Losses {
        let (b, o, a) = (batch.size, self.obs_len, self.action_len);
        let lr = self.cfg.learning_rate;
        let obs = matrix(&batch.obs, b, o, &self.device);
        let actions = matrix(&batch.actions, b, a, &self.device);
        let next_obs = matrix(&batch.next_obs, b, o, &self.plain);
        let reward = matrix(&batch.rewards, b, 1, &self.plain);
        let not_done = matrix(&batch.terminated, b, 1, &self.plain).neg().add_scalar(1.0);

        // 1. Entropy coefficient: α of this step is read before its own update.
        let alpha = self.alpha();
        let noise = Tensor::<2>::random([b, a], Distribution::Normal(0.0, 1.0), &self.device);
        let pi = self.actor.sample(obs.clone(), noise);
        let log_prob_const = pi.log_prob.clone().detach();
        let log_alpha = self.log_alpha.value.val().unsqueeze_dim::<2>(0);
        let alpha_loss = (log_alpha * log_prob_const.add_scalar(self.target_entropy)).mean().neg();
        let alpha_loss_value = scalar(alpha_loss.clone());
        let grads = GradientsParams::from_grads(alpha_loss.backward(), &self.log_alpha);
        self.log_alpha = self.alpha_opt.step(lr, self.log_alpha.clone(), grads);

        // 2. Target, without gradients: the current actor at s', the target critics.
        let acting = self.actor.valid();
        let next_noise = Tensor::<2>::random([b, a], Distribution::Normal(0.0, 1.0), &self.plain);
        let next = acting.sample(next_obs.clone(), next_noise);
        let atoms = self.targets.forward_all(next_obs, next.action); // [B, N, out]
        let discount = not_done.mul_scalar(self.cfg.gamma);
        let soft = next.log_prob.mul_scalar(alpha);
        let target = match self.cfg.critic {
            CriticKind::Twin => {
                let q = atoms.min_dim(1).reshape([b, 1]);
                reward + discount * (q - soft)
            }
            CriticKind::Quantile { critics, quantiles, drop_per_critic } => {
                let keep = critics * quantiles - drop_per_critic * critics;
                let pooled = atoms.reshape([b, critics * quantiles]).sort(1).narrow(1, 0, keep);
                reward + discount * (pooled - soft)
            }
        };

        // 3. Critics.
        let current = self.critics.forward_all(obs.clone(), actions); // [B, N, out]
        let critic_loss = match self.cfg.critic {
            CriticKind::Twin => {
                let n = self.critics.nets.len() as f32;
                (current - target.unsqueeze_dim::<3>(1)).powf_scalar(2.0).mean().mul_scalar(0.5 * n)
            }
            CriticKind::Quantile { quantiles, .. } => {
                let keep = target.dims()[1];
                quantile_huber_loss(current, target, b, quantiles, keep, &self.device)
            }
        };
        let critic_loss_value = scalar(critic_loss.clone());
        let grads = GradientsParams::from_grads(critic_loss.backward(), &self.critics);
        self.critics = self.critic_opt.step(lr, self.critics.clone(), grads);

        // 4. Actor, against the updated critics.
        let q_pi = self.critics.forward_all(obs, pi.action);
        let q_pi = match self.cfg.critic {
            CriticKind::Twin => q_pi.min_dim(1).reshape([b, 1]),
            CriticKind::Quantile { .. } => q_pi.mean_dims(&[1, 2]).reshape([b, 1]),
        };
        let entropy = -scalar(pi.log_prob.clone().detach().mean());
        let actor_loss = (pi.log_prob.mul_scalar(alpha) - q_pi).mean();
        let actor_loss_value = scalar(actor_loss.clone());
        let grads = GradientsParams::from_grads(actor_loss.backward(), &self.actor);
        self.actor = self.actor_opt.step(lr, self.actor.clone(), grads);
        self.acting = None;

        // 5. Polyak averaging of the targets.
        self.targets = polyak(self.targets.clone(), &self.critics, self.cfg.tau);
        self.updates += 1;
        Losses {
            critic: critic_loss_value,
            actor: actor_loss_value,
            alpha_loss: alpha_loss_value,
            alpha,
            entropy,
        }
    }
}

/// Quantile Huber loss (κ = 1) of `current` [B, N, M] against `target` [B, K]: the mean over
/// B × N × M × K of |τ_m − 1{δ < 0}| · H(δ), δ = target − current, τ_m = (m + ½)/M.
pub fn quantile_huber_loss(
    current: Tensor<3>,
    target: Tensor<2>,
    b: usize,
    quantiles: usize,
    keep: usize,
    device: &Device,
) -> Tensor<1> {
    let delta = target.reshape([b, 1, 1, keep]) - current.unsqueeze_dim::<4>(3); // [B, N, M, K]
    let abs = delta.clone().abs();
    let clipped = abs.clone().clamp_max(1.0);
    let huber = clipped.clone().powf_scalar(2.0).mul_scalar(0.5) + (abs - clipped);
    let taus: Vec<f32> = (0..quantiles).map(|m| (m as f32 + 0.5) / quantiles as f32).collect();
    let tau = Tensor::<4>::from_data(TensorData::new(taus, [1, 1, quantiles, 1]), device);
    let below = delta.detach().lower_elem(0.0).float();
    let weight = (tau - below).abs();
    (weight * huber).mean()
}

struct Collect(Vec<Tensor<1>>);

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
        let t = p.val().without_autodiff();
        let n = t.shape().num_elements();
        self.0.push(t.reshape([n]));
    }
}

struct Polyak {
    source: std::vec::IntoIter<Tensor<1>>,
    tau: f32,
}

impl ModuleMapper for Polyak {
    fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let tau = self.tau;
        match self.source.next() {
            Some(s) => p.map(|t| {
                let dims = t.dims();
                t.mul_scalar(1.0 - tau) + s.reshape(dims).mul_scalar(tau)
            }),
            None => p,
        }
    }
}

/// target ← (1 − τ)·target + τ·online, parameter by parameter in field order.
pub fn polyak<M: Module>(target: M, online: &M, tau: f32) -> M {
    let mut c = Collect(Vec::new());
    online.visit(&mut c);
    target.map(&mut Polyak { source: c.0.into_iter(), tau })
}
