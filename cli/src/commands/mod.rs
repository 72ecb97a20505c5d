//! One module per `legnav` command, each with its `Args` and its `run`; helpers a command
//! shares with another live beside it (`single_run.rs`, `bench_*.rs`).

pub mod actor;
pub mod bench;
pub mod bench_learner;
pub mod bench_rl;
pub mod bench_sim;
pub mod bench_train;
pub mod bench_transport;
pub mod eval;
pub mod learner;
pub mod model;
pub mod orchestrator;
pub mod render;
pub mod report;
pub mod robot;
pub mod scan;
pub mod scenarios;
pub mod single_run;
pub mod status;
pub mod step;
pub mod train;
pub mod train_offpolicy;
pub mod train_ppo;
