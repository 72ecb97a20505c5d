//! The policy file: one format for every policy. A safetensors file holds the encoder's and
//! the actor's tensors by module path (`encoder.calf.convs.0.weight`, `actor.mean.bias`, …) and
//! a JSON [`PolicyHeader`] in the metadata under `legnav`. It is all an actor, an evaluator or a
//! robot needs, and it is what the learner broadcasts as weights. Every size in the header is
//! bounded before anything is allocated. Trainer checkpoints (`crate::checkpoint`) build on it.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::prelude::*;
use safetensors::{Dtype, SafeTensors, tensor::TensorView};
use serde::{Deserialize, Serialize};

use crate::acting::{Policy, PolicyHead};
use crate::encoder::{Encoder, EncoderSpec};
use crate::nets::{ActionHead, Activation, Actor, GaussianActor};
use crate::offpolicy::OffPolicy;

pub const FORMAT: &str = "legnav-checkpoint";
pub const FORMAT_VERSION: u32 = 1;
pub(crate) const HEADER_KEY: &str = "legnav";

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{0}: not a safetensors file ({1})")]
    Safetensors(String, safetensors::SafeTensorError),
    #[error("{0}: no LegNav header (metadata key `legnav`); not a LegNav checkpoint")]
    NoHeader(String),
    #[error("{0}: bad header: {1}")]
    Header(String, String),
    #[error("{what}: format version {found}, this build reads version {FORMAT_VERSION}")]
    Version { what: String, found: u32 },
    #[error("{what}: tensor `{name}` is missing")]
    Missing { what: String, name: String },
    #[error(
        "{what}: tensor `{name}` has shape {found:?} and dtype {dtype}, the model needs {expected:?} f32"
    )]
    Shape { what: String, name: String, expected: Vec<usize>, found: Vec<usize>, dtype: String },
    #[error("{what}: tensor `{name}` holds a non-finite value")]
    NonFinite { what: String, name: String },
    #[error("the learner's networks hold a non-finite parameter: not saved, the checkpoint on disk is kept")]
    NonFiniteNetworks,
    #[error("{0}: checkpoint does not match: {1}")]
    Mismatch(String, String),
    #[error("{0}: corrupt trainer state: {1}")]
    State(String, String),
}

pub(crate) fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io { path: path.to_path_buf(), source }
}

/// The action squashings a policy file may declare.
pub const SQUASHINGS: [&str; 3] = ["tanh-gaussian", "tanh-mean-clipped-gaussian", "clipped-gaussian"];

/// What a policy file says about itself.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyHeader {
    pub format: String,
    pub version: u32,
    pub model: EncoderSpec,
    pub actor_hidden: Vec<usize>,
    /// "sac" or "tqc" (the head that produced it).
    pub algo: String,
    pub observation_len: usize,
    pub action_len: usize,
    /// Simulator profile and observation layout the policy was trained on, when known.
    pub profile: Option<String>,
    pub observation_layout: Option<String>,
    /// How actions map to commands: `tanh-gaussian` (a = tanh(u), the SAC / TQC head),
    /// `tanh-mean-clipped-gaussian` (a = clip(tanh(μ) + σε, −1, 1), the public code's SAC / TQC
    /// head) or `clipped-gaussian` (a = clip(u, −1, 1), PPO's state-independent σ); then
    /// v = (a₀+1)/2·v_max, ω = a₁·ω_max.
    pub action_squashing: String,
    /// The nonlinearity of the actor's hidden layers (files without it: ReLU).
    #[serde(default)]
    pub actor_activation: Activation,
    /// Gradient steps behind these weights.
    pub updates: u64,
    pub weights_version: u64,
    /// For a weight average of several policy files (`legnav model average`, [`crate::average`]):
    /// the gradient steps of each averaged file, ascending; absent for a trained policy.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub averaged_from: Option<Vec<u64>>,
}

/// The most parameters a policy file may describe (the paper's CALF has about 236 k; the
/// largest heads here a few million): a header asking for more is refused before anything is
/// allocated.
pub const MAX_POLICY_PARAMETERS: u128 = 1 << 25;
/// The most policy files one average takes ([`crate::average`]; a run keeps a snapshot per
/// checkpoint, hundreds are plenty, and each is read into memory), and so the longest
/// `averaged_from` a header may hold.
pub const MAX_AVERAGED: usize = 1000;
/// Bounds on the header's plain sizes, checked before the parameter estimate.
const MAX_OBSERVATION_LEN: usize = 1 << 16;
const MAX_ACTIONS: usize = 16;
const MAX_LAYERS: usize = 16;

impl PolicyHeader {
    /// Refuses headers whose sizes no simulator produces or whose network would not fit in
    /// memory, before a tensor is made.
    fn check_sizes(&self, what: &str) -> Result<(), CheckpointError> {
        let refuse = |why: String| Err(CheckpointError::Header(what.into(), why));
        if self.observation_len == 0 || self.observation_len > MAX_OBSERVATION_LEN {
            return refuse(format!(
                "observation_len {} is not in 1..={MAX_OBSERVATION_LEN}",
                self.observation_len
            ));
        }
        if self.action_len == 0 || self.action_len > MAX_ACTIONS {
            return refuse(format!("action_len {} is not in 1..={MAX_ACTIONS}", self.action_len));
        }
        if let Some(from) = &self.averaged_from
            && !(2..=MAX_AVERAGED).contains(&from.len())
        {
            return refuse(format!("averaged_from lists {} policies, not 2..={}", from.len(), MAX_AVERAGED));
        }
        let layers = match &self.model {
            EncoderSpec::Flat => 0,
            EncoderSpec::Calf(c) => c.filters.len().max(c.kernels.len()).max(c.mlp.len()),
            EncoderSpec::Tagd(c) => c.embedding.len().max(c.score.len()).max(c.feature.len()),
        };
        if layers.max(self.actor_hidden.len()) > MAX_LAYERS {
            return refuse(format!("more than {MAX_LAYERS} layers in one network"));
        }
        let features = self.model.feature_len(self.observation_len) as u128;
        let actor = crate::encoder::dense_parameters(
            std::iter::once(features)
                .chain(self.actor_hidden.iter().map(|&w| w as u128))
                .chain([2 * self.action_len as u128]),
        );
        let total = self.model.parameter_bound(self.observation_len).saturating_add(actor);
        if total > MAX_POLICY_PARAMETERS {
            return refuse(format!(
                "the header describes a network of about {total} parameters, more than the limit of \
                 {MAX_POLICY_PARAMETERS}"
            ));
        }
        Ok(())
    }

    fn check(&self, what: &str) -> Result<(), CheckpointError> {
        if self.format != FORMAT {
            return Err(CheckpointError::Header(
                what.into(),
                format!("format `{}`, expected `{FORMAT}`", self.format),
            ));
        }
        if self.version != FORMAT_VERSION {
            return Err(CheckpointError::Version { what: what.into(), found: self.version });
        }
        self.check_sizes(what)?;
        self.model.validate(self.observation_len).map_err(|e| CheckpointError::Header(what.into(), e))?;
        if !SQUASHINGS.contains(&self.action_squashing.as_str()) {
            return Err(CheckpointError::Header(
                what.into(),
                format!("action squashing `{}` is not supported", self.action_squashing),
            ));
        }
        Ok(())
    }
}

pub(crate) struct NamedTensor {
    pub(crate) name: String,
    pub(crate) id: u64,
    pub(crate) shape: Vec<usize>,
    pub(crate) values: Vec<f32>,
}

pub(crate) fn all_finite(tensors: &[NamedTensor]) -> bool {
    tensors.iter().all(|t| t.values.iter().all(|v| v.is_finite()))
}

/// Collects every float parameter with its module path.
pub(crate) struct Collect {
    prefix: String,
    path: Vec<String>,
    out: Vec<NamedTensor>,
}

/// `prefix.a.b.c`: the tensor name of a parameter at module path `[a, b, c]`.
fn tensor_name(prefix: &str, path: &[String]) -> String {
    std::iter::once(prefix).chain(path.iter().map(String::as_str)).collect::<Vec<_>>().join(".")
}

impl ModuleVisitor for Collect {
    fn enter_module(&mut self, name: &str, _container: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _name: &str, _container: &str) {
        self.path.pop();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let t = param.val();
        let shape = t.dims().to_vec();
        let n = shape.iter().product();
        let values = t.into_data().convert::<f32>().try_to_vec::<f32>().unwrap_or_else(|_| vec![f32::NAN; n]);
        self.out.push(NamedTensor {
            name: tensor_name(&self.prefix, &self.path),
            id: param.id.val(),
            shape,
            values,
        });
    }
}

pub(crate) fn collect<M: Module>(module: &M, prefix: &str, out: &mut Vec<NamedTensor>) {
    let mut c = Collect { prefix: prefix.into(), path: Vec::new(), out: Vec::new() };
    module.visit(&mut c);
    out.append(&mut c.out);
}

/// Replaces every float parameter with the stored tensor of the same path, checking shapes,
/// and (for trainer checkpoints) restoring the parameter ids the optimiser states refer to.
pub(crate) struct Load<'a> {
    what: &'a str,
    prefix: String,
    path: Vec<String>,
    file: &'a SafeTensors<'a>,
    ids: Option<&'a BTreeMap<String, u64>>,
    error: Option<CheckpointError>,
}

impl Load<'_> {
    fn tensor<const D: usize>(&self, name: &str, like: &Tensor<D>) -> Result<Tensor<D>, CheckpointError> {
        let view = self
            .file
            .tensor(name)
            .map_err(|_| CheckpointError::Missing { what: self.what.into(), name: name.into() })?;
        let expected = like.dims().to_vec();
        if view.dtype() != Dtype::F32 || view.shape() != expected.as_slice() {
            return Err(CheckpointError::Shape {
                what: self.what.into(),
                name: name.into(),
                expected,
                found: view.shape().to_vec(),
                dtype: format!("{:?}", view.dtype()),
            });
        }
        let values: Vec<f32> = f32_values(&view).collect();
        if values.iter().any(|v| !v.is_finite()) {
            return Err(CheckpointError::NonFinite { what: self.what.into(), name: name.into() });
        }
        let dims: [usize; D] = like.dims();
        Ok(Tensor::<D>::from_data(TensorData::new(values, dims), &like.device()))
    }
}

impl ModuleMapper for Load<'_> {
    fn enter_module(&mut self, name: &str, _container: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _name: &str, _container: &str) {
        self.path.pop();
    }
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        if self.error.is_some() {
            return param;
        }
        let name = tensor_name(&self.prefix, &self.path);
        let current = param.val();
        match self.tensor(&name, &current) {
            Ok(t) => {
                let id = self.ids.and_then(|ids| ids.get(&name)).map_or(param.id, |&v| ParamId::from(v));
                Param::initialized(id, t.set_require_grad(current.is_require_grad()))
            }
            Err(e) => {
                self.error = Some(e);
                param
            }
        }
    }
}

/// The values of an f32 tensor, little-endian as safetensors stores them.
pub(crate) fn f32_values<'a>(view: &'a TensorView<'_>) -> impl Iterator<Item = f32> + 'a {
    view.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
}

pub(crate) fn load<M: Module>(
    module: M,
    prefix: &str,
    file: &SafeTensors<'_>,
    ids: Option<&BTreeMap<String, u64>>,
    what: &str,
) -> Result<M, CheckpointError> {
    let mut l = Load { what, prefix: prefix.into(), path: Vec::new(), file, ids, error: None };
    let m = module.map(&mut l);
    match l.error {
        Some(e) => Err(e),
        None => Ok(m),
    }
}

pub(crate) fn serialise(
    tensors: &[NamedTensor],
    metadata: HashMap<String, String>,
) -> Result<Vec<u8>, String> {
    let bytes: Vec<Vec<u8>> =
        tensors.iter().map(|t| t.values.iter().flat_map(|v| v.to_le_bytes()).collect()).collect();
    let views = tensors
        .iter()
        .zip(&bytes)
        .map(|(t, b)| TensorView::new(Dtype::F32, t.shape.clone(), b).map(|v| (t.name.clone(), v)))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| e.to_string())?;
    safetensors::serialize(views, Some(metadata)).map_err(|e| e.to_string())
}

pub(crate) fn parse<'a>(bytes: &'a [u8], what: &str) -> Result<(SafeTensors<'a>, String), CheckpointError> {
    let file = SafeTensors::deserialize(bytes).map_err(|e| CheckpointError::Safetensors(what.into(), e))?;
    let (_, metadata) =
        SafeTensors::read_metadata(bytes).map_err(|e| CheckpointError::Safetensors(what.into(), e))?;
    let header = metadata
        .metadata()
        .as_ref()
        .and_then(|m| m.get(HEADER_KEY))
        .cloned()
        .ok_or_else(|| CheckpointError::NoHeader(what.into()))?;
    Ok((file, header))
}

impl OffPolicy {
    pub(crate) fn policy_header(&self, weights_version: u64, profile: Option<&str>) -> PolicyHeader {
        PolicyHeader {
            format: FORMAT.into(),
            version: FORMAT_VERSION,
            model: self.cfg.encoder.clone(),
            actor_hidden: self.cfg.actor_hidden.clone(),
            algo: self.cfg.critic.algo_name().into(),
            observation_len: self.observation_len(),
            action_len: self.action_len(),
            profile: profile.map(str::to_string),
            observation_layout: None,
            action_squashing: self.nets.actor.head().squashing_name().into(),
            actor_activation: Activation::Relu,
            updates: self.updates,
            weights_version,
            averaged_from: None,
        }
    }

    /// A warm start: takes the encoder and the actor of a policy file (`bytes`, read from
    /// `what`), whose header must describe this learner's networks for the simulator profile
    /// `profile`; the target encoder copies the loaded encoder, and a frozen copy of the loaded
    /// actor stays as π₀ of `init_policy_kl_weight`. The critics, the optimisers and
    /// α stay as built (so `critic_warmup_updates` should give the critics time to learn the
    /// loaded policy's values first). On an error nothing of the learner has changed.
    pub fn warm_start(
        &mut self,
        bytes: &[u8],
        what: &str,
        profile: &str,
    ) -> Result<PolicyHeader, CheckpointError> {
        let header = read_policy_header(bytes, what)?;
        let ours = self.policy_header(0, Some(profile));
        let differs = |field: &str, file: String, learner: String| {
            Err(CheckpointError::Mismatch(
                what.into(),
                format!(
                    "its {field} is {file}, the learner's config has {learner}: it cannot start this run"
                ),
            ))
        };
        if header.model != ours.model {
            return differs("encoder", format!("{:?}", header.model), format!("{:?}", ours.model));
        }
        if header.actor_hidden != ours.actor_hidden {
            return differs(
                "actor_hidden",
                format!("{:?}", header.actor_hidden),
                format!("{:?}", ours.actor_hidden),
            );
        }
        if (header.observation_len, header.action_len) != (ours.observation_len, ours.action_len) {
            return differs(
                "observation and action length",
                format!("{} and {}", header.observation_len, header.action_len),
                format!("{} and {}", ours.observation_len, ours.action_len),
            );
        }
        if header.action_squashing != ours.action_squashing {
            return differs("action squashing", header.action_squashing.clone(), ours.action_squashing);
        }
        if header.actor_activation != ours.actor_activation {
            return differs(
                "actor activation",
                format!("{:?}", header.actor_activation),
                format!("{:?}", ours.actor_activation),
            );
        }
        if let Some(trained_on) = &header.profile
            && trained_on != profile
        {
            return differs("simulator profile", trained_on.clone(), profile.into());
        }
        let (file, _) = parse(bytes, what)?;
        let encoder = load(self.nets.encoder.clone(), "encoder", &file, None, what)?;
        let actor = load(self.nets.actor.clone(), "actor", &file, None, what)?;
        self.nets.target_encoder = encoder.valid();
        self.nets.encoder = encoder;
        self.nets.init_actor = Some(actor.valid());
        self.nets.actor = actor;
        self.acting = None;
        Ok(header)
    }

    /// The current policy as a policy file (also the weights blob the learner broadcasts).
    pub fn policy_bytes(&self, weights_version: u64, profile: Option<&str>) -> Result<Vec<u8>, String> {
        policy_file_bytes(&self.policy_header(weights_version, profile), &self.nets.encoder, &self.nets.actor)
    }
}

/// A policy file of an encoder and an actor head under `header`.
pub(crate) fn policy_file_bytes<A: Module>(
    header: &PolicyHeader,
    encoder: &Encoder,
    actor: &A,
) -> Result<Vec<u8>, String> {
    let mut tensors = Vec::new();
    collect(encoder, "encoder", &mut tensors);
    collect(actor, "actor", &mut tensors);
    let json = serde_json::to_string(header).map_err(|e| e.to_string())?;
    serialise(&tensors, HashMap::from([(HEADER_KEY.to_string(), json)]))
}

/// Reads a policy file's header without building the model.
pub fn read_policy_header(bytes: &[u8], what: &str) -> Result<PolicyHeader, CheckpointError> {
    let (_, header) = parse(bytes, what)?;
    let header: PolicyHeader =
        serde_json::from_str(&header).map_err(|e| CheckpointError::Header(what.into(), e.to_string()))?;
    header.check(what)?;
    Ok(header)
}

/// Builds the inference policy of a policy file on the CPU device.
pub fn load_policy(bytes: &[u8], what: &str) -> Result<(PolicyHeader, Policy), CheckpointError> {
    let header = read_policy_header(bytes, what)?;
    let (file, _) = parse(bytes, what)?;
    let device = crate::cpu_device();
    let features = header.model.feature_len(header.observation_len);
    let encoder = Encoder::new(&header.model, &device);
    let probe = encoder.forward(Tensor::<2>::zeros([1, header.observation_len], &device));
    let encoder = load(encoder, "encoder", &file, None, what)?;
    let (hidden, actions) = (&header.actor_hidden, header.action_len);
    let head = if header.action_squashing == "clipped-gaussian" {
        let actor =
            GaussianActor::new(features, hidden, header.actor_activation, actions, 0.0, false, &device);
        let _ = actor.distribution(probe);
        PolicyHead::Clipped(load(actor, "actor", &file, None, what)?)
    } else {
        let head = if header.action_squashing == ActionHead::TanhMeanClipped.squashing_name() {
            ActionHead::TanhMeanClipped
        } else {
            ActionHead::TanhGaussian
        };
        let actor = Actor::with_head(features, hidden, actions, head, &device);
        let _ = actor.distribution(probe);
        PolicyHead::Squashed(load(actor, "actor", &file, None, what)?)
    };
    let policy = Policy::with_head(encoder, head, header.observation_len, actions, device);
    Ok((header, policy))
}

pub fn load_policy_file(path: &Path) -> Result<(PolicyHeader, Policy), CheckpointError> {
    let bytes = read_policy_bytes(path)?;
    load_policy(&bytes, &path.display().to_string())
}

/// The largest policy file read: the most parameters a header may describe, as f32, and room
/// for the header.
pub const MAX_POLICY_FILE_BYTES: u64 = (MAX_POLICY_PARAMETERS as u64) * 4 + (1 << 20);

/// A policy file's bytes, refused (naming the file) when it is larger than any policy file can
/// be, before it is read into memory.
pub fn read_policy_bytes(path: &Path) -> Result<Vec<u8>, CheckpointError> {
    let len = std::fs::metadata(path).map_err(io(path))?.len();
    if len > MAX_POLICY_FILE_BYTES {
        return Err(CheckpointError::Header(
            path.display().to_string(),
            format!(
                "{len} bytes, more than a policy file of at most {MAX_POLICY_PARAMETERS} parameters can be"
            ),
        ));
    }
    std::fs::read(path).map_err(io(path))
}
