//! LegNav simulator: social robot navigation among pedestrians seen as two moving legs by an
//! ankle-height 2D LiDAR.
//!
//! - [`geometry`] and [`lidar`]: primitives and the culled ray caster with its noise model.
//! - [`crowd`] and [`gait`]: Headed Social Force Model pedestrians and the Non-Slip Gait model.
//! - [`robot`], [`reward`], [`scenario`]: unicycle kinematics, reward and terminal events,
//!   episode generation.
//! - [`Env`] and [`VecEnv`]: one environment and a batch with auto-reset.
//! - [`config`]: every constant as data, in the `paper` and `legnav-sim` profiles.
//!
//! The crate knows nothing of networks, learners or rendering.

pub mod batch;
pub mod config;
pub mod crowd;
pub mod env;
pub mod envelope;
pub mod expr;
pub mod gait;
pub mod geometry;
pub mod lidar;
pub mod observation;
pub mod pendulum;
pub mod reward;
pub mod robot;
pub mod scenario;
pub mod scenario_file;
pub mod vec_env;

pub use config::SimConfig;
pub use env::{Env, RobotState, SimModel, StepInfo, derive_seed};
pub use reward::{Events, Outcome, RewardParts};
pub use scenario::{EpisodeSettings, Scenario, ScenarioKind, SpawnError};
pub use vec_env::VecEnv;

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("configuration: {0}")]
    Config(String),
    #[error("unknown scenario {0}")]
    UnknownScenario(String),
    #[error("{source} (batch seed {seed}, env {env}, episode {episode})")]
    Spawn { source: SpawnError, seed: u64, env: u64, episode: u64 },
    #[error("shape: {0}")]
    Shape(String),
}
