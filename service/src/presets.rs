//! Loading a training preset: built in by name, from a TOML file, or the one a run directory
//! was started with; and the orchestrator's curriculum settings of a preset.

use std::path::Path;

use anyhow::{Context, Result};
use legnav_orchestrator::CurriculumConfig;
use legnav_policy::preset::TrainPreset;
use legnav_policy::run_dir::RunDir;

pub fn load_preset(preset: Option<&str>, config: Option<&Path>) -> Result<TrainPreset> {
    Ok(match (config, preset) {
        (Some(path), _) => {
            let text =
                std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
            TrainPreset::from_toml(&text, &path.display().to_string())?
        }
        (None, Some(name)) => TrainPreset::builtin(name)?,
        (None, None) => TrainPreset::builtin("smoke")?,
    })
}

/// The resolved preset a run directory was started with.
pub fn run_preset(dir: &Path) -> Result<TrainPreset> {
    let path = RunDir::new(dir).config();
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("{} is not a run directory (no config.toml)", dir.display()))?;
    Ok(TrainPreset::from_toml(&text, &path.display().to_string())?)
}

pub(crate) fn curriculum_config(p: &TrainPreset) -> CurriculumConfig {
    CurriculumConfig {
        enabled: p.curriculum.enabled,
        window_episodes: p.curriculum.window_episodes,
        max_distance_step: p.curriculum.max_distance_step,
        ghost_follows_curriculum: p.ghost_follows_curriculum(),
        fixed_ghost_probability: f64::from(p.sim.ghost_probability),
        fixed_goal_distance: f64::from(p.sim.max_goal_distance),
        fixed_scenarios: p.sim.scenarios.clone(),
    }
}
