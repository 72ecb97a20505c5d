//! Trainer checkpoints that resume exactly. A **trainer checkpoint** is a directory: `policy.safetensors`, `networks.safetensors`
//!   (every network, targets included, a warm start's π₀ too, with burn's parameter ids so the optimiser states
//!   attach again), one burnpack file per Adam state, and `state.postcard` (configuration,
//!   counters, generator states, replay buffer). It is written into a sibling directory,
//!   flushed to the disk and swapped into place atomically ([`crate::durable`]), so a complete
//!   checkpoint is in place at every moment; loading one first puts a crashed swap back in order.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use burn::module::Module;
use burn::optim::OptimizerRecord;
use safetensors::SafeTensors;
use serde::{Deserialize, Serialize};

use crate::offpolicy::{OffPolicy, OffPolicyConfig};
use crate::policy_file::{
    CheckpointError, FORMAT_VERSION, HEADER_KEY, NamedTensor, all_finite, collect, io, load, parse, serialise,
};

/// The tensor prefix of a warm-started run's π₀ in `networks.safetensors`.
const INIT_ACTOR: &str = "init_actor";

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
            std::fs::write(tmp.join(crate::run_dir::RunDir::POLICY_FILE), policy).map_err(io(tmp))?;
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
        if let Some(init_actor) = &self.nets.init_actor {
            collect(init_actor, INIT_ACTOR, &mut t);
        }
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
            std::fs::write(tmp.join(crate::run_dir::RunDir::POLICY_FILE), policy).map_err(io(tmp))?;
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

    /// [`OffPolicy::load_trainer_on`] under the run's learner settings of now (`config`, from
    /// its `config.toml`): the settings read at every update come from it
    /// ([`OffPolicy::retune`], each change logged); a change to any other is refused. How both
    /// the service's learner and the single-process trainer resume.
    pub fn load_trainer_under<S: serde::de::DeserializeOwned>(
        dir: &Path,
        device: burn::prelude::Device,
        config: &OffPolicyConfig,
    ) -> Result<(Self, S), CheckpointError> {
        let (mut learner, state) = Self::load_trainer_on(dir, device)?;
        let changes = learner.retune(config).map_err(|e| {
            CheckpointError::Mismatch(dir.display().to_string(), format!("the run's config.toml: {e}"))
        })?;
        for change in changes {
            tracing::info!(%change, "learner setting from config.toml");
        }
        Ok((learner, state))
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
        // A warm-started run's π₀ (checkpoints of other runs have none).
        let prefix = format!("{INIT_ACTOR}.");
        if file.names().iter().any(|name| name.starts_with(&prefix)) {
            nets.init_actor = Some(load(nets.actor.valid(), INIT_ACTOR, &file, None, &what)?);
        }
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
    use crate::encoder::EncoderSpec;
    use crate::nets::ActionHead;
    use crate::policy_file::{MAX_POLICY_PARAMETERS, PolicyHeader, load_policy};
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

    /// Every float parameter of `module`, in visiting order.
    fn parameter_values<M: Module>(module: &M) -> Vec<f32> {
        let mut t = Vec::new();
        collect(module, "", &mut t);
        t.into_iter().flat_map(|t| t.values).collect()
    }

    /// The warm-start tests' batch of 8 (observations from `obs`) with these rewards.
    fn warm_start_batch(rewards: Vec<f32>) -> crate::replay::Batch {
        crate::replay::Batch {
            size: 8,
            obs: obs(8),
            next_obs: obs(8).iter().map(|v| 1.0 - v).collect(),
            actions: (0..16).map(|i| (i as f32 / 8.0) - 1.0).collect(),
            rewards,
            terminated: vec![0.0; 8],
            discounts: Vec::new(),
        }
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

    /// A warm start takes a policy file's encoder and actor, bit for bit: the warm-started
    /// learner acts as the file's; during `critic_warmup_updates` only the critics move (the
    /// actor, both encoders and α stay as loaded), after it everything trains.
    #[test]
    fn a_warm_start_takes_the_policy_and_warms_up_the_critics_alone() {
        let mut trained = small_calf_learner(1);
        let bytes = trained.policy_bytes(3, Some("paper")).unwrap();
        let calf = CalfConfig { mlp: vec![32, 16], token: 8, heads: 2, ..CalfConfig::paper(24, 3, 5) };
        let cfg = OffPolicyConfig {
            critic_hidden: vec![16],
            batch_size: 8,
            critic_warmup_updates: 2,
            ..OffPolicyConfig::calf_sac(calf)
        };
        let mut fresh = OffPolicy::new(cfg, 77, 2, 9).unwrap();
        let x = obs(5);
        let mut rng = Pcg64Mcg::seed_from_u64(0);
        let theirs = trained.policy().act(&x, 5, ActMode::Deterministic, &mut rng);
        assert_ne!(fresh.policy().act(&x, 5, ActMode::Deterministic, &mut rng), theirs);
        let header = fresh.warm_start(&bytes, "calf.safetensors", "paper").unwrap();
        assert_eq!(header.weights_version, 3);
        assert_eq!(fresh.policy().act(&x, 5, ActMode::Deterministic, &mut rng), theirs);

        let values = |l: &OffPolicy, part: &str| match part {
            "encoder" => parameter_values(&l.nets.encoder),
            "target_encoder" => parameter_values(&l.nets.target_encoder),
            "actor" => parameter_values(&l.nets.actor),
            _ => parameter_values(&l.nets.critics),
        };
        assert_eq!(values(&fresh, "encoder"), values(&fresh, "target_encoder"));
        let batch = warm_start_batch(vec![0.5; 8]);
        let parts = ["encoder", "target_encoder", "actor", "critics"];
        let before: Vec<Vec<f32>> = parts.iter().map(|p| values(&fresh, p)).collect();
        let alpha = fresh.alpha();
        for _ in 0..2 {
            assert_eq!(fresh.update(&batch).skipped, None);
        }
        let warmed: Vec<Vec<f32>> = parts.iter().map(|p| values(&fresh, p)).collect();
        assert_eq!(&warmed[..3], &before[..3], "the encoders and the actor moved during the warm-up");
        assert_ne!(warmed[3], before[3], "the critics did not learn");
        assert_eq!(fresh.alpha(), alpha);
        fresh.update(&batch);
        let after: Vec<Vec<f32>> = parts.iter().map(|p| values(&fresh, p)).collect();
        for (k, part) in parts.iter().enumerate() {
            assert_ne!(after[k], warmed[k], "{part} did not train after the warm-up");
        }
        assert_ne!(fresh.alpha(), alpha);
    }

    /// `init_policy_kl_weight` holds a warm-started actor near the file's: the reported KL to
    /// π₀ is exactly 0 at the first update (the actor is π₀), and after 30 updates at lr 1e-3
    /// on one batch the held actor's is under a quarter of the free one's (Adam moves every
    /// parameter ~lr a step, so only the term's pull back keeps it near). A learner that was not
    /// warm-started reports 0. The checkpoint keeps π₀: a resumed learner has the same.
    #[test]
    fn the_kl_weight_holds_a_warm_started_actor_near_the_file_and_resumes_with_it() {
        let trained = small_calf_learner(1);
        let bytes = trained.policy_bytes(3, Some("paper")).unwrap();
        let calf = CalfConfig { mlp: vec![32, 16], token: 8, heads: 2, ..CalfConfig::paper(24, 3, 5) };
        let warm = |beta: Option<f32>| {
            let cfg = OffPolicyConfig {
                critic_hidden: vec![16],
                batch_size: 8,
                learning_rate: 1e-3,
                init_policy_kl_weight: beta,
                ..OffPolicyConfig::calf_sac(calf.clone())
            };
            let mut l = OffPolicy::new(cfg, 77, 2, 9).unwrap();
            l.warm_start(&bytes, "calf.safetensors", "paper").unwrap();
            l
        };
        let batch = warm_start_batch((0..8).map(|i| i as f32 / 4.0).collect());
        let kl_after = |l: &mut OffPolicy| {
            let first = l.update(&batch);
            assert_eq!(first.init_policy_kl, 0.0);
            let mut last = first;
            for _ in 0..30 {
                last = l.update(&batch);
                assert_eq!(last.skipped, None);
            }
            last.init_policy_kl
        };
        let (mut free, mut held) = (warm(None), warm(Some(50.0)));
        let (free_kl, held_kl) = (kl_after(&mut free), kl_after(&mut held));
        assert!(free_kl > 0.0 && held_kl < 0.25 * free_kl, "held {held_kl}, free {free_kl}");
        let mut cold = small_calf_learner(2);
        assert_eq!(cold.update(&batch).init_policy_kl, 0.0);

        let init_actor =
            |l: &OffPolicy| parameter_values(l.nets.init_actor.as_ref().expect("a warm start keeps π₀"));
        let file_actor = parameter_values(&trained.nets.actor);
        assert_eq!(init_actor(&held), file_actor);
        let dir = tempfile::tempdir().unwrap();
        held.save_trainer(dir.path(), &(), 0, Some("paper")).unwrap();
        let (resumed, ()) = OffPolicy::load_trainer(dir.path()).unwrap();
        assert_eq!(init_actor(&resumed), file_actor);
        cold.save_trainer(dir.path(), &(), 0, Some("paper")).unwrap();
        assert!(OffPolicy::load_trainer::<()>(dir.path()).unwrap().0.nets.init_actor.is_none());
    }

    /// A policy file of other networks, another profile or broken bytes is refused by name, and
    /// the learner is left as it was.
    #[test]
    fn a_warm_start_from_a_policy_of_other_networks_is_refused_by_name() {
        let mut fresh = small_calf_learner(4);
        let untouched = fresh.policy_bytes(0, Some("paper")).unwrap();
        let err = |l: &mut OffPolicy, bytes: &[u8], profile: &str| {
            l.warm_start(bytes, "other.safetensors", profile).err().map(|e| e.to_string()).unwrap_or_default()
        };
        let calf = CalfConfig { mlp: vec![32, 12], token: 8, heads: 2, ..CalfConfig::paper(24, 3, 5) };
        let cfg = OffPolicyConfig { critic_hidden: vec![16], ..OffPolicyConfig::calf_sac(calf) };
        let other = OffPolicy::new(cfg, 77, 2, 1).unwrap().policy_bytes(0, Some("paper")).unwrap();
        let e = err(&mut fresh, &other, "paper");
        assert!(e.contains("other.safetensors") && e.contains("its encoder is"), "{e}");
        let wider = OffPolicyConfig { actor_hidden: vec![8], ..fresh.config().clone() };
        let other = OffPolicy::new(wider, 77, 2, 1).unwrap().policy_bytes(0, Some("paper")).unwrap();
        assert!(err(&mut fresh, &other, "paper").contains("its actor_hidden is [8]"));
        let sim = small_calf_learner(5).policy_bytes(0, Some("legnav-sim")).unwrap();
        let e = err(&mut fresh, &sim, "paper");
        assert!(e.contains("its simulator profile is legnav-sim"), "{e}");
        assert!(err(&mut fresh, b"hello", "paper").contains("not a safetensors file"));
        assert_eq!(fresh.policy_bytes(0, Some("paper")).unwrap(), untouched);
    }

    /// A file larger than any policy file can be is refused by its size, before it is read
    /// (a sparse file: nothing of it is on disk).
    #[test]
    fn an_oversized_policy_file_is_refused_before_it_is_read() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("huge.safetensors");
        std::fs::File::create(&path).unwrap().set_len(crate::policy_file::MAX_POLICY_FILE_BYTES + 1).unwrap();
        let e = crate::policy_file::read_policy_bytes(&path).unwrap_err().to_string();
        assert!(e.contains("huge.safetensors") && e.contains("more than a policy file"), "{e}");
        let e = crate::policy_file::load_policy_file(&path).err().unwrap().to_string();
        assert!(e.contains("more than a policy file"), "{e}");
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
            discounts: Vec::new(),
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
