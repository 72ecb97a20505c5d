//! `legnav report`: a run's learning curves (Fig. 8 of the paper) from its TensorBoard scalars.

use std::path::PathBuf;

use anyhow::Result;

use legnav_policy::run_dir::RunDir;

#[derive(clap::Args)]
pub struct Args {
    /// The run directory (`legnav train --run-dir`).
    pub run_dir: PathBuf,
    /// The PNG to write (default: RUN_DIR/learning-curves.png).
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
}

pub fn run(args: Args) -> Result<()> {
    let Args { run_dir, out } = args;
    let run = RunDir::new(&run_dir);
    let dir = run.tensorboard();
    if !dir.is_dir() {
        anyhow::bail!(
            "{} has no tensorboard/ directory: is it a `legnav train` run directory?",
            run_dir.display()
        );
    }
    let series = legnav_learner::tensorboard::read_dir(&dir)?;
    let out = out.unwrap_or_else(|| run.learning_curves());
    let name =
        legnav_service::preset::TrainPreset::of_run(&run_dir).map_or_else(|_| "run".to_string(), |p| p.name);
    let title = format!("{} ({name})", run_dir.display());
    legnav_eval::report::curves::write_learning_curves(&series, &title, &out)?;
    println!("{}", out.display());
    Ok(())
}
