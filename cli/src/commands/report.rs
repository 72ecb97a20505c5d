//! `legnav report`: a run's learning curves (Fig. 8 of the paper) and when it reached each
//! curriculum level, from its TensorBoard scalars.

use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::{Context, Result};

use legnav_eval::report::milestones::{self, RunPoint};
use legnav_learner::tensorboard::TimedSeries;
use legnav_policy::run_dir::RunDir;

#[derive(clap::Args)]
pub struct Args {
    /// The run directory (`legnav train --run-dir`).
    pub run_dir: PathBuf,
    /// The PNG to write (default: RUN_DIR/learning-curves.png); the milestones (env steps,
    /// gradient steps and wall time to each curriculum level) go beside it as `.md` and to
    /// stdout.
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
    let timed = legnav_learner::tensorboard::read_dir_timed(&dir)?;
    let series = legnav_learner::tensorboard::untimed(&timed);
    let out = out.unwrap_or_else(|| run.learning_curves());
    let name =
        legnav_service::preset::TrainPreset::of_run(&run_dir).map_or_else(|_| "run".to_string(), |p| p.name);
    let title = format!("{} ({name})", run_dir.display());
    legnav_eval::report::curves::write_learning_curves(&series, &title, &out)?;
    let table = milestones::markdown(
        &milestones::milestones(&run_points(&timed), &legnav_orchestrator::curriculum::TRAINING_SCENARIOS),
        &format!("Milestones of {title}, from its TensorBoard scalars."),
    );
    let md = out.with_extension("md");
    std::fs::write(&md, &table).with_context(|| format!("writing {}", md.display()))?;
    print!("{table}\n{}\n{}\n", out.display(), md.display());
    Ok(())
}

/// The run's logged points: the curriculum level where the run has one (the service), else the
/// success rate's points, each with the gradient steps logged with it (same step, nearest
/// wall time: a resumed run logs some steps twice).
fn run_points(timed: &TimedSeries) -> Vec<RunPoint> {
    let timeline = timed.get("curriculum/level").map(|p| (p, true));
    let Some((points, has_level)) =
        timeline.or_else(|| timed.get("episode/success_rate").map(|p| (p, false)))
    else {
        return Vec::new();
    };
    let mut updates: HashMap<u64, Vec<(f64, u64)>> = HashMap::new();
    for p in timed.get("train/gradient_steps").into_iter().flatten() {
        updates.entry(p.step).or_default().push((p.wall_time, p.value as u64));
    }
    points
        .iter()
        .map(|p| RunPoint {
            env_steps: p.step,
            wall_time: p.wall_time,
            level: has_level.then_some(p.value),
            updates: updates.get(&p.step).and_then(|at| {
                at.iter()
                    .min_by(|a, b| (a.0 - p.wall_time).abs().total_cmp(&(b.0 - p.wall_time).abs()))
                    .map(|u| u.1)
            }),
        })
        .collect()
}
