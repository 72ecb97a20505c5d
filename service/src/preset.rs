//! Training presets: what to simulate, for how long, and the learner's full configuration, as
//! TOML with every field explicit (`deny_unknown_fields`). A run writes its resolved preset
//! back out beside its outputs, so `--config <run>/config.toml` repeats it.

use std::path::{Path, PathBuf};

use legnav_orchestrator::curriculum::{CurriculumConfig, CurriculumSettings};
use legnav_policy::run_dir::RunDir;
use legnav_sim::config::TerminalRewardOverrides;
use serde::{Deserialize, Serialize};

use legnav_policy::offpolicy::{OffPolicy, OffPolicyConfig};

use crate::schedule::{ResolvedSchedule, ScheduleEntry};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainPreset {
    pub name: String,
    pub description: String,
    pub seed: u64,
    pub sim: SimSection,
    pub run: RunSection,
    pub learner: OffPolicyConfig,
    /// The distributed service (`legnav train` without `--single-process`).
    #[serde(default)]
    pub service: ServiceSection,
    #[serde(default)]
    pub curriculum: CurriculumSettings,
    /// Settings that change at given gradient-step counts (`[[schedule]]`; see
    /// [`crate::schedule`]).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub schedule: Vec<ScheduleEntry>,
}

/// How the learner, its rate limiter and the actors run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServiceSection {
    pub actors: usize,
    pub envs_per_actor: usize,
    /// Steps per trajectory chunk.
    pub chunk_steps: usize,
    /// Samples-per-insert limiter: how many gradient steps the learner may run ahead of, or
    /// fall behind, `learner.updates_per_transition × inserts`. 0 is strict lock-step.
    pub tolerance_updates: f64,
    pub publish_every_updates: u64,
    pub checkpoint_every_updates: u64,
    /// Chunks produced by weights older than this many versions are dropped.
    pub max_policy_lag: u64,
    /// Stop after this many env steps in total (0: run until stopped).
    pub total_env_steps: u64,
}

impl Default for ServiceSection {
    fn default() -> Self {
        Self {
            actors: 2,
            envs_per_actor: 16,
            chunk_steps: 16,
            tolerance_updates: 4.0,
            publish_every_updates: 20,
            checkpoint_every_updates: 1000,
            max_policy_lag: 50,
            total_env_steps: 0,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimSection {
    /// Simulator profile (`paper`, `legnav-sim` or `paper-goal-4m`).
    pub profile: String,
    /// Scenario names drawn uniformly at each reset.
    pub scenarios: Vec<String>,
    /// Environments stepped together.
    pub envs: usize,
    pub max_goal_distance: f32,
    pub ghost_probability: f32,
    /// Terminal rewards set over the profile's for training (`[sim.terminal_rewards]`, e.g.
    /// `passive = -9.0`); actors are handed them when they register.
    #[serde(default, skip_serializing_if = "TerminalRewardOverrides::is_empty")]
    pub terminal_rewards: TerminalRewardOverrides,
}

impl SimSection {
    /// The simulator configuration the run's environments step: the profile with
    /// `terminal_rewards` set over it.
    pub fn sim_config(&self) -> Result<legnav_sim::SimConfig, String> {
        legnav_sim::SimConfig::profile(&self.profile)
            .and_then(|sim| sim.with_terminal_rewards(&self.terminal_rewards))
            .map_err(|e| format!("sim: {e}"))
    }

    /// `terminal_rewards` as registering actors are handed them (none when it sets nothing).
    pub fn terminal_rewards_message(&self) -> Option<legnav_proto::v1::TerminalRewards> {
        let t = &self.terminal_rewards;
        (!t.is_empty()).then_some(legnav_proto::v1::TerminalRewards {
            goal: t.goal,
            obstacle: t.obstacle,
            wall: t.wall,
            active: t.active,
            passive: t.passive,
            timeout: t.timeout,
        })
    }

    pub fn validate(&self) -> Result<(), String> {
        self.terminal_rewards.validate().map_err(|e| format!("sim: {e}"))?;
        if self.envs == 0 {
            return Err("sim.envs must be at least 1".into());
        }
        if self.scenarios.is_empty() {
            return Err("sim.scenarios needs at least one scenario name".into());
        }
        if !(0.0..=1.0).contains(&self.ghost_probability) {
            return Err(format!("sim.ghost_probability {} is not in [0, 1]", self.ghost_probability));
        }
        Ok(())
    }
}

fn check_intervals(log_every: usize, checkpoint_every: usize) -> Result<(), String> {
    if log_every == 0 || checkpoint_every == 0 {
        return Err("run.log_every_env_steps and run.checkpoint_every_env_steps must be positive".into());
    }
    Ok(())
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSection {
    pub total_env_steps: usize,
    pub replay_capacity: usize,
    pub checkpoint_every_env_steps: usize,
    pub log_every_env_steps: usize,
    /// Where the learner's networks run (`flex`, `libtorch`, `cuda:N`; see
    /// [`crate::device`]). Actors always act on `flex`.
    #[serde(default)]
    pub device: legnav_policy::device::ComputeDevice,
    /// Keep the policy of every checkpoint in `RUN_DIR/snapshots/` (about 1 MB each), for
    /// `legnav eval --snapshots` and so that no good policy of a long run is overwritten.
    #[serde(default)]
    pub keep_policy_snapshots: bool,
    /// A policy file whose encoder and actor a new run starts from, its critics untrained (a
    /// warm start: [`TrainPreset::new_learner`]). Relative to the directory `legnav train`
    /// runs in. Read when the run starts, never on a resume (the checkpoint has it all).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_policy: Option<PathBuf>,
}

const BUILTIN: [(&str, &str); 9] = [
    ("sac", include_str!("../presets/sac.toml")),
    ("sac-2core", include_str!("../presets/sac-2core.toml")),
    ("sac-2core-half-ghost", include_str!("../presets/sac-2core-half-ghost.toml")),
    ("sac-2core-shipped", include_str!("../presets/sac-2core-shipped.toml")),
    ("tqc", include_str!("../presets/tqc.toml")),
    ("sac-quick", include_str!("../presets/sac-quick.toml")),
    ("tagd-sac-quick", include_str!("../presets/tagd-sac-quick.toml")),
    ("tqc-quick", include_str!("../presets/tqc-quick.toml")),
    ("smoke", include_str!("../presets/smoke.toml")),
];

/// PPO presets (on-policy: `legnav train --single-process` only).
const BUILTIN_PPO: [(&str, &str); 1] = [("ppo-quick", include_str!("../presets/ppo-quick.toml"))];

/// Whether a preset's TOML describes PPO (a `[ppo]` table instead of `[learner]`).
pub fn is_ppo_toml(text: &str) -> bool {
    toml::from_str::<toml::Table>(text).is_ok_and(|t| t.contains_key("ppo"))
}

/// A PPO training: the simulation, the run's length and logging, and the PPO configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PpoPreset {
    pub name: String,
    pub description: String,
    pub seed: u64,
    pub sim: SimSection,
    pub run: PpoRunSection,
    pub ppo: legnav_policy::ppo::PpoConfig,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PpoRunSection {
    /// Rounded up to whole rollouts (envs × rollout_steps).
    pub total_env_steps: usize,
    /// Checkpoints and log lines come after the first rollout that reaches each multiple.
    pub checkpoint_every_env_steps: usize,
    pub log_every_env_steps: usize,
    /// As [`RunSection::keep_policy_snapshots`].
    #[serde(default)]
    pub keep_policy_snapshots: bool,
}

impl PpoPreset {
    pub fn builtin_names() -> Vec<&'static str> {
        BUILTIN_PPO.iter().map(|(n, _)| *n).collect()
    }

    pub fn builtin(name: &str) -> Option<Result<Self, PresetError>> {
        BUILTIN_PPO
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, t)| Self::from_toml(t, &format!("preset {name}")))
    }

    pub fn from_toml(text: &str, what: &str) -> Result<Self, PresetError> {
        let preset: Self =
            toml::from_str(text).map_err(|e| PresetError::Parse(what.into(), e.to_string()))?;
        preset.validate().map_err(|e| PresetError::Invalid(what.into(), e))?;
        Ok(preset)
    }

    pub fn validate(&self) -> Result<(), String> {
        self.sim.validate()?;
        check_intervals(self.run.log_every_env_steps, self.run.checkpoint_every_env_steps)?;
        let sim = legnav_sim::SimConfig::profile(&self.sim.profile).map_err(|e| e.to_string())?;
        self.ppo.validate(sim.observation_len())?;
        let samples = self.sim.envs * self.ppo.rollout_steps;
        if self.ppo.minibatch_size > samples {
            return Err(format!(
                "ppo.minibatch_size {} is more than a rollout holds (sim.envs × ppo.rollout_steps = {samples})",
                self.ppo.minibatch_size
            ));
        }
        Ok(())
    }

    /// Env steps of one rollout.
    pub fn rollout_env_steps(&self) -> usize {
        self.sim.envs * self.ppo.rollout_steps
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_else(|e| format!("# could not serialise the preset: {e}\n"))
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PresetError {
    #[error("unknown preset `{0}` (built-in: {1})")]
    Unknown(String, String),
    #[error("{0}: {1}")]
    Parse(String, String),
    #[error("{0}: {1}")]
    Invalid(String, String),
    #[error("reading {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{0} is not a run directory (no config.toml)")]
    NotARunDir(PathBuf),
}

impl TrainPreset {
    /// The preset a command names: a TOML file, else a built-in by name, else `smoke`.
    pub fn load(name: Option<&str>, file: Option<&Path>) -> Result<Self, PresetError> {
        match (file, name) {
            (Some(path), _) => {
                let text = std::fs::read_to_string(path)
                    .map_err(|source| PresetError::Io { path: path.to_path_buf(), source })?;
                Self::from_toml(&text, &path.display().to_string())
            }
            (None, Some(name)) => Self::builtin(name),
            (None, None) => Self::builtin("smoke"),
        }
    }

    /// The resolved preset a run directory was started with.
    pub fn of_run(dir: &Path) -> Result<Self, PresetError> {
        let path = RunDir::new(dir).config();
        let text = std::fs::read_to_string(&path).map_err(|_| PresetError::NotARunDir(dir.to_path_buf()))?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// The orchestrator's curriculum for this preset: its `[curriculum]` section, with the fixed
    /// goal distance, ghost probability and scenarios of `[sim]` for a disabled curriculum.
    pub fn curriculum_config(&self) -> CurriculumConfig {
        let mut cfg = CurriculumConfig::from_settings(
            &self.curriculum,
            self.ghost_follows_curriculum(),
            f64::from(self.sim.ghost_probability),
            f64::from(self.sim.max_goal_distance),
            self.sim.scenarios.clone(),
        );
        cfg.ghost_schedule = self.resolved_schedule().ghost;
        cfg
    }

    /// The `[[schedule]]` resolved against `[learner]`. [`Self::validate`] resolved it when the
    /// preset was loaded and after every override, so a failure here is a bug: it is logged
    /// and the run keeps its preset's settings throughout.
    pub fn resolved_schedule(&self) -> ResolvedSchedule {
        self.try_resolve_schedule().unwrap_or_else(|e| {
            tracing::error!(error = %e, "the preset's schedule does not resolve: it is not followed");
            ResolvedSchedule::default()
        })
    }

    fn try_resolve_schedule(&self) -> Result<ResolvedSchedule, String> {
        if self.schedule.is_empty() {
            return Ok(ResolvedSchedule::default());
        }
        let sim = legnav_sim::SimConfig::profile(&self.sim.profile).map_err(|e| e.to_string())?;
        crate::schedule::resolve(
            &self.learner,
            &self.schedule,
            sim.observation_len(),
            self.curriculum.enabled && self.ghost_follows_curriculum(),
        )
    }

    /// The learner a new run starts with: built from `[learner]` and the seed, then, with
    /// `run.init_policy`, warm-started from that policy file's encoder and actor (each
    /// mismatch with `[learner]` or `[sim] profile` a named error).
    pub fn new_learner(&self, device: legnav_policy::device::Device) -> Result<OffPolicy, String> {
        let (learner, warm) = self.build_learner(device)?;
        if let (Some(path), Some(header)) = (&self.run.init_policy, warm) {
            tracing::info!(
                policy = %path.display(),
                its_updates = header.updates,
                critic_warmup_updates = self.learner.critic_warmup_updates,
                "warm start: the encoder and actor from a policy file, the critics untrained"
            );
        }
        Ok(learner)
    }

    /// Whether [`TrainPreset::new_learner`] would succeed, for a check before a run starts.
    pub fn check_learner(&self) -> Result<(), String> {
        self.build_learner(legnav_policy::cpu_device()).map(drop)
    }

    fn build_learner(
        &self,
        device: legnav_policy::device::Device,
    ) -> Result<(OffPolicy, Option<legnav_policy::policy_file::PolicyHeader>), String> {
        let sim = legnav_sim::SimConfig::profile(&self.sim.profile).map_err(|e| e.to_string())?;
        let mut learner =
            OffPolicy::new_on(self.learner.clone(), sim.observation_len(), 2, self.seed, device)
                .map_err(|e| format!("learner config: {e}"))?;
        let held = self.learner.init_policy_kl_weight.is_some_and(|beta| beta > 0.0);
        let Some(path) = &self.run.init_policy else {
            if held {
                return Err("learner.init_policy_kl_weight holds the policy near a warm start's, and \
                            this run has none: set run.init_policy (or --init-policy) or leave it out"
                    .into());
            }
            return Ok((learner, None));
        };
        let bytes = legnav_policy::policy_file::read_policy_bytes(path)
            .map_err(|e| format!("run.init_policy: {e}"))?;
        let header = learner
            .warm_start(&bytes, &path.display().to_string(), &self.sim.profile)
            .map_err(|e| format!("run.init_policy: {e}"))?;
        Ok((learner, Some(header)))
    }

    pub fn builtin_names() -> Vec<&'static str> {
        BUILTIN.iter().map(|(n, _)| *n).collect()
    }

    pub fn builtin(name: &str) -> Result<Self, PresetError> {
        if let Some((_, text)) = BUILTIN_PPO.iter().find(|(n, _)| *n == name) {
            return Self::from_toml(text, &format!("preset {name}"));
        }
        let text = BUILTIN
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, t)| *t)
            .ok_or_else(|| PresetError::Unknown(name.into(), Self::builtin_names().join(", ")))?;
        Self::from_toml(text, &format!("preset {name}"))
    }

    /// Parses and checks a preset; `what` names the source in errors.
    pub fn from_toml(text: &str, what: &str) -> Result<Self, PresetError> {
        if is_ppo_toml(text) {
            return Err(PresetError::Invalid(
                what.into(),
                "a PPO preset: PPO is on-policy and trains with `legnav train --single-process`; the \
                 service's learner is off-policy (SAC / TQC)"
                    .into(),
            ));
        }
        let mut preset: Self =
            toml::from_str(text).map_err(|e| PresetError::Parse(what.into(), e.to_string()))?;
        preset.resolve_profile_defaults();
        preset.validate().map_err(|e| PresetError::Invalid(what.into(), e))?;
        Ok(preset)
    }

    /// Fills what the simulator profile decides when the file leaves it out: the actor's
    /// action head and whether ghost mode follows the curriculum. The resolved preset written
    /// beside a run then states both.
    pub fn resolve_profile_defaults(&mut self) {
        let profile = self.sim.profile.as_str();
        self.learner.action_head.get_or_insert(legnav_policy::nets::ActionHead::for_profile(profile));
        self.curriculum.ghost_follows_curriculum.get_or_insert(profile == "legnav-sim");
    }

    /// Whether the ghost probability follows the curriculum (see [`CurriculumSettings`]).
    pub fn ghost_follows_curriculum(&self) -> bool {
        self.curriculum.ghost_follows_curriculum.unwrap_or(self.sim.profile == "legnav-sim")
    }

    pub fn validate(&self) -> Result<(), String> {
        self.sim.validate()?;
        check_intervals(self.run.log_every_env_steps, self.run.checkpoint_every_env_steps)?;
        self.curriculum.validate()?;
        let s = &self.service;
        if s.actors == 0 || s.envs_per_actor == 0 || s.chunk_steps == 0 {
            return Err(
                "service.actors, service.envs_per_actor and service.chunk_steps must be positive".into()
            );
        }
        if !(s.tolerance_updates >= 0.0 && s.tolerance_updates.is_finite()) {
            return Err(format!("service.tolerance_updates {} must be ≥ 0", s.tolerance_updates));
        }
        if s.publish_every_updates == 0 || s.checkpoint_every_updates == 0 {
            return Err(
                "service.publish_every_updates and service.checkpoint_every_updates must be positive".into(),
            );
        }
        if self.run.replay_capacity == 0 {
            return Err("run.replay_capacity must be positive".into());
        }
        self.try_resolve_schedule()?;
        // TAGD decodes its own input: its numbers must be the simulator's.
        if let legnav_policy::encoder::EncoderSpec::Tagd(t) = &self.learner.encoder {
            let sim = legnav_sim::SimConfig::profile(&self.sim.profile).map_err(|e| e.to_string())?;
            let actual = legnav_sim::observation::ObservationScale::of(&sim);
            if t.scale != actual {
                return Err(format!(
                    "learner.encoder.scale {:?} is not the `{}` profile's observation {actual:?}",
                    t.scale, self.sim.profile
                ));
            }
        }
        Ok(())
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_else(|e| format!("# could not serialise the preset: {e}\n"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use legnav_policy::encoder::EncoderSpec;
    use legnav_policy::offpolicy::CriticKind;

    #[test]
    fn builtin_presets_parse_and_round_trip() {
        for name in TrainPreset::builtin_names() {
            let p = TrainPreset::builtin(name).unwrap();
            assert_eq!(p.name, name);
            assert!(matches!(p.learner.encoder, EncoderSpec::Calf(_) | EncoderSpec::Tagd(_)));
            let again = TrainPreset::from_toml(&p.to_toml(), "round trip").unwrap();
            assert_eq!(p, again);
        }
        // The full presets carry the public code's learner settings exactly, with the paper
        // profile's action head filled in at load.
        let calf = legnav_policy::calf::CalfConfig::paper(216, 3, 14);
        let paper_head = Some(legnav_policy::nets::ActionHead::TanhGaussian);
        assert_eq!(
            TrainPreset::builtin("sac").unwrap().learner,
            OffPolicyConfig { action_head: paper_head, ..OffPolicyConfig::calf_sac(calf.clone()) }
        );
        assert_eq!(
            TrainPreset::builtin("tqc").unwrap().learner,
            OffPolicyConfig { action_head: paper_head, ..OffPolicyConfig::calf_tqc(calf) }
        );
        let sac = TrainPreset::builtin("sac").unwrap();
        assert_eq!(sac.service.actors * sac.service.envs_per_actor, 2048, "the public code's 2048 envs");
        let tqc = TrainPreset::builtin("tqc-quick").unwrap();
        assert_eq!(
            tqc.learner.critic,
            CriticKind::Quantile { critics: 5, quantiles: 25, drop_per_critic: 2 }
        );
    }

    /// `sac-2core-half-ghost` is `sac-2core` with the two changes the shipped policy's run
    /// made late (humans that react in half the episodes, the curriculum paced without
    /// passive collisions) from the first episode, and a seed of its own: nothing else, so
    /// that its curve compares with the second run's.
    #[test]
    fn the_half_ghost_preset_is_sac_2core_with_two_changes() {
        let base = TrainPreset::builtin("sac-2core").unwrap();
        let half = TrainPreset::builtin("sac-2core-half-ghost").unwrap();
        assert_eq!((base.sim.ghost_probability, half.sim.ghost_probability), (1.0, 0.5));
        assert!(!base.curriculum.ignore_passive_collisions && half.curriculum.ignore_passive_collisions);
        assert_ne!(base.seed, half.seed);
        let mut undone = half.clone();
        undone.name = base.name.clone();
        undone.description = base.description.clone();
        undone.seed = base.seed;
        undone.sim.ghost_probability = base.sim.ghost_probability;
        undone.curriculum.ignore_passive_collisions = false;
        assert_eq!(undone, base);
    }

    /// The shipped policy's recipe is sac-2core-half-ghost under `paper-goal-4m` with the two
    /// changes its run made part-way, scheduled at the counts it made them.
    #[test]
    fn the_shipped_recipe_is_the_half_ghost_preset_with_its_schedule() {
        let half = TrainPreset::builtin("sac-2core-half-ghost").unwrap();
        let shipped = TrainPreset::builtin("sac-2core-shipped").unwrap();
        assert_eq!(shipped.sim.profile, "paper-goal-4m");
        let schedule = shipped.resolved_schedule();
        let slower = OffPolicyConfig { learning_rate: 1e-4, ..half.learner.clone() };
        assert_eq!(schedule.learner, vec![(245_474, slower)]);
        assert_eq!(schedule.ghost, vec![(280_492, 1.0)]);
        assert_eq!(shipped.curriculum_config().ghost_schedule, schedule.ghost);
        let mut undone = shipped.clone();
        undone.name = half.name.clone();
        undone.description = half.description.clone();
        undone.sim.profile = half.sim.profile.clone();
        undone.schedule.clear();
        assert_eq!(undone, half);
    }

    /// What a preset leaves out, the profile decides, and the resolved preset says it: the
    /// `legnav-sim` profile brings the public code's action head and its ghost curriculum,
    /// `paper` the tanh-squashed head and ghost mode throughout. A preset that says otherwise wins.
    #[test]
    fn the_profile_fills_the_action_head_and_the_ghost_curriculum() {
        let text = include_str!("../presets/sac-quick.toml");
        let paper = TrainPreset::from_toml(text, "p").unwrap();
        assert_eq!(paper.learner.action_head, Some(legnav_policy::nets::ActionHead::TanhGaussian));
        assert_eq!(paper.curriculum.ghost_follows_curriculum, Some(false));
        let code =
            TrainPreset::from_toml(&text.replace("profile = \"paper\"", "profile = \"legnav-sim\""), "p")
                .unwrap();
        assert_eq!(code.learner.action_head, Some(legnav_policy::nets::ActionHead::TanhMeanClipped));
        assert!(code.ghost_follows_curriculum());
        assert!(code.to_toml().contains("ghost_follows_curriculum = true"));
        assert!(code.to_toml().contains("action_head = \"tanh-mean-clipped\""));
        let forced = format!("{text}\n[curriculum]\nghost_follows_curriculum = false\n")
            .replace("profile = \"paper\"", "profile = \"legnav-sim\"");
        assert!(!TrainPreset::from_toml(&forced, "p").unwrap().ghost_follows_curriculum());
    }

    #[test]
    fn ppo_presets_parse_round_trip_and_stay_out_of_the_service() {
        for name in PpoPreset::builtin_names() {
            let p = PpoPreset::builtin(name).unwrap().unwrap();
            assert_eq!(p.name, name);
            assert_eq!(PpoPreset::from_toml(&p.to_toml(), "round trip").unwrap(), p);
            let e = TrainPreset::builtin(name).unwrap_err().to_string();
            assert!(e.contains("--single-process"), "{e}");
        }
        assert!(PpoPreset::builtin("sac-quick").is_none());
        let quick = PpoPreset::builtin("ppo-quick").unwrap().unwrap();
        // The paper's CALF-PPO heads with the public code's update settings. The single-process
        // trainer runs no curriculum, so the entropy bonus is the public code's final 0.005.
        let calf = legnav_policy::calf::CalfConfig::paper(216, 3, 14);
        let public = legnav_policy::ppo::PpoConfig::calf(calf);
        assert_eq!((quick.ppo.entropy_coef, quick.ppo.final_entropy_coef), (0.005, None));
        assert_eq!(
            legnav_policy::ppo::PpoConfig {
                rollout_steps: public.rollout_steps,
                minibatch_size: public.minibatch_size,
                entropy_coef: public.entropy_coef,
                final_entropy_coef: public.final_entropy_coef,
                ..quick.ppo.clone()
            },
            public
        );
        let text = include_str!("../presets/ppo-quick.toml");
        for (from, to, needle) in [
            ("epochs", "epoch", "epoch"),
            ("minibatch_size = 512", "minibatch_size = 1_000_000", "more than a rollout"),
            ("gamma = 0.99", "gamma = 1.5", "gamma"),
        ] {
            let e = PpoPreset::from_toml(&text.replace(from, to), "p.toml").unwrap_err().to_string();
            assert!(e.contains("p.toml") && e.contains(needle), "{from}: {e}");
        }
        assert!(is_ppo_toml(text) && !is_ppo_toml(include_str!("../presets/sac-quick.toml")));
    }

    #[test]
    fn typos_and_bad_values_are_named() {
        let text = include_str!("../presets/sac-quick.toml").replace("batch_size", "batchsize");
        let e = TrainPreset::from_toml(&text, "my.toml").unwrap_err().to_string();
        assert!(e.contains("my.toml") && e.contains("batchsize"), "{e}");
        let text = include_str!("../presets/sac-quick.toml").replace("envs = 16", "envs = 0");
        let e = TrainPreset::from_toml(&text, "my.toml").unwrap_err().to_string();
        assert!(e.contains("sim.envs"), "{e}");
        assert!(TrainPreset::builtin("nope").unwrap_err().to_string().contains("sac-quick"));
        let text = include_str!("../presets/tagd-sac-quick.toml").replace("dt = 0.", "dt = 1.");
        let e = TrainPreset::from_toml(&text, "tagd.toml").unwrap_err().to_string();
        assert!(e.contains("learner.encoder.scale") && e.contains("`paper` profile"), "{e}");
    }

    /// `[curriculum] goal_distance_limit` reaches the orchestrator's curriculum; a bad one is
    /// refused by name before a run starts.
    #[test]
    fn the_goal_distance_limit_reaches_the_curriculum() {
        let shipped = include_str!("../presets/sac-2core-shipped.toml");
        let limited = |value: &str| {
            shipped.replace("[curriculum]\n", &format!("[curriculum]\ngoal_distance_limit = {value}\n"))
        };
        let preset = TrainPreset::from_toml(&limited("6.0"), "goal6.toml").unwrap();
        assert_eq!(preset.curriculum_config().goal_distance_limit, Some(6.0));
        assert_eq!(
            TrainPreset::from_toml(shipped, "p").unwrap().curriculum_config().goal_distance_limit,
            None
        );
        let e = TrainPreset::from_toml(&limited("-1.0"), "goal6.toml").unwrap_err().to_string();
        assert!(e.contains("goal6.toml") && e.contains("curriculum.goal_distance_limit -1"), "{e}");
    }

    /// `[sim.terminal_rewards]` sets the run's rewards over the profile's (the environments the
    /// learner's process steps and what actors are handed), is written back with the resolved
    /// preset, and a bad one is refused by name before a run starts.
    #[test]
    fn terminal_rewards_reach_the_environments_and_the_actors() {
        let shipped = include_str!("../presets/sac-2core-shipped.toml");
        let with = |table: &str| {
            shipped.replace("ghost_probability = 0.5\n", &format!("ghost_probability = 0.5\n{table}\n"))
        };
        let preset =
            TrainPreset::from_toml(&with("terminal_rewards = { passive = -9.0 }"), "p9.toml").unwrap();
        let sim = preset.sim.sim_config().unwrap();
        let t = &sim.reward.terminal;
        assert_eq!((t.passive, t.timeout, t.active), (-9.0, -9.0, -50.0));
        let message = preset.sim.terminal_rewards_message().unwrap();
        assert_eq!((message.passive, message.timeout), (Some(-9.0), None));
        let again = TrainPreset::from_toml(&preset.to_toml(), "resolved").unwrap();
        assert_eq!(again.sim.terminal_rewards, preset.sim.terminal_rewards);

        let plain = TrainPreset::from_toml(shipped, "p").unwrap();
        assert_eq!(plain.sim.terminal_rewards_message(), None);
        assert_eq!(plain.sim.sim_config().unwrap(), legnav_sim::SimConfig::profile("paper-goal-4m").unwrap());
        assert!(!plain.to_toml().contains("terminal_rewards"), "nothing is written for no overrides");

        let e =
            TrainPreset::from_toml(&with("terminal_rewards = { pasive = -9.0 }"), "typo.toml").unwrap_err();
        assert!(e.to_string().contains("typo.toml") && e.to_string().contains("pasive"), "{e}");
        let e =
            TrainPreset::from_toml(&with("terminal_rewards = { passive = -1e9 }"), "big.toml").unwrap_err();
        assert!(e.to_string().contains("terminal_rewards.passive"), "{e}");
    }
}
