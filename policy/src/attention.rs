//! CALF's temporal self-attention over the N frame tokens.

use burn::module::Module;
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::softmax;

/// One temporal self-attention layer: bias-free Q, K, V and output projections, softmax over
/// the N frames without positional encoding, residual and LayerNorm (no feed-forward block).
#[derive(Module, Debug)]
pub struct FrameAttention {
    pub(crate) query: Linear,
    pub(crate) key: Linear,
    pub(crate) value: Linear,
    pub(crate) output: Linear,
    pub(crate) norm: LayerNorm,
    pub(crate) heads: usize,
}

impl FrameAttention {
    pub(crate) fn new(width: usize, heads: usize, epsilon: f64, device: &Device) -> Self {
        let proj = || LinearConfig::new(width, width).with_bias(false).init(device);
        Self {
            query: proj(),
            key: proj(),
            value: proj(),
            output: proj(),
            norm: LayerNormConfig::new(width).with_epsilon(epsilon).init(device),
            heads,
        }
    }

    /// The query, key, value and output projections.
    pub fn projections(&self) -> [&Linear; 4] {
        [&self.query, &self.key, &self.value, &self.output]
    }
    pub fn norm(&self) -> &LayerNorm {
        &self.norm
    }
    pub fn heads(&self) -> usize {
        self.heads
    }

    /// [B, N, W] → [B, N, W].
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let [b, n, w] = x.dims();
        let (h, d) = (self.heads, w / self.heads);
        let split = |t: Tensor<3>| t.reshape([b, n, h, d]).swap_dims(1, 2); // [B, H, N, d]
        let q = split(self.query.forward(x.clone()));
        let k = split(self.key.forward(x.clone()));
        let v = split(self.value.forward(x.clone()));
        let scores = q.matmul(k.swap_dims(2, 3)).div_scalar((d as f32).sqrt());
        let context = softmax(scores, 3).matmul(v).swap_dims(1, 2).reshape([b, n, w]);
        self.norm.forward(x + self.output.forward(context))
    }
}
