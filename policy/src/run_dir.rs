//! The files of a training run's directory, named in one place. Every process of a run (the
//! single-process trainer, the learner, a separate orchestrator, the supervisor, `legnav
//! report`, an evaluator given the directory) finds its files through [`RunDir`], so a name
//! changes here or nowhere.
//!
//! ```text
//! RUN_DIR/
//!   config.toml                 the resolved preset the run started with
//!   sim.toml                    the resolved simulator configuration
//!   policy.safetensors          the newest policy file (what `legnav eval --policy` reads)
//!   checkpoint/                 the trainer checkpoint `--resume` continues from
//!   tensorboard/                TensorBoard event files (`legnav report` reads them)
//!   progress.jsonl              single-process runs: one JSON line per log interval
//!   learning-curves.png         `legnav report`'s default output
//!   learner.addr                the learner's gRPC address while it runs
//!   metrics.addr                the learner's (or orchestrator's) /metrics address
//!   supervisor-metrics.addr     the `legnav train` supervisor's /metrics address
//!   orchestrator.addr           a separate orchestrator's gRPC address while it runs
//!   orchestrator-state.json     a separate orchestrator's saved curriculum
//!   token                       the run's token (mode 0600), made by `legnav train` unless given
//! ```

use std::path::{Path, PathBuf};

/// A run directory: its path, and the path of each file in it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RunDir {
    root: PathBuf,
}

impl RunDir {
    /// The name of the policy file inside a run directory (and inside a trainer checkpoint).
    pub const POLICY_FILE: &'static str = "policy.safetensors";

    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The run's id: the directory's own name.
    pub fn run_id(&self) -> String {
        self.root.file_name().map_or_else(|| "run".into(), |n| n.to_string_lossy().into_owned())
    }

    pub fn config(&self) -> PathBuf {
        self.root.join("config.toml")
    }

    pub fn sim_config(&self) -> PathBuf {
        self.root.join("sim.toml")
    }

    pub fn policy(&self) -> PathBuf {
        self.root.join(Self::POLICY_FILE)
    }

    pub fn checkpoint(&self) -> PathBuf {
        self.root.join("checkpoint")
    }

    pub fn tensorboard(&self) -> PathBuf {
        self.root.join("tensorboard")
    }

    pub fn progress(&self) -> PathBuf {
        self.root.join("progress.jsonl")
    }

    pub fn learning_curves(&self) -> PathBuf {
        self.root.join("learning-curves.png")
    }

    pub fn learner_addr(&self) -> PathBuf {
        self.root.join("learner.addr")
    }

    pub fn metrics_addr(&self) -> PathBuf {
        self.root.join("metrics.addr")
    }

    pub fn supervisor_metrics_addr(&self) -> PathBuf {
        self.root.join("supervisor-metrics.addr")
    }

    pub fn orchestrator_addr(&self) -> PathBuf {
        self.root.join("orchestrator.addr")
    }

    pub fn orchestrator_state(&self) -> PathBuf {
        self.root.join("orchestrator-state.json")
    }

    pub fn token(&self) -> PathBuf {
        self.root.join("token")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_file_lies_in_the_run_directory_under_a_distinct_name() {
        let run = RunDir::new("/runs/sac-7");
        let files = [
            run.config(),
            run.sim_config(),
            run.policy(),
            run.checkpoint(),
            run.tensorboard(),
            run.progress(),
            run.learning_curves(),
            run.learner_addr(),
            run.metrics_addr(),
            run.supervisor_metrics_addr(),
            run.orchestrator_addr(),
            run.orchestrator_state(),
            run.token(),
        ];
        let names: std::collections::BTreeSet<_> = files.iter().map(|f| f.file_name()).collect();
        assert_eq!(names.len(), files.len(), "two files share a name");
        assert!(files.iter().all(|f| f.parent() == Some(Path::new("/runs/sac-7"))));
        assert_eq!(run.policy().file_name().and_then(|n| n.to_str()), Some(RunDir::POLICY_FILE));
        assert_eq!(run.run_id(), "sac-7");
    }
}
