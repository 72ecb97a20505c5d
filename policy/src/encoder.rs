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

    pub fn is_identity(&self) -> bool {
        self.calf.is_none() && self.tagd.is_none()
    }
}
