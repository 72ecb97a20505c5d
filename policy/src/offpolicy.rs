//! SAC (twin critics, automatic entropy tuning) and TQC (N critics × M quantiles, truncation
//! of the top atoms of the pooled target) as one learner: the critic head is the only
//! difference. Both can sit on a shared encoder (CALF) with a target copy. The order within an
//! update: critic target, critics, actor (against the updated critics), the encoder, α,
//! polyak. The encoder takes **one** Adam step on g_critic + s·g_actor, both taken at the
//! weights it had when the update began (a second optimiser for the actor's share would give
//! it a nearly full-size step whatever s is, since Adam ignores a constant gradient scale).
//! α is read once at the start, so this equals SB3's order (α first) without an encoder.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};

use crate::acting::{ActMode, Policy, normal_noise};
use crate::calf::CalfConfig;
use crate::encoder::{Encoder, EncoderSpec};
use crate::grads::{clip_global_norm, global_norm};
use crate::nets::{ActionHead, Actor, Critic, Critics, LogAlpha, gaussian_kl};
use crate::quantile::{fused_quantile_huber, quantile_huber_loss};
use crate::replay::{Batch, FramePrecision, ObsLayout, ReplayBuffer};
use crate::tensors::matrix;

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

/// Which losses train the shared encoder (there is nothing to train without one).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderGradients {
    /// The critic loss trains the encoder (the public code's SAC and TQC both do).
    pub from_critic: bool,
    /// Scale s of the actor loss's gradient into the encoder: its one Adam step follows
    /// g_critic + s·g_actor. 0 blocks it (SAC in the public code). The public TQC's 0.1 is
    /// relative to a critic loss summed over the K target atoms; ours takes their mean, so the
    /// same balance is 0.1 / K.
    pub actor_scale: f32,
}

impl CriticKind {
    /// The algorithm this critic head makes: `sac` or `tqc` (as written in policy headers).
    pub fn algo_name(&self) -> &'static str {
        match self {
            Self::Twin => "sac",
            Self::Quantile { .. } => "tqc",
        }
    }
}

/// Which encoder the next action a' ~ π(·|s') is computed from, for the critic target.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum NextActionFeatures {
    /// The target encoder (the public code's SAC).
    Target,
    /// The online encoder without gradient (the public code's TQC).
    Online,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OffPolicyConfig {
    pub critic: CriticKind,
    pub encoder: EncoderSpec,
    /// Hidden widths of the actor between the features and the μ / log σ heads.
    pub actor_hidden: Vec<usize>,
    /// Hidden widths of each critic on [features, action].
    pub critic_hidden: Vec<usize>,
    /// Dense → ReLU → LayerNorm in each critic's hidden layers (the public code's SAC critics).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub critic_layer_norm: bool,
    pub encoder_gradients: EncoderGradients,
    pub next_action_features: NextActionFeatures,
    pub learning_rate: f64,
    /// Learning rate of the actor; default: `learning_rate` (the critics and the encoder keep
    /// that). Lower, it slows the policy while fresh critics learn to value it, as a run
    /// warm-started from a policy file needs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub actor_learning_rate: Option<f64>,
    /// Learning rate of log α; default: `learning_rate`.
    pub alpha_learning_rate: Option<f64>,
    pub gamma: f32,
    pub tau: f32,
    pub batch_size: usize,
    pub buffer_size: usize,
    /// Uniform random actions before this many env steps; updates start after it.
    pub learning_starts: usize,
    pub initial_alpha: f32,
    /// Default −dim(A). With `final_target_entropy`, this is the target at the curriculum's
    /// highest exploration level.
    pub target_entropy: Option<f32>,
    /// The target entropy at the curriculum's lowest exploration level; in between it moves
    /// linearly with the level. None: the target stays put.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub final_target_entropy: Option<f32>,
    /// Each optimiser's gradients (critics, actor, encoder; not α) are scaled to this global
    /// L2 norm when above it (the public code: 10). None: no clipping.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_grad_norm: Option<f32>,
    /// How the actor squashes its Gaussian; unset, the simulator profile decides
    /// ([`ActionHead::for_profile`], filled in when a preset is loaded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_head: Option<ActionHead>,
    pub adam_epsilon: f64,
    /// Gradient steps per collected transition (SB3's default 1; the public CALF code 0.0244).
    pub updates_per_transition: f64,
    /// Storage of the replay buffer's LiDAR frames.
    pub replay_precision: FramePrecision,
    /// The first updates of a run train the critics only: the actor, the encoder and α stay as
    /// they are. For a run warm-started from a policy file (`run.init_policy`), whose critics
    /// start untrained: an actor stepped against them would unlearn what it knew before they
    /// value its actions. 0 (the default): every update trains everything.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub critic_warmup_updates: u64,
    /// β of the term β·KL(π(·|s) ‖ π₀(·|s)) the actor's loss adds, π₀ the actor a warm start
    /// loaded (`run.init_policy`; kept in the checkpoint): it holds the policy near the one the
    /// run started from while the fresh critics' values for actions it rarely took are still
    /// extrapolations. The KL of the Gaussians before the squash ([`gaussian_kl`]); π₀ reads
    /// the current encoder's features (π₀'s own when the encoder is frozen). None: no term.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_policy_kl_weight: Option<f32>,
    /// Each sampled batch's rewards are divided by the standard deviation of the rewards in
    /// the replay buffer (not centred), as the public code's SAC divides them by the root of a
    /// running variance: the critics fit values of about unit scale whatever the reward's
    /// terms weigh, so the clipping norm and the entropy bonus meet values of one size. The
    /// statistics are those of the transitions the buffer holds, recomputed for every batch,
    /// not a running estimate since the start: nothing to keep in a checkpoint, and they follow
    /// the curriculum as the buffer does. false (the default): rewards as the simulator gives.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub normalise_rewards: bool,
    /// Transitions per return in the critics' target: with n > 1 a sampled transition is
    /// followed through its episode for up to n steps, its target Σₖ γᵏ rₖ + γᵐ·(Q − α log π)
    /// at the m-th next observation (m < n where the episode ends or the buffer does not hold
    /// the rest). The intermediate steps' entropy terms are left out and the steps after the
    /// first were acted by older policies without correction (the plain n-step return). Needs
    /// a frame-stacked encoder (CALF, TAGD): the replay follows episodes by frame ids. 1 (the
    /// default): one-step targets.
    #[serde(default = "one_step", skip_serializing_if = "is_one_step")]
    pub n_step: usize,
}

fn is_zero(n: &u64) -> bool {
    *n == 0
}

fn one_step() -> usize {
    1
}

fn is_one_step(n: &usize) -> bool {
    *n == 1
}

/// The longest n-step return a config may ask for: beyond it γⁿ-discounted bootstrapping is
/// mostly the older policies' rewards.
pub const MAX_N_STEP: usize = 32;

impl OffPolicyConfig {
    /// SAC with the RL Zoo's Pendulum-v1 settings (lr 1e-3, SB3 defaults otherwise).
    pub fn sac() -> Self {
        Self {
            critic: CriticKind::Twin,
            encoder: EncoderSpec::Flat,
            actor_hidden: vec![256, 256],
            critic_hidden: vec![256, 256],
            critic_layer_norm: false,
            encoder_gradients: EncoderGradients { from_critic: true, actor_scale: 0.0 },
            next_action_features: NextActionFeatures::Target,
            learning_rate: 1e-3,
            actor_learning_rate: None,
            alpha_learning_rate: None,
            gamma: 0.99,
            tau: 0.005,
            batch_size: 256,
            buffer_size: 1_000_000,
            learning_starts: 100,
            initial_alpha: 1.0,
            target_entropy: None,
            final_target_entropy: None,
            max_grad_norm: None,
            action_head: None,
            adam_epsilon: 1e-8,
            updates_per_transition: 1.0,
            replay_precision: FramePrecision::F32,
            critic_warmup_updates: 0,
            init_policy_kl_weight: None,
            normalise_rewards: false,
            n_step: 1,
        }
    }
    /// TQC with the TQC paper's critics (5 × 25 atoms, drop 2 per critic) and the same
    /// settings otherwise.
    pub fn tqc() -> Self {
        Self { critic: CriticKind::Quantile { critics: 5, quantiles: 25, drop_per_critic: 2 }, ..Self::sac() }
    }

    /// CALF with the public code's SAC settings: heads on the 128-d embedding, critics 256-128
    /// (Dense → ReLU → LayerNorm) on [embedding, action], encoder trained by the critics only, lr 3e-4 (α 1e-4), Adam
    /// ε 1e-5, gradients clipped at a global norm of 10, batch 512, target entropy −1, rewards
    /// divided by their standard deviation.
    pub fn calf_sac(calf: CalfConfig) -> Self {
        Self {
            critic: CriticKind::Twin,
            encoder: EncoderSpec::Calf(calf),
            actor_hidden: Vec::new(),
            critic_hidden: vec![256, 128],
            critic_layer_norm: true,
            encoder_gradients: EncoderGradients { from_critic: true, actor_scale: 0.0 },
            next_action_features: NextActionFeatures::Target,
            learning_rate: 3e-4,
            actor_learning_rate: None,
            alpha_learning_rate: Some(1e-4),
            gamma: 0.99,
            tau: 0.005,
            batch_size: 512,
            buffer_size: 1_000_000,
            learning_starts: 10_000,
            initial_alpha: 1.0,
            target_entropy: Some(-1.0),
            final_target_entropy: None,
            max_grad_norm: Some(10.0),
            action_head: None,
            adam_epsilon: 1e-5,
            updates_per_transition: 50.0 / 2048.0,
            replay_precision: FramePrecision::F16,
            critic_warmup_updates: 0,
            init_policy_kl_weight: None,
            normalise_rewards: true,
            n_step: 1,
        }
    }

    /// CALF with TQC as the public code runs it, except that the truncation is the TQC paper's
    /// 2 atoms per critic (the code drops 3 of 125): the actor's encoder gradient at the public
    /// code's 0.1 relative to its atom-summed critic loss (0.1 / 115 against our mean over the
    /// 115 kept atoms), next action from the online encoder, target entropy −2, buffer 300 k,
    /// rewards as the simulator gives them (the public TQC does not normalise them).
    pub fn calf_tqc(calf: CalfConfig) -> Self {
        Self {
            critic: CriticKind::Quantile { critics: 5, quantiles: 25, drop_per_critic: 2 },
            encoder_gradients: EncoderGradients { from_critic: true, actor_scale: 0.1 / 115.0 },
            critic_layer_norm: false,
            next_action_features: NextActionFeatures::Online,
            target_entropy: Some(-2.0),
            buffer_size: 300_000,
            updates_per_transition: 20.0 / 2048.0,
            normalise_rewards: false,
            ..Self::calf_sac(calf)
        }
    }

    /// TAGD with a SAC head, sized as the public code's TAGD (actor
    /// and critics 128-64-64, γ 0.98, τ 0.005, lr 3e-4, batch 256, buffer 600 k). The public
    /// code trains it with DDPG and a separate encoder per network; here the one encoder is
    /// trained by the critics' and the actor's gradients summed, with SAC's entropy tuning.
    pub fn tagd_sac(tagd: crate::tagd::TagdConfig) -> Self {
        Self {
            critic: CriticKind::Twin,
            encoder: EncoderSpec::Tagd(tagd),
            actor_hidden: vec![128, 64, 64],
            critic_hidden: vec![128, 64, 64],
            critic_layer_norm: false,
            encoder_gradients: EncoderGradients { from_critic: true, actor_scale: 1.0 },
            next_action_features: NextActionFeatures::Target,
            learning_rate: 3e-4,
            actor_learning_rate: None,
            alpha_learning_rate: None,
            gamma: 0.98,
            tau: 0.005,
            batch_size: 256,
            buffer_size: 600_000,
            learning_starts: 10_000,
            initial_alpha: 1.0,
            target_entropy: Some(-2.0),
            final_target_entropy: None,
            max_grad_norm: Some(10.0),
            action_head: None,
            adam_epsilon: 1e-8,
            updates_per_transition: 50.0 / 2048.0,
            replay_precision: FramePrecision::F16,
            critic_warmup_updates: 0,
            init_policy_kl_weight: None,
            normalise_rewards: false,
            n_step: 1,
        }
    }

    /// How the replay buffer splits observations: frames shared between stacks under CALF.
    pub fn replay_layout(&self, obs_len: usize) -> ObsLayout {
        match &self.encoder {
            EncoderSpec::Calf(c) => ObsLayout { global: c.global_len, frames: c.frames, frame_len: c.rays },
            EncoderSpec::Tagd(c) => {
                ObsLayout { global: c.scale.global_len(), frames: c.scale.frames, frame_len: c.scale.rays }
            }
            EncoderSpec::Flat => ObsLayout::flat(obs_len),
        }
    }

    /// An empty replay buffer for this learner, of at most `cap` transitions.
    pub fn replay_buffer(&self, obs_len: usize, action_len: usize, cap: usize) -> ReplayBuffer {
        let capacity = self.buffer_size.min(cap).max(1);
        ReplayBuffer::with_layout(capacity, self.replay_layout(obs_len), action_len, self.replay_precision)
    }

    /// The settings a resumed run may change ([`OffPolicy::retune`]): each is read at every
    /// update, none shapes a network, an optimiser's state or the replay buffer. Not the replay
    /// ratio: the service's limiter owes `ratio × inserts − updates` over the whole run, so a new
    /// ratio would owe (or forgive) hundreds of thousands of updates at once.
    pub const TUNABLE_ON_RESUME: [&'static str; 15] = [
        "learning_rate",
        "actor_learning_rate",
        "alpha_learning_rate",
        "gamma",
        "tau",
        "batch_size",
        "target_entropy",
        "final_target_entropy",
        "max_grad_norm",
        "encoder_gradients",
        "next_action_features",
        "critic_warmup_updates",
        "init_policy_kl_weight",
        "normalise_rewards",
        "n_step",
    ];

    pub fn validate(&self, obs_len: usize) -> Result<(), String> {
        self.encoder.validate(obs_len)?;
        if let CriticKind::Quantile { critics, quantiles, drop_per_critic } = self.critic
            && (critics == 0 || quantiles == 0 || drop_per_critic >= quantiles)
        {
            return Err(format!(
                "tqc: {critics} critics × {quantiles} quantiles, dropping {drop_per_critic} per critic \
                 leaves no target atom"
            ));
        }
        if !(self.updates_per_transition > 0.0 && self.updates_per_transition.is_finite()) {
            return Err(format!("updates_per_transition {} must be positive", self.updates_per_transition));
        }
        if self.batch_size == 0 || self.buffer_size == 0 {
            return Err("batch_size and buffer_size must be positive".into());
        }
        if !(0.0..=1.0).contains(&self.tau) || !(0.0..=1.0).contains(&self.gamma) {
            return Err(format!("tau {} and gamma {} must lie in [0, 1]", self.tau, self.gamma));
        }
        for (name, lr) in [
            ("learning_rate", Some(self.learning_rate)),
            ("actor_learning_rate", self.actor_learning_rate),
            ("alpha_learning_rate", self.alpha_learning_rate),
        ] {
            if let Some(lr) = lr
                && !(lr > 0.0 && lr.is_finite())
            {
                return Err(format!("{name} {lr} must be positive"));
            }
        }
        if !(1..=MAX_N_STEP).contains(&self.n_step) {
            return Err(format!("n_step {} must lie in 1..={MAX_N_STEP}", self.n_step));
        }
        if self.n_step > 1 && self.replay_layout(obs_len).frames == 0 {
            return Err(format!(
                "n_step {} needs a frame-stacked encoder (calf, tagd): the replay follows episodes by their \
                 frames, and a flat observation has none",
                self.n_step
            ));
        }
        if let Some(n) = self.max_grad_norm
            && !(n > 0.0 && n.is_finite())
        {
            return Err(format!("max_grad_norm {n} must be positive (leave it out for no clipping)"));
        }
        if !self.encoder_gradients.actor_scale.is_finite() || self.encoder_gradients.actor_scale < 0.0 {
            return Err(format!(
                "encoder_gradients.actor_scale {} must be ≥ 0",
                self.encoder_gradients.actor_scale
            ));
        }
        if let Some(beta) = self.init_policy_kl_weight
            && !(beta >= 0.0 && beta.is_finite())
        {
            return Err(format!("init_policy_kl_weight {beta} must be ≥ 0"));
        }
        if self.final_target_entropy.is_some_and(|h| !h.is_finite()) {
            return Err("final_target_entropy must be finite".into());
        }
        Ok(())
    }
}

/// Scalars of one update, for logging.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Losses {
    pub critic: f32,
    pub actor: f32,
    pub alpha_loss: f32,
    pub alpha: f32,
    /// −mean log π of the batch: the policy's entropy estimate.
    pub entropy: f32,
    /// Mean KL(π ‖ π₀) of the batch to the actor of a warm start (0 when the run was not
    /// warm-started), with or without `init_policy_kl_weight`.
    #[serde(default)]
    pub init_policy_kl: f32,
    /// Set when a loss or a gradient was not finite and the update stopped short of it.
    #[serde(default)]
    pub skipped: Option<SkippedStep>,
}

/// The step an update stopped at because its loss or gradient norm was not finite (NaN or ±∞).
/// Nothing of that step or after it is applied: no optimiser moves, no target moves, the
/// update count stays.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SkippedStep {
    /// The critics' loss or gradient: the networks are untouched.
    Critic,
    /// The actor's loss, its gradient or the encoder's: the critics' (finite) step is kept.
    Actor,
}

impl SkippedStep {
    /// A short stable label for counters.
    pub fn label(self) -> &'static str {
        match self {
            Self::Critic => "critic",
            Self::Actor => "actor",
        }
    }
}

/// Everything an off-policy learner trains, in one place so that checkpoints can walk it.
pub struct OffPolicy {
    pub(crate) cfg: OffPolicyConfig,
    device: Device,
    plain: Device,
    obs_len: usize,
    action_len: usize,
    /// The target entropy at the highest and at the lowest exploration level.
    target_entropy: [f32; 2],
    /// The curriculum's exploration level in [0, 1] (1: the most exploration).
    exploration: f32,
    pub(crate) nets: Networks,
    pub(crate) optimisers: Optimisers,
    /// Noise of the updates (the acting noise belongs to whoever acts).
    pub(crate) rng: Pcg64Mcg,
    pub(crate) acting: Option<Policy>,
    pub(crate) updates: u64,
    skipped_updates: u64,
    phases: UpdatePhases,
}

/// Where the updates' wall time went, in seconds summed over every update of this learner, by
/// part of [`OffPolicy::update`]. A CPU device computes as it is called, so these are compute
/// times there; a GPU device queues its work, and they are mostly launch times.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct UpdatePhases {
    /// The online encoder's forward pass on the batch (its graph kept for the backward pass).
    pub encoder_forward: f64,
    /// The TD target: target encoder, the actor at s', the target critics.
    pub target: f64,
    /// The critics' forward pass, loss, backward pass and clipping.
    pub critics: f64,
    /// The actor's loss through the frozen critics, its backward pass and clipping.
    pub actor: f64,
    /// The encoder's one backward pass and clipping.
    pub encoder_backward: f64,
    /// The critics', actor's and encoder's Adam steps.
    pub adam: f64,
    /// The entropy coefficient's loss and step.
    pub alpha: f64,
    /// Polyak averaging of the target networks.
    pub polyak: f64,
}

impl UpdatePhases {
    /// Each part with its seconds, in the update's order.
    pub fn parts(&self) -> [(&'static str, f64); 8] {
        [
            ("encoder_forward", self.encoder_forward),
            ("target", self.target),
            ("critics", self.critics),
            ("actor", self.actor),
            ("encoder_backward", self.encoder_backward),
            ("adam", self.adam),
            ("alpha", self.alpha),
            ("polyak", self.polyak),
        ]
    }

    /// Each part as a fraction of their sum (all 0 before any update).
    pub fn shares(&self) -> Self {
        let total: f64 = self.parts().iter().map(|(_, s)| s).sum();
        let share = |s: f64| if total > 0.0 { s / total } else { 0.0 };
        Self {
            encoder_forward: share(self.encoder_forward),
            target: share(self.target),
            critics: share(self.critics),
            actor: share(self.actor),
            encoder_backward: share(self.encoder_backward),
            adam: share(self.adam),
            alpha: share(self.alpha),
            polyak: share(self.polyak),
        }
    }
}

/// Seconds since the last lap.
struct Laps(std::time::Instant);

impl Laps {
    fn lap(&mut self) -> f64 {
        let now = std::time::Instant::now();
        let seconds = now.duration_since(self.0).as_secs_f64();
        self.0 = now;
        seconds
    }
}

pub(crate) struct Networks {
    pub encoder: Encoder,
    pub target_encoder: Encoder,
    pub actor: Actor,
    /// The actor a warm start loaded, without autodiff: π₀ of `init_policy_kl_weight`.
    pub init_actor: Option<Actor>,
    pub critics: Critics,
    pub targets: Critics,
    pub log_alpha: LogAlpha,
}

pub(crate) struct Optimisers {
    pub actor: ModuleOptimizer,
    pub critic: ModuleOptimizer,
    pub encoder: ModuleOptimizer,
    pub alpha: ModuleOptimizer,
}

fn scalar(t: Tensor<1>) -> f32 {
    t.into_data().try_to_vec::<f32>().ok().and_then(|v| v.first().copied()).unwrap_or(f32::NAN)
}

impl OffPolicy {
    /// A learner for `obs_len`-dimensional observations and `action_len` actions in [−1, 1],
    /// on the CPU device.
    pub fn new(cfg: OffPolicyConfig, obs_len: usize, action_len: usize, seed: u64) -> Result<Self, String> {
        Self::new_on(cfg, obs_len, action_len, seed, crate::cpu_device())
    }

    /// The same learner on `plain` (a device without autodiff; see [`crate::device`]). The
    /// initial weights depend on the backend's generator, so a seed gives the same network only
    /// on the same backend; the update noise is ours and the same everywhere.
    pub fn new_on(
        cfg: OffPolicyConfig,
        obs_len: usize,
        action_len: usize,
        seed: u64,
        plain: Device,
    ) -> Result<Self, String> {
        cfg.validate(obs_len)?;
        plain.seed(seed);
        let device = plain.clone().autodiff();
        let (n_critics, outputs) = match cfg.critic {
            CriticKind::Twin => (2, 1),
            CriticKind::Quantile { critics, quantiles, .. } => (critics, quantiles),
        };
        let features = cfg.encoder.feature_len(obs_len);
        let encoder = Encoder::new(&cfg.encoder, &device);
        let actor = Actor::with_head(
            features,
            &cfg.actor_hidden,
            action_len,
            cfg.action_head.unwrap_or_default(),
            &device,
        );
        let critics = Critics {
            nets: (0..n_critics)
                .map(|_| {
                    Critic::with_layer_norm(
                        features,
                        action_len,
                        &cfg.critic_hidden,
                        outputs,
                        cfg.critic_layer_norm,
                        &device,
                    )
                })
                .collect(),
        };
        // Parameters are drawn lazily on first use: touch every network now, in a fixed order,
        // so the seed fixes them and the targets copy initialised weights.
        let probe = encoder.forward(Tensor::<2>::zeros([1, obs_len], &device));
        let _ = actor.distribution(probe.clone());
        let _ = critics.forward_all(probe, Tensor::<2>::zeros([1, action_len], &device));
        let adam = AdamConfig::new().with_epsilon(cfg.adam_epsilon as f32);
        let nets = Networks {
            target_encoder: encoder.valid(),
            targets: critics.valid(),
            log_alpha: LogAlpha::new(cfg.initial_alpha, &device),
            init_actor: None,
            encoder,
            actor,
            critics,
        };
        let start = cfg.target_entropy.unwrap_or(-(action_len as f32));
        Ok(Self {
            target_entropy: [start, cfg.final_target_entropy.unwrap_or(start)],
            exploration: 1.0,
            optimisers: Optimisers {
                actor: adam.init(),
                critic: adam.init(),
                encoder: adam.init(),
                alpha: adam.init(),
            },
            nets,
            rng: Pcg64Mcg::seed_from_u64(seed ^ 0x005e_ed0f_a1ea_2ae2),
            cfg,
            device,
            plain,
            obs_len,
            action_len,
            acting: None,
            updates: 0,
            skipped_updates: 0,
            phases: UpdatePhases::default(),
        })
    }

    pub fn config(&self) -> &OffPolicyConfig {
        &self.cfg
    }

    /// Takes the training settings of `new` (a resumed run's `config.toml`) over the ones the
    /// checkpoint was saved with, so that a resumed run does what its config says: the
    /// [`OffPolicyConfig::TUNABLE_ON_RESUME`] fields (learning rates, γ, τ, batch size, entropy
    /// targets, clipping, encoder gradients) may change between sessions; every
    /// other field fixes the networks, their optimisers or the replay buffer when the run
    /// starts, and a change in one is refused, naming it. Returns each change as
    /// `field: old → new`.
    pub fn retune(&mut self, new: &OffPolicyConfig) -> Result<Vec<String>, String> {
        new.validate(self.obs_len)?;
        let changes = crate::retune::tunable_changes(
            &self.cfg,
            new,
            &OffPolicyConfig::TUNABLE_ON_RESUME,
            "learner",
            "it shapes the networks, their optimisers or the replay buffer",
        )?;
        self.cfg = new.clone();
        let start = self.cfg.target_entropy.unwrap_or(-(self.action_len as f32));
        self.target_entropy = [start, self.cfg.final_target_entropy.unwrap_or(start)];
        Ok(changes)
    }

    /// Follows a schedule of settings (a preset's `[[schedule]]`, resolved: each entry is the
    /// whole configuration in force from that gradient-step count on, in rising order): where
    /// the entry in force at this learner's update count differs from what it runs with, it
    /// [`retune`](Self::retune)s to it, logs the changes and returns the entry's count with
    /// them. Before the first entry nothing changes (the preset's own `[learner]` holds).
    /// Called after every update and on a resume, so a run resumed past an entry runs with that
    /// entry's settings.
    pub fn follow_schedule(
        &mut self,
        schedule: &[(u64, OffPolicyConfig)],
    ) -> Result<Option<(u64, Vec<String>)>, String> {
        let Some((from, cfg)) = schedule.iter().rev().find(|(from, _)| *from <= self.updates) else {
            return Ok(None);
        };
        if cfg == &self.cfg {
            return Ok(None);
        }
        let changes = self.retune(cfg)?;
        tracing::info!(
            updates = self.updates,
            from_updates = from,
            changes = changes.join(", "),
            "schedule: the learner's settings changed"
        );
        Ok(Some((*from, changes)))
    }

    pub fn updates(&self) -> u64 {
        self.updates
    }
    pub fn observation_len(&self) -> usize {
        self.obs_len
    }
    pub fn action_len(&self) -> usize {
        self.action_len
    }
    pub fn alpha(&self) -> f32 {
        scalar(self.nets.log_alpha.value.val().exp())
    }

    /// Sets the curriculum's exploration level (clamped to [0, 1]); the entropy target moves
    /// with it when the config has a `final_target_entropy`.
    pub fn set_exploration(&mut self, level: f32) {
        if level.is_finite() {
            self.exploration = level.clamp(0.0, 1.0);
        }
    }

    pub fn exploration(&self) -> f32 {
        self.exploration
    }

    /// H* at the current exploration level: the final target at level 0, the first at 1.
    pub fn target_entropy(&self) -> f32 {
        let [start, end] = self.target_entropy;
        end + self.exploration * (start - end)
    }

    /// Clips `grads` to the configured global norm, if any; returns their norm before clipping
    /// (NaN or ∞ when a gradient is not finite, which skips the update).
    fn clip<M: Module>(&self, module: &M, grads: &mut GradientsParams) -> f32 {
        match self.cfg.max_grad_norm {
            Some(max) => clip_global_norm(module, grads, max),
            None => global_norm(module, grads),
        }
    }

    /// Where the updates' time went so far (see [`UpdatePhases`]).
    pub fn phases(&self) -> UpdatePhases {
        self.phases
    }

    /// Updates that stopped at a non-finite loss or gradient since this learner was built.
    pub fn skipped_updates(&self) -> u64 {
        self.skipped_updates
    }

    fn skip(&mut self, step: SkippedStep, critic: f32, actor: f32, alpha: f32) -> Losses {
        self.skipped_updates += 1;
        Losses {
            critic,
            actor,
            alpha_loss: f32::NAN,
            alpha,
            entropy: f32::NAN,
            init_policy_kl: f32::NAN,
            skipped: Some(step),
        }
    }

    /// The current policy, as an inference copy (cached until the next update).
    pub fn policy(&mut self) -> &Policy {
        self.acting.get_or_insert_with(|| {
            Policy::new(
                self.nets.encoder.valid(),
                self.nets.actor.valid(),
                self.obs_len,
                self.action_len,
                self.plain.clone(),
            )
        })
    }

    /// Actions in [−1, 1] for `rows` observations: tanh(μ) when deterministic, else a sample
    /// drawn with `rng`.
    pub fn act<R: Rng + ?Sized>(&mut self, obs: &[f32], rows: usize, mode: ActMode, rng: &mut R) -> Vec<f32> {
        self.policy().act(obs, rows, mode, rng)
    }

    /// A batch of `batch_size` transitions drawn from `buffer` for the next [`update`](Self::update),
    /// as `n_step`-step returns when it is above 1 ([`ReplayBuffer::sample_n_step`]), its
    /// rewards divided by √(Var + 10⁻⁸) of the buffer's rewards when `normalise_rewards`
    /// is set (the ε of gym's and SB3's reward normalisation; LegNav's rewards always vary).
    /// Returns the σ it divided by, if it did.
    pub fn sample_batch<R: Rng + ?Sized>(
        &self,
        buffer: &ReplayBuffer,
        rng: &mut R,
        out: &mut Batch,
    ) -> Option<f64> {
        match self.cfg.n_step {
            1 => buffer.sample(self.cfg.batch_size, rng, out),
            n => buffer.sample_n_step(self.cfg.batch_size, n, self.cfg.gamma, rng, out),
        }
        if !self.cfg.normalise_rewards {
            return None;
        }
        let std = (buffer.reward_variance() + 1e-8).sqrt();
        let scale = (1.0 / std) as f32;
        out.rewards.iter_mut().for_each(|r| *r *= scale);
        Some(std)
    }

    /// One gradient step on `batch`.
    pub fn update(&mut self, batch: &Batch) -> Losses {
        let (b, o, a) = (batch.size, self.obs_len, self.action_len);
        let lr = self.cfg.learning_rate;
        let grads_cfg = self.cfg.encoder_gradients;
        let has_encoder = !self.nets.encoder.is_identity();
        let obs = matrix(&batch.obs, b, o, &self.device);
        let actions = matrix(&batch.actions, b, a, &self.device);
        let next_obs = matrix(&batch.next_obs, b, o, &self.plain);
        let reward = matrix(&batch.rewards, b, 1, &self.plain);
        let next_noise = normal_noise(&mut self.rng, b, a, &self.plain);
        let noise = normal_noise(&mut self.rng, b, a, &self.device);
        // α of this step is read before its own update (SB3's order).
        let alpha = self.alpha();
        let mut laps = Laps(std::time::Instant::now());

        // During the critics' warm-up nothing else moves (see `critic_warmup_updates`).
        let warming_up = self.updates < self.cfg.critic_warmup_updates;
        let critic_trains_encoder = has_encoder && grads_cfg.from_critic && !warming_up;
        let actor_trains_encoder = has_encoder && grads_cfg.actor_scale != 0.0 && !warming_up;

        // The encoder runs once per update: its graph waits for the one backward pass that
        // carries both losses' gradients into it (step 3). When neither loss trains it, it runs
        // without a graph: burn's autodiff never frees a graph that no backward pass consumes
        // (a frozen encoder's grew the learner by 3 GB a minute).
        let (embedding, obs_tokens) = if critic_trains_encoder || actor_trains_encoder {
            let (embedding, tokens) = self.nets.encoder.forward_with_tokens(obs);
            (embedding, tokens.map(Tensor::inner))
        } else {
            let (embedding, tokens) = self.nets.encoder.valid().forward_with_tokens(obs.inner());
            (embedding.autodiff(), tokens)
        };
        self.phases.encoder_forward += laps.lap();

        // 1. Target, without gradients: the current actor at s', the target critics. The
        // online encoder at s' reuses the frame tokens s and s' share.
        let target_features = self.nets.target_encoder.forward(next_obs.clone());
        let next_features = match self.cfg.next_action_features {
            NextActionFeatures::Target => target_features.clone(),
            NextActionFeatures::Online => {
                self.nets.encoder.valid().successor_forward(&batch.obs, &batch.next_obs, next_obs, obs_tokens)
            }
        };
        let next = self.nets.actor.valid().sample(next_features, next_noise);
        let atoms = self.nets.targets.forward_all(target_features, next.action); // [B, N, out]
        let discount = if batch.discounts.is_empty() {
            let not_done = matrix(&batch.terminated, b, 1, &self.plain).neg().add_scalar(1.0);
            not_done.mul_scalar(self.cfg.gamma)
        } else {
            matrix(&batch.discounts, b, 1, &self.plain)
        };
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
        self.phases.target += laps.lap();

        // 2. Critics. They, and then the actor, read the encoder's embedding as a leaf of their
        // own graphs and report the gradient at it; the encoder's gradient is linear in that
        // gradient, so one pass on g_critic + s·g_actor is the sum of two passes, at the cost
        // of one.
        let leaf = |tracked: bool| {
            let features = embedding.clone().detach();
            if tracked { features.require_grad() } else { features }
        };
        let critic_features = leaf(critic_trains_encoder);
        let current = self.nets.critics.forward_all(critic_features.clone(), actions); // [B, N, out]
        // (what backward runs on, the loss's value)
        let (critic_loss, critic_loss_value) = match self.cfg.critic {
            CriticKind::Twin => {
                let n = self.nets.critics.nets.len() as f32;
                let loss =
                    (current - target.unsqueeze_dim::<3>(1)).powf_scalar(2.0).mean().mul_scalar(0.5 * n);
                let value = scalar(loss.clone());
                (loss, value)
            }
            // On the CPU the closed-form gradient in one pass; elsewhere the tensor form.
            CriticKind::Quantile { quantiles, .. } if crate::device::is_cpu(&self.plain) => {
                fused_quantile_huber(current, target, quantiles, &self.device)
            }
            CriticKind::Quantile { quantiles, .. } => {
                let keep = target.dims()[1];
                let loss = quantile_huber_loss(current, target, b, quantiles, keep, &self.device);
                let value = scalar(loss.clone());
                (loss, value)
            }
        };
        let mut grads = critic_loss.backward();
        let mut critic_grads = GradientsParams::from_module(&mut grads, &self.nets.critics);
        let critic_norm = self.clip(&self.nets.critics, &mut critic_grads);
        self.phases.critics += laps.lap();
        if !(critic_loss_value.is_finite() && critic_norm.is_finite()) {
            return self.skip(SkippedStep::Critic, critic_loss_value, f32::NAN, alpha);
        }
        self.nets.critics = self.optimisers.critic.step(lr, self.nets.critics.clone(), critic_grads);
        self.phases.adam += laps.lap();
        let from_critic = critic_trains_encoder.then(|| critic_features.grad(&grads)).flatten();

        // 3. Actor, against the updated critics, on the embedding of the encoder as the update
        // found it; then the encoder's one backward pass.
        let actor_features = leaf(actor_trains_encoder);
        let pi = self.nets.actor.sample(actor_features.clone(), noise);
        // The critics as constants: the actor's loss needs their gradient at the action only,
        // not at their weights (one product per layer fewer in its backward pass).
        let frozen_critics = self.nets.critics.clone().no_grad();
        let q_pi = frozen_critics.forward_all(actor_features.clone(), pi.action);
        let q_pi = match self.cfg.critic {
            CriticKind::Twin => q_pi.min_dim(1).reshape([b, 1]),
            CriticKind::Quantile { .. } => q_pi.mean_dims(&[1, 2]).reshape([b, 1]),
        };
        let log_prob = pi.log_prob.clone().detach();
        let entropy = -scalar(log_prob.clone().mean());
        let mut actor_loss = (pi.log_prob.mul_scalar(alpha) - q_pi).mean();
        // How far the policy is from a warm start's (reported with or without the term).
        let mut init_policy_kl = 0.0;
        if let Some(init_actor) = &self.nets.init_actor {
            let held = init_actor.gaussian(actor_features.clone().detach().inner());
            let kl = gaussian_kl(self.nets.actor.gaussian(actor_features.clone()), held).mean();
            init_policy_kl = scalar(kl.clone().detach());
            if let Some(beta) = self.cfg.init_policy_kl_weight.filter(|&beta| beta > 0.0) {
                actor_loss = actor_loss + kl.mul_scalar(beta);
            }
        }
        let actor_loss_value = scalar(actor_loss.clone());
        let mut grads = actor_loss.backward();
        let from_actor = actor_trains_encoder.then(|| actor_features.grad(&grads)).flatten();
        let mut actor_grads = GradientsParams::from_module(&mut grads, &self.nets.actor);
        let actor_norm = self.clip(&self.nets.actor, &mut actor_grads);
        self.phases.actor += laps.lap();

        // The encoder: one step on g_critic + s·g_actor, from one backward pass.
        let scale = grads_cfg.actor_scale;
        let at_embedding = match (from_critic, from_actor) {
            (Some(critic), Some(actor)) => Some(critic + actor.mul_scalar(scale)),
            (Some(critic), None) => Some(critic),
            (None, Some(actor)) => Some(actor.mul_scalar(scale)),
            (None, None) => None,
        };
        let mut encoder_grads = match at_embedding {
            Some(g) => GradientsParams::from_grads((embedding * g).sum().backward(), &self.nets.encoder),
            None => GradientsParams::new(),
        };
        let encoder_norm =
            if encoder_grads.is_empty() { 0.0 } else { self.clip(&self.nets.encoder, &mut encoder_grads) };
        self.phases.encoder_backward += laps.lap();
        if !(actor_loss_value.is_finite() && actor_norm.is_finite() && encoder_norm.is_finite()) {
            return self.skip(SkippedStep::Actor, critic_loss_value, actor_loss_value, alpha);
        }
        if !warming_up {
            let actor_lr = self.cfg.actor_learning_rate.unwrap_or(lr);
            self.nets.actor = self.optimisers.actor.step(actor_lr, self.nets.actor.clone(), actor_grads);
        }
        let encoder_stepped = !encoder_grads.is_empty();
        if encoder_stepped {
            self.nets.encoder = self.optimisers.encoder.step(lr, self.nets.encoder.clone(), encoder_grads);
        }
        self.acting = None;
        self.phases.adam += laps.lap();

        // 4. Entropy coefficient, on the batch's log π (no gradient into the actor).
        let log_alpha = self.nets.log_alpha.value.val().unsqueeze_dim::<2>(0);
        let alpha_loss = (log_alpha * log_prob.add_scalar(self.target_entropy())).mean().neg();
        let alpha_loss_value = scalar(alpha_loss.clone());
        let grads = GradientsParams::from_grads(alpha_loss.backward(), &self.nets.log_alpha);
        let alpha_lr = self.cfg.alpha_learning_rate.unwrap_or(lr);
        if !warming_up {
            self.nets.log_alpha = self.optimisers.alpha.step(alpha_lr, self.nets.log_alpha.clone(), grads);
        }
        self.phases.alpha += laps.lap();

        // 5. Polyak averaging of the targets.
        self.nets.targets = polyak(self.nets.targets.clone(), &self.nets.critics, self.cfg.tau);
        // (An encoder that did not move has nothing to track: (1 − τ)·x + τ·x is x only up to
        // rounding.)
        if has_encoder && encoder_stepped {
            self.nets.target_encoder =
                polyak(self.nets.target_encoder.clone(), &self.nets.encoder, self.cfg.tau);
        }
        self.phases.polyak += laps.lap();
        self.updates += 1;
        Losses {
            critic: critic_loss_value,
            actor: actor_loss_value,
            alpha_loss: alpha_loss_value,
            alpha,
            entropy,
            init_policy_kl,
            skipped: None,
        }
    }

    /// Parameter counts: (encoder, actor head, each critic).
    pub fn parameter_counts(&self) -> (usize, usize, usize) {
        let critic = self.nets.critics.nets.first().map_or(0, |c| c.num_params());
        (self.nets.encoder.num_params(), self.nets.actor.num_params(), critic)
    }
    pub fn critic_count(&self) -> usize {
        self.nets.critics.nets.len()
    }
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calf::CalfConfig;
    use rand::RngExt;

    fn learner(gradients: EncoderGradients) -> OffPolicy {
        let calf = CalfConfig { mlp: vec![32, 16], token: 8, heads: 2, ..CalfConfig::paper(24, 3, 5) };
        let cfg = OffPolicyConfig {
            critic_hidden: vec![16],
            encoder_gradients: gradients,
            ..OffPolicyConfig::calf_sac(calf)
        };
        OffPolicy::new(cfg, 77, 2, 4).unwrap()
    }

    /// A resume's settings reach the updates: a learner built with lr 3e-4 and retuned to 1e-4
    /// takes the same update as one built with 1e-4; the changes come back as `field: old → new`,
    /// and the moved entropy target applies at once.
    #[test]
    fn a_retuned_learner_updates_with_the_new_settings() {
        let gradients = EncoderGradients { from_critic: true, actor_scale: 0.0 };
        let mut retuned = learner(gradients);
        let new = OffPolicyConfig {
            learning_rate: 1e-4,
            final_target_entropy: Some(-3.0),
            ..retuned.config().clone()
        };
        let mut built = OffPolicy::new(new.clone(), 77, 2, 4).unwrap();
        let changes = retuned.retune(&new).unwrap();
        assert_eq!(changes, ["final_target_entropy: unset → -3.0", "learning_rate: 0.0003 → 0.0001"]);
        assert_eq!(retuned.config(), &new);
        retuned.set_exploration(0.0);
        assert_eq!(retuned.target_entropy(), -3.0);
        retuned.set_exploration(1.0);
        assert_eq!(all_weights(&retuned), all_weights(&built));
        retuned.update(&batch());
        built.update(&batch());
        assert_eq!(all_weights(&retuned), all_weights(&built), "the retuned learner took another step");
        // Retuning to the settings it has changes nothing.
        assert!(retuned.retune(&new).unwrap().is_empty());
    }

    /// A schedule's entry takes over at its update count: a learner that follows
    /// [lr 1e-4 from update 2] steps as the base config (3e-4) for two updates, then as one
    /// built with 1e-4 (same weights after the third update as that learner given the same
    /// batches after the switch); nothing changes again while the entry holds, and an entry
    /// that would change a fixed setting is refused by name.
    #[test]
    fn a_schedule_entry_applies_from_its_update_count() {
        let gradients = EncoderGradients { from_critic: true, actor_scale: 0.0 };
        let mut scheduled = learner(gradients);
        let slower = OffPolicyConfig { learning_rate: 1e-4, ..scheduled.config().clone() };
        let schedule = vec![(2, slower.clone())];
        assert_eq!(scheduled.follow_schedule(&schedule).unwrap(), None, "before its entry");
        scheduled.update(&batch());
        assert_eq!(scheduled.follow_schedule(&schedule).unwrap(), None);
        scheduled.update(&batch());
        let (from, changes) = scheduled.follow_schedule(&schedule).unwrap().expect("the entry applies at 2");
        assert_eq!((from, changes), (2, vec!["learning_rate: 0.0003 → 0.0001".to_string()]));
        assert_eq!(scheduled.config(), &slower);
        assert_eq!(scheduled.follow_schedule(&schedule).unwrap(), None, "it applies once");
        // The same two updates at 3e-4, then lr 1e-4, by hand.
        let mut by_hand = learner(gradients);
        by_hand.update(&batch());
        by_hand.update(&batch());
        by_hand.retune(&slower).unwrap();
        scheduled.update(&batch());
        by_hand.update(&batch());
        assert_eq!(all_weights(&scheduled), all_weights(&by_hand));
        let wider = OffPolicyConfig { critic_hidden: vec![32], ..slower };
        let err = scheduled.follow_schedule(&[(1, wider)]).unwrap_err();
        assert!(err.contains("learner.critic_hidden"), "{err}");
    }

    /// A setting that shapes the networks, the optimisers or the replay buffer cannot change on
    /// resume: refused, naming it, the learner's settings untouched; invalid settings are refused.
    #[test]
    fn a_resume_cannot_change_what_the_networks_are() {
        let mut l = learner(EncoderGradients { from_critic: true, actor_scale: 0.0 });
        let before = l.config().clone();
        let wider = OffPolicyConfig { critic_hidden: vec![32], ..before.clone() };
        let e = l.retune(&wider).unwrap_err();
        assert!(e.starts_with("learner.critic_hidden: [16] → [32]: this setting is fixed"), "{e}");
        let eps = OffPolicyConfig { adam_epsilon: 1e-8, ..before.clone() };
        assert!(l.retune(&eps).unwrap_err().starts_with("learner.adam_epsilon: "));
        let ratio = OffPolicyConfig { updates_per_transition: 0.125, ..before.clone() };
        assert!(l.retune(&ratio).unwrap_err().starts_with("learner.updates_per_transition: "));
        let bad = OffPolicyConfig { tau: 2.0, ..before.clone() };
        assert!(l.retune(&bad).unwrap_err().contains("tau 2 and gamma"));
        assert_eq!(l.config(), &before);
    }

    /// With `normalise_rewards` a sampled batch's rewards are the stored ones over the buffer's
    /// standard deviation: stored 0, 2 and 4 (variance 8/3, σ = 1.632993) come back as 0,
    /// 1.224745 and 2.44949; without it, as stored.
    #[test]
    fn normalised_rewards_are_divided_by_the_buffers_standard_deviation() {
        let mut buffer = ReplayBuffer::new(8, 77, 2);
        for r in [0.0, 2.0, 4.0] {
            buffer.push(0, &[0.5; 77], &[0.0, 0.0], r, &[0.5; 77], false);
        }
        let drawn = |normalise: bool| {
            let mut l = learner(EncoderGradients { from_critic: true, actor_scale: 0.0 });
            let cfg = OffPolicyConfig { normalise_rewards: normalise, batch_size: 64, ..l.config().clone() };
            l.retune(&cfg).unwrap();
            let mut batch = Batch::default();
            let std = l.sample_batch(&buffer, &mut Pcg64Mcg::seed_from_u64(3), &mut batch);
            assert_eq!(std.is_some(), normalise);
            assert!(std.is_none_or(|s| (s - (8.0f64 / 3.0).sqrt()).abs() < 1e-6), "{std:?}");
            assert_eq!(batch.size, 64);
            let mut values: Vec<f32> = batch.rewards.clone();
            values.sort_by(f32::total_cmp);
            values.dedup();
            values
        };
        assert_eq!(drawn(false), vec![0.0, 2.0, 4.0]);
        let normalised = drawn(true);
        assert_eq!(normalised.len(), 3, "{normalised:?}");
        for (got, want) in normalised.iter().zip([0.0, 1.224_745, 2.449_49]) {
            assert!((got - want).abs() < 1e-5, "{normalised:?}");
        }
        assert!(OffPolicyConfig::calf_sac(CalfConfig::paper(24, 3, 5)).normalise_rewards, "the public SAC's");
        assert!(
            !OffPolicyConfig::calf_tqc(CalfConfig::paper(24, 3, 5)).normalise_rewards,
            "the public TQC's"
        );
    }

    fn batch() -> Batch {
        let mut rng = Pcg64Mcg::seed_from_u64(8);
        let mut v = |n: usize| (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect::<Vec<f32>>();
        Batch {
            size: 8,
            obs: v(8 * 77),
            next_obs: v(8 * 77),
            actions: v(16),
            rewards: v(8),
            terminated: vec![0.0; 8],
            discounts: Vec::new(),
        }
    }

    fn encoder_weights(l: &OffPolicy) -> Vec<u8> {
        let mut t = Vec::new();
        l.nets.encoder.visit(&mut Collect(&mut t));
        t
    }

    struct Collect<'a>(&'a mut Vec<u8>);
    impl ModuleVisitor for Collect<'_> {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            let v = p.val().into_data().try_to_vec::<f32>().unwrap();
            self.0.extend(v.iter().flat_map(|x| x.to_le_bytes()));
        }
    }

    /// Every trained parameter's bytes: the encoder, the actor, the critics and their targets.
    fn all_weights(l: &OffPolicy) -> Vec<u8> {
        let mut t = Vec::new();
        l.nets.encoder.visit(&mut Collect(&mut t));
        l.nets.actor.visit(&mut Collect(&mut t));
        l.nets.critics.visit(&mut Collect(&mut t));
        l.nets.targets.visit(&mut Collect(&mut t));
        l.nets.target_encoder.visit(&mut Collect(&mut t));
        t
    }

    fn floats(bytes: &[u8]) -> Vec<f32> {
        bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
    }

    fn encoder_values(l: &OffPolicy) -> Vec<f32> {
        floats(&encoder_weights(l))
    }

    fn actor_values(l: &OffPolicy) -> Vec<f32> {
        let mut t = Vec::new();
        l.nets.actor.visit(&mut Collect(&mut t));
        floats(&t)
    }

    fn critic_values(l: &OffPolicy) -> Vec<f32> {
        let mut t = Vec::new();
        l.nets.critics.visit(&mut Collect(&mut t));
        floats(&t)
    }

    /// The largest |after − before| over a module's parameters.
    fn largest_move(before: &[f32], after: &[f32]) -> f32 {
        before.iter().zip(after).map(|(b, a)| (a - b).abs()).fold(0.0, f32::max)
    }

    /// The actor steps at `actor_learning_rate`, the critics and the encoder at `learning_rate`.
    /// Adam's first step moves a parameter by lr · g / (|g| + ε) (its moments' bias correction
    /// makes m̂ = g, v̂ = g²): with ε = 1e-12, lr exactly for every parameter with a gradient,
    /// so the largest move of each module is its learning rate.
    #[test]
    fn the_actor_steps_at_its_own_learning_rate() {
        let calf = CalfConfig { mlp: vec![32, 16], token: 8, heads: 2, ..CalfConfig::paper(24, 3, 5) };
        let moves = |actor_learning_rate: Option<f64>| {
            let cfg = OffPolicyConfig {
                critic_hidden: vec![16],
                learning_rate: 1e-3,
                actor_learning_rate,
                adam_epsilon: 1e-12,
                ..OffPolicyConfig::calf_sac(calf.clone())
            };
            let mut l = OffPolicy::new(cfg, 77, 2, 4).unwrap();
            let (actor, critics, encoder) = (actor_values(&l), critic_values(&l), encoder_values(&l));
            l.update(&batch());
            (
                largest_move(&actor, &actor_values(&l)),
                largest_move(&critics, &critic_values(&l)),
                largest_move(&encoder, &encoder_values(&l)),
            )
        };
        let close = |got: f32, want: f32| (got - want).abs() <= 0.01 * want;
        let (actor, critics, encoder) = moves(Some(1e-5));
        assert!(close(actor, 1e-5), "the actor moved by {actor}, not 1e-5");
        assert!(close(critics, 1e-3) && close(encoder, 1e-3), "critics {critics}, encoder {encoder}");
        let (actor, ..) = moves(None);
        assert!(close(actor, 1e-3), "unset, the actor moved by {actor}, not learning_rate's 1e-3");
        let zero = OffPolicyConfig { actor_learning_rate: Some(0.0), ..OffPolicyConfig::calf_sac(calf) };
        assert_eq!(zero.validate(77).unwrap_err(), "actor_learning_rate 0 must be positive");
    }

    /// The resident memory of this process, in bytes (Linux).
    fn resident_bytes() -> u64 {
        let statm = std::fs::read_to_string("/proc/self/statm").unwrap();
        let pages: u64 = statm.split_whitespace().nth(1).unwrap().parse().unwrap();
        pages * 4096
    }

    /// An encoder that no loss trains (the critics' warm-up of a warm-started run) runs without
    /// an autodiff graph: burn never frees a graph that no backward pass consumes, and the
    /// frozen encoder's grew the learner by 3 GB a minute.
    #[test]
    fn updates_with_a_frozen_encoder_do_not_grow_the_process() {
        let mut l = learner(EncoderGradients { from_critic: false, actor_scale: 0.0 });
        for _ in 0..20 {
            l.update(&batch());
        }
        let before = resident_bytes();
        for _ in 0..300 {
            l.update(&batch());
        }
        // (Of this process alone: nextest runs each test in its own; the old path grew it by
        // 78 MB here.)
        let grown = resident_bytes().saturating_sub(before);
        assert!(grown < 32 << 20, "300 updates grew the process by {} MB", grown >> 20);
    }

    /// Every part of an update is timed, and the shares of their sum add up to one.
    #[test]
    fn every_part_of_the_update_is_timed() {
        let mut l = learner(EncoderGradients { from_critic: true, actor_scale: 0.1 });
        assert_eq!(l.phases().shares(), UpdatePhases::default());
        l.update(&batch());
        l.update(&batch());
        for (name, seconds) in l.phases().parts() {
            assert!(seconds > 0.0, "{name} took no time");
        }
        let shares: f64 = l.phases().shares().parts().iter().map(|(_, s)| s).sum();
        assert!((shares - 1.0).abs() < 1e-12, "{shares}");
    }

    /// A reward of 3e38 is finite, but its squared TD error is not: the update stops before
    /// any optimiser step, counts itself skipped and leaves every network as it was; the next
    /// sound batch trains as usual. A NaN parameter is caught by `parameters_finite`.
    #[test]
    fn a_non_finite_loss_skips_the_update_and_leaves_the_networks_alone() {
        let mut l = learner(EncoderGradients { from_critic: true, actor_scale: 0.1 });
        let before = all_weights(&l);
        let mut poisoned = batch();
        poisoned.rewards[3] = 3e38;
        let losses = l.update(&poisoned);
        assert_eq!(losses.skipped, Some(SkippedStep::Critic), "{losses:?}");
        assert!(!losses.critic.is_finite());
        assert_eq!((l.updates(), l.skipped_updates()), (0, 1));
        assert!(all_weights(&l) == before, "a skipped update moved a network");
        assert!(l.parameters_finite());

        let losses = l.update(&batch());
        assert_eq!(losses.skipped, None);
        assert_eq!((l.updates(), l.skipped_updates()), (1, 1));
        assert!(all_weights(&l) != before);

        let device = l.plain.clone().autodiff();
        l.nets.log_alpha.value = Param::from_tensor(Tensor::<1>::from_floats([f32::NAN], &device));
        assert!(!l.parameters_finite());
    }

    /// Which losses move the shared encoder is exactly what the config says.
    #[test]
    fn encoder_gradient_routing_follows_the_config() {
        let moved = |g: EncoderGradients| {
            let mut l = learner(g);
            let before = encoder_weights(&l);
            let losses = l.update(&batch());
            assert!(losses.critic.is_finite() && losses.actor.is_finite());
            encoder_weights(&l) != before
        };
        assert!(moved(EncoderGradients { from_critic: true, actor_scale: 0.0 }));
        assert!(!moved(EncoderGradients { from_critic: false, actor_scale: 0.0 }));
        assert!(moved(EncoderGradients { from_critic: false, actor_scale: 0.1 }));
    }

    /// Largest |Δθ| of the encoder over the first update.
    fn first_step_of_the_encoder(gradients: EncoderGradients) -> f32 {
        let mut l = learner(gradients);
        let before = encoder_values(&l);
        l.update(&batch());
        largest_move(&before, &encoder_values(&l))
    }

    /// The critic's and the actor's gradients reach the encoder as one Adam step on
    /// g_critic + s·g_actor. A fresh Adam moves every weight by at most one step size on its
    /// first update whatever the gradient, so the encoder moves no farther with both sources
    /// than with the critic's alone; two optimisers (one per source) moved it up to twice as far.
    #[test]
    fn the_encoder_takes_one_adam_step_on_the_summed_gradient() {
        let critic_only = first_step_of_the_encoder(EncoderGradients { from_critic: true, actor_scale: 0.0 });
        assert!(critic_only > 0.0);
        for scale in [0.1, 1.0] {
            let both = first_step_of_the_encoder(EncoderGradients { from_critic: true, actor_scale: scale });
            assert!(both <= critic_only * 1.001, "scale {scale}: {both} against one step of {critic_only}");
            assert!(both > 0.5 * critic_only);
        }
    }

    /// `max_grad_norm` reaches every optimiser: clipped to a global norm of 10⁻⁹, each
    /// gradient falls far below Adam's ε (10⁻⁵), so the first step moves the actor's and the
    /// encoder's weights by ~10⁻⁴ of the step size instead of about one step size.
    #[test]
    fn gradients_are_clipped_to_the_global_norm() {
        let largest_first_step = |clip: Option<f32>| {
            let calf = CalfConfig { mlp: vec![32, 16], token: 8, heads: 2, ..CalfConfig::paper(24, 3, 5) };
            let cfg = OffPolicyConfig {
                critic_hidden: vec![16],
                max_grad_norm: clip,
                ..OffPolicyConfig::calf_sac(calf)
            };
            let mut l = OffPolicy::new(cfg, 77, 2, 4).unwrap();
            let (encoder, actor) = (encoder_values(&l), actor_values(&l));
            l.update(&batch());
            (largest_move(&encoder, &encoder_values(&l)), largest_move(&actor, &actor_values(&l)))
        };
        let lr = OffPolicyConfig::calf_sac(CalfConfig::paper(24, 3, 5)).learning_rate as f32;
        let (free_encoder, free_actor) = largest_first_step(None);
        assert!(free_encoder > 0.5 * lr && free_actor > 0.5 * lr, "{free_encoder} {free_actor}");
        let (encoder, actor) = largest_first_step(Some(1e-9));
        assert!(encoder < 1e-3 * lr && actor < 1e-3 * lr, "{encoder} {actor} against a step of {lr}");
    }

    /// H* moves linearly from `target_entropy` (level 1) to `final_target_entropy` (level 0),
    /// and the α loss −log α·(log π + H*) uses the current one.
    #[test]
    fn the_exploration_level_sets_the_entropy_target() {
        let make = |level: f32| {
            let calf = CalfConfig { mlp: vec![32, 16], token: 8, heads: 2, ..CalfConfig::paper(24, 3, 5) };
            let cfg = OffPolicyConfig {
                critic_hidden: vec![16],
                initial_alpha: 0.5,
                target_entropy: Some(-1.0),
                final_target_entropy: Some(-3.0),
                ..OffPolicyConfig::calf_sac(calf)
            };
            let mut l = OffPolicy::new(cfg, 77, 2, 4).unwrap();
            l.set_exploration(level);
            l
        };
        let targets: Vec<f32> = [1.0, 0.25, 0.0, 7.0].map(|e| make(e).target_entropy()).to_vec();
        assert_eq!(targets, vec![-1.0, -2.5, -3.0, -1.0]);
        // The α loss −log α·mean(log π + H*) = ln 2·(H* − entropy) at α = 0.5, whatever the
        // initial weights (parallel tests share burn's generator).
        for (level, target) in [(1.0, -1.0), (0.0, -3.0)] {
            let losses = make(level).update(&batch());
            let by_hand = 2f32.ln() * (target - losses.entropy);
            assert!((losses.alpha_loss - by_hand).abs() < 1e-4, "{} vs {by_hand}", losses.alpha_loss);
        }
    }

    #[test]
    fn bad_configs_are_refused() {
        let bad = OffPolicyConfig {
            critic: CriticKind::Quantile { critics: 2, quantiles: 3, drop_per_critic: 3 },
            ..OffPolicyConfig::sac()
        };
        assert!(OffPolicy::new(bad, 3, 1, 0).err().unwrap().contains("leaves no target atom"));
        let calf = OffPolicyConfig::calf_sac(CalfConfig::paper(216, 3, 14));
        assert!(OffPolicy::new(calf.clone(), 100, 2, 0).err().unwrap().contains("662"));
        let clip = OffPolicyConfig { max_grad_norm: Some(0.0), ..calf.clone() };
        assert!(OffPolicy::new(clip, 662, 2, 0).err().unwrap().contains("max_grad_norm"));
        let scale = OffPolicyConfig {
            encoder_gradients: EncoderGradients { from_critic: true, actor_scale: -0.1 },
            ..calf.clone()
        };
        assert!(OffPolicy::new(scale, 662, 2, 0).err().unwrap().contains("actor_scale"));
        for beta in [-1.0, f32::NAN] {
            let kl = OffPolicyConfig { init_policy_kl_weight: Some(beta), ..calf.clone() };
            assert!(OffPolicy::new(kl, 662, 2, 0).err().unwrap().contains("init_policy_kl_weight"));
        }
        for n in [0, MAX_N_STEP + 1] {
            let e = OffPolicy::new(OffPolicyConfig { n_step: n, ..calf.clone() }, 662, 2, 0).err().unwrap();
            assert!(e.contains(&format!("n_step {n} must lie in 1..=32")), "{e}");
        }
        let flat = OffPolicyConfig { n_step: 3, ..OffPolicyConfig::sac() };
        assert!(OffPolicy::new(flat, 3, 1, 0).err().unwrap().contains("needs a frame-stacked encoder"));
        assert!(OffPolicy::new(OffPolicyConfig { n_step: 3, ..calf }, 662, 2, 0).is_ok());
    }

    /// With `n_step = 3` the learner's batches are 3-step returns at its γ: an episode of four
    /// steps, rewards 1, terminated at the last; from its first step 1 + 0.99 + 0.99² = 2.9701
    /// and γ³ = 0.970299, from its third 1 + 0.99 = 1.99 and 0 (it terminated).
    #[test]
    fn the_learner_samples_n_step_returns_at_its_discount() {
        let mut l = learner(EncoderGradients { from_critic: true, actor_scale: 0.0 });
        let cfg =
            OffPolicyConfig { n_step: 3, normalise_rewards: false, batch_size: 200, ..l.config().clone() };
        l.retune(&cfg).unwrap();
        let mut buffer = cfg.replay_buffer(77, 2, 64);
        // Global part 5 values, then frames t, t + 1, t + 2 of 24 values each.
        let obs = |t: usize| -> Vec<f32> {
            let mut o = vec![t as f32; 5];
            for f in 0..3 {
                o.extend(std::iter::repeat_n((t + f) as f32 + 0.5, 24));
            }
            o
        };
        for t in 0..4 {
            buffer.push(0, &obs(t), &[0.0, 0.0], 1.0, &obs(t + 1), t == 3);
        }
        let mut batch = Batch::default();
        l.sample_batch(&buffer, &mut Pcg64Mcg::seed_from_u64(1), &mut batch);
        let mut rows: Vec<(usize, f32, f32)> =
            (0..200).map(|i| (batch.obs[i * 77] as usize, batch.rewards[i], batch.discounts[i])).collect();
        rows.sort_by_key(|r| r.0);
        rows.dedup_by_key(|r| r.0);
        let want = [(0, 2.9701, 0.970_299), (1, 2.9701, 0.0), (2, 1.99, 0.0), (3, 1.0, 0.0)];
        assert_eq!(rows.len(), 4, "{rows:?}");
        for ((t, r, d), (wt, wr, wd)) in rows.into_iter().zip(want) {
            assert_eq!(t, wt);
            assert!((r - wr).abs() < 1e-5 && (d - wd).abs() < 1e-6, "t = {t}: {r}, {d}");
        }
    }

    /// The update bootstraps with the batch's discounts when it has them: γ·(1 − terminated)
    /// written out takes the one-step update exactly; other discounts (an n-step batch's γᵐ)
    /// take another.
    #[test]
    fn written_out_discounts_are_the_one_step_target() {
        let gradients = EncoderGradients { from_critic: true, actor_scale: 0.0 };
        let (mut implicit, mut explicit, mut longer) =
            (learner(gradients), learner(gradients), learner(gradients));
        let one_step = batch();
        let gamma = implicit.config().gamma;
        let written = Batch {
            discounts: one_step.terminated.iter().map(|&d| gamma * (1.0 - d)).collect(),
            ..one_step.clone()
        };
        let three_step = Batch { discounts: vec![gamma.powi(3); 8], ..one_step.clone() };
        implicit.update(&one_step);
        explicit.update(&written);
        longer.update(&three_step);
        assert_eq!(all_weights(&implicit), all_weights(&explicit));
        assert_ne!(all_weights(&implicit), all_weights(&longer));
    }
}
