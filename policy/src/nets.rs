//! Plain MLP networks: the actor and critic heads, on raw low-dimensional observations
//! (Pendulum, the VanillaE2E ablation) or on the embedding of an encoder such as CALF.

use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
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

    /// An MLP of the given layers.
    pub fn from_layers(layers: Vec<Linear>, activation: Activation) -> Self {
        Self { layers, activation }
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

/// How the SAC / TQC actor turns its Gaussian into an action in [−1, 1].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActionHead {
    /// a = tanh(μ + σ·ε), log π with the tanh Jacobian (the paper, SB3, the TQC paper).
    #[default]
    TanhGaussian,
    /// a = clip(tanh(μ) + σ·ε, −1, 1), log π of the unclipped Gaussian sample with no Jacobian
    /// (the public code's SAC and TQC heads, `legnav-sim` profile).
    TanhMeanClipped,
}

impl ActionHead {
    /// The `action_squashing` a policy file records for this head.
    pub fn squashing_name(self) -> &'static str {
        match self {
            Self::TanhGaussian => "tanh-gaussian",
            Self::TanhMeanClipped => "tanh-mean-clipped-gaussian",
        }
    }

    /// The head a simulator profile trains with when the learner config does not say.
    pub fn for_profile(profile: &str) -> Self {
        if profile == "legnav-sim" { Self::TanhMeanClipped } else { Self::TanhGaussian }
    }
}

/// A Gaussian policy with state-dependent log σ, squashed to [−1, 1] by its [`ActionHead`].
#[derive(Module, Debug)]
pub struct Actor {
    trunk: Mlp,
    mean: Linear,
    log_std: Linear,
    #[module(skip)]
    head: ActionHead,
}

/// A sampled action: a = tanh(u) and log π(a|s) with the tanh correction, shape [B, 1].
pub struct ActionSample {
    pub action: Tensor<2>,
    pub log_prob: Tensor<2>,
}

impl Actor {
    /// The tanh-squashed Gaussian actor.
    pub fn new(obs: usize, hidden: &[usize], actions: usize, device: &Device) -> Self {
        Self::with_head(obs, hidden, actions, ActionHead::TanhGaussian, device)
    }

    pub fn with_head(
        obs: usize,
        hidden: &[usize],
        actions: usize,
        head: ActionHead,
        device: &Device,
    ) -> Self {
        let mut sizes = vec![obs];
        sizes.extend_from_slice(hidden);
        let h = *sizes.last().unwrap_or(&obs);
        Self {
            trunk: Mlp::new(&sizes, device),
            mean: LinearConfig::new(h, actions).init(device),
            log_std: LinearConfig::new(h, actions).init(device),
            head,
        }
    }

    pub fn head(&self) -> ActionHead {
        self.head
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

    /// The Gaussian the action is squashed from, as (centre, log σ): N(μ, σ²) under tanh for
    /// `TanhGaussian`, N(tanh μ, σ²) under the clip for `TanhMeanClipped`.
    pub fn gaussian(&self, obs: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let (mean, log_std) = self.distribution(obs);
        match self.head {
            ActionHead::TanhGaussian => (mean, log_std),
            ActionHead::TanhMeanClipped => (mean.tanh(), log_std),
        }
    }

    /// A reparameterised sample. `TanhGaussian`: u = μ + σ·ε, a = tanh(u), with
    /// log π = Σ_i [−ε_i²/2 − log σ_i − ½ log 2π − log(1 − tanh²(u_i) + 1e-6)].
    /// `TanhMeanClipped`: u = tanh(μ) + σ·ε, a = clip(u, −1, 1), with the Gaussian terms only.
    pub fn sample(&self, obs: Tensor<2>, noise: Tensor<2>) -> ActionSample {
        let (mean, log_std) = self.distribution(obs);
        let gaussian = noise.clone().powf_scalar(2.0).mul_scalar(-0.5) - log_std.clone() - 0.5 * log_2pi();
        match self.head {
            ActionHead::TanhGaussian => {
                let action = (mean + log_std.exp() * noise).tanh();
                let squash = (action.clone().powf_scalar(2.0).neg().add_scalar(1.0 + 1e-6)).log();
                ActionSample { action, log_prob: (gaussian - squash).sum_dim(1) }
            }
            ActionHead::TanhMeanClipped => {
                let action = (mean.tanh() + log_std.exp() * noise).clamp(-1.0, 1.0);
                ActionSample { action, log_prob: gaussian.sum_dim(1) }
            }
        }
    }
}

/// KL(N(m, σ²) ‖ N(m₀, σ₀²)) of diagonal Gaussians given as (centre, log σ) rows, summed over
/// the action dimensions: Σ_i [log σ₀_i − log σ_i + (σ_i² + (m_i − m₀_i)²) / (2σ₀_i²) − ½],
/// shape [B, 1]. Two actors of one [`ActionHead`] squash by the same map: for tanh (a
/// bijection) this is the KL of their actions; for the clip, an upper bound of it.
pub fn gaussian_kl(
    (centre, log_std): (Tensor<2>, Tensor<2>),
    (centre0, log_std0): (Tensor<2>, Tensor<2>),
) -> Tensor<2> {
    let spread = (log_std.clone().mul_scalar(2.0).exp() + (centre - centre0).powf_scalar(2.0))
        / log_std0.clone().mul_scalar(2.0).exp().mul_scalar(2.0);
    (log_std0 - log_std + spread).sub_scalar(0.5).sum_dim(1)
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

/// Q(s, a) with `outputs` values: 1 for SAC, M quantile atoms for TQC. Optionally each
/// hidden layer is Dense → ReLU → LayerNorm (the public code's SAC critics).
#[derive(Module, Debug)]
pub struct Critic {
    net: Mlp,
    /// One per hidden layer, or none.
    norms: Vec<LayerNorm>,
}

impl Critic {
    pub fn new(obs: usize, actions: usize, hidden: &[usize], outputs: usize, device: &Device) -> Self {
        Self::with_layer_norm(obs, actions, hidden, outputs, false, device)
    }

    pub fn with_layer_norm(
        obs: usize,
        actions: usize,
        hidden: &[usize],
        outputs: usize,
        layer_norm: bool,
        device: &Device,
    ) -> Self {
        let mut sizes = vec![obs + actions];
        sizes.extend_from_slice(hidden);
        sizes.push(outputs);
        let norms = if layer_norm {
            hidden.iter().map(|&h| LayerNormConfig::new(h).init(device)).collect()
        } else {
            Vec::new()
        };
        Self { net: Mlp::new(&sizes, device), norms }
    }

    pub fn forward(&self, obs: Tensor<2>, action: Tensor<2>) -> Tensor<2> {
        let x = Tensor::cat(vec![obs, action], 1);
        if self.norms.is_empty() {
            return self.net.forward(x);
        }
        let layers = self.net.layers();
        let last = layers.len() - 1;
        let mut x = x;
        for (layer, norm) in layers[..last].iter().zip(&self.norms) {
            x = norm.forward(relu(layer.forward(x)));
        }
        layers[last].forward(x)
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
        if let Some(layers) = self.uniform_layers() {
            return batched(&layers, Tensor::cat(vec![obs, action], 1));
        }
        self.one_by_one(obs, action)
    }

    /// Each critic on its own, then side by side.
    pub fn one_by_one(&self, obs: Tensor<2>, action: Tensor<2>) -> Tensor<3> {
        let outs: Vec<Tensor<3>> =
            self.nets.iter().map(|c| c.forward(obs.clone(), action.clone()).unsqueeze_dim(1)).collect();
        Tensor::cat(outs, 1)
    }

    /// The critics' layers, layer-major, if the ensemble can run as batched products: two or
    /// more ReLU critics without LayerNorm whose layers all have the same shapes and biases.
    fn uniform_layers(&self) -> Option<Vec<Vec<&Linear>>> {
        let first = self.nets.first()?;
        let shapes =
            |c: &Critic| -> Vec<[usize; 2]> { c.net.layers().iter().map(|l| l.weight.dims()).collect() };
        let uniform = self.nets.len() >= 2
            && self.nets.iter().all(|c| {
                c.norms.is_empty()
                    && c.net.activation() == Activation::Relu
                    && !c.net.is_empty()
                    && shapes(c) == shapes(first)
                    && c.net.layers().iter().all(|l| l.bias.is_some())
            });
        uniform.then(|| {
            (0..first.net.layers().len())
                .map(|i| self.nets.iter().map(|c| &c.net.layers()[i]).collect())
                .collect()
        })
    }
}

/// The ensemble as batched products, the same function as each critic's `forward`: the first
/// layer (whose input every critic shares) as one product against the weights side by side,
/// each later layer as one product batched over the critics ([N, B, in] · [N, in, out]), which
/// flex spreads over the critics instead of splitting N small products.
fn batched(layers: &[Vec<&Linear>], x: Tensor<2>) -> Tensor<3> {
    let bias = |l: &Linear| l.bias.as_ref().map(|b| b.val());
    let (b, n) = (x.dims()[0], layers[0].len());
    let first = &layers[0];
    let width = first[0].weight.dims()[1];
    let weights = Tensor::cat(first.iter().map(|l| l.weight.val()).collect(), 1); // [in, N·w]
    let biases: Vec<Tensor<1>> = first.iter().filter_map(|l| bias(l)).collect();
    let y = x.matmul(weights) + Tensor::cat(biases, 0).unsqueeze_dim::<2>(0);
    let mut h = y.reshape([b, n, width]).swap_dims(0, 1); // [N, B, w]
    for layer in &layers[1..] {
        h = relu(h);
        let weights = Tensor::stack::<3>(layer.iter().map(|l| l.weight.val()).collect(), 0); // [N, in, out]
        let biases: Vec<Tensor<1>> = layer.iter().filter_map(|l| bias(l)).collect();
        h = h.matmul(weights) + Tensor::stack::<2>(biases, 0).unsqueeze_dim::<3>(1);
    }
    h.swap_dims(0, 1) // [B, N, out]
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The Gaussians' KL against hand-computed values: row 0, m = (0.5, 0), σ = (0.5, 1)
    /// against the standard normal: ln 2 + (0.25 + 0.25)/2 − ½ = ln 2 − 0.25 in the first
    /// dimension, 0 in the second; row 1, N(0, 1) against m₀ = 1, σ₀ = 2 in both:
    /// 2·[ln 2 + (1 + 1)/8 − ½] = 2 ln 2 − 0.5. A Gaussian against itself: exactly 0.
    #[test]
    fn the_gaussian_kl_matches_the_hand_computed_values() {
        let device = crate::cpu_device();
        let rows = |v: [f32; 4]| Tensor::<1>::from_floats(v.as_slice(), &device).reshape([2, 2]);
        let half = 0.5f32.ln();
        let two = 2f32.ln();
        let ours = (rows([0.5, 0.0, 0.0, 0.0]), rows([half, 0.0, 0.0, 0.0]));
        let reference = (rows([0.0, 0.0, 1.0, 1.0]), rows([0.0, 0.0, two, two]));
        let kl = crate::tensors::to_vec(gaussian_kl(ours.clone(), reference));
        let by_hand = [2f32.ln() - 0.25, 2.0 * 2f32.ln() - 0.5];
        for (got, want) in kl.iter().zip(by_hand) {
            assert!((got - want).abs() < 1e-6, "{kl:?} against {by_hand:?}");
        }
        assert_eq!(crate::tensors::to_vec(gaussian_kl(ours.clone(), ours)), [0.0, 0.0]);
    }

    /// With LayerNorm the critic is Dense → ReLU → LayerNorm per hidden layer: fresh norms
    /// (γ = 1, β = 0) make every hidden activation row zero-mean, unit-variance, so scaling the
    /// input's hidden pre-activations by a positive factor leaves the output unchanged.
    /// The batched ensemble is the critics one by one: values and the gradients at the inputs
    /// and at every weight, for TQC's shape (5 critics, 25 atoms) and for two scalar critics.
    #[test]
    fn batched_critics_equal_the_critics_one_by_one() {
        use burn::module::ModuleVisitor;
        use rand::{RngExt, SeedableRng};
        struct Grads<'a>(&'a burn::tensor::Gradients, Vec<Vec<f32>>);
        impl ModuleVisitor for Grads<'_> {
            fn visit_float<const D: usize>(&mut self, p: &burn::module::Param<Tensor<D>>) {
                let g = p.val().grad(self.0).map(|g| g.into_data().try_to_vec::<f32>().unwrap_or_default());
                self.1.push(g.unwrap_or_default());
            }
        }
        let device = crate::cpu_device().autodiff();
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(5);
        for (count, hidden, outputs) in [(5, vec![32, 16], 25), (2, vec![24], 1)] {
            let critics =
                Critics { nets: (0..count).map(|_| Critic::new(9, 2, &hidden, outputs, &device)).collect() };
            assert!(critics.uniform_layers().is_some());
            let random = |rng: &mut rand_pcg::Pcg64Mcg, cols: usize| {
                let v: Vec<f32> = (0..7 * cols).map(|_| rng.random_range(-1.0f32..1.0)).collect();
                Tensor::<1>::from_floats(v.as_slice(), &device).reshape([7, cols])
            };
            let (obs, action) = (random(&mut rng, 9), random(&mut rng, 2));
            let probe: Vec<f32> = (0..7 * count * outputs).map(|_| rng.random_range(-1.0f32..1.0)).collect();
            let probe = Tensor::<1>::from_floats(probe.as_slice(), &device).reshape([7, count, outputs]);
            let run = |batched: bool| {
                let (o, a) = (obs.clone().require_grad(), action.clone().require_grad());
                let y = if batched {
                    critics.forward_all(o.clone(), a.clone())
                } else {
                    critics.one_by_one(o.clone(), a.clone())
                };
                let value = y.clone().into_data().try_to_vec::<f32>().unwrap_or_default();
                let grads = (y * probe.clone()).sum().backward();
                let mut visitor = Grads(&grads, Vec::new());
                critics.visit(&mut visitor);
                let at = |t: &Tensor<2>| {
                    t.grad(&grads).map(|g| g.into_data().try_to_vec::<f32>().unwrap_or_default())
                };
                let mut all = vec![value, at(&o).unwrap_or_default(), at(&a).unwrap_or_default()];
                all.extend(visitor.1);
                all
            };
            let (expected, got) = (run(false), run(true));
            assert_eq!(expected.len(), 3 + count * 2 * (hidden.len() + 1));
            for (i, (e, g)) in expected.iter().zip(&got).enumerate() {
                crate::frame_tokens::tests::assert_close(e, g, 1e-5, &format!("{count} critics, value {i}"));
            }
        }
    }

    #[test]
    fn layer_norm_critics_normalise_each_hidden_layer() {
        let device = crate::cpu_device();
        let plain = Critic::new(3, 1, &[8, 4], 1, &device);
        let normed = Critic::with_layer_norm(3, 1, &[8, 4], 1, true, &device);
        assert_eq!(normed.norms.len(), 2);
        assert_eq!(normed.num_params(), plain.num_params() + 2 * (8 + 4));
        // A first layer without bias: doubling the input doubles its ReLU output, which the
        // norm undoes up to its ε. The layer's weights are fixed so that its output has a
        // variance near 0.2 and ε's share stays below 1e-4; random weights can leave one small
        // unit alive, where ε alone moved Q by 4e-3 (a CI failure).
        let mut c = Critic::with_layer_norm(3, 1, &[8, 4], 1, true, &device);
        let mut layers = c.net.layers().to_vec();
        let weights: Vec<f32> = (0..4 * 8).map(|i| ((i % 7) as f32 - 3.0) * 0.5).collect();
        layers[0].weight = burn::module::Param::from_tensor(Tensor::<2>::from_data(
            TensorData::new(weights, [4, 8]),
            &device,
        ));
        layers[0].bias = None;
        c.net = Mlp::from_layers(layers, Activation::Relu);
        let x = |k: f32| {
            Tensor::<2>::from_data(TensorData::new(vec![0.5 * k, -0.2 * k, 0.9 * k], [1, 3]), &device)
        };
        let a = |k: f32| Tensor::<2>::from_data(TensorData::new(vec![0.3 * k], [1, 1]), &device);
        let q = |k: f32| c.forward(x(k), a(k)).into_data().try_to_vec::<f32>().unwrap_or_default()[0];
        assert!((q(1.0) - q(2.0)).abs() < 2e-4, "{} vs {}", q(1.0), q(2.0));
    }

    /// The public code's head: a = clip(tanh(μ) + σ·ε, −1, 1) and log π = Σ(−ε²/2 − log σ −
    /// ½ log 2π), checked against the actor's own (μ, log σ); the deterministic action is tanh(μ).
    #[test]
    fn tanh_mean_clipped_sample_by_hand() {
        let device = crate::cpu_device();
        let actor = Actor::with_head(3, &[4], 2, ActionHead::TanhMeanClipped, &device);
        let obs =
            Tensor::<2>::from_data(TensorData::new(vec![0.3f32, -0.7, 1.1, 2.0, 0.0, -1.5], [2, 3]), &device);
        let eps = [0.4f32, -2.5, 30.0, 0.1];
        let noise = Tensor::<2>::from_data(TensorData::new(eps.to_vec(), [2, 2]), &device);
        let values = |t: Tensor<2>| t.into_data().try_to_vec::<f32>().unwrap_or_default();
        let (mu, log_std) = actor.distribution(obs.clone());
        let (mu, log_std) = (values(mu), values(log_std));
        let s = actor.sample(obs.clone(), noise);
        let (action, log_prob) = (values(s.action), values(s.log_prob));
        for (row, &got) in log_prob.iter().enumerate() {
            let mut lp = 0.0;
            for k in 0..2 {
                let i = row * 2 + k;
                let u = mu[i].tanh() + log_std[i].exp() * eps[i];
                assert!((action[i] - u.clamp(-1.0, 1.0)).abs() < 1e-6, "{i}: {} vs {u}", action[i]);
                lp += -0.5 * eps[i] * eps[i] - log_std[i] - 0.5 * log_2pi();
            }
            assert!((got - lp).abs() < 1e-4, "{got} vs {lp}");
        }
        assert!(action[2] == 1.0, "ε = 30 clips at the bound");
        let det = values(actor.deterministic(obs));
        assert!(det.iter().zip(&mu).all(|(d, m)| (d - m.tanh()).abs() < 1e-6));
    }
}
