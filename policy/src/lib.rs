//! Networks and learners for LegNav, on burn's `flex` CPU backend, independent of any
//! transport: the distributed service reuses these pieces unchanged.
//!
//! - [`nets`]: MLP actor (tanh-squashed Gaussian) and critics (scalar or quantile heads).
//! - [`replay`]: a uniform replay buffer with termination flags and true final observations.
//! - [`offpolicy`]: SAC with automatic entropy tuning and TQC, as pure update functions.
//! - [`train`]: the single-process off-policy loop over any [`legnav_sim::batch::BatchEnv`].
//!
//! Not built yet (issue 4): CALF, VanillaE2E and TAGD encoders, PPO, checkpoints.

pub mod nets;
pub mod offpolicy;
pub mod replay;
pub mod train;

/// The CPU device every learner uses: burn's pure-Rust `flex` backend (chosen by measurement,
/// see `burn-notes.md`: fastest pure-Rust backend at batch 1 and within 0.5–0.65× of PyTorch
/// at batch 256).
pub fn cpu_device() -> burn::prelude::Device {
    burn::prelude::Device::flex()
}
