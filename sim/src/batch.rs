//! The interface learners see: a batch of environments stepped together with actions
//! normalised to [−1, 1] per dimension, flat observation rows, and separate termination and
//! truncation flags with the true final observation of every ended episode.

use crate::SimError;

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
    fn observations(&self) -> &[f32];
    fn final_observations(&self) -> &[f32];
    fn rewards(&self) -> &[f32];
    fn terminated(&self) -> &[bool];
    fn truncated(&self) -> &[bool];
}
