//! A batch of environments stepped together: flat output arrays (structure of arrays over the
//! batch), rayon across chunks of environments, and auto-reset.
//!
//! Each environment owns its RNG and writes only its own rows, so results are bit-identical
//! for any thread count and chunk size.

use std::sync::Arc;

use rayon::prelude::*;

use crate::SimError;
use crate::batch::{BatchEnv, StepBuffers};
use crate::config::SimConfig;
use crate::env::{Env, SimModel, StepInfo};
use crate::scenario::EpisodeSettings;

pub struct VecEnv {
    model: Arc<SimModel>,
    envs: Vec<Env>,
    settings: EpisodeSettings,
    obs_len: usize,
    out: StepBuffers,
    infos: Vec<StepInfo>,
    /// Env-unit actions converted from normalised ones, reused across steps.
    scaled: Vec<f32>,
}

impl VecEnv {
    /// `num_envs` environments; environment i draws from the stream (seed, i).
    pub fn new(
        cfg: SimConfig,
        num_envs: usize,
        seed: u64,
        settings: EpisodeSettings,
    ) -> Result<Self, SimError> {
        let model = SimModel::new(cfg)?;
        Self::with_model(model, num_envs, seed, settings)
    }

    pub fn with_model(
        model: Arc<SimModel>,
        num_envs: usize,
        seed: u64,
        settings: EpisodeSettings,
    ) -> Result<Self, SimError> {
        if num_envs == 0 {
            return Err(SimError::Config("a VecEnv needs at least one environment".into()));
        }
        let obs_len = model.cfg.observation_len();
        let envs = (0..num_envs).map(|i| Env::new(Arc::clone(&model), seed, i as u64)).collect();
        Ok(Self {
            model,
            envs,
            settings,
            obs_len,
            out: StepBuffers::new(num_envs, obs_len),
            infos: vec![StepInfo::default(); num_envs],
            scaled: vec![0.0; 2 * num_envs],
        })
    }

    pub fn len(&self) -> usize {
        self.envs.len()
    }
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }
    pub fn observation_len(&self) -> usize {
        self.obs_len
    }
    pub fn model(&self) -> &Arc<SimModel> {
        &self.model
    }
    pub fn envs(&self) -> &[Env] {
        &self.envs
    }
    pub fn settings(&self) -> &EpisodeSettings {
        &self.settings
    }
    /// New curriculum settings, applied by each environment at its next reset.
    pub fn set_settings(&mut self, settings: EpisodeSettings) {
        self.settings = settings;
    }

    pub fn infos(&self) -> &[StepInfo] {
        &self.infos
    }

    /// Chunk size: a few chunks per thread so that slow episodes balance out.
    fn chunk(&self) -> usize {
        (self.envs.len() / (rayon::current_num_threads() * 4)).clamp(1, 64)
    }

    /// Resets every environment.
    pub fn reset(&mut self) -> Result<(), SimError> {
        let chunk = self.chunk();
        let (settings, obs_len) = (&self.settings, self.obs_len);
        self.envs.par_chunks_mut(chunk).zip(self.out.obs.par_chunks_mut(chunk * obs_len)).try_for_each(
            |(envs, obs)| {
                for (env, o) in envs.iter_mut().zip(obs.chunks_mut(obs_len)) {
                    env.reset(settings, o)?;
                }
                Ok(())
            },
        )
    }

    /// Steps every environment with `actions` (`len() × 2`, `[v, ω]` per row). Environments
    /// whose episode ended keep their last observation in [`BatchEnv::final_observations`] and
    /// start a new episode, whose first observation is in [`Self::observations`].
    pub fn step(&mut self, actions: &[f32]) -> Result<(), SimError> {
        if actions.len() != 2 * self.envs.len() {
            return Err(SimError::Shape(format!(
                "actions: expected {} values (2 per environment), got {}",
                2 * self.envs.len(),
                actions.len()
            )));
        }
        let chunk = self.chunk();
        let (settings, n) = (&self.settings, self.obs_len);
        let StepBuffers { obs, final_obs, rewards, terminated, truncated } = &mut self.out;
        self.envs
            .par_chunks_mut(chunk)
            .zip(obs.par_chunks_mut(chunk * n))
            .zip(final_obs.par_chunks_mut(chunk * n))
            .zip(rewards.par_chunks_mut(chunk))
            .zip(terminated.par_chunks_mut(chunk))
            .zip(truncated.par_chunks_mut(chunk))
            .zip(self.infos.par_chunks_mut(chunk))
            .zip(actions.par_chunks(chunk * 2))
            .try_for_each(|(((((((envs, obs), fin), rew), term), trunc), infos), acts)| {
                for (k, env) in envs.iter_mut().enumerate() {
                    let o = &mut obs[k * n..(k + 1) * n];
                    let info = *env.step([acts[2 * k], acts[2 * k + 1]], o);
                    rew[k] = info.reward.total;
                    infos[k] = info;
                    match info.outcome {
                        None => {
                            term[k] = false;
                            trunc[k] = false;
                        }
                        Some(outcome) => {
                            term[k] = !outcome.is_truncation();
                            trunc[k] = outcome.is_truncation();
                            fin[k * n..(k + 1) * n].copy_from_slice(o);
                            env.reset(settings, o)?;
                        }
                    }
                }
                Ok(())
            })
    }
}

impl BatchEnv for VecEnv {
    fn num_envs(&self) -> usize {
        self.envs.len()
    }
    fn observation_len(&self) -> usize {
        self.obs_len
    }
    fn action_len(&self) -> usize {
        2
    }
    fn reset_all(&mut self) -> Result<(), SimError> {
        self.reset()
    }
    /// a ∈ [−1, 1]²: v = (a₀ + 1)/2 · v_max of each env's episode, ω = a₁ · ω_max.
    fn step_normalised(&mut self, actions: &[f32]) -> Result<(), SimError> {
        if actions.len() != 2 * self.envs.len() {
            return Err(SimError::Shape(format!(
                "actions: expected {} values (2 per environment), got {}",
                2 * self.envs.len(),
                actions.len()
            )));
        }
        let omega_max = self.model.cfg.robot.omega_max;
        let mut scaled = std::mem::take(&mut self.scaled);
        for ((out, a), env) in scaled.chunks_mut(2).zip(actions.chunks(2)).zip(&self.envs) {
            out.copy_from_slice(&crate::robot::command_from_normalised(
                [a[0], a[1]],
                env.robot().v_max,
                omega_max,
            ));
        }
        let result = self.step(&scaled);
        self.scaled = scaled;
        result
    }
    fn buffers(&self) -> &StepBuffers {
        &self.out
    }
}
