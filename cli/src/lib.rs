//! The `legnav` command's library: argument types and one module per subcommand, so that the
//! integration tests can drive the same code the binary runs.

pub mod commands;
pub mod dashboard;
pub mod profile;
pub mod progress;
pub mod telemetry;
