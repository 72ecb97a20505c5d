//! The acting path: an inference copy of the encoder and the actor on the plain CPU device,
//! batched over environments, with CALF's per-frame token cache.

use burn::prelude::*;
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::encoder::Encoder;
use crate::nets::{Actor, GaussianActor};
use crate::tensors::{matrix, to_vec};

/// Standard-normal noise from our own generator (not the device's), so that a run can be
/// checkpointed and resumed bit for bit.
pub fn normal_noise<R: Rng + ?Sized>(rng: &mut R, rows: usize, cols: usize, device: &Device) -> Tensor<2> {
    let values: Vec<f32> = (0..rows * cols).map(|_| StandardNormal.sample(rng)).collect();
    Tensor::<2>::from_data(TensorData::new(values, [rows, cols]), device)
}

/// Deterministic (tanh μ) or stochastic (tanh of a Gaussian sample) actions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ActMode {
    Deterministic,
    Stochastic,
}

/// How a policy turns its features into actions in [−1, 1].
#[derive(Clone, Debug)]
pub enum PolicyHead {
    /// SAC / TQC: a = tanh(u), u ~ N(μ(s), σ(s)); deterministic a = tanh(μ).
    Squashed(Actor),
    /// PPO: a = clip(u, −1, 1), u ~ N(μ(s), σ); deterministic a = clip(μ, −1, 1).
    Clipped(GaussianActor),
}

impl PolicyHead {
    /// The name written in policy headers (`action_squashing`).
    pub fn squashing(&self) -> &'static str {
        match self {
            Self::Squashed(_) => "tanh-gaussian",
            Self::Clipped(_) => "clipped-gaussian",
        }
    }
}

/// An inference copy of a policy.
#[derive(Clone, Debug)]
pub struct Policy {
    pub encoder: Encoder,
    pub head: PolicyHead,
    obs_len: usize,
    action_len: usize,
    device: Device,
}

impl Policy {
    pub fn new(encoder: Encoder, actor: Actor, obs_len: usize, action_len: usize, device: Device) -> Self {
        Self { encoder, head: PolicyHead::Squashed(actor), obs_len, action_len, device }
    }

    pub fn with_head(
        encoder: Encoder,
        head: PolicyHead,
        obs_len: usize,
        action_len: usize,
        device: Device,
    ) -> Self {
        Self { encoder, head, obs_len, action_len, device }
    }
    pub fn observation_len(&self) -> usize {
        self.obs_len
    }
    pub fn action_len(&self) -> usize {
        self.action_len
    }

    fn head<R: Rng + ?Sized>(&self, features: Tensor<2>, mode: ActMode, rng: &mut R) -> Vec<f32> {
        let rows = features.dims()[0];
        let a = match (&self.head, mode) {
            (PolicyHead::Squashed(actor), ActMode::Deterministic) => actor.deterministic(features),
            (PolicyHead::Squashed(actor), ActMode::Stochastic) => {
                let noise = normal_noise(rng, rows, self.action_len, &self.device);
                actor.sample(features, noise).action
            }
            (PolicyHead::Clipped(actor), mode) => {
                let (mean, log_std) = actor.distribution(features);
                let u = match mode {
                    ActMode::Deterministic => mean,
                    ActMode::Stochastic => {
                        let noise = normal_noise(rng, rows, self.action_len, &self.device);
                        mean + noise * log_std.exp().unsqueeze_dim::<2>(0)
                    }
                };
                u.clamp(-1.0, 1.0)
            }
        };
        to_vec(a)
    }

    /// Actions in [−1, 1] for `rows` observations, the full forward pass.
    pub fn act<R: Rng + ?Sized>(&self, obs: &[f32], rows: usize, mode: ActMode, rng: &mut R) -> Vec<f32> {
        let x = matrix(obs, rows, self.obs_len, &self.device);
        self.head(self.encoder.forward(x), mode, rng)
    }

    /// The same actions, with only the newest frame of each row going through the CNN: the
    /// older frames' tokens come from `cache`. `episode_start[i]` marks rows whose stack holds
    /// no frame seen before (the first observation of an episode); those are encoded in full.
    /// Without a CALF encoder this is [`Policy::act`].
    pub fn act_cached<R: Rng + ?Sized>(
        &self,
        cache: &mut TokenCache,
        obs: &[f32],
        episode_start: &[bool],
        mode: ActMode,
        rng: &mut R,
    ) -> Vec<f32> {
        let rows = episode_start.len();
        let Some(calf) = &self.encoder.calf else {
            return self.act(obs, rows, mode, rng);
        };
        let (g, n, r, w) = (calf.global_len(), calf.frames(), calf.rays(), calf.token_len());
        cache.resize(rows, n, w);
        let row = |i: usize| &obs[i * self.obs_len..(i + 1) * self.obs_len];
        // Scans to encode: every row's newest frame, plus all older frames of starting rows.
        let mut scans = Vec::with_capacity(rows * r);
        let mut targets = Vec::with_capacity(rows);
        for (i, &start) in episode_start.iter().enumerate() {
            let fresh = start || !cache.filled[i];
            for f in if fresh { 0..n - 1 } else { 0..0 } {
                scans.extend_from_slice(&row(i)[g + f * r..g + (f + 1) * r]);
                targets.push((i, f));
            }
            scans.extend_from_slice(&row(i)[g + (n - 1) * r..g + n * r]);
            targets.push((i, n - 1));
            if !fresh {
                // Shift the ring: frame f takes frame f + 1's token.
                cache.tokens[i * n * w..(i + 1) * n * w].copy_within(w.., 0);
            }
            cache.filled[i] = true;
        }
        let tokens = to_vec(calf.frame_tokens(matrix(&scans, targets.len(), r, &self.device)));
        for (k, &(i, f)) in targets.iter().enumerate() {
            cache.tokens[(i * n + f) * w..(i * n + f + 1) * w].copy_from_slice(&tokens[k * w..(k + 1) * w]);
        }
        let mut global = Vec::with_capacity(rows * g);
        for i in 0..rows {
            global.extend_from_slice(&row(i)[..g]);
        }
        let token_tensor =
            Tensor::<3>::from_data(TensorData::new(cache.tokens.clone(), [rows, n, w]), &self.device);
        let features = calf.embed_tokens(token_tensor, matrix(&global, rows, g, &self.device));
        self.head(features, mode, rng)
    }
}

/// The CNN tokens of the last N frames of every environment row.
#[derive(Clone, Debug, Default)]
pub struct TokenCache {
    tokens: Vec<f32>,
    filled: Vec<bool>,
    shape: (usize, usize, usize),
}

impl TokenCache {
    fn resize(&mut self, rows: usize, frames: usize, width: usize) {
        if self.shape != (rows, frames, width) {
            self.shape = (rows, frames, width);
            self.tokens = vec![0.0; rows * frames * width];
            self.filled = vec![false; rows];
        }
    }

    /// Forgets every row (after new weights: the cached tokens came from the old CNN).
    pub fn invalidate(&mut self) {
        self.filled.iter_mut().for_each(|f| *f = false);
    }

    /// Keeps the rows with `keep[i]`, in order, so a batch whose finished rows are dropped
    /// goes on using the cached tokens of the rows that remain.
    pub fn retain_rows(&mut self, keep: &[bool]) {
        let (rows, frames, width) = self.shape;
        if rows == 0 {
            return;
        }
        assert_eq!(keep.len(), rows, "one flag per cached row");
        let row_len = frames * width;
        let mut out = 0;
        for (i, _) in keep.iter().enumerate().filter(|(_, k)| **k) {
            self.tokens.copy_within(i * row_len..(i + 1) * row_len, out * row_len);
            self.filled[out] = self.filled[i];
            out += 1;
        }
        self.tokens.truncate(out * row_len);
        self.filled.truncate(out);
        self.shape = (out, frames, width);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calf::CalfConfig;
    use crate::encoder::EncoderSpec;
    use rand::SeedableRng;
    use rand_pcg::Pcg64Mcg;

    /// A small CALF (3 frames of 24 rays) so the test runs in milliseconds.
    pub(crate) fn small_calf() -> CalfConfig {
        CalfConfig { mlp: vec![32, 16], token: 8, heads: 2, ..CalfConfig::paper(24, 3, 5) }
    }

    /// Stepping a fake FIFO stack for several steps with episode restarts and rows leaving the
    /// batch: the cached path gives the same actions as the full forward pass every step.
    #[test]
    fn token_cache_equals_the_full_forward_pass() {
        let dev = crate::cpu_device();
        dev.seed(11);
        let cfg = small_calf();
        let spec = EncoderSpec::Calf(cfg.clone());
        let encoder = Encoder::new(&spec, &dev);
        let actor = Actor::new(spec.feature_len(cfg.observation_len()), &[], 2, &dev);
        let policy = Policy::new(encoder, actor, cfg.observation_len(), 2, dev);
        let (mut rows, (g, n, r)) = (4, (cfg.global_len, cfg.frames, cfg.rays));
        let mut rng = Pcg64Mcg::seed_from_u64(3);
        let frame = |rng: &mut Pcg64Mcg| -> Vec<f32> {
            (0..r).map(|_| rand::RngExt::random_range(rng, 0.0f32..1.0)).collect()
        };
        let mut stacks: Vec<Vec<f32>> = (0..rows).map(|_| frame(&mut rng).repeat(n)).collect();
        let mut starts = vec![true; rows];
        let mut cache = TokenCache::default();
        let mut unused = Pcg64Mcg::seed_from_u64(0);
        for step in 0..12 {
            let mut obs = Vec::new();
            for (i, stack) in stacks.iter().enumerate() {
                obs.extend((0..g).map(|j| (i * 10 + j + step) as f32 * 0.01));
                obs.extend_from_slice(stack);
            }
            let full = policy.act(&obs, rows, ActMode::Deterministic, &mut unused);
            let cached = policy.act_cached(&mut cache, &obs, &starts, ActMode::Deterministic, &mut unused);
            for (a, b) in full.iter().zip(&cached) {
                assert!((a - b).abs() < 1e-5, "step {step}: {full:?} vs {cached:?}");
            }
            for (i, stack) in stacks.iter_mut().enumerate() {
                // Row 1 restarts every 4 steps with a fresh repeated scan; the others shift.
                starts[i] = i == 1 && step % 4 == 3;
                if starts[i] {
                    *stack = frame(&mut rng).repeat(n);
                } else {
                    stack.drain(..r);
                    stack.extend(frame(&mut rng));
                }
            }
            // Rows 0 and 2 finish at step 7: the batch shrinks and the cache follows it.
            if step == 7 {
                let keep = [false, true, false, true];
                cache.retain_rows(&keep);
                let mut k = keep.iter();
                stacks.retain(|_| *k.next().unwrap());
                let mut k = keep.iter();
                starts.retain(|_| *k.next().unwrap());
                rows = stacks.len();
            }
        }
    }
}
