//! Choosing the simulator configuration from `--profile` / `--config`.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use legnav_sim::SimConfig;

#[derive(Clone, Debug, clap::Args)]
pub struct ConfigArgs {
    /// Built-in simulator profile: `paper` (default) or `legnav-sim`.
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
    let mut name = output.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    name.push(".config.toml");
    let path = output.with_file_name(name);
    std::fs::write(&path, cfg.to_toml_string()).with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}
