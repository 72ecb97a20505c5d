//! `legnav model`: what a model is made of (parameter counts per part).

use anyhow::Result;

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
    }
}
