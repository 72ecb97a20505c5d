//! Plain MLP networks: the actor and critic heads, on raw low-dimensional observations
//! (Pendulum, the VanillaE2E ablation) or on the embedding of an encoder such as CALF.

use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::relu;
use serde::{Deserialize, Serialize};

/// The nonlinearity between an MLP's layers.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Activation {
    #[default]
    Relu,
    /// What SB3 and CleanRL use for PPO.
    Tanh,
}

impl Activation {
    pub fn apply(self, x: Tensor<2>) -> Tensor<2> {
        match self {
            Self::Relu => relu(x),
            Self::Tanh => x.tanh(),
        }
    }
}

/// A linear layer with orthogonal weights of the given gain and zero bias (the PPO
/// implementations' initialisation), or burn's default initialisation for `None`.
pub fn linear(input: usize, output: usize, orthogonal_gain: Option<f64>, device: &Device) -> Linear {
    match orthogonal_gain {
        None => LinearConfig::new(input, output).init(device),
        Some(gain) => {
            // burn's orthogonal initialiser needs a matrix, so the bias is set apart.
            let mut layer = LinearConfig::new(input, output)
                .with_bias(false)
                .with_initializer(burn::nn::Initializer::Orthogonal { gain })
                .init(device);
            layer.bias = Some(burn::module::Param::from_tensor(Tensor::<1>::zeros([output], device)));
            layer
        }
    }
}

/// Linear layers with an activation between them (none after the last).
#[derive(Module, Debug)]
pub struct Mlp {
    layers: Vec<Linear>,
    #[module(skip)]
    activation: Activation,
}

impl Mlp {
    /// `sizes` = [input, hidden…, output], ReLU, burn's default initialisation.
    pub fn new(sizes: &[usize], device: &Device) -> Self {
        Self::with(sizes, Activation::Relu, None, device)
    }

    /// Any activation; `orthogonal_gain` initialises every layer orthogonally with that gain.
    pub fn with(
        sizes: &[usize],
        activation: Activation,
        orthogonal_gain: Option<f64>,
        device: &Device,
    ) -> Self {
        let layers = sizes.windows(2).map(|w| linear(w[0], w[1], orthogonal_gain, device)).collect();
        Self { layers, activation }
    }

    pub fn is_empty(&self) -> bool {
        self.layers.is_empty()
    }

    pub fn activation(&self) -> Activation {
        self.activation
    }

    pub fn layers(&self) -> &[Linear] {
        &self.layers
    }

    /// With no layers (sizes = [input]) this is the identity.
    pub fn forward(&self, mut x: Tensor<2>) -> Tensor<2> {
        let last = self.layers.len().saturating_sub(1);
        for (i, layer) in self.layers.iter().enumerate() {
            x = layer.forward(x);
            if i < last {
                x = self.activation.apply(x);
            }
        }
        x
    }

    /// The layers with the activation after the last one too: a trunk in front of heads.
    pub fn trunk(&self, x: Tensor<2>) -> Tensor<2> {
        if self.layers.is_empty() { x } else { self.activation.apply(self.forward(x)) }
    }
}

/// ln 2π, the normal density's constant.
pub(crate) fn log_2pi() -> f32 {
    (2.0 * std::f32::consts::PI).ln()
}

/// Bounds of the actor's log σ (SB3 and the TQC code clamp to [−20, 2]).
pub const LOG_STD_MIN: f32 = -20.0;
pub const LOG_STD_MAX: f32 = 2.0;

/// A tanh-squashed Gaussian policy with state-dependent log σ.
#[derive(Module, Debug)]
pub struct Actor {
    trunk: Mlp,
    mean: Linear,
    log_std: Linear,
}

/// A sampled action: a = tanh(u) and log π(a|s) with the tanh correction, shape [B, 1].
pub struct ActionSample {
    pub action: Tensor<2>,
    pub log_prob: Tensor<2>,
}

impl Actor {
    pub fn new(obs: usize, hidden: &[usize], actions: usize, device: &Device) -> Self {
        let mut sizes = vec![obs];
        sizes.extend_from_slice(hidden);
        let h = *sizes.last().unwrap_or(&obs);
        Self {
            trunk: Mlp::new(&sizes, device),
            mean: LinearConfig::new(h, actions).init(device),
            log_std: LinearConfig::new(h, actions).init(device),
        }
    }

    /// (μ, log σ), log σ clamped.
    pub fn distribution(&self, obs: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        // An empty trunk means the heads read an encoder's embedding directly.
        let h = self.trunk.trunk(obs);
        (self.mean.forward(h.clone()), self.log_std.forward(h).clamp(LOG_STD_MIN, LOG_STD_MAX))
    }

    /// tanh(μ): the deterministic action.
    pub fn deterministic(&self, obs: Tensor<2>) -> Tensor<2> {
        self.distribution(obs).0.tanh()
    }

    /// A reparameterised sample u = μ + σ·ε, a = tanh(u), with
    /// log π = Σ_i [−ε_i²/2 − log σ_i − ½ log 2π − log(1 − tanh²(u_i) + 1e-6)].
    pub fn sample(&self, obs: Tensor<2>, noise: Tensor<2>) -> ActionSample {
        let (mean, log_std) = self.distribution(obs);
        let u = mean + log_std.clone().exp() * noise.clone();
        let action = u.tanh();
        let gaussian = noise.powf_scalar(2.0).mul_scalar(-0.5) - log_std - 0.5 * log_2pi();
        let squash = (action.clone().powf_scalar(2.0).neg().add_scalar(1.0 + 1e-6)).log();
        let log_prob = (gaussian - squash).sum_dim(1);
        ActionSample { action, log_prob }
    }
}

/// A Gaussian policy with a state-independent log σ and no squashing (PPO): the sample is
/// used unclipped in the log-probability, and only the copy sent to the robot is clipped to
/// [−1, 1].
#[derive(Module, Debug)]
pub struct GaussianActor {
    trunk: Mlp,
    mean: Linear,
    pub log_std: burn::module::Param<Tensor<1>>,
}

impl GaussianActor {
    /// Orthogonal initialisation (hidden gain √2, mean 0.01) when `orthogonal`, as SB3 and
    /// CleanRL do.
    pub fn new(
        features: usize,
        hidden: &[usize],
        activation: Activation,
        actions: usize,
        log_std_init: f32,
        orthogonal: bool,
        device: &Device,
    ) -> Self {
        let mut sizes = vec![features];
        sizes.extend_from_slice(hidden);
        let h = *sizes.last().unwrap_or(&features);
        let gain = |g: f64| orthogonal.then_some(g);
        Self {
            trunk: Mlp::with(&sizes, activation, gain(std::f64::consts::SQRT_2), device),
            mean: linear(h, actions, gain(0.01), device),
            log_std: burn::module::Param::from_tensor(Tensor::<1>::full([actions], log_std_init, device)),
        }
    }

    pub fn activation(&self) -> Activation {
        self.trunk.activation()
    }

    /// (μ [B, A], log σ [A]).
    pub fn distribution(&self, features: Tensor<2>) -> (Tensor<2>, Tensor<1>) {
        (self.mean.forward(self.trunk.trunk(features)), self.log_std.val())
    }

    /// Σ_i log N(a_i; μ_i, σ_i), shape [B, 1].
    pub fn log_prob(mean: Tensor<2>, log_std: Tensor<1>, action: Tensor<2>) -> Tensor<2> {
        let log_std = log_std.unsqueeze_dim::<2>(0);
        let z = (action - mean) / log_std.clone().exp();
        (z.powf_scalar(2.0).mul_scalar(-0.5) - log_std).sub_scalar(0.5 * log_2pi()).sum_dim(1)
    }
}

/// Q(s, a) with `outputs` values: 1 for SAC, M quantile atoms for TQC.
#[derive(Module, Debug)]
pub struct Critic {
    net: Mlp,
}

impl Critic {
    pub fn new(obs: usize, actions: usize, hidden: &[usize], outputs: usize, device: &Device) -> Self {
        let mut sizes = vec![obs + actions];
        sizes.extend_from_slice(hidden);
        sizes.push(outputs);
        Self { net: Mlp::new(&sizes, device) }
    }

    pub fn forward(&self, obs: Tensor<2>, action: Tensor<2>) -> Tensor<2> {
        self.net.forward(Tensor::cat(vec![obs, action], 1))
    }
}

/// An ensemble of critics optimised together.
#[derive(Module, Debug)]
pub struct Critics {
    pub nets: Vec<Critic>,
}

impl Critics {
    /// [B, N, outputs].
    pub fn forward_all(&self, obs: Tensor<2>, action: Tensor<2>) -> Tensor<3> {
        let outs: Vec<Tensor<3>> =
            self.nets.iter().map(|c| c.forward(obs.clone(), action.clone()).unsqueeze_dim(1)).collect();
        Tensor::cat(outs, 1)
    }
}

/// log α as a module so that an optimiser can step it.
#[derive(Module, Debug)]
pub struct LogAlpha {
    pub value: burn::module::Param<Tensor<1>>,
}

impl LogAlpha {
    pub fn new(initial_alpha: f32, device: &Device) -> Self {
        let t = Tensor::<1>::from_data(TensorData::new(vec![initial_alpha.ln()], [1]), device);
        Self { value: burn::module::Param::from_tensor(t) }
    }
}
