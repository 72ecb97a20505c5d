//! The observation encoder in front of the actor and critic heads: the identity (the heads read
//! the raw observation, as the MLP baselines and Pendulum do), CALF, or TAGD.

use burn::module::Module;
use burn::prelude::*;
use serde::{Deserialize, Serialize};

use crate::calf::{Calf, CalfConfig};
use crate::tagd::{Tagd, TagdConfig};

/// Which encoder a model uses; part of every checkpoint header.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum EncoderSpec {
    /// No encoder: the heads' MLPs see the flat observation (VanillaE2E, Pendulum).
    Flat,
    Calf(CalfConfig),
    Tagd(TagdConfig),
}

impl EncoderSpec {
    /// Width of what the heads read for an `obs_len`-dimensional observation.
    pub fn feature_len(&self, obs_len: usize) -> usize {
        match self {
            Self::Flat => obs_len,
            Self::Calf(c) => c.embedding_len(),
            Self::Tagd(c) => c.embedding_len(),
        }
    }

    /// An upper bound on the encoder's parameter count, from its config alone (nothing is
    /// allocated), in u128 so that no header can overflow it.
    pub fn parameter_bound(&self, obs_len: usize) -> u128 {
        match self {
            Self::Flat => 0,
            Self::Calf(c) => {
                let mut total = 0u128;
                let (mut channels, mut length) = (1u128, c.rays as u128);
                let stride = c.stride.max(1) as u128;
                for (&f, &k) in c.filters.iter().zip(&c.kernels) {
                    total += (channels * k as u128 + 1) * f as u128;
                    channels = f as u128;
                    length = length.div_ceil(stride);
                }
                let token = c.token as u128;
                total += (channels * length + 1) * token; // the token projection
                total += 4 * (token * token + token) + 4 * token; // attention and its norms
                let fused = token * c.frames as u128 + c.global_len as u128;
                total + dense_parameters(std::iter::once(fused).chain(c.mlp.iter().map(|&w| w as u128)))
            }
            Self::Tagd(c) => {
                // Each of the two streams reads at most a sector's rays, its centroids and the
                // waypoints, through the embedding, score and feature MLPs.
                let input = (2 * c.scale.rays / c.sectors.max(1) + 2 * c.waypoints + 16) as u128;
                let width = |v: &[usize]| v.iter().map(|&w| w as u128).collect::<Vec<_>>();
                let embedding = dense_parameters(std::iter::once(input).chain(width(&c.embedding)));
                let last = c.embedding.last().map_or(input, |&w| w as u128);
                let score = dense_parameters(std::iter::once(last).chain(width(&c.score)).chain([1]));
                let feature = dense_parameters(
                    std::iter::once(last).chain(width(&c.feature)).chain([c.output as u128]),
                );
                let _ = obs_len;
                2 * (embedding + score + feature)
            }
        }
    }

    pub fn validate(&self, obs_len: usize) -> Result<(), String> {
        match self {
            Self::Flat => Ok(()),
            Self::Calf(c) => {
                c.validate()?;
                if c.observation_len() != obs_len {
                    return Err(format!(
                        "calf expects {} observation values ({} global + {} frames × {} rays), the \
                         environment gives {obs_len}",
                        c.observation_len(),
                        c.global_len,
                        c.frames,
                        c.rays
                    ));
                }
                Ok(())
            }
            Self::Tagd(c) => {
                c.validate()?;
                let expected = c.scale.observation_len();
                if expected != obs_len {
                    return Err(format!(
                        "tagd expects {expected} observation values ({} frames × {} rays + {} global), \
                         the environment gives {obs_len}",
                        c.scale.frames,
                        c.scale.rays,
                        c.scale.global_len()
                    ));
                }
                Ok(())
            }
        }
    }

    /// Short name for summaries and headers.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Flat => "mlp",
            Self::Calf(_) => "calf",
            Self::Tagd(_) => "tagd",
        }
    }
}

#[derive(Module, Debug)]
pub struct Encoder {
    pub calf: Option<Calf>,
    pub tagd: Option<Tagd>,
}

impl Encoder {
    pub fn new(spec: &EncoderSpec, device: &Device) -> Self {
        match spec {
            EncoderSpec::Flat => Self { calf: None, tagd: None },
            EncoderSpec::Calf(cfg) => Self { calf: Some(Calf::new(cfg, device)), tagd: None },
            EncoderSpec::Tagd(cfg) => Self { calf: None, tagd: Some(Tagd::new(cfg, device)) },
        }
    }

    pub fn forward(&self, obs: Tensor<2>) -> Tensor<2> {
        match (&self.calf, &self.tagd) {
            (Some(calf), _) => calf.forward(obs),
            (None, Some(tagd)) => tagd.forward(obs),
            (None, None) => obs,
        }
    }

    /// [`Encoder::forward`], with CALF's frame tokens where it has them, for
    /// [`Encoder::successor_forward`].
    pub fn forward_with_tokens(&self, obs: Tensor<2>) -> (Tensor<2>, Option<Tensor<3>>) {
        match &self.calf {
            Some(calf) => calf.forward_with_tokens(obs),
            None => (self.forward(obs), None),
        }
    }

    /// The embedding of `next` (as a tensor and as host values), whose rows are the successors
    /// of `obs`'s rows, given the frame tokens this same network gave `obs`: CALF reuses them
    /// ([`Calf::successor_forward`]); otherwise, or without tokens, the plain forward pass.
    pub fn successor_forward(
        &self,
        obs: &[f32],
        next: &[f32],
        next_tensor: Tensor<2>,
        tokens: Option<Tensor<3>>,
    ) -> Tensor<2> {
        match (&self.calf, tokens) {
            (Some(calf), Some(tokens)) => calf.successor_forward(obs, next, tokens),
            _ => self.forward(next_tensor),
        }
    }

    pub fn is_identity(&self) -> bool {
        self.calf.is_none() && self.tagd.is_none()
    }
}

/// Weights and biases of a chain of dense layers of the given widths.
pub fn dense_parameters(widths: impl IntoIterator<Item = u128>) -> u128 {
    let widths: Vec<u128> = widths.into_iter().collect();
    widths.windows(2).map(|w| (w[0] + 1).saturating_mul(w[1])).fold(0, u128::saturating_add)
}
