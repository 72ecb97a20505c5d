//! CALF, the paper's encoder (Table 2): a shared 1D-CNN turns each LiDAR frame into a 64-d
//! token, one temporal self-attention layer mixes the N tokens, and an MLP fuses them with the
//! global state (goal stack and kinematics) into the shared embedding the heads read.
//!
//! The observation is `[global (g values) | frame 0 … frame N−1 (oldest first, R rays each)]`,
//! the layout `legnav_sim::env` writes.

use burn::module::Module;
use burn::nn::conv::{Conv1d, Conv1dConfig};
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig, PaddingConfig1d};
use burn::prelude::*;
use burn::tensor::activation::relu;
use serde::{Deserialize, Serialize};

use crate::attention::FrameAttention;
use crate::frame_tokens::frame_tokens;
use crate::nets::Mlp;

/// How the convolutions see past the ends of the scan.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ScanPadding {
    /// TensorFlow/Flax `SAME` zero padding (the extra pad on the high side), as the public code.
    Zero,
    /// Wrap-around padding: ray 0 and ray R−1 are neighbours, as they are on a 360° scan.
    Circular,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalfConfig {
    pub rays: usize,
    pub frames: usize,
    /// Values before the frames: 3·N goal stack + 5 kinematics = 14 for N = 3.
    pub global_len: usize,
    pub filters: Vec<usize>,
    pub kernels: Vec<usize>,
    pub stride: usize,
    pub padding: ScanPadding,
    pub token: usize,
    pub heads: usize,
    pub mlp: Vec<usize>,
    /// LayerNorm ε (Flax's default 1e-6).
    pub layer_norm_epsilon: f64,
}

impl CalfConfig {
    /// Table 2 of the paper for `rays` rays, `frames` frames and `global_len` global values.
    pub fn paper(rays: usize, frames: usize, global_len: usize) -> Self {
        Self {
            rays,
            frames,
            global_len,
            filters: vec![32, 64, 64],
            kernels: vec![7, 5, 3],
            stride: 2,
            padding: ScanPadding::Zero,
            token: 64,
            heads: 4,
            mlp: vec![256, 128],
            layer_norm_epsilon: 1e-6,
        }
    }

    pub fn observation_len(&self) -> usize {
        self.global_len + self.frames * self.rays
    }

    /// Width of the embedding the heads read.
    pub fn embedding_len(&self) -> usize {
        self.mlp.last().copied().unwrap_or(self.frames * self.token + self.global_len)
    }

    /// Checks that the layer lists agree and that the attention heads divide the token.
    pub fn validate(&self) -> Result<(), String> {
        if self.filters.is_empty() || self.filters.len() != self.kernels.len() {
            return Err(format!(
                "calf: {} filter counts for {} kernel sizes (need the same, non-zero number)",
                self.filters.len(),
                self.kernels.len()
            ));
        }
        if self.heads == 0 || !self.token.is_multiple_of(self.heads) {
            return Err(format!("calf: token width {} is not divisible by {} heads", self.token, self.heads));
        }
        if self.rays == 0 || self.frames == 0 || self.stride == 0 {
            return Err("calf: rays, frames and stride must be positive".into());
        }
        if self.kernels.contains(&0) {
            return Err("calf: kernel sizes must be positive".into());
        }
        Ok(())
    }

    /// Length after each convolution and its (low, high) padding: SAME gives ⌈L/s⌉ outputs.
    pub fn conv_geometry(&self) -> Vec<(usize, usize, usize)> {
        let mut length = self.rays;
        self.kernels
            .iter()
            .map(|&k| {
                let out = length.div_ceil(self.stride);
                let total = ((out - 1) * self.stride + k).saturating_sub(length);
                let low = total / 2;
                length = out;
                (out, low, total - low)
            })
            .collect()
    }
}

#[derive(Module, Debug)]
pub struct Calf {
    convs: Vec<Conv1d>,
    token: Linear,
    token_norm: LayerNorm,
    attention: FrameAttention,
    fusion: Mlp,
    rays: usize,
    frames: usize,
    global_len: usize,
    token_len: usize,
    /// (low, high) wrap-around pad per convolution; empty for zero padding.
    circular: Vec<(usize, usize)>,
    /// The LayerNorms' ε, for the LibTorch encoder (burn's LayerNorm keeps its own private).
    #[module(skip)]
    layer_norm_epsilon: f64,
}

impl Calf {
    pub fn new(cfg: &CalfConfig, device: &Device) -> Self {
        let geometry = cfg.conv_geometry();
        let mut channels = 1;
        let convs = cfg
            .filters
            .iter()
            .zip(&cfg.kernels)
            .zip(&geometry)
            .map(|((&filters, &kernel), &(_, low, high))| {
                let padding = match cfg.padding {
                    ScanPadding::Zero => PaddingConfig1d::Explicit(low, high),
                    ScanPadding::Circular => PaddingConfig1d::Valid,
                };
                let conv = Conv1dConfig::new(channels, filters, kernel)
                    .with_stride(cfg.stride)
                    .with_padding(padding);
                channels = filters;
                conv.init(device)
            })
            .collect();
        let flat = channels * geometry.last().map_or(cfg.rays, |g| g.0);
        let mut fusion = vec![cfg.frames * cfg.token + cfg.global_len];
        fusion.extend_from_slice(&cfg.mlp);
        Self {
            convs,
            token: LinearConfig::new(flat, cfg.token).init(device),
            token_norm: LayerNormConfig::new(cfg.token).with_epsilon(cfg.layer_norm_epsilon).init(device),
            attention: FrameAttention::new(cfg.token, cfg.heads, cfg.layer_norm_epsilon, device),
            fusion: Mlp::new(&fusion, device),
            rays: cfg.rays,
            frames: cfg.frames,
            global_len: cfg.global_len,
            token_len: cfg.token,
            circular: match cfg.padding {
                ScanPadding::Zero => Vec::new(),
                ScanPadding::Circular => geometry.iter().map(|&(_, low, high)| (low, high)).collect(),
            },
            layer_norm_epsilon: cfg.layer_norm_epsilon,
        }
    }

    pub fn frames(&self) -> usize {
        self.frames
    }
    pub fn rays(&self) -> usize {
        self.rays
    }
    pub fn global_len(&self) -> usize {
        self.global_len
    }
    pub fn token_len(&self) -> usize {
        self.token_len
    }

    /// The per-frame token of each scan: [M, R] → [M, token].
    pub fn frame_tokens(&self, scans: Tensor<2>) -> Tensor<2> {
        frame_tokens(&self.convs, &self.circular, &self.token, scans)
    }

    /// The per-frame stack's layers: convolutions, wrap-around pads, token projection.
    pub fn frame_stack(&self) -> (&[Conv1d], &[(usize, usize)], &Linear) {
        (&self.convs, &self.circular, &self.token)
    }

    pub fn token_norm(&self) -> &LayerNorm {
        &self.token_norm
    }
    pub fn attention(&self) -> &FrameAttention {
        &self.attention
    }
    pub fn fusion(&self) -> &Mlp {
        &self.fusion
    }
    pub fn layer_norm_epsilon(&self) -> f64 {
        self.layer_norm_epsilon
    }

    /// The layers torch's fast path reads.
    #[cfg(feature = "tch")]
    pub(crate) fn layers(&self) -> crate::torch_calf::CalfLayers<'_> {
        crate::torch_calf::CalfLayers {
            convs: &self.convs,
            circular: &self.circular,
            token: &self.token,
            token_norm: &self.token_norm,
            attention: &self.attention,
            fusion: &self.fusion,
            frames: self.frames,
            rays: self.rays,
            global_len: self.global_len,
            token_len: self.token_len,
            layer_norm_epsilon: self.layer_norm_epsilon,
        }
    }

    /// The embedding from the frame tokens [B, N, token] (oldest first) and the global state.
    pub fn embed_tokens(&self, tokens: Tensor<3>, global: Tensor<2>) -> Tensor<2> {
        let [b, n, w] = tokens.dims();
        let mixed = self.attention.forward(self.token_norm.forward(tokens));
        let flat = mixed.reshape([b, n * w]);
        relu(self.fusion.forward(Tensor::cat(vec![flat, global], 1)))
    }

    /// The full forward pass on observations [B, g + N·R].
    pub fn forward(&self, obs: Tensor<2>) -> Tensor<2> {
        self.forward_with_tokens(obs).0
    }

    /// The forward pass, also giving the frame tokens [B, N, token] where the device's path
    /// computes them on their own (LibTorch's fused embedding does not: `None`).
    pub fn forward_with_tokens(&self, obs: Tensor<2>) -> (Tensor<2>, Option<Tensor<3>>) {
        #[cfg(feature = "tch")]
        if let Some(embedding) = crate::torch_calf::embedding(&self.layers(), &obs) {
            return (embedding, None);
        }
        let [b, _] = obs.dims();
        let global = obs.clone().narrow(1, 0, self.global_len);
        let scans =
            obs.narrow(1, self.global_len, self.frames * self.rays).reshape([b * self.frames, self.rays]);
        let tokens = self.frame_tokens(scans).reshape([b, self.frames, self.token_len]);
        (self.embed_tokens(tokens.clone(), global), Some(tokens))
    }

    /// The embedding of each row's successor observation, `next` (host values, `B` rows), given
    /// `obs` (host values) and `tokens` [B, N, token], the frame tokens this same network gave
    /// `obs`. A successor's N − 1 older scans are its predecessor's newest N − 1 (the frame
    /// stack shifts by one per step): where they are equal bit for bit, their tokens are taken
    /// from `tokens` and only the newest scan goes through the per-frame stack, a third of the
    /// stack's work at N = 3. Rows that differ (none, unless the data was built otherwise) run
    /// all their scans. Equals [`Calf::forward`] on `next` to rounding.
    pub fn successor_forward(&self, obs: &[f32], next: &[f32], tokens: Tensor<3>) -> Tensor<2> {
        let (g, n, r, w) = (self.global_len, self.frames, self.rays, self.token_len);
        let len = g + n * r;
        let b = next.len() / len;
        debug_assert_eq!(obs.len(), next.len());
        debug_assert_eq!(tokens.dims(), [b, n, w]);
        let device = tokens.device();
        let mut global = Vec::with_capacity(b * g);
        let mut fresh = Vec::new();
        // Row of each successor frame's token in [tokens of `obs` (B·N rows) | fresh tokens].
        let mut rows = Vec::with_capacity(b * n);
        let mut fresh_rows = b * n;
        for (i, (prev, succ)) in obs.chunks_exact(len).zip(next.chunks_exact(len)).enumerate() {
            global.extend_from_slice(&succ[..g]);
            let shifted = bitwise_equal(&prev[g + r..], &succ[g..g + (n - 1) * r]);
            for f in 0..n {
                if shifted && f + 1 < n {
                    rows.push((i * n + f + 1) as i64);
                } else {
                    fresh.extend_from_slice(&succ[g + f * r..g + (f + 1) * r]);
                    rows.push(fresh_rows as i64);
                    fresh_rows += 1;
                }
            }
        }
        let fresh = self.frame_tokens(crate::tensors::matrix(&fresh, fresh.len() / r, r, &device));
        let known = tokens.reshape([b * n, w]);
        let rows = Tensor::<1, Int>::from_data(TensorData::new(rows, [b * n]), &device);
        let successor = Tensor::cat(vec![known, fresh], 0).select(0, rows).reshape([b, n, w]);
        self.embed_tokens(successor, crate::tensors::matrix(&global, b, g, &device))
    }
}

fn bitwise_equal(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame_tokens::wrap;

    fn values(t: Tensor<2>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    #[test]
    fn same_padding_matches_the_public_code() {
        // The public code's SAME padding: (2, 3) on 216 for k = 7, (1, 2) on 108 for k = 5, (0, 1) on 54.
        let cfg = CalfConfig::paper(216, 3, 14);
        assert_eq!(cfg.conv_geometry(), vec![(108, 2, 3), (54, 1, 2), (27, 0, 1)]);
        assert_eq!(cfg.embedding_len(), 128);
        assert_eq!(cfg.observation_len(), 662);
        assert!(CalfConfig { heads: 5, ..cfg.clone() }.validate().is_err());
        assert!(CalfConfig { kernels: vec![7, 5], ..cfg }.validate().is_err());
    }

    #[test]
    fn wrap_pads_from_the_other_end() {
        let dev = crate::cpu_device();
        let x = Tensor::<3>::from_data(TensorData::new(vec![1.0f32, 2.0, 3.0, 4.0], [1, 1, 4]), &dev);
        let y = wrap(x, 2, 1).reshape([1, 7]);
        assert_eq!(values(y), vec![3.0, 4.0, 1.0, 2.0, 3.0, 4.0, 1.0]);
    }

    #[test]
    fn encoder_shapes_and_parameter_count() {
        let dev = crate::cpu_device();
        dev.seed(3);
        let cfg = CalfConfig::paper(216, 3, 14);
        let calf = Calf::new(&cfg, &dev);
        let obs = Tensor::<2>::zeros([2, 662], &dev);
        assert_eq!(calf.forward(obs).dims(), [2, 128]);
        // The public code's SharedEncoder has 236,096 parameters; ours adds the Q/K/V/output
        // projections without biases exactly as it does, so the counts agree.
        assert_eq!(calf.num_params(), 236_096);
    }

    /// The successor's embedding from its predecessor's tokens equals the plain forward pass,
    /// for rows whose stack shifted by one step and for rows that did not (their scans differ).
    #[test]
    fn successor_embedding_reuses_tokens_and_equals_the_forward_pass() {
        use rand::{RngExt, SeedableRng};
        let dev = crate::cpu_device();
        dev.seed(11);
        let cfg = CalfConfig::paper(216, 3, 14);
        let calf = Calf::new(&cfg, &dev).valid();
        let (g, n, r, len) = (14, 3, 216, cfg.observation_len());
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(4);
        // 40 rows (the stack's fast path and its groups), every fourth one not a successor.
        let rows = 40;
        let mut obs = vec![0.0f32; rows * len];
        let mut next = vec![0.0f32; rows * len];
        for i in 0..rows {
            obs[i * len..(i + 1) * len].iter_mut().for_each(|v| *v = rng.random::<f32>());
            next[i * len..(i + 1) * len].iter_mut().for_each(|v| *v = rng.random::<f32>());
            if i % 4 != 0 {
                let (o, s) = (&obs[i * len..(i + 1) * len], &mut next[i * len..(i + 1) * len]);
                s[g..g + (n - 1) * r].copy_from_slice(&o[g + r..]);
            }
        }
        let (_, tokens) = calf.forward_with_tokens(crate::tensors::matrix(&obs, rows, len, &dev));
        let reused = calf.successor_forward(&obs, &next, tokens.expect("flex gives the tokens"));
        let plain = calf.forward(crate::tensors::matrix(&next, rows, len, &dev));
        let (reused, plain) = (values(reused), values(plain));
        assert_eq!(reused.len(), rows * 128);
        for (k, (u, v)) in reused.iter().zip(&plain).enumerate() {
            assert!((u - v).abs() < 1e-5, "row {} value {}: {u} vs {v}", k / 128, k % 128);
        }
        // The shifted rows read the tokens given (here another batch's), the others do not.
        let other = vec![0.5f32; rows * len];
        let (_, wrong) = calf.forward_with_tokens(crate::tensors::matrix(&other, rows, len, &dev));
        let misled = values(calf.successor_forward(&obs, &next, wrong.expect("tokens")));
        for i in 0..rows {
            let row = |v: &[f32]| v[i * 128..(i + 1) * 128].to_vec();
            let gap = row(&misled).iter().zip(row(&plain)).map(|(u, v)| (u - v).abs()).fold(0.0, f32::max);
            assert_eq!(gap < 1e-5, i % 4 == 0, "row {i}: gap {gap}");
        }
    }

    /// A circular scan shifted by one stride-product of rays is the same scene rotated: with
    /// circular padding the tokens of the convolutional stack do not depend on where the seam is
    /// (up to the final flatten), which zero padding breaks.
    #[test]
    fn circular_padding_sees_across_the_seam() {
        let dev = crate::cpu_device();
        dev.seed(5);
        let cfg = CalfConfig { padding: ScanPadding::Circular, ..CalfConfig::paper(216, 3, 14) };
        let calf = Calf::new(&cfg, &dev);
        // An object straddling the seam (rays 214, 215, 0, 1) versus the same object moved to
        // rays 6..10 by a rotation of 8 rays (a multiple of the total stride, 8).
        let mut seam = vec![0.0f32; 216];
        for r in [214, 215, 0, 1] {
            seam[r] = 1.0;
        }
        let rotated: Vec<f32> = (0..216).map(|i| seam[(i + 216 - 8) % 216]).collect();
        let scans = Tensor::<2>::from_data(TensorData::new([seam, rotated].concat(), [2, 216]), &dev);
        let mut x = scans.reshape([2, 1, 216]);
        for (i, conv) in calf.convs.iter().enumerate() {
            let (low, high) = calf.circular[i];
            x = relu(conv.forward(wrap(x, low, high)));
        }
        let [_, c, l] = x.dims();
        let maps = x.into_data().try_to_vec::<f32>().unwrap();
        let (a, b) = maps.split_at(c * l);
        // Rotating the input by 8 rays rotates the 27-long output maps by exactly one position.
        for ch in 0..c {
            for p in 0..l {
                let (u, v) = (a[ch * l + p], b[ch * l + (p + 1) % l]);
                assert!((u - v).abs() < 1e-5, "channel {ch} position {p}: {u} vs {v}");
            }
        }
    }

    /// The attention by hand: with identity projections and one head, each output token is the
    /// softmax-weighted mean of the tokens plus the residual, then normalised.
    #[test]
    fn attention_is_a_softmax_mixture_with_residual() {
        let dev = crate::cpu_device();
        let attn = FrameAttention::new(2, 1, 1e-6, &dev);
        let eye = Tensor::<2>::from_data(TensorData::new(vec![1.0f32, 0.0, 0.0, 1.0], [2, 2]), &dev);
        let set = |l: Linear| Linear { weight: burn::module::Param::from_tensor(eye.clone()), ..l };
        let attn = FrameAttention {
            query: set(attn.query),
            key: set(attn.key),
            value: set(attn.value),
            output: set(attn.output),
            ..attn
        };
        let x = Tensor::<3>::from_data(TensorData::new(vec![1.0f32, 0.0, 0.0, 2.0], [1, 2, 2]), &dev);
        let y = values(attn.forward(x).reshape([1, 4]));
        // Scores (÷√2): token 0 · [1,0] = 1, token 0 · [0,2] = 0 → w = softmax(1/√2, 0).
        let s = 1.0f32 / 2f32.sqrt();
        let w0 = [s.exp() / (s.exp() + 1.0), 1.0 / (s.exp() + 1.0)];
        let mix0 = [1.0 + w0[0] * 1.0, w0[1] * 2.0];
        // Token 1: scores 0 and 4/√2.
        let t = 4.0 * s;
        let w1 = [1.0 / (1.0 + t.exp()), t.exp() / (1.0 + t.exp())];
        let mix1 = [w1[0], 2.0 + w1[1] * 2.0];
        // LayerNorm of two values [a, b] is [−1, 1] or [1, −1] (γ = 1, β = 0) by sign of b − a.
        let norm = |m: [f32; 2]| if m[1] > m[0] { [-1.0, 1.0] } else { [1.0, -1.0] };
        let expected = [norm(mix0), norm(mix1)].concat();
        for (a, b) in y.iter().zip(&expected) {
            assert!((a - b).abs() < 1e-3, "{y:?} vs {expected:?}");
        }
    }
}
