//! The interface learners see: a batch of environments stepped together with actions
//! normalised to [−1, 1] per dimension, flat observation rows, and separate termination and
//! truncation flags with the true final observation of every ended episode.

use crate::SimError;

/// The per-step outputs of a batch, row-major: one observation row, reward and pair of flags
/// per environment, and the final observation of every episode that ended in the last step.
#[derive(Clone, Debug, Default)]
pub struct StepBuffers {
    pub obs: Vec<f32>,
    pub final_obs: Vec<f32>,
    pub rewards: Vec<f32>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
}

impl StepBuffers {
    pub fn new(num_envs: usize, obs_len: usize) -> Self {
        Self {
            obs: vec![0.0; num_envs * obs_len],
            final_obs: vec![0.0; num_envs * obs_len],
            rewards: vec![0.0; num_envs],
            terminated: vec![false; num_envs],
            truncated: vec![false; num_envs],
        }
    }
}

pub trait BatchEnv {
    fn num_envs(&self) -> usize;
    fn observation_len(&self) -> usize;
    fn action_len(&self) -> usize;
    /// Starts an episode in every environment.
    fn reset_all(&mut self) -> Result<(), SimError>;
    /// Steps every environment; `actions` has `num_envs() × action_len()` values in [−1, 1]
    /// (clipped), which each environment maps to its own units. Ended episodes are reset at
    /// once: their last observation moves to [`BatchEnv::final_observations`].
    fn step_normalised(&mut self, actions: &[f32]) -> Result<(), SimError>;
    fn buffers(&self) -> &StepBuffers;

    /// Current observations, `num_envs() × observation_len()`.
    fn observations(&self) -> &[f32] {
        &self.buffers().obs
    }
    /// The last observation of episodes that ended in the latest step (other rows are stale);
    /// bootstrap truncated episodes from these.
    fn final_observations(&self) -> &[f32] {
        &self.buffers().final_obs
    }
    fn rewards(&self) -> &[f32] {
        &self.buffers().rewards
    }
    fn terminated(&self) -> &[bool] {
        &self.buffers().terminated
    }
    fn truncated(&self) -> &[bool] {
        &self.buffers().truncated
    }
}
