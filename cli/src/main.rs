//! The `legnav` binary: parses the command line, sets up logging and the thread pool, and hands
//! each command to its module in `legnav::commands` (one module per command, with its `Args`).

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use legnav::commands::{
    actor, bench, eval, learner, model, orchestrator, render, report, robot, scan, scenarios, status, step,
    train,
};

// burn's CPU backend allocates and frees large tensors on every operation; glibc hands them
// back to the kernel each time (munmap + TLB shootdowns cost a quarter of a CALF update).
// mimalloc keeps them. (LibTorch's tensors bypass it: `torch_malloc.rs`.)
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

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
    Scan(scan::Args),
    /// Step one environment and write a JSON-lines trace (the reset state, then one line per step).
    Step(step::Args),
    /// Draw an episode (live, or replayed from a `legnav step` trace) as a GIF, a PNG or PNG frames.
    Render(render::Args),
    /// Evaluate policies and planners the way the paper does: the table (Table 3), the dashboard
    /// (Fig. 9 and 10) or a custom grid, into Markdown / CSV / JSON / PNG and per-episode JSONL.
    Eval(eval::Args),
    /// The built-in scenarios.
    Scenarios(scenarios::Args),
    /// A controller on a ROS 2 robot (`drive`), or a LegNav episode posing as a ROS 2 robot
    /// (`sim`); DDS through RustDDS, no ROS installation needed. See docs/robot.md.
    Robot(robot::Args),
    /// Train a policy: the learner (orchestrator embedded) and N actors as local processes over
    /// gRPC, or `--single-process` for the reference loop in this process.
    Train(train::Args),
    /// The learner role (with the orchestrator embedded), for clusters and `legnav train`.
    Learner(learner::Args),
    /// The orchestrator role on its own (clusters): curriculum, actor registry, run status,
    /// `/metrics` and the dashboard; the learner's counters are polled from it.
    Orchestrator(orchestrator::Args),
    /// The actor role: steps B environments and streams trajectories to the learner.
    Actor(actor::Args),
    /// Learning curves of a training run (Fig. 8 of the paper) from its TensorBoard scalars.
    Report(report::Args),
    /// A live view of a running training.
    Status(status::Args),
    /// Networks.
    Model(model::Args),
    /// Benchmarks.
    Bench(bench::Args),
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
    // ros2-client 0.12 drops a node's own writers after its DDS participant has stopped, and
    // RustDDS logs an ERROR for each on every clean exit of `legnav robot`; RUST_LOG shows them.
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,rustdds::dds::pubsub=off"));
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    match cli.log_format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
    #[cfg(all(feature = "tch", target_os = "linux", target_env = "gnu"))]
    match legnav::torch_malloc::keep_freed_memory() {
        None => tracing::debug!("GLIBC_TUNABLES sets glibc's allocator; LibTorch's heap left as set"),
        Some(refused) if refused.is_empty() => {}
        Some(refused) => tracing::warn!(?refused, "glibc refused heap settings for LibTorch's tensors"),
    }
    if let Some(n) = cli.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()
            .context("configuring the thread pool")?;
    }
    match cli.command {
        Command::Scan(args) => scan::run(args),
        Command::Step(args) => step::run(args),
        Command::Render(args) => render::run(args),
        Command::Eval(args) => eval::run(args),
        Command::Scenarios(args) => scenarios::run(args),
        Command::Robot(args) => robot::run(args),
        Command::Train(args) => train::run(args),
        Command::Learner(args) => learner::run(args),
        Command::Orchestrator(args) => orchestrator::run(args),
        Command::Actor(args) => actor::run(args),
        Command::Report(args) => report::run(args),
        Command::Status(args) => status::run(args),
        Command::Model(args) => model::run(args),
        Command::Bench(args) => bench::run(args),
    }
}
