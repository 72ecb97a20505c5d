//! Evaluating navigation policies the way the paper does.
//!
//! - [`metrics`]: per-episode metrics from a step trace, aggregates with 95 % intervals;
//! - controllers (what drives the robot: learned policies, DWA, MPPI, `zero`, `straight`, all
//!   from the observation only) come from `legnav-control`;
//! - [`runner`]: suites of (scenario, v_max) cells run in lock-step batches, reproducible from
//!   one seed;
//! - [`report`]: the paper's Table 3 as Markdown / CSV / JSON and the dashboard PNGs.
//!
//! Knows the simulator and the policy format; knows nothing of transports or the service.

pub mod metrics;
pub mod report;
pub mod runner;

pub use metrics::{EpisodeMetrics, OutcomeClass, Summary};
pub use runner::{EpisodeRecord, Suite, SuiteKind};

/// Everything that can go wrong in an evaluation, with what it concerns.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("simulator: {0}")]
    Sim(#[from] legnav_sim::SimError),
    #[error(transparent)]
    Control(#[from] legnav_control::ControlError),
    #[error("controller spec {0:?}: {1}")]
    Spec(String, String),
    #[error("{0}: {1}")]
    Io(String, std::io::Error),
    #[error("plot {0}: {1}")]
    Plot(String, String),
}
