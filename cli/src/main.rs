use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use legnav::commands::{bench, eval, learner, render, robot, scan, scenarios, service, step, train};
use legnav::profile::{ConfigArgs, ScenarioArgs};
use legnav_transport::TransportKind;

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
enum SuiteArg {
    Table,
    Dashboard,
    Custom,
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
        /// Re-run an evaluated episode from this `legnav eval --out` directory, with its
        /// controller (pick it with --controller, --cell and --episode as in episodes.jsonl).
        #[arg(long, value_name = "DIR", conflicts_with = "trace")]
        eval: Option<PathBuf>,
        /// With --eval: the controller's label (default: the first evaluated).
        #[arg(long, requires = "eval")]
        controller: Option<String>,
        /// With --eval: the cell (`cell` in episodes.jsonl).
        #[arg(long, default_value_t = 0, requires = "eval")]
        cell: usize,
        /// With --eval: the episode within the cell (`episode` in episodes.jsonl).
        #[arg(long, default_value_t = 0, requires = "eval")]
        episode: u64,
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
    /// Evaluate policies and planners the way the paper does: the table (Table 3), the dashboard
    /// (Fig. 9 and 10) or a custom grid, into Markdown / CSV / JSON / PNG and per-episode JSONL.
    Eval {
        #[command(flatten)]
        config: ConfigArgs,
        /// `zero`, `straight`, `dwa[:FILE.toml]`, `mppi[:FILE.toml]`, a policy file or a run directory; `LABEL=SPEC`
        /// names the row. Give it once per method.
        #[arg(long = "policy", required = true)]
        policies: Vec<String>,
        #[arg(long, value_enum, default_value = "table")]
        suite: SuiteArg,
        /// Episodes per cell (per scenario for the table, per scenario and v_max for the dashboard).
        #[arg(long, default_value_t = 32)]
        episodes: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Scenarios (default: the six test scenarios).
        #[arg(long, value_delimiter = ',')]
        scenarios: Vec<String>,
        /// Fixed v_max values for `--suite custom` (default: U[0.2, 2.0] per episode).
        #[arg(long, value_delimiter = ',')]
        vmax: Vec<f32>,
        /// Evaluate only the first waypoint of multi-waypoint scenarios (the public code's table).
        #[arg(long)]
        first_waypoint: bool,
        /// Extra scenario files (TOML) to evaluate on.
        #[arg(long, value_name = "FILE")]
        scenario_file: Vec<PathBuf>,
        /// Environments stepped together.
        #[arg(long, default_value_t = 64)]
        batch: usize,
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
    },
    /// The built-in scenarios.
    Scenarios {
        #[command(subcommand)]
        what: ScenariosCommand,
    },
    /// A controller on a ROS 2 robot (`drive`), or a LegNav episode posing as a ROS 2 robot
    /// (`sim`); DDS through RustDDS, no ROS installation needed. See docs/robot.md.
    Robot {
        #[command(subcommand)]
        what: RobotCommand,
    },
    /// Train a policy: the learner (orchestrator embedded) and N actors as local processes over
    /// gRPC, or `--single-process` for the reference loop in this process.
    Train {
        /// Run everything in this process (the reference the service is checked against).
        #[arg(long)]
        single_process: bool,
        /// A built-in preset: smoke, sac-quick, tqc-quick.
        #[arg(long, conflicts_with = "config")]
        preset: Option<String>,
        /// A preset file (TOML; see `policy/presets/`).
        #[arg(long, value_name = "FILE")]
        config: Option<PathBuf>,
        /// Where checkpoints, logs and the resolved config go (default runs/<preset>-<time>).
        #[arg(long, value_name = "DIR")]
        run_dir: Option<PathBuf>,
        /// Continue the run in DIR from its checkpoint.
        #[arg(long, value_name = "DIR", conflicts_with_all = ["preset", "config", "run_dir"])]
        resume: Option<PathBuf>,
        /// Override the preset's total env steps.
        #[arg(long)]
        steps: Option<usize>,
        #[arg(long)]
        seed: Option<u64>,
        /// Single-process: override the number of environments.
        #[arg(long)]
        envs: Option<usize>,
        /// Where the learner's networks run: `flex` (pure-Rust CPU), or with the `tch` / `cuda`
        /// cargo features `libtorch` and `cuda:N` (default: the preset's `run.device`).
        #[arg(long, value_name = "DEVICE")]
        device: Option<legnav_policy::device::ComputeDevice>,
        /// Service: number of actor processes.
        #[arg(long)]
        actors: Option<usize>,
        /// Service: environments per actor.
        #[arg(long)]
        envs_per_actor: Option<usize>,
        /// Service data plane for chunks and weights: `shm` (iceoryx2 shared memory, the local
        /// default) or `grpc`. The control plane is gRPC either way.
        #[arg(long, default_value = "shm")]
        transport: TransportKind,
        /// File holding the run's shared token (else $LEGNAV_TOKEN; never a command-line
        /// value, which every user can read in the process list).
        #[arg(long, value_name = "FILE")]
        token_file: Option<PathBuf>,
        /// The learner's Prometheus `/metrics` (port 0: any free port, written to
        /// RUN_DIR/metrics.addr; `off`: none). With a fixed port P, actor i serves on P + 1 + i.
        #[arg(long, default_value = "127.0.0.1:0")]
        metrics_addr: String,
    },
    /// The learner role (with the orchestrator embedded), for clusters and `legnav train`.
    Learner {
        #[arg(long, conflicts_with = "config")]
        preset: Option<String>,
        #[arg(long, value_name = "FILE")]
        config: Option<PathBuf>,
        #[arg(long, value_name = "DIR")]
        run_dir: PathBuf,
        /// Address to serve gRPC on (port 0 picks one; the bound address goes to DIR/learner.addr).
        #[arg(long, default_value = "127.0.0.1:50051")]
        listen: String,
        /// Continue from DIR/checkpoint.
        #[arg(long)]
        resume: bool,
        /// Where the learner's networks run: `flex` (pure-Rust CPU), or with the `tch` / `cuda`
        /// cargo features `libtorch` and `cuda:N` (default: the preset's `run.device`).
        #[arg(long, value_name = "DEVICE")]
        device: Option<legnav_policy::device::ComputeDevice>,
        /// File holding the run's shared token (else $LEGNAV_TOKEN; never a command-line
        /// value, which every user can read in the process list).
        #[arg(long, value_name = "FILE")]
        token_file: Option<PathBuf>,
        /// `shm`: serve chunks and weights over iceoryx2 for actors on this host as well as
        /// over gRPC; `grpc`: gRPC only.
        #[arg(long, default_value = "shm")]
        transport: TransportKind,
        /// The orchestrator's address when it runs as a process of its own
        /// (`legnav orchestrator`); without it the orchestrator is embedded.
        #[arg(long, value_name = "URL")]
        orchestrator: Option<String>,
        #[command(flatten)]
        tls: service::TlsArgs,
        /// Prometheus `/metrics` (port 0: any free port, written to DIR/metrics.addr; `off`).
        #[arg(long, default_value = "127.0.0.1:0")]
        metrics_addr: String,
        /// Set by `legnav train`: stop (with a final checkpoint) when this process is no
        /// longer the parent.
        #[arg(long, hide = true)]
        supervisor_pid: Option<u32>,
    },
    /// The orchestrator role on its own (clusters): curriculum, actor registry, run status,
    /// `/metrics` and the dashboard; the learner's counters are polled from it.
    Orchestrator {
        #[arg(long, conflicts_with = "config")]
        preset: Option<String>,
        #[arg(long, value_name = "FILE")]
        config: Option<PathBuf>,
        /// Where its state (the curriculum), its address and the TensorBoard scalars go.
        #[arg(long, value_name = "DIR")]
        run_dir: PathBuf,
        #[arg(long, default_value = "127.0.0.1:50052")]
        listen: String,
        /// The learner's gRPC address, e.g. http://learner:50051.
        #[arg(long, value_name = "URL")]
        learner: String,
        /// File holding the run's shared token (else $LEGNAV_TOKEN).
        #[arg(long, value_name = "FILE")]
        token_file: Option<PathBuf>,
        /// Prometheus `/metrics` and the dashboard (port 0: any free port; `off`).
        #[arg(long, default_value = "127.0.0.1:0")]
        metrics_addr: String,
        #[command(flatten)]
        tls: service::TlsArgs,
    },
    /// The actor role: steps B environments and streams trajectories to the learner.
    Actor {
        /// The learner's gRPC address, e.g. http://127.0.0.1:50051.
        #[arg(long)]
        learner: String,
        /// The orchestrator's address if it runs apart from the learner.
        #[arg(long)]
        orchestrator: Option<String>,
        #[arg(long)]
        id: Option<u32>,
        #[arg(long, default_value = "actor")]
        name: String,
        /// The run's preset (TOML): its envs per actor, chunk steps and simulator profile are
        /// this actor's defaults (the flags below override them).
        #[arg(long, value_name = "FILE")]
        config: Option<PathBuf>,
        /// Environments (default: the preset's envs per actor, else 16).
        #[arg(long)]
        envs: Option<usize>,
        /// Steps per chunk (default: the preset's, else 16).
        #[arg(long)]
        chunk_steps: Option<usize>,
        /// Simulator profile (default: the preset's, else `paper`).
        #[arg(long)]
        profile: Option<String>,
        /// File holding the run's shared token (else $LEGNAV_TOKEN; never a command-line
        /// value, which every user can read in the process list).
        #[arg(long, value_name = "FILE")]
        token_file: Option<PathBuf>,
        /// Data plane: `grpc` (any host) or `shm` (iceoryx2, on the learner's host).
        #[arg(long, default_value = "grpc")]
        transport: TransportKind,
        #[command(flatten)]
        tls: service::TlsArgs,
        /// Stop after this many env steps (0: until the learner goes away).
        #[arg(long, default_value_t = 0)]
        max_steps: u64,
        /// Give up after the learner has been unreachable this many seconds.
        #[arg(long, default_value_t = 60)]
        connect_timeout: u64,
        /// Prometheus `/metrics` (port 0: any free port, logged; `off`).
        #[arg(long, default_value = "127.0.0.1:0")]
        metrics_addr: String,
        /// Set by `legnav train`: stop when this process is no longer the parent.
        #[arg(long, hide = true)]
        supervisor_pid: Option<u32>,
    },
    /// Learning curves of a training run (Fig. 8 of the paper) from its TensorBoard scalars.
    Report {
        /// The run directory (`legnav train --run-dir`).
        run_dir: PathBuf,
        /// The PNG to write (default: RUN_DIR/learning-curves.png).
        #[arg(long, value_name = "FILE")]
        out: Option<PathBuf>,
    },
    /// A live view of a running training.
    Status {
        #[arg(long, default_value = "http://127.0.0.1:50051")]
        addr: String,
        #[arg(long)]
        json: bool,
        /// File holding the run's token (else $LEGNAV_TOKEN).
        #[arg(long, value_name = "FILE")]
        token_file: Option<PathBuf>,
        #[command(flatten)]
        tls: service::TlsArgs,
    },
    /// Networks.
    Model {
        #[command(subcommand)]
        what: ModelCommand,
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
enum RobotCommand {
    /// Subscribe to the robot's LaserScan and Odometry, publish Twist (or TwistStamped) from a
    /// policy or planner every control period. Ctrl-C stops the robot and the node.
    Drive {
        #[command(flatten)]
        config: ConfigArgs,
        /// `zero`, `straight`, `dwa[:FILE.toml]`, `mppi[:FILE.toml]`, a policy file or a run directory.
        #[arg(long)]
        policy: String,
        /// The robot's topics, LiDAR mounting, limits and goals (TOML; see deploy/robot/).
        #[arg(long, value_name = "FILE")]
        robot: Option<PathBuf>,
        /// A waypoint X,Y (metres); repeat for a chain, the last is the goal.
        #[arg(long = "goal", value_name = "X,Y", value_parser = robot::parse_point)]
        goals: Vec<[f32; 2]>,
        /// Waypoints from a JSON file (`legnav robot sim --waypoints-out` writes one).
        #[arg(long, value_name = "FILE", conflicts_with = "goals")]
        waypoints: Option<PathBuf>,
        /// The frame of --goal: `start` (relative to the robot's pose at the first control step) or `odom`.
        #[arg(long, value_enum)]
        waypoint_frame: Option<robot::FrameArg>,
        /// The speed limit the policy is conditioned on, m/s.
        #[arg(long)]
        vmax: Option<f32>,
        /// Act every control period (`timer`) or on every new scan (`scan`).
        #[arg(long, value_enum)]
        tick: Option<robot::TickArg>,
        #[command(flatten)]
        link: robot::LinkArgs,
        /// End once the last waypoint is reached.
        #[arg(long)]
        exit_on_arrival: bool,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Write one JSON line per control step, and the resolved configs beside it.
        #[arg(long, value_name = "FILE")]
        record: Option<PathBuf>,
    },
    /// Run one LegNav episode as a ROS 2 robot: publish /scan and /odom, obey /cmd_vel, until
    /// the episode ends.
    Sim {
        #[command(flatten)]
        config: ConfigArgs,
        #[command(flatten)]
        scenario: ScenarioArgs,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Which episode of the seed's stream (as `legnav eval` numbers them within a cell).
        #[arg(long, default_value_t = 0)]
        episode: u64,
        #[arg(long, default_value_t = 0.9)]
        vmax: f32,
        #[arg(long, default_value_t = 9.0)]
        max_goal_distance: f32,
        /// Topics and frames of the simulated robot (TOML).
        #[arg(long, value_name = "FILE")]
        robot: Option<PathBuf>,
        /// Step only when the TwistStamped answering the current scan arrives (implies --stamped).
        #[arg(long)]
        lockstep: bool,
        #[command(flatten)]
        link: robot::LinkArgs,
        /// Write the episode's waypoints (odometry frame) as JSON for `legnav robot drive --waypoints`.
        #[arg(long, value_name = "FILE")]
        waypoints_out: Option<PathBuf>,
        /// Write one JSON line per step (pose, command, outcome).
        #[arg(long, value_name = "FILE")]
        record: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum ModelCommand {
    /// Parameter counts of a model with an algorithm's heads.
    Summary {
        #[arg(long, value_enum, default_value = "calf")]
        model: learner::ModelKind,
        #[arg(long, value_enum, default_value = "sac")]
        algo: bench::RlBenchAlgo,
        #[command(flatten)]
        config: ConfigArgs,
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum BenchCommand {
    /// The data plane alone: chunk throughput and round trips, weight broadcast delays, for
    /// iceoryx2 shared memory and gRPC on loopback.
    Transport {
        #[arg(long, value_delimiter = ',', default_value = "shm,grpc")]
        transport: Vec<TransportKind>,
        /// Comma-separated numbers of actor threads pushing chunks.
        #[arg(long, value_delimiter = ',', default_value = "1,4")]
        clients: Vec<usize>,
        /// Comma-separated numbers of weight subscribers.
        #[arg(long, value_delimiter = ',', default_value = "1,4")]
        subscribers: Vec<usize>,
        /// Envs per chunk.
        #[arg(long, default_value_t = 64)]
        envs: usize,
        /// Steps per chunk.
        #[arg(long, default_value_t = 16)]
        steps: usize,
        /// Size of the weight blob in bytes.
        #[arg(long, default_value_t = 1_500_000)]
        weights_bytes: usize,
        /// Seconds per chunk measurement (the weights run publishes every 20 ms as long).
        #[arg(long, default_value_t = 3.0)]
        seconds: f64,
        #[arg(long)]
        json: bool,
    },
    /// Gradient steps/s of the learner and acting passes/s, on LegNav observations.
    Learner {
        #[arg(long, value_enum, default_value = "calf")]
        model: learner::ModelKind,
        /// Comma-separated algorithms.
        #[arg(long, value_enum, value_delimiter = ',', default_value = "sac")]
        algo: Vec<bench::RlAlgo>,
        /// Comma-separated training batch sizes.
        #[arg(long, value_delimiter = ',', default_value = "256")]
        batch: Vec<usize>,
        /// Comma-separated acting batch sizes (timed with and without the token cache).
        #[arg(long, value_delimiter = ',', default_value = "1,256")]
        act_batch: Vec<usize>,
        /// Time the gradient steps only, without the acting windows.
        #[arg(long, conflicts_with = "act_batch")]
        no_acting: bool,
        /// Seconds timed per measurement window.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
        /// Timed windows per measurement; the reported rate is their median (all are in `rounds`).
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
        rounds: u32,
        /// The learner's device: `flex`, or with the `tch` / `cuda` features `libtorch`, `cuda:N`.
        #[arg(long, default_value = "flex")]
        device: legnav_policy::device::ComputeDevice,
        #[command(flatten)]
        config: ConfigArgs,
        #[arg(long)]
        json: bool,
    },
    /// Train a learner from scratch on a small problem and evaluate it.
    Rl {
        #[arg(long, value_enum, default_value = "pendulum")]
        env: bench::RlEnv,
        #[arg(long, value_enum, default_value = "sac")]
        algo: bench::RlBenchAlgo,
        /// Env steps of training (PPO rounds up to whole rollouts).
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
    /// End-to-end env-steps/s of `legnav train` (learner + N actor processes) against the
    /// single-process loop with the same preset, env count and samples-per-insert ratio.
    Train {
        #[arg(long, default_value = "smoke")]
        preset: String,
        /// Comma-separated actor counts (each compared with a single process of as many envs).
        #[arg(long, value_delimiter = ',', default_value = "1,2")]
        actors: Vec<usize>,
        /// Comma-separated data planes to time the service with.
        #[arg(long, value_delimiter = ',', default_value = "shm,grpc")]
        transport: Vec<TransportKind>,
        /// Seconds timed per run, after its warm-up.
        #[arg(long, default_value_t = 30.0)]
        seconds: f64,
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

fn run_robot(what: RobotCommand) -> Result<()> {
    match what {
        RobotCommand::Drive {
            config,
            policy,
            robot: robot_file,
            goals,
            waypoints,
            waypoint_frame,
            vmax,
            tick,
            link,
            exit_on_arrival,
            seed,
            record,
        } => {
            let mut cfg = robot::load_robot_config(robot_file.as_deref())?;
            if let Some(file) = waypoints {
                let w = robot::read_waypoints(&file)?;
                cfg.waypoints = w.waypoints;
                cfg.waypoint_frame = w.frame;
            } else if !goals.is_empty() {
                cfg.waypoints = goals;
            }
            if let Some(f) = waypoint_frame {
                cfg.waypoint_frame = f.into();
            }
            cfg.v_max = vmax.unwrap_or(cfg.v_max);
            cfg.tick = tick.map(Into::into).unwrap_or(cfg.tick);
            cfg.stamped |= link.stamped;
            cfg.lidar_yaw = link.lidar_yaw.unwrap_or(cfg.lidar_yaw);
            cfg.domain_id = link.domain_id.unwrap_or(cfg.domain_id);
            cfg.exit_on_arrival |= exit_on_arrival;
            robot::drive(robot::DriveOptions {
                sim: config.load()?,
                controller: policy,
                robot: cfg,
                seed,
                record,
            })
        }
        RobotCommand::Sim {
            config,
            scenario,
            seed,
            episode,
            vmax,
            max_goal_distance,
            robot: robot_file,
            lockstep,
            link,
            waypoints_out,
            record,
        } => {
            let mut cfg = match &robot_file {
                Some(p) => {
                    let text =
                        std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
                    toml::from_str(&text).with_context(|| format!("simulated robot file {}", p.display()))?
                }
                None => legnav_robot::sim_robot::SimRobotConfig {
                    domain_id: robot::ros_domain_id()?.unwrap_or(0),
                    ..Default::default()
                },
            };
            cfg.lockstep |= lockstep;
            cfg.stamped |= link.stamped || lockstep;
            cfg.lidar_yaw = link.lidar_yaw.unwrap_or(cfg.lidar_yaw);
            cfg.domain_id = link.domain_id.unwrap_or(cfg.domain_id);
            robot::sim(robot::SimRobotOptions {
                sim: config.load()?,
                scenarios: scenario,
                seed,
                episode,
                v_max: vmax,
                max_goal_distance,
                robot: cfg,
                waypoints_out,
                record,
            })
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
            eval,
            controller,
            cell,
            episode,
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
            eval: eval.map(|dir| render::EvalEpisode { dir, controller, cell, episode }),
            out,
            frames,
            width,
            height,
            bodies: !no_bodies,
        }),
        Command::Eval {
            config,
            policies,
            suite,
            episodes,
            seed,
            scenarios,
            vmax,
            first_waypoint,
            scenario_file,
            batch,
            out,
        } => {
            let suite = match suite {
                SuiteArg::Table => legnav_eval::SuiteKind::Table,
                SuiteArg::Dashboard => legnav_eval::SuiteKind::Dashboard,
                SuiteArg::Custom => legnav_eval::SuiteKind::Custom,
            };
            let result = eval::run(&eval::EvalOptions {
                cfg: config.load()?,
                policies,
                suite,
                scenarios,
                vmax,
                episodes,
                seed,
                first_waypoint,
                scenario_files: scenario_file,
                batch,
                out,
            })?;
            for f in &result.files {
                println!("{}", f.display());
            }
            Ok(())
        }
        Command::Robot { what } => run_robot(what),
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
        Command::Train {
            single_process,
            preset,
            config,
            run_dir,
            resume,
            steps,
            seed,
            envs,
            device,
            actors,
            envs_per_actor,
            transport,
            token_file,
            metrics_addr,
        } => {
            if single_process {
                return train::run(&train::TrainOptions {
                    preset,
                    config,
                    run_dir,
                    resume,
                    steps,
                    seed,
                    envs,
                    device,
                });
            }
            let (mut p, run_dir, resume) = match &resume {
                Some(dir) => {
                    let path = dir.join("config.toml");
                    let text = std::fs::read_to_string(&path).with_context(|| {
                        format!("{} is not a run directory (no config.toml)", dir.display())
                    })?;
                    (
                        legnav_policy::preset::TrainPreset::from_toml(&text, &path.display().to_string())?,
                        dir.clone(),
                        true,
                    )
                }
                None => {
                    let p = service::load_preset(preset.as_deref(), config.as_deref())?;
                    let dir = run_dir.unwrap_or_else(|| {
                        let secs = std::time::SystemTime::now()
                            .duration_since(std::time::UNIX_EPOCH)
                            .map_or(0, |d| d.as_secs());
                        PathBuf::from("runs").join(format!("{}-{secs}", p.name))
                    });
                    (p, dir, false)
                }
            };
            if let Some(n) = actors {
                p.service.actors = n;
            }
            if let Some(b) = envs_per_actor {
                p.service.envs_per_actor = b;
            }
            if let Some(s) = steps {
                p.service.total_env_steps = s as u64;
            }
            if let Some(s) = seed {
                p.seed = s;
            }
            if let Some(d) = device {
                p.run.device = d;
            }
            p.validate().map_err(anyhow::Error::msg)?;
            let metrics_addr = legnav::telemetry::parse_addr(&metrics_addr)?;
            service::run_train(service::TrainServiceOptions {
                preset: p,
                run_dir,
                resume,
                token: legnav_transport::auth::load_token(token_file.as_deref())?,
                metrics_addr,
                transport,
            })
        }
        Command::Learner {
            preset,
            config,
            run_dir,
            listen,
            resume,
            device,
            token_file,
            transport,
            orchestrator,
            tls,
            metrics_addr,
            supervisor_pid,
        } => {
            let tls = tls.apply()?;
            let mut preset = if resume && config.is_none() && preset.is_none() {
                let path = run_dir.join("config.toml");
                let text =
                    std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
                legnav_policy::preset::TrainPreset::from_toml(&text, &path.display().to_string())?
            } else {
                service::load_preset(preset.as_deref(), config.as_deref())?
            };
            if let Some(d) = device {
                preset.run.device = d;
            }
            let metrics_addr = legnav::telemetry::parse_addr(&metrics_addr)?;
            service::run_learner(service::LearnerOptions {
                preset,
                run_dir,
                listen,
                resume,
                token: legnav_transport::auth::load_token(token_file.as_deref())?,
                metrics_addr,
                supervisor_pid,
                transport,
                orchestrator,
                tls,
            })
        }
        Command::Orchestrator { preset, config, run_dir, listen, learner, token_file, metrics_addr, tls } => {
            let tls = tls.apply()?;
            let preset = match (&preset, &config) {
                (None, None) if run_dir.join("config.toml").exists() => service::run_preset(&run_dir)?,
                _ => service::load_preset(preset.as_deref(), config.as_deref())?,
            };
            service::run_orchestrator(service::OrchestratorOptions {
                preset,
                run_dir,
                listen,
                learner,
                token: legnav_transport::auth::load_token(token_file.as_deref())?,
                metrics_addr: legnav::telemetry::parse_addr(&metrics_addr)?,
                tls,
            })
        }
        Command::Actor {
            learner,
            orchestrator,
            id,
            name,
            config,
            envs,
            chunk_steps,
            profile,
            token_file,
            transport,
            tls,
            max_steps,
            connect_timeout,
            metrics_addr,
            supervisor_pid,
        } => {
            let preset = config.as_deref().map(|c| service::load_preset(None, Some(c))).transpose()?;
            let envs = envs.or(preset.as_ref().map(|p| p.service.envs_per_actor)).unwrap_or(16);
            let chunk_steps = chunk_steps.or(preset.as_ref().map(|p| p.service.chunk_steps)).unwrap_or(16);
            let profile = profile.or(preset.map(|p| p.sim.profile)).unwrap_or_else(|| "paper".into());
            if envs == 0 || chunk_steps == 0 {
                anyhow::bail!("--envs and --chunk-steps must be at least 1");
            }
            if let Some(problem) = legnav_orchestrator::actor_name_problem(&name) {
                anyhow::bail!("--name: {problem}");
            }
            // An actor only dials out: the client side of its TLS.
            tls.apply()?;
            if let Some(addr) = legnav::telemetry::parse_addr(&metrics_addr)? {
                legnav::telemetry::serve(addr, None, std::sync::Arc::new(legnav_actor::is_ready))?;
            }
            if let Some(pid) = supervisor_pid {
                // An actor holds nothing the run needs (the learner has it all), so it simply
                // exits once its supervisor is gone, wherever its loop happens to be waiting.
                std::thread::Builder::new().name("supervisor-watch".into()).spawn(move || {
                    while std::os::unix::process::parent_id() == pid {
                        std::thread::sleep(std::time::Duration::from_millis(500));
                    }
                    tracing::warn!(supervisor = pid, "the supervisor is gone; the actor stops");
                    std::process::exit(0);
                })?;
            }
            let steps = legnav_actor::run(&legnav_actor::ActorConfig {
                learner,
                orchestrator,
                name,
                requested_id: id,
                envs,
                chunk_steps,
                profile,
                token: legnav_transport::auth::load_token(token_file.as_deref())?
                    .map(legnav_proto::Secret::new),
                transport,
                connect_timeout: std::time::Duration::from_secs(connect_timeout),
                max_env_steps: max_steps,
            })?;
            tracing::info!(env_steps = steps, "actor done");
            Ok(())
        }
        Command::Report { run_dir, out } => {
            let dir = run_dir.join(service::TENSORBOARD_DIR);
            if !dir.is_dir() {
                anyhow::bail!(
                    "{} has no tensorboard/ directory: is it a `legnav train` run directory?",
                    run_dir.display()
                );
            }
            let series = legnav_learner::tensorboard::read_dir(&dir)?;
            let out = out.unwrap_or_else(|| run_dir.join("learning-curves.png"));
            let name = service::run_preset(&run_dir).map_or_else(|_| "run".to_string(), |p| p.name);
            let title = format!("{} ({name})", run_dir.display());
            legnav_eval::report::curves::write_learning_curves(&series, &title, &out)?;
            println!("{}", out.display());
            Ok(())
        }
        Command::Status { addr, json, token_file, tls } => {
            tls.apply()?;
            let token = legnav_transport::auth::load_token(token_file.as_deref())?;
            service::status(&addr, json, token.as_deref())
        }
        Command::Model { what: ModelCommand::Summary { model, algo, config, json } } => {
            let s = learner::summary(model, algo, &config.load()?)?;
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
        Command::Bench {
            what:
                BenchCommand::Learner {
                    model,
                    algo,
                    batch,
                    act_batch,
                    no_acting,
                    seconds,
                    rounds,
                    device,
                    config,
                    json,
                },
        } => {
            let r = learner::bench(
                model,
                &algo,
                &batch,
                if no_acting { &[] } else { &act_batch },
                learner::Windows { seconds, rounds: rounds as usize },
                device,
                &config.load()?,
            )?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!("backend {} threads {}", r.backend, r.threads);
                for x in &r.results {
                    match x {
                        learner::LearnerResult::Update { algo, model, batch, grad_steps_per_s, .. } => {
                            println!(
                                "{model} {algo} batch {batch:>4}: {grad_steps_per_s:>8.2} gradient steps/s"
                            )
                        }
                        learner::LearnerResult::Act { act_batch, token_cache, obs_per_s, .. } => println!(
                            "act batch {act_batch:>4} token cache {:<5}: {obs_per_s:>10.0} observations/s",
                            token_cache
                        ),
                    }
                }
            }
            Ok(())
        }
        Command::Bench {
            what:
                BenchCommand::Transport {
                    transport,
                    clients,
                    subscribers,
                    envs,
                    steps,
                    weights_bytes,
                    seconds,
                    json,
                },
        } => {
            let r = legnav::commands::bench_transport::run(
                &legnav::commands::bench_transport::TransportBenchOptions {
                    transports: transport,
                    clients,
                    subscribers,
                    envs,
                    steps,
                    weights_bytes,
                    seconds,
                },
            )?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
                return Ok(());
            }
            use legnav::commands::bench_transport::TransportResult as R;
            for x in &r.results {
                match x {
                    R::Chunks {
                        transport,
                        clients,
                        chunk_bytes,
                        chunks_per_s,
                        mb_per_s,
                        p50_ms,
                        p99_ms,
                        ..
                    } => {
                        println!(
                            "{transport:>4} chunks  {clients} clients  {:.2} MB each: {chunks_per_s:>8.1} chunks/s {mb_per_s:>8.1} MB/s  round trip p50 {p50_ms:.2} ms p99 {p99_ms:.2} ms",
                            *chunk_bytes as f64 / 1e6
                        );
                    }
                    R::Weights { transport, subscribers, blob_bytes, versions, p50_ms, p99_ms, .. } => {
                        println!(
                            "{transport:>4} weights {subscribers} subscribers {:.2} MB × {versions}: delay p50 {p50_ms:.2} ms p99 {p99_ms:.2} ms",
                            *blob_bytes as f64 / 1e6
                        );
                    }
                }
            }
            Ok(())
        }
        Command::Bench { what: BenchCommand::Train { preset, actors, transport, seconds, json } } => {
            let preset = service::load_preset(Some(&preset), None)?;
            let r = legnav::commands::bench_train::run(preset, &actors, &transport, seconds)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!("preset {} threads {}", r.preset, r.threads);
                for x in &r.results {
                    println!(
                        "{:>14} {:>4} actors {} envs {:>3}: {:>7.0} env-steps/s {:>6.2} gradient steps/s{}",
                        x.mode,
                        x.transport.unwrap_or(""),
                        x.actors,
                        x.envs,
                        x.env_steps_per_s,
                        x.grad_steps_per_s,
                        x.overhead.map_or(String::new(), |o| format!("  overhead {:+.1} %", 100.0 * o))
                    );
                }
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
