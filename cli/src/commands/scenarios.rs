//! `legnav scenarios list|show`.

use anyhow::{Result, bail};
use legnav_sim::scenario_file::BUILTIN_FILES;
use legnav_sim::scenario_file::FileScenario;

/// One line per built-in scenario: name, kind, registry index, summary.
pub fn list() -> Result<String> {
    let mut out = String::new();
    for (index, (file, text)) in BUILTIN_FILES.iter().enumerate() {
        let s = FileScenario::from_toml(text, file)?;
        let f = s.file();
        out.push_str(&format!("{:<22} {:<5} {:>2}  {}\n", f.name, f.kind.name(), index, f.summary));
    }
    Ok(out)
}

/// The file of a built-in scenario, as shipped.
pub fn show(name: &str) -> Result<&'static str> {
    match BUILTIN_FILES.iter().find(|(file, _)| file.trim_end_matches(".toml") == name) {
        Some((_, text)) => Ok(text),
        None => {
            let names: Vec<&str> = BUILTIN_FILES.iter().map(|(f, _)| f.trim_end_matches(".toml")).collect();
            bail!("no built-in scenario {name:?}; known: {}", names.join(", "))
        }
    }
}

#[derive(clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub what: ScenariosCommand,
}

#[derive(clap::Subcommand)]
pub enum ScenariosCommand {
    /// One line per scenario: name, kind (train/test), registry index, summary.
    List,
    /// Print a scenario's file.
    Show { name: String },
}

pub fn run(args: Args) -> Result<()> {
    match args.what {
        ScenariosCommand::List => {
            print!("{}", list()?);
            Ok(())
        }
        ScenariosCommand::Show { name } => {
            print!("{}", show(&name)?);
            Ok(())
        }
    }
}
