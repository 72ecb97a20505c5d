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

/// Tells mimalloc never to give freed pages back to the kernel. By default it does so a
/// second after they are freed, and the learner's multi-megabyte tensors (a CALF update's
/// im2col buffers reach 26 MB) then come back as fresh pages that the kernel zeroes on first
/// touch: 15 k page faults in 5 s of CALF-TQC updates, 5 % of the update in `clear_page`,
/// against 0.5 k with the pages kept. The process holds its peak, which it reaches on every
/// update anyway.
fn keep_freed_pages() {
    // SAFETY: `mi_option_set` only stores an integer option; it is thread-safe and valid at any
    // time, and `mi_option_purge_delay` is one of its options (−1: never purge).
    #[allow(unsafe_code)]
    unsafe {
        libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1);
    }
}

/// `mi_option_purge_delay` in mimalloc's `mi_option_e` (v2 and v3), which `libmimalloc-sys`
/// does not name.
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// LegNav: train and evaluate robots that navigate among pedestrians seen as legs by a 2D LiDAR.
#[derive(Parser)]
#[command(name = "legnav", version, about)]
struct Cli {
    /// Worker threads (default: one per core, and one more for commands whose work is learner
    /// updates: `learner`, `train --single-process`, `bench learner`, `bench rl`; the learner
    /// that `legnav train` starts beside its actors keeps one per core).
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
    keep_freed_pages();
    match run(Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            // The whole cause chain on one line; no backtrace for user errors.
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

impl Command {
    /// Whether this command's own work is the learner's gradient steps (see [`learner_threads`]).
    /// Not the learner `legnav train` starts (`--supervisor-pid`): it shares its cores with the
    /// actors (`bench train --preset smoke --actors 1`: 509 / 515 env-steps/s with the extra
    /// thread, 547 / 566 without).
    fn runs_learner_updates(&self) -> bool {
        match self {
            Self::Learner(args) => args.supervisor_pid.is_none(),
            Self::Train(args) => args.single_process,
            Self::Bench(args) => {
                matches!(args.what, bench::BenchCommand::Learner { .. } | bench::BenchCommand::Rl { .. })
            }
            _ => false,
        }
    }
}

/// The thread pool of a process that runs learner updates, when `--threads` does not say: one
/// thread more than the cores. flex runs a batched product of four or more matrices one matrix
/// per thread, so TQC's five critics on two threads go three and two, and one core idles for a
/// fifth of every critic product; three threads let the kernel share two cores out evenly.
/// Measured on 2 cores: Pendulum TQC 42 → 47 env-steps/s, CALF-TQC 8.1 → 9.2 gradient steps/s,
/// CALF-SAC (whose two critics split evenly) unchanged. Values do not depend on the thread
/// count, so this changes speed only.
fn learner_threads(cores: usize) -> usize {
    cores + 1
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
    let threads = cli.threads.or_else(|| {
        let cores = std::thread::available_parallelism().map_or(1, usize::from);
        cli.command.runs_learner_updates().then(|| learner_threads(cores))
    });
    if let Some(n) = threads {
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

#[cfg(test)]
mod tests {
    use clap::Parser;

    /// Learner updates get one thread more than the cores, nothing else does.
    #[test]
    fn only_learner_commands_get_the_extra_thread() {
        let runs = |line: &str| {
            let cli = super::Cli::try_parse_from(line.split_whitespace()).unwrap();
            cli.command.runs_learner_updates()
        };
        assert!(runs("legnav bench rl --env pendulum --algo tqc"));
        assert!(runs("legnav bench learner --algo sac,tqc"));
        assert!(runs("legnav train --single-process --preset smoke"));
        assert!(!runs("legnav train --preset smoke"));
        assert!(runs("legnav learner --config c.toml --run-dir run"));
        assert!(!runs("legnav learner --config c.toml --run-dir run --supervisor-pid 1"));
        assert!(!runs("legnav bench sim"));
        assert!(!runs("legnav eval --policy mppi --out out"));
        assert_eq!(super::learner_threads(2), 3);
    }

    /// `legnav train --help` names every built-in preset (its list had fallen behind).
    #[test]
    fn the_train_help_names_every_built_in_preset() {
        use clap::CommandFactory;
        let cli = super::Cli::command();
        let train = cli.find_subcommand("train").unwrap();
        let preset = train.get_arguments().find(|a| a.get_id() == "preset").unwrap();
        let help = preset.get_help().unwrap().to_string();
        let names = legnav_service::preset::TrainPreset::builtin_names()
            .into_iter()
            .chain(legnav_service::preset::PpoPreset::builtin_names());
        for name in names {
            assert!(help.split([' ', ',']).any(|w| w == name), "{name} is not in {help:?}");
        }
    }

    /// Option 15 is the purge delay: its default, 1000 ms, is no other option's, and setting it
    /// reads back.
    #[test]
    #[allow(unsafe_code)]
    fn the_option_set_is_the_purge_delay() {
        // SAFETY: reading an integer option.
        let default = unsafe { libmimalloc_sys::mi_option_get(super::MI_OPTION_PURGE_DELAY) };
        assert_eq!(default, 1000, "not mimalloc's purge delay (or MIMALLOC_PURGE_DELAY is set)");
        super::keep_freed_pages();
        // SAFETY: as above.
        assert_eq!(unsafe { libmimalloc_sys::mi_option_get(super::MI_OPTION_PURGE_DELAY) }, -1);
    }
}
