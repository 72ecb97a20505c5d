//! One checkpoint format for every policy, and trainer checkpoints that resume exactly.
//!
//! - A **policy file** is a safetensors file: the encoder's and the actor's tensors by module
//!   path (`encoder.calf.convs.0.weight`, `actor.mean.bias`, …) and a JSON [`PolicyHeader`] in
//!   the metadata under `legnav`. It is all an actor, an evaluator or a robot needs, and it is
//!   what the learner broadcasts as weights.
//! - A **trainer checkpoint** is a directory: `policy.safetensors`, `networks.safetensors`
//!   (every network, targets included, with burn's parameter ids so the optimiser states
//!   attach again), one burnpack file per Adam state, and `state.postcard` (configuration,
//!   counters, generator states, replay buffer). It is written into a sibling directory,
//!   flushed to the disk and swapped into place atomically ([`crate::durable`]), so a complete
//!   checkpoint is in place at every moment; loading one first puts a crashed swap back in order.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::optim::OptimizerRecord;
use burn::prelude::*;
use safetensors::{Dtype, SafeTensors, tensor::TensorView};
use serde::{Deserialize, Serialize};

use crate::acting::{Policy, PolicyHead};
use crate::encoder::{Encoder, EncoderSpec};
use crate::nets::{ActionHead, Activation, Actor, GaussianActor};
use crate::offpolicy::{OffPolicy, OffPolicyConfig};

pub const FORMAT: &str = "legnav-checkpoint";
pub const FORMAT_VERSION: u32 = 1;
const HEADER_KEY: &str = "legnav";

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
}

/// The most parameters a policy file may describe (the paper's CALF has about 236 k; the
/// largest heads here a few million): a header asking for more is refused before anything is
/// allocated.
pub const MAX_POLICY_PARAMETERS: u128 = 1 << 25;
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

struct NamedTensor {
    name: String,
    id: u64,
    shape: Vec<usize>,
    values: Vec<f32>,
}

fn all_finite(tensors: &[NamedTensor]) -> bool {
    tensors.iter().all(|t| t.values.iter().all(|v| v.is_finite()))
}

/// Collects every float parameter with its module path.
struct Collect {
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

fn collect<M: Module>(module: &M, prefix: &str, out: &mut Vec<NamedTensor>) {
    let mut c = Collect { prefix: prefix.into(), path: Vec::new(), out: Vec::new() };
    module.visit(&mut c);
    out.append(&mut c.out);
}

/// Replaces every float parameter with the stored tensor of the same path, checking shapes,
/// and (for trainer checkpoints) restoring the parameter ids the optimiser states refer to.
struct Load<'a> {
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
        let values: Vec<f32> =
            view.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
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

fn load<M: Module>(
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

fn serialise(tensors: &[NamedTensor], metadata: HashMap<String, String>) -> Result<Vec<u8>, String> {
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

fn parse<'a>(bytes: &'a [u8], what: &str) -> Result<(SafeTensors<'a>, String), CheckpointError> {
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

fn write_optimiser(
    optimiser: &burn::optim::ModuleOptimizer,
    path: &Path,
    what: &str,
) -> Result<(), CheckpointError> {
    let bytes = optimiser
        .to_record()
        .into_bytes()
        .map_err(|e| CheckpointError::State(what.into(), format!("{e:?}")))?;
    std::fs::write(path, &bytes[..]).map_err(io(path))
}

/// Gives the configured optimiser in `slot` (its ε) the moments saved at `path`.
fn read_optimiser(slot: &mut burn::optim::ModuleOptimizer, path: &Path) -> Result<(), CheckpointError> {
    let bytes = std::fs::read(path).map_err(io(path))?;
    let record = OptimizerRecord::from_bytes(burn::tensor::Bytes::from_bytes_vec(bytes))
        .map_err(|e| CheckpointError::State(path.display().to_string(), format!("{e:?}")))?;
    let configured = std::mem::replace(slot, burn::optim::AdamConfig::new().init());
    *slot = configured.load_record(record);
    Ok(())
}

/// What a PPO trainer checkpoint holds besides its tensors and Adam state.
#[derive(Serialize, Deserialize)]
struct PpoState {
    format_version: u32,
    config_json: String,
    observation_len: usize,
    action_len: usize,
    updates: u64,
    grad_steps: u64,
    env_steps: usize,
    episodes: usize,
    recent_returns: Vec<f32>,
    rng: rand_pcg::Pcg64Mcg,
    resumes: u32,
    param_ids: BTreeMap<String, u64>,
}

impl crate::ppo::Ppo {
    /// Writes a PPO trainer checkpoint to `dir` (atomically replacing any previous one): the
    /// policy file, every parameter with its id, the Adam state and the counters and
    /// generator. Taken between rollouts, it resumes exactly (fresh episodes aside).
    pub fn save_trainer(&self, dir: &Path, profile: Option<&str>) -> Result<(), CheckpointError> {
        let what = dir.display().to_string();
        let fail = |e: String| CheckpointError::State(what.clone(), e);
        crate::durable::replace_dir(dir, |tmp| {
            let policy = self.policy_bytes(self.updates(), profile).map_err(fail)?;
            std::fs::write(tmp.join("policy.safetensors"), policy).map_err(io(tmp))?;
            let mut tensors = Vec::new();
            collect(&self.model, "model", &mut tensors);
            let param_ids = tensors.iter().map(|t| (t.name.clone(), t.id)).collect();
            std::fs::write(
                tmp.join("networks.safetensors"),
                serialise(&tensors, HashMap::new()).map_err(fail)?,
            )
            .map_err(io(tmp))?;
            write_optimiser(&self.optimiser, &tmp.join("optim-model.bpk"), &what)?;
            let state = PpoState {
                format_version: FORMAT_VERSION,
                config_json: serde_json::to_string(self.config()).map_err(|e| fail(e.to_string()))?,
                observation_len: self.obs_len,
                action_len: self.action_len,
                updates: self.updates,
                grad_steps: self.grad_steps,
                env_steps: self.env_steps,
                episodes: self.episodes,
                recent_returns: self.recent_returns.iter().copied().collect(),
                rng: self.rng.clone(),
                resumes: self.resumes,
                param_ids,
            };
            let bytes = postcard::to_stdvec(&state).map_err(|e| fail(e.to_string()))?;
            std::fs::write(tmp.join("state.postcard"), bytes).map_err(io(tmp))
        })
    }

    /// Restores a PPO trainer from [`Ppo::save_trainer`]'s directory; its `resumes` counts up.
    pub fn load_trainer(dir: &Path) -> Result<Self, CheckpointError> {
        recover_before_loading(dir)?;
        let what = dir.display().to_string();
        let state_path = dir.join("state.postcard");
        let bytes = std::fs::read(&state_path).map_err(io(&state_path))?;
        let state: PpoState =
            postcard::from_bytes(&bytes).map_err(|e| CheckpointError::State(what.clone(), e.to_string()))?;
        if state.format_version != FORMAT_VERSION {
            return Err(CheckpointError::Version { what, found: state.format_version });
        }
        let config: crate::ppo::PpoConfig = serde_json::from_str(&state.config_json)
            .map_err(|e| CheckpointError::State(what.clone(), format!("config: {e}")))?;
        let mut ppo = Self::new(config, state.observation_len, state.action_len, 0)
            .map_err(|e| CheckpointError::Mismatch(what.clone(), e))?;
        let nets_path = dir.join("networks.safetensors");
        let bytes = std::fs::read(&nets_path).map_err(io(&nets_path))?;
        let file =
            SafeTensors::deserialize(&bytes).map_err(|e| CheckpointError::Safetensors(what.clone(), e))?;
        ppo.model = load(ppo.model.clone(), "model", &file, Some(&state.param_ids), &what)?;
        read_optimiser(&mut ppo.optimiser, &dir.join("optim-model.bpk"))?;
        ppo.rng = state.rng;
        ppo.updates = state.updates;
        ppo.grad_steps = state.grad_steps;
        ppo.env_steps = state.env_steps;
        ppo.episodes = state.episodes;
        ppo.recent_returns = state.recent_returns.into_iter().collect();
        ppo.resumes = state.resumes + 1;
        Ok(ppo)
    }
}

impl OffPolicy {
    fn policy_header(&self, weights_version: u64, profile: Option<&str>) -> PolicyHeader {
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
        }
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
    let bytes = std::fs::read(path).map_err(io(path))?;
    load_policy(&bytes, &path.display().to_string())
}

pub use crate::durable::write_atomically;

/// Whether `dir` holds a trainer checkpoint, once a crashed swap next to it is put back in
/// order ([`crate::durable::recover`], each step logged).
pub fn checkpoint_present(dir: &Path) -> Result<bool, CheckpointError> {
    recover_before_loading(dir)?;
    Ok(dir.join("state.postcard").is_file())
}

fn recover_before_loading(dir: &Path) -> Result<(), CheckpointError> {
    for done in crate::durable::recover(dir)? {
        tracing::warn!(checkpoint = %dir.display(), "{done}");
    }
    Ok(())
}

/// What a trainer checkpoint adds to the networks, serialised with postcard.
#[derive(Serialize, Deserialize)]
pub struct TrainerState<S> {
    pub format_version: u32,
    /// JSON: the config has internally tagged enums, which postcard cannot read back.
    pub config_json: String,
    pub observation_len: usize,
    pub action_len: usize,
    pub updates: u64,
    pub learner_rng: rand_pcg::Pcg64Mcg,
    pub param_ids: BTreeMap<String, u64>,
    /// The driver's own state (replay buffer, counters, generators), opaque here.
    pub extra: S,
}

impl OffPolicy {
    /// Whether every parameter of every network (encoders, actor, critics, their targets and
    /// log α) is finite: the learner publishes and checkpoints only networks that are.
    pub fn parameters_finite(&self) -> bool {
        all_finite(&self.all_tensors())
    }

    fn all_tensors(&self) -> Vec<NamedTensor> {
        let mut t = Vec::new();
        collect(&self.nets.encoder, "encoder", &mut t);
        collect(&self.nets.target_encoder, "target_encoder", &mut t);
        collect(&self.nets.actor, "actor", &mut t);
        collect(&self.nets.critics, "critics", &mut t);
        collect(&self.nets.targets, "targets", &mut t);
        collect(&self.nets.log_alpha, "log_alpha", &mut t);
        t
    }

    /// Every Adam state with the file stem it is saved under.
    fn optimisers_mut(&mut self) -> [(&'static str, &mut burn::optim::ModuleOptimizer); 4] {
        let o = &mut self.optimisers;
        [
            ("actor", &mut o.actor),
            ("critic", &mut o.critic),
            ("encoder", &mut o.encoder),
            ("alpha", &mut o.alpha),
        ]
    }

    fn optimisers(&self) -> [(&'static str, &burn::optim::ModuleOptimizer); 4] {
        let o = &self.optimisers;
        [("actor", &o.actor), ("critic", &o.critic), ("encoder", &o.encoder), ("alpha", &o.alpha)]
    }

    /// Writes a trainer checkpoint to `dir` (replacing any previous one there atomically);
    /// `extra` is the driving loop's state.
    pub fn save_trainer<S: Serialize>(
        &self,
        dir: &Path,
        extra: &S,
        weights_version: u64,
        profile: Option<&str>,
    ) -> Result<(), CheckpointError> {
        // One read of every parameter: checked, then written.
        let tensors = self.all_tensors();
        if !all_finite(&tensors) {
            return Err(CheckpointError::NonFiniteNetworks);
        }
        let what = dir.display().to_string();
        let fail = |e: String| CheckpointError::State(what.clone(), e);
        crate::durable::replace_dir(dir, |tmp| {
            let policy = self.policy_bytes(weights_version, profile).map_err(fail)?;
            std::fs::write(tmp.join("policy.safetensors"), policy).map_err(io(tmp))?;
            let param_ids: BTreeMap<String, u64> = tensors.iter().map(|t| (t.name.clone(), t.id)).collect();
            let header = serde_json::to_string(&self.policy_header(weights_version, profile))
                .map_err(|e| fail(e.to_string()))?;
            let nets =
                serialise(&tensors, HashMap::from([(HEADER_KEY.to_string(), header)])).map_err(fail)?;
            std::fs::write(tmp.join("networks.safetensors"), nets).map_err(io(tmp))?;
            for (name, optimiser) in self.optimisers() {
                write_optimiser(optimiser, &tmp.join(format!("optim-{name}.bpk")), &what)?;
            }
            let state = TrainerState {
                format_version: FORMAT_VERSION,
                config_json: serde_json::to_string(&self.cfg).map_err(|e| fail(e.to_string()))?,
                observation_len: self.observation_len(),
                action_len: self.action_len(),
                updates: self.updates,
                learner_rng: self.rng.clone(),
                param_ids,
                extra,
            };
            let bytes = postcard::to_stdvec(&state).map_err(|e| fail(e.to_string()))?;
            std::fs::write(tmp.join("state.postcard"), bytes).map_err(io(tmp))
        })
    }

    /// Restores a learner and the driver's state from a trainer checkpoint, on the CPU device.
    pub fn load_trainer<S: serde::de::DeserializeOwned>(dir: &Path) -> Result<(Self, S), CheckpointError> {
        Self::load_trainer_on(dir, crate::cpu_device())
    }

    /// The same onto `device`: the checkpoint holds plain little-endian tensors, so a run may
    /// resume on another backend than the one that wrote it.
    pub fn load_trainer_on<S: serde::de::DeserializeOwned>(
        dir: &Path,
        device: burn::prelude::Device,
    ) -> Result<(Self, S), CheckpointError> {
        recover_before_loading(dir)?;
        let what = dir.display().to_string();
        let state_path = dir.join("state.postcard");
        let bytes = std::fs::read(&state_path).map_err(io(&state_path))?;
        let state: TrainerState<S> =
            postcard::from_bytes(&bytes).map_err(|e| CheckpointError::State(what.clone(), e.to_string()))?;
        if state.format_version != FORMAT_VERSION {
            return Err(CheckpointError::Version { what, found: state.format_version });
        }
        let config: OffPolicyConfig = serde_json::from_str(&state.config_json)
            .map_err(|e| CheckpointError::State(what.clone(), format!("config: {e}")))?;
        let mut learner = OffPolicy::new_on(config, state.observation_len, state.action_len, 0, device)
            .map_err(|e| CheckpointError::Mismatch(what.clone(), e))?;
        let nets_path = dir.join("networks.safetensors");
        let bytes = std::fs::read(&nets_path).map_err(io(&nets_path))?;
        let (file, _) = parse(&bytes, &what)?;
        let ids = Some(&state.param_ids);
        let nets = &mut learner.nets;
        nets.encoder = load(nets.encoder.clone(), "encoder", &file, ids, &what)?;
        nets.target_encoder = load(nets.target_encoder.clone(), "target_encoder", &file, ids, &what)?;
        nets.actor = load(nets.actor.clone(), "actor", &file, ids, &what)?;
        nets.critics = load(nets.critics.clone(), "critics", &file, ids, &what)?;
        nets.targets = load(nets.targets.clone(), "targets", &file, ids, &what)?;
        nets.log_alpha = load(nets.log_alpha.clone(), "log_alpha", &file, ids, &what)?;
        for (name, slot) in learner.optimisers_mut() {
            read_optimiser(slot, &dir.join(format!("optim-{name}.bpk")))?;
        }
        learner.rng = state.learner_rng;
        learner.updates = state.updates;
        Ok((learner, state.extra))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::acting::ActMode;
    use crate::calf::CalfConfig;
    use rand::SeedableRng;
    use rand_pcg::Pcg64Mcg;

    fn small_calf_learner(seed: u64) -> OffPolicy {
        let calf = CalfConfig { mlp: vec![32, 16], token: 8, heads: 2, ..CalfConfig::paper(24, 3, 5) };
        let cfg =
            OffPolicyConfig { critic_hidden: vec![16], batch_size: 8, ..OffPolicyConfig::calf_sac(calf) };
        OffPolicy::new(cfg, 77, 2, seed).unwrap()
    }

    /// Where the crash-injection child writes its checkpoint.
    const CHILD_DIR_ENV: &str = "LEGNAV_TEST_CRASH_CHECKPOINT_DIR";

    /// The child of `a_crash_at_every_step_of_the_swap_keeps_a_complete_checkpoint`: saves a
    /// checkpoint at update 2 over the one there, under the crash variable it was given.
    #[test]
    #[ignore = "a child process of the crash-injection test"]
    fn crash_injection_child() {
        let Some(dir) = std::env::var_os(CHILD_DIR_ENV) else { return };
        let mut learner = small_calf_learner(2);
        learner.updates = 2;
        learner.save_trainer(Path::new(&dir), &(), 2, None).unwrap();
    }

    /// A real process, killed (abort: no destructor, no flush) right after each step of the
    /// swap, on the atomic-exchange path and on the two-rename fallback: the checkpoint then
    /// loads, complete, as the old one (update 1) before the swap and the new one (update 2)
    /// after it, and nothing but the checkpoint is left next to it.
    #[test]
    fn a_crash_at_every_step_of_the_swap_keeps_a_complete_checkpoint() {
        use crate::durable::{CRASH_AFTER_ENV, SWAP_STEPS};
        let exe = std::env::current_exe().unwrap();
        let mut crashes = 0;
        for exchange in [true, false] {
            for step in SWAP_STEPS {
                let parent = tempfile::tempdir().unwrap();
                let dir = parent.path().join("checkpoint");
                let mut first = small_calf_learner(1);
                first.updates = 1;
                first.save_trainer(&dir, &(), 1, None).unwrap();
                let mut child = std::process::Command::new(&exe);
                child
                    .args(["--exact", "checkpoint::tests::crash_injection_child", "--ignored", "--quiet"])
                    .env(CRASH_AFTER_ENV, step)
                    .env(CHILD_DIR_ENV, &dir)
                    .stdout(std::process::Stdio::null())
                    .stderr(std::process::Stdio::null());
                if !exchange {
                    child.env("LEGNAV_CHECKPOINT_NO_EXCHANGE", "1");
                }
                let status = child.status().unwrap();
                let crashed = !status.success();
                crashes += usize::from(crashed);
                let swapped = !crashed || !matches!(step, "written" | "synced" | "aside");
                let (loaded, ()) = OffPolicy::load_trainer(&dir)
                    .unwrap_or_else(|e| panic!("exchange {exchange}, crash after {step}: {e}"));
                assert_eq!(
                    loaded.updates(),
                    if swapped { 2 } else { 1 },
                    "exchange {exchange}, crash after {step} (crashed: {crashed})"
                );
                let left: Vec<_> = std::fs::read_dir(parent.path())
                    .unwrap()
                    .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                    .collect();
                assert_eq!(left, ["checkpoint"], "exchange {exchange}, crash after {step}");
            }
        }
        // The fallback has 6 steps to crash after, the atomic path 5 (or 6 where the
        // filesystem cannot exchange and it falls back).
        assert!(crashes >= 11, "only {crashes} crashes happened");
    }

    fn obs(rows: usize) -> Vec<f32> {
        (0..rows * 77).map(|i| ((i * 37) % 101) as f32 / 101.0).collect()
    }

    #[test]
    fn policy_file_round_trips_exactly() {
        let mut learner = small_calf_learner(1);
        let bytes = learner.policy_bytes(7, Some("paper")).unwrap();
        let (header, loaded) = load_policy(&bytes, "mem").unwrap();
        assert_eq!(header.algo, "sac");
        assert_eq!(header.weights_version, 7);
        assert_eq!(header.profile.as_deref(), Some("paper"));
        let mut rng = Pcg64Mcg::seed_from_u64(0);
        let x = obs(5);
        let a = learner.policy().act(&x, 5, ActMode::Deterministic, &mut rng);
        let b = loaded.act(&x, 5, ActMode::Deterministic, &mut rng);
        assert_eq!(a, b);
        // The tensor names are module paths a reader in another language can use.
        let (file, _) = parse(&bytes, "mem").unwrap();
        let names = file.names();
        assert!(names.contains(&"encoder.calf.convs.0.weight"), "{names:?}");
        assert!(names.contains(&"actor.mean.weight"), "{names:?}");
    }

    /// The public code's head (tanh inside the mean, clipped sample) is written into the header
    /// and rebuilt on load: stochastic actions with the same noise agree bit for bit.
    #[test]
    fn the_clipped_tanh_mean_head_round_trips() {
        let calf = CalfConfig { mlp: vec![32, 16], token: 8, heads: 2, ..CalfConfig::paper(24, 3, 5) };
        let cfg = OffPolicyConfig {
            critic_hidden: vec![16],
            action_head: Some(ActionHead::TanhMeanClipped),
            ..OffPolicyConfig::calf_sac(calf)
        };
        let mut learner = OffPolicy::new(cfg, 77, 2, 3).unwrap();
        let bytes = learner.policy_bytes(1, Some("legnav-sim")).unwrap();
        let (header, loaded) = load_policy(&bytes, "mem").unwrap();
        assert_eq!(header.action_squashing, "tanh-mean-clipped-gaussian");
        let x = obs(5);
        let a = learner.policy().act(&x, 5, ActMode::Stochastic, &mut Pcg64Mcg::seed_from_u64(4));
        let b = loaded.act(&x, 5, ActMode::Stochastic, &mut Pcg64Mcg::seed_from_u64(4));
        assert_eq!(a, b);
        assert!(a.iter().all(|v| (-1.0..=1.0).contains(v)));
    }

    #[test]
    fn bad_policy_files_are_named_errors() {
        let mut learner = small_calf_learner(2);
        let bytes = learner.policy_bytes(0, None).unwrap();
        let err = |b: &[u8]| load_policy(b, "p.safetensors").err().map(|e| e.to_string()).unwrap_or_default();
        let half = err(&bytes[..bytes.len() / 2]);
        assert!(half.contains("not a safetensors file"), "{half}");
        assert!(err(b"hello").contains("not a safetensors file"));
        // A safetensors file from elsewhere (no header).
        let one = NamedTensor { name: "w".into(), id: 0, shape: vec![2], values: vec![1.0, 2.0] };
        let foreign = serialise(&[one], HashMap::new()).unwrap();
        assert!(err(&foreign).contains("no LegNav header"), "{}", err(&foreign));
        // A header describing a different network: the first tensor that disagrees is named.
        let (_, header) = parse(&bytes, "mem").unwrap();
        let mut h: PolicyHeader = serde_json::from_str(&header).unwrap();
        let mut tensors = Vec::new();
        collect(&learner.nets.encoder, "encoder", &mut tensors);
        collect(&learner.nets.actor, "actor", &mut tensors);
        if let EncoderSpec::Calf(c) = &mut h.model {
            c.mlp = vec![32, 12];
        }
        let wrong =
            serialise(&tensors, HashMap::from([(HEADER_KEY.into(), serde_json::to_string(&h).unwrap())]));
        let e = err(&wrong.unwrap());
        assert!(e.contains("fusion") && e.contains("shape"), "{e}");
        h.version = 99;
        let future =
            serialise(&tensors, HashMap::from([(HEADER_KEY.into(), serde_json::to_string(&h).unwrap())]));
        assert!(err(&future.unwrap()).contains("format version 99"));
        // NaN weights are refused.
        tensors[0].values[0] = f32::NAN;
        let h = learner.policy_header(0, None);
        let nan =
            serialise(&tensors, HashMap::from([(HEADER_KEY.into(), serde_json::to_string(&h).unwrap())]));
        assert!(err(&nan.unwrap()).contains("non-finite"));
        let _ = learner.policy();
    }

    /// A header asking for a 3·10⁹-wide layer (or any network beyond the limit) is refused
    /// before anything is allocated; it once made `legnav eval` take all 24 GiB.
    #[test]
    fn oversized_headers_are_refused_before_allocating() {
        let learner = small_calf_learner(5);
        let mut tensors = Vec::new();
        collect(&learner.nets.encoder, "encoder", &mut tensors);
        let with = |edit: &dyn Fn(&mut PolicyHeader)| {
            let mut h = learner.policy_header(0, None);
            edit(&mut h);
            let bytes =
                serialise(&tensors, HashMap::from([(HEADER_KEY.into(), serde_json::to_string(&h).unwrap())]))
                    .unwrap();
            load_policy(&bytes, "big.safetensors").err().map(|e| e.to_string()).unwrap_or_default()
        };
        let set_mlp = |h: &mut PolicyHeader| {
            if let EncoderSpec::Calf(c) = &mut h.model {
                c.mlp = vec![3_000_000_000, 128];
            }
        };
        let e = with(&set_mlp);
        assert!(e.contains("big.safetensors") && e.contains("more than the limit"), "{e}");
        let e = with(&|h| h.actor_hidden = vec![1 << 40]);
        assert!(e.contains("more than the limit"), "{e}");
        let e = with(&|h| h.actor_hidden = vec![8; 40]);
        assert!(e.contains("layers"), "{e}");
        let e = with(&|h| h.observation_len = usize::MAX);
        assert!(e.contains("observation_len"), "{e}");
        let e = with(&|h| h.action_len = 0);
        assert!(e.contains("action_len"), "{e}");
        // The paper's CALF with its SAC head is far inside the limit.
        let calf = EncoderSpec::Calf(CalfConfig::paper(216, 3, 14));
        assert!(calf.parameter_bound(662) < MAX_POLICY_PARAMETERS / 32);
    }

    #[test]
    fn failed_trainer_save_keeps_the_previous_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("ckpt");
        let learner = small_calf_learner(3);
        learner.save_trainer(&target, &1u32, 0, None).unwrap();
        let (_, extra): (OffPolicy, u32) = OffPolicy::load_trainer(&target).unwrap();
        assert_eq!(extra, 1);
        // A corrupt state file is an error naming the directory, not a panic.
        std::fs::write(target.join("state.postcard"), b"\x01\x02").unwrap();
        let e = OffPolicy::load_trainer::<u32>(&target).err().unwrap().to_string();
        assert!(e.contains("ckpt") && (e.contains("corrupt") || e.contains("version")), "{e}");
        // Saving again replaces it whole.
        learner.save_trainer(&target, &2u32, 0, None).unwrap();
        let (_, extra): (OffPolicy, u32) = OffPolicy::load_trainer(&target).unwrap();
        assert_eq!(extra, 2);
        let leftovers: Vec<_> =
            std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(leftovers.len(), 1, "temporary directories are cleaned up: {leftovers:?}");
    }

    /// A trainer moved to LibTorch through its checkpoint computes the updates flex computes
    /// (up to the kernels' summation order), and a LibTorch trainer resumes on flex.
    #[cfg(feature = "tch")]
    #[test]
    fn a_trainer_moves_between_flex_and_libtorch() {
        use crate::replay::Batch;
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("ckpt");
        let mut flex = small_calf_learner(4);
        flex.save_trainer(&target, &0u32, 0, None).unwrap();
        let device = crate::device::ComputeDevice::Libtorch.device().unwrap();
        let (mut torch, _): (OffPolicy, u32) = OffPolicy::load_trainer_on(&target, device).unwrap();
        let mut rng = Pcg64Mcg::seed_from_u64(8);
        let mut values =
            |n: usize| (0..n).map(|_| rand::RngExt::random_range(&mut rng, -1.0f32..1.0)).collect::<Vec<_>>();
        let batch = Batch {
            size: 8,
            obs: values(8 * 77),
            next_obs: values(8 * 77),
            actions: values(16),
            rewards: values(8),
            terminated: vec![0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0],
        };
        let close = |a: f32, b: f32| (a - b).abs() <= 1e-4 * (1.0 + a.abs().max(b.abs()));
        for step in 0..3 {
            let (a, b) = (flex.update(&batch), torch.update(&batch));
            for (name, x, y) in
                [("critic", a.critic, b.critic), ("actor", a.actor, b.actor), ("alpha", a.alpha, b.alpha)]
            {
                assert!(close(x, y), "update {step}: {name} loss flex {x} libtorch {y}");
            }
        }
        let x = obs(6);
        let act = |l: &mut OffPolicy| {
            l.policy().act(&x, 6, ActMode::Deterministic, &mut Pcg64Mcg::seed_from_u64(0))
        };
        let (on_flex, on_torch) = (act(&mut flex), act(&mut torch));
        assert!(on_flex.iter().zip(&on_torch).all(|(a, b)| close(*a, *b)), "{on_flex:?} vs {on_torch:?}");
        // Back to flex: the weights bit for bit what the LibTorch trainer had.
        torch.save_trainer(&target, &1u32, torch.updates(), None).unwrap();
        let (back, extra): (OffPolicy, u32) = OffPolicy::load_trainer(&target).unwrap();
        assert_eq!((extra, back.updates()), (1, 3));
        assert_eq!(back.policy_bytes(0, None).unwrap(), torch.policy_bytes(0, None).unwrap());
    }
}
