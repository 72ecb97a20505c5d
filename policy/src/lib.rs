//! Networks and learners for LegNav, on burn's `flex` CPU backend, independent of any
//! transport: the distributed service reuses these pieces unchanged.
//!
//! - [`calf`]: the paper's CALF encoder (per-frame 1D-CNN tokens, temporal self-attention,
//!   fusion MLP); [`encoder`] puts it (or TAGD, or nothing for MLP baselines) in front of the heads.
//! - [`tagd`]: the TAGD baseline's encoder (sector descriptors, spatial and temporal attention).
//! - [`nets`]: MLP actors (tanh-squashed Gaussian; clipped Gaussian for PPO) and critics (scalar or quantile heads).
//! - [`acting`]: the inference copy of a policy, batched, with CALF's per-frame token cache.
//! - [`replay`]: a uniform replay buffer that stores each LiDAR frame once.
//! - [`offpolicy`]: SAC with automatic entropy tuning and TQC, as pure update functions.
//! - [`quantile`]: TQC's quantile Huber loss, as tensors and as a fused CPU pass.
//! - [`device`]: which burn backend a learner runs on (`flex`, or LibTorch / CUDA behind features).
//! - [`checkpoint`]: policy files (safetensors + header) and exact-resume trainer checkpoints.
//! - [`average`]: the weight average of several policy files of one network.
//! - [`grads`]: global-norm gradient clipping.
//! - [`retune`]: which saved learner settings a resumed run's config may change.
//! - [`ppo`]: PPO (GAE, clipped surrogate, global gradient-norm clipping) on any encoder.
//! - [`train`]: the single-process off-policy loop over any [`legnav_sim::batch::BatchEnv`].

pub mod acting;
pub mod attention;
pub mod average;
pub mod calf;
pub mod checkpoint;
mod conv_geometry;
pub mod device;
pub mod durable;
pub mod encoder;
mod flex_calf;
pub mod frame_tokens;
mod gemm;
pub mod grads;
pub mod nets;
pub mod offpolicy;
pub mod policy_file;
pub mod ppo;
pub mod quantile;
pub mod replay;
pub mod retune;
pub mod run_dir;
mod stack_kernels;
pub mod tagd;
pub mod tensors;
#[cfg(feature = "tch")]
mod torch_calf;
pub mod trainer;

/// The default device, and the one every acting copy and policy file uses: burn's pure-Rust
/// `flex` backend (chosen by measurement, README "Backends": fastest pure-Rust backend, and
/// the fastest of all at batch 1). Learners may run elsewhere: see [`device`].
pub fn cpu_device() -> burn::prelude::Device {
    burn::prelude::Device::flex()
}
