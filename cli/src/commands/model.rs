//! `legnav model`: what a model is made of (parameter counts per part), and the weight
//! average of several policy files.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use legnav_policy::run_dir::RunDir;

use crate::profile::ConfigArgs;

#[derive(clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub what: ModelCommand,
}

#[derive(clap::Subcommand)]
pub enum ModelCommand {
    /// Parameter counts of a model with an algorithm's heads.
    Summary {
        #[arg(long, value_enum, default_value = "calf")]
        model: crate::commands::bench_learner::ModelKind,
        #[arg(long, value_enum, default_value = "sac")]
        algo: crate::commands::bench_rl::RlBenchAlgo,
        #[command(flatten)]
        config: ConfigArgs,
        #[arg(long)]
        json: bool,
    },
    /// The weight average of policy files of one network (stochastic weight averaging): the
    /// files named, or the last N snapshots of a run. A run's late snapshots average to a
    /// policy about as good as their mean or better, without picking one on a test seed.
    Average {
        /// Policy files to average.
        files: Vec<PathBuf>,
        /// Average the last `--last` snapshots of this run directory (its `snapshots/`).
        #[arg(long, requires = "last", conflicts_with = "files")]
        run: Option<PathBuf>,
        /// How many of the run's latest snapshots.
        #[arg(long, requires = "run")]
        last: Option<usize>,
        /// Only the run's snapshots at multiples of this many updates: the periodic ones
        /// (`[service] checkpoint_every_updates`), not those a stop leaves at its own count.
        #[arg(long, requires = "run")]
        every: Option<u64>,
        /// Where to write the average (refused if it exists, unless --force).
        #[arg(long)]
        out: PathBuf,
        /// Replace an existing `--out` (never one of the inputs).
        #[arg(long)]
        force: bool,
    },
}

pub fn run(args: Args) -> Result<()> {
    match args.what {
        ModelCommand::Summary { model, algo, config, json } => {
            let s = crate::commands::bench_learner::summary(model, algo, &config.load()?)?;
            if json {
                println!("{}", serde_json::to_string(&s)?);
            } else {
                println!("{} + {} heads, observation {} values", s.model, s.algo, s.observation_len);
                println!("{:<24} {:>10}", "encoder", s.encoder);
                println!("{:<24} {:>10}", "actor head", s.actor_head);
                if s.algo == "ppo" {
                    println!("{:<24} {:>10}", "value head", s.per_critic);
                } else {
                    println!("{:<24} {:>10}", format!("critics ({} ×)", s.critics), s.per_critic);
                    println!("{:<24} {:>10}", "log α", 1);
                }
                println!("{:<24} {:>10}", "total (without targets)", s.total);
            }
            Ok(())
        }
        ModelCommand::Average { files, run, last, every, out, force } => {
            average(files, run, last, every, out, force)
        }
    }
}

fn average(
    mut files: Vec<PathBuf>,
    run: Option<PathBuf>,
    last: Option<usize>,
    every: Option<u64>,
    out: PathBuf,
    force: bool,
) -> Result<()> {
    if let (Some(run), Some(last)) = (run, last) {
        let mut snapshots = RunDir::new(&run)
            .list_snapshots()
            .with_context(|| format!("reading the snapshots of {}", run.display()))?;
        let mut which = String::new();
        if let Some(every) = every {
            if every == 0 {
                bail!("--every 0: give the updates between the snapshots to keep (≥ 1)");
            }
            snapshots.retain(|s| s.updates % every == 0);
            which = format!(" at multiples of {every} updates");
        }
        if snapshots.len() < last {
            bail!(
                "{} has {} policy snapshots{which}, fewer than --last {last}",
                run.display(),
                snapshots.len()
            );
        }
        files = snapshots[snapshots.len() - last..].iter().map(|s| s.path.clone()).collect();
    }
    if files.len() < 2 {
        bail!("name at least two policy files, or a run with --run DIR --last N (N ≥ 2)");
    }
    if files.len() > legnav_policy::average::MAX_AVERAGED {
        bail!(
            "at most {} files can be averaged, {} given",
            legnav_policy::average::MAX_AVERAGED,
            files.len()
        );
    }
    let same_file = |f: &PathBuf| match (std::fs::canonicalize(f), std::fs::canonicalize(&out)) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    };
    if let Some(input) = files.iter().find(|f| same_file(f)) {
        bail!(
            "--out {} is one of the inputs ({}); write the average elsewhere",
            out.display(),
            input.display()
        );
    }
    if out.exists() && !force {
        bail!("{} exists; pass --force to replace it", out.display());
    }
    let bytes = files
        .iter()
        .map(|f| std::fs::read(f).with_context(|| format!("reading {}", f.display())))
        .collect::<Result<Vec<_>>>()?;
    let names: Vec<String> = files.iter().map(|f| f.display().to_string()).collect();
    let inputs: Vec<(&str, &[u8])> =
        names.iter().map(String::as_str).zip(bytes.iter().map(Vec::as_slice)).collect();
    let (header, averaged) = legnav_policy::average::average_policies(&inputs)?;
    legnav_policy::durable::write_atomically(&out, &averaged)?;
    let from = header.averaged_from.as_deref().unwrap_or_default();
    println!(
        "averaged {} policy files (updates {}..={}) into {}",
        files.len(),
        from.first().copied().unwrap_or_default(),
        from.last().copied().unwrap_or_default(),
        out.display()
    );
    Ok(())
}
