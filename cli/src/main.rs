use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use legnav::commands::{bench, render, scan, scenarios, step};
use legnav::profile::{ConfigArgs, ScenarioArgs};

/// LegNav: train and evaluate robots that navigate among pedestrians seen as legs by a 2D LiDAR.
#[derive(Parser)]
#[command(name = "legnav", version, about)]
struct Cli {
    /// Worker threads for batched simulation (default: one per core).
    #[arg(long, global = true)]
    threads: Option<usize>,
    /// Log format on stderr.
    #[arg(long, global = true, value_enum, default_value = "text")]
    log_format: LogFormat,
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum LogFormat {
    Text,
    Json,
}

#[derive(Subcommand)]
enum Command {
    /// Print the noiseless LiDAR ranges of a JSON scene file as {"ranges": [...]}.
    Scan {
        #[arg(long, value_name = "FILE")]
        scene: PathBuf,
    },
    /// Step one environment and write a JSON-lines trace (the reset state, then one line per step).
    Step {
        #[command(flatten)]
        config: ConfigArgs,
        #[command(flatten)]
        scenario: ScenarioArgs,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 200)]
        steps: u64,
        #[arg(long, value_enum, default_value = "random")]
        actions: step::ActionMode,
        /// Upper end of the goal distance for scenarios that use the curriculum distance.
        #[arg(long, default_value_t = 9.0)]
        max_goal_distance: f32,
        #[arg(long, value_name = "FILE", default_value = "trace.jsonl")]
        trace: PathBuf,
    },
    /// Draw an episode (live, or replayed from a `legnav step` trace) as a GIF, a PNG or PNG frames.
    Render {
        #[command(flatten)]
        config: ConfigArgs,
        #[command(flatten)]
        scenario: ScenarioArgs,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// The robot's policy (trained checkpoints come with the learner).
        #[arg(long, value_enum, default_value = "random")]
        policy: step::ActionMode,
        #[arg(long, default_value_t = 200)]
        steps: u64,
        #[arg(long, default_value_t = 9.0)]
        max_goal_distance: f32,
        /// Replay this trace instead of simulating.
        #[arg(long, value_name = "FILE")]
        trace: Option<PathBuf>,
        /// `.gif` for the animation, `.png` for the last frame.
        #[arg(long, value_name = "FILE")]
        out: Option<PathBuf>,
        /// Also write every frame as DIR/frame_NNNNN.png.
        #[arg(long, value_name = "DIR")]
        frames: Option<PathBuf>,
        #[arg(long, default_value_t = 720)]
        width: u32,
        #[arg(long, default_value_t = 480)]
        height: u32,
        /// Hide the pedestrians' body rings and headings.
        #[arg(long)]
        no_bodies: bool,
    },
    /// The built-in scenarios.
    Scenarios {
        #[command(subcommand)]
        what: ScenariosCommand,
    },
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
}

#[derive(Subcommand)]
enum ScenariosCommand {
    /// One line per scenario: name, kind (train/test), registry index, summary.
    List,
    /// Print a scenario's file.
    Show { name: String },
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Train a learner from scratch on a small problem and evaluate it.
    Rl {
        #[arg(long, value_enum, default_value = "pendulum")]
        env: bench::RlEnv,
        #[arg(long, value_enum, default_value = "sac")]
        algo: bench::RlAlgo,
        #[arg(long, default_value_t = 20_000)]
        steps: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Deterministic evaluation episodes after training.
        #[arg(long, default_value_t = 30)]
        episodes: usize,
        #[arg(long)]
        json: bool,
    },
    /// Env-steps/s of the batched simulator with random actions.
    Sim {
        #[command(flatten)]
        config: ConfigArgs,
        /// Comma-separated batch sizes.
        #[arg(long, value_delimiter = ',', default_value = "1,64,1024,4096")]
        envs: Vec<usize>,
        #[command(flatten)]
        scenario: ScenarioArgs,
        /// Seconds timed per batch size.
        #[arg(long, default_value_t = 3.0)]
        seconds: f64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
    },
}

fn main() -> std::process::ExitCode {
    match run(Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            // The whole cause chain on one line; no backtrace for user errors.
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    match cli.log_format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
    if let Some(n) = cli.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()
            .context("configuring the thread pool")?;
    }
    match cli.command {
        Command::Scan { scene } => scan::run(&scene),
        Command::Step { config, scenario, seed, steps, actions, max_goal_distance, trace } => {
            step::run(&step::StepOptions {
                cfg: config.load()?,
                scenarios: scenario,
                seed,
                steps,
                actions,
                max_goal_distance,
                trace,
            })
        }
        Command::Render {
            config,
            scenario,
            seed,
            policy,
            steps,
            max_goal_distance,
            trace,
            out,
            frames,
            width,
            height,
            no_bodies,
        } => render::run(&render::RenderOptions {
            cfg: config.load()?,
            scenarios: scenario,
            seed,
            policy,
            steps,
            max_goal_distance,
            trace,
            out,
            frames,
            width,
            height,
            bodies: !no_bodies,
        }),
        Command::Scenarios { what: ScenariosCommand::List } => {
            print!("{}", scenarios::list()?);
            Ok(())
        }
        Command::Scenarios { what: ScenariosCommand::Show { name } } => {
            print!("{}", scenarios::show(&name)?);
            Ok(())
        }
        Command::Bench { what: BenchCommand::Rl { env, algo, steps, seed, episodes, json } } => {
            let r = bench::run_rl(env, algo, steps, seed, episodes)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!(
                    "{} {} steps {} seed {}: mean return {:.1} ± {:.1} over {} episodes, {:.0} env-steps/s",
                    r.algo,
                    r.env,
                    r.steps,
                    r.seed,
                    r.mean_return,
                    r.std_return,
                    r.episodes,
                    r.env_steps_per_s
                );
            }
            Ok(())
        }
        Command::Bench { what: BenchCommand::Sim { config, envs, scenario, seconds, seed, json } } => {
            let cfg = config.load()?;
            let report = bench::run_sim(&cfg, &scenario, &envs, seconds, seed)?;
            if json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                println!("profile {} scenario {}", report.profile, report.scenario);
                println!("{:>8} {:>8} {:>16}", "envs", "threads", "env-steps/s");
                for r in &report.results {
                    println!("{:>8} {:>8} {:>16.0}", r.envs, r.threads, r.env_steps_per_s);
                }
            }
            Ok(())
        }
    }
}
