//! What the two single-process training loops (`train_offpolicy.rs`, `train_ppo.rs`) share:
//! their options, the outcome counts of a log window, and the run directory's creation.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use legnav_policy::device::ComputeDevice;
use legnav_policy::run_dir::RunDir;
use legnav_sim::SimConfig;
use legnav_sim::reward::Outcome;
use serde::Serialize;

pub struct TrainOptions {
    pub preset: Option<String>,
    pub config: Option<PathBuf>,
    pub run_dir: Option<PathBuf>,
    pub resume: Option<PathBuf>,
    /// A new run's `run.init_policy` (off-policy presets only).
    pub init_policy: Option<PathBuf>,
    pub steps: Option<usize>,
    /// Turns `run.keep_policy_snapshots` on (never off).
    pub keep_policy_snapshots: bool,
    pub seed: Option<u64>,
    pub envs: Option<usize>,
    /// Overrides the preset's `run.device`.
    pub device: Option<ComputeDevice>,
}

impl TrainOptions {
    /// Applies `--steps`, `--keep-policy-snapshots`, `--seed` and `--envs` to a preset's
    /// fields. A fresh run and a resumed one take them alike: on a resume they change the
    /// run's `config.toml` (written again at every start), as the service's overrides do, and a
    /// resumed run starts fresh episodes anyway, so a new seed or env count is safe there.
    pub fn override_fields(
        &self,
        total_env_steps: &mut usize,
        keep_snapshots: &mut bool,
        seed: &mut u64,
        envs: &mut usize,
    ) {
        if let Some(steps) = self.steps {
            *total_env_steps = steps;
        }
        *keep_snapshots |= self.keep_policy_snapshots;
        if let Some(s) = self.seed {
            *seed = s;
        }
        if let Some(n) = self.envs {
            *envs = n;
        }
    }
}

/// Outcome counts of the episodes that ended since the last log line.
#[derive(Clone, Debug, Default, Serialize)]
pub struct OutcomeCounts {
    pub episodes: usize,
    pub goal: usize,
    pub obstacle: usize,
    pub wall: usize,
    pub active_collision: usize,
    pub passive_collision: usize,
    pub timeout: usize,
}

impl OutcomeCounts {
    pub fn add(&mut self, outcome: Outcome) {
        self.episodes += 1;
        match outcome {
            Outcome::Goal => self.goal += 1,
            Outcome::Obstacle => self.obstacle += 1,
            Outcome::Wall => self.wall += 1,
            Outcome::ActiveCollision => self.active_collision += 1,
            Outcome::PassiveCollision => self.passive_collision += 1,
            Outcome::Timeout => self.timeout += 1,
        }
    }
    pub fn success_rate(&self) -> f64 {
        if self.episodes == 0 { f64::NAN } else { self.goal as f64 / self.episodes as f64 }
    }

    /// The TensorBoard scalars of a log window's episodes, with the mean training return.
    pub fn scalars(&self, mean_return: f32) -> Vec<(&'static str, f64)> {
        let share = |k: usize| if self.episodes == 0 { f64::NAN } else { k as f64 / self.episodes as f64 };
        vec![
            ("episode/return_mean", f64::from(mean_return)),
            ("episode/success_rate", self.success_rate()),
            ("episode/outcome/obstacle", share(self.obstacle)),
            ("episode/outcome/wall", share(self.wall)),
            ("episode/outcome/active_collision", share(self.active_collision)),
            ("episode/outcome/passive_collision", share(self.passive_collision)),
            ("episode/outcome/timeout", share(self.timeout)),
        ]
    }
}

/// `runs/<name>-<unix seconds>`.
pub fn default_run_dir(name: &str) -> PathBuf {
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
    PathBuf::from("runs").join(format!("{name}-{secs}"))
}

/// Refuses to start a new run where one already is.
pub fn refuse_existing_run(dir: &Path) -> Result<()> {
    if RunDir::new(dir).checkpoint().exists() {
        bail!(
            "{} already holds a run; continue it with --resume {0}, or pick another --run-dir",
            dir.display()
        );
    }
    Ok(())
}

/// Creates the run directory with its resolved preset and simulator configuration, and opens
/// its `progress.jsonl` for appending.
pub fn prepare_run_dir(dir: &Path, preset_toml: &str, sim: &SimConfig) -> Result<std::fs::File> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let run = RunDir::new(dir);
    for (path, text) in [(run.config(), preset_toml.to_string()), (run.sim_config(), sim.to_toml_string())] {
        legnav_policy::durable::write_atomically(&path, text.as_bytes())
            .with_context(|| format!("writing {}", path.display()))?;
    }
    let path = run.progress();
    std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)
        .with_context(|| format!("opening {}", path.display()))
}
