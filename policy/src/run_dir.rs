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
//!   snapshots/                  the policy at each checkpoint, kept when the preset says
//!     policy-u00080000-s00001280000.safetensors   (updates, env steps; `legnav eval --snapshots`)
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

use crate::policy_file::CheckpointError;

/// A policy kept from one checkpoint of a run (`RUN_DIR/snapshots/`).
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub struct Snapshot {
    /// Gradient steps (PPO: updates) the policy had taken.
    pub updates: u64,
    /// Env steps the run had collected.
    pub env_steps: u64,
    pub path: PathBuf,
}

impl Snapshot {
    /// `policy-u{updates:08}-s{env_steps:011}.safetensors`: zero-padded, so the names sort as
    /// the run went, and both counts are read back from the name alone.
    pub fn file_name(updates: u64, env_steps: u64) -> String {
        format!("policy-u{updates:08}-s{env_steps:011}.safetensors")
    }

    /// The counts in a snapshot's file name; `None` for any other name.
    pub fn parse_name(name: &str) -> Option<(u64, u64)> {
        let counts = name.strip_prefix("policy-u")?.strip_suffix(".safetensors")?;
        let (updates, env_steps) = counts.split_once("-s")?;
        let digits = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
        if !digits(updates) || !digits(env_steps) {
            return None;
        }
        Some((updates.parse().ok()?, env_steps.parse().ok()?))
    }
}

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

    pub fn snapshots(&self) -> PathBuf {
        self.root.join("snapshots")
    }

    /// Keeps `policy` (a policy file's bytes) as the snapshot at these counts, written
    /// atomically; an existing snapshot of the same counts (a resumed run repeating a
    /// checkpoint) is replaced.
    pub fn keep_snapshot(
        &self,
        updates: u64,
        env_steps: u64,
        policy: &[u8],
    ) -> Result<PathBuf, CheckpointError> {
        let dir = self.snapshots();
        std::fs::create_dir_all(&dir).map_err(crate::policy_file::io(&dir))?;
        let path = dir.join(Snapshot::file_name(updates, env_steps));
        crate::durable::write_atomically(&path, policy)?;
        Ok(path)
    }

    /// The run's snapshots in the order they were taken (by updates); other files in
    /// `snapshots/` are passed over. A run without the directory has none.
    pub fn list_snapshots(&self) -> std::io::Result<Vec<Snapshot>> {
        let dir = self.snapshots();
        let entries = match std::fs::read_dir(&dir) {
            Ok(entries) => entries,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
            Err(e) => return Err(e),
        };
        let mut found = Vec::new();
        for entry in entries {
            let entry = entry?;
            let name = entry.file_name();
            if let Some((updates, env_steps)) = name.to_str().and_then(Snapshot::parse_name) {
                found.push(Snapshot { updates, env_steps, path: entry.path() });
            }
        }
        found.sort();
        Ok(found)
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
            run.snapshots(),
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

    #[test]
    fn a_snapshot_name_gives_back_its_counts() {
        let name = Snapshot::file_name(80_000, 1_280_000);
        assert_eq!(name, "policy-u00080000-s00001280000.safetensors");
        assert_eq!(Snapshot::parse_name(&name), Some((80_000, 1_280_000)));
        // Counts past the padding still round-trip.
        let big = Snapshot::file_name(123_456_789, 98_765_432_101);
        assert_eq!(Snapshot::parse_name(&big), Some((123_456_789, 98_765_432_101)));
        for other in [
            "policy.safetensors",
            "policy-u-s1.safetensors",
            "policy-u1-s.safetensors",
            "policy-u+1-s2.safetensors",
            "policy-u1-s2.safetensors.partial-7",
            "policy-u1-s2-s3.safetensors",
            "policy-u99999999999999999999-s1.safetensors",
        ] {
            assert_eq!(Snapshot::parse_name(other), None, "{other}");
        }
    }

    #[test]
    fn kept_snapshots_are_listed_in_the_order_they_were_taken() {
        let dir = tempfile::tempdir().expect("tempdir");
        let run = RunDir::new(dir.path());
        assert_eq!(run.list_snapshots().expect("no directory is no snapshots"), vec![]);
        for (updates, steps, bytes) in
            [(10_000u64, 160_000u64, b"b"), (5_000, 80_000, b"a"), (100_000, 1_600_000, b"c")]
        {
            run.keep_snapshot(updates, steps, bytes).expect("kept");
        }
        std::fs::write(run.snapshots().join("notes.txt"), "not a snapshot").expect("write");
        let listed = run.list_snapshots().expect("listed");
        let counts: Vec<_> = listed.iter().map(|s| (s.updates, s.env_steps)).collect();
        assert_eq!(counts, vec![(5_000, 80_000), (10_000, 160_000), (100_000, 1_600_000)]);
        assert_eq!(std::fs::read(&listed[0].path).expect("read"), b"a");
        // The same counts again (a resumed run) replace the file.
        run.keep_snapshot(5_000, 80_000, b"again").expect("kept");
        assert_eq!(std::fs::read(&run.list_snapshots().expect("listed")[0].path).expect("read"), b"again");
    }
}
