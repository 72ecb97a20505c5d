//! Choosing the simulator configuration from `--profile` / `--config`.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use legnav_sim::SimConfig;

#[derive(Clone, Debug, clap::Args)]
pub struct ConfigArgs {
    /// Built-in simulator profile: `paper` (default), `legnav-sim`, or `paper-goal-4m` (paper with
    /// goal offsets and distance observed over 4 m instead of 16.97 m).
    #[arg(long, default_value = "paper")]
    pub profile: String,
    /// A complete simulator configuration in TOML (overrides --profile).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
}

impl ConfigArgs {
    pub fn load(&self) -> Result<SimConfig> {
        match &self.config {
            Some(path) => load_config_file(path),
            None => Ok(SimConfig::profile(&self.profile)?),
        }
    }
}

pub fn load_config_file(path: &Path) -> Result<SimConfig> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading config {}", path.display()))?;
    SimConfig::from_toml_str(&text).with_context(|| format!("in config {}", path.display()))
}

/// Writes the resolved configuration beside an output file, as `<output>.config.toml`.
pub fn write_resolved_config(cfg: &SimConfig, output: &Path) -> Result<PathBuf> {
    write_beside(output, ".config.toml", &cfg.to_toml_string())
}

/// Writes `text` beside `output` as `<output><suffix>`.
pub fn write_beside(output: &Path, suffix: &str, text: &str) -> Result<PathBuf> {
    let mut name = output.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    name.push(suffix);
    let path = output.with_file_name(name);
    std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

/// Which scenario to run, from the built-ins or from user files.
#[derive(Clone, Debug, clap::Args)]
pub struct ScenarioArgs {
    /// Scenario name (see `legnav scenarios list`); defaults to the first --scenario-file, else `random`.
    #[arg(long)]
    pub scenario: Option<String>,
    /// A scenario file (TOML) to add to the built-ins; may be given several times.
    #[arg(long, value_name = "FILE")]
    pub scenario_file: Vec<PathBuf>,
}

impl ScenarioArgs {
    /// The model with the built-in and user scenarios, and the name to run.
    pub fn model(&self, cfg: SimConfig) -> Result<(std::sync::Arc<legnav_sim::SimModel>, String)> {
        let mut scenarios = legnav_sim::scenario_file::builtin_scenarios();
        let mut first_user = None;
        for path in &self.scenario_file {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading scenario file {}", path.display()))?;
            let s = legnav_sim::scenario_file::FileScenario::from_toml(&text, &path.display().to_string())?;
            if scenarios.iter().any(|b| b.name() == legnav_sim::Scenario::name(&s)) {
                anyhow::bail!(
                    "scenario file {}: the name {:?} is already taken",
                    path.display(),
                    legnav_sim::Scenario::name(&s)
                );
            }
            first_user.get_or_insert_with(|| legnav_sim::Scenario::name(&s).to_string());
            scenarios.push(Box::new(s));
        }
        let name = self.scenario.clone().or(first_user).unwrap_or_else(|| "random".to_string());
        let model = legnav_sim::SimModel::with_scenarios(cfg, scenarios)?;
        model.scenario_index(&name)?;
        Ok((model, name))
    }
}
