//! `legnav robot drive` (a controller on a ROS 2 robot) and `legnav robot sim` (a LegNav
//! episode posing as one).

use crate::profile::ConfigArgs;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, Result, bail};
use legnav_control::ControllerSpec;
use legnav_robot::drive::{Driver, WaypointFrame};
use legnav_robot::node::{RobotConfig, TickSource, run_driver};
use legnav_robot::sim_robot::{SimRobotConfig, run_sim_robot};
use legnav_sim::{Env, SimConfig};
use serde::{Deserialize, Serialize};

use crate::profile::{ScenarioArgs, write_beside, write_resolved_config};

/// A goal chain as a file: what `legnav robot sim --waypoints-out` writes and
/// `legnav robot drive --waypoints` reads.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WaypointsFile {
    pub frame: WaypointFrame,
    pub waypoints: Vec<[f32; 2]>,
}

pub fn read_waypoints(path: &Path) -> Result<WaypointsFile> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading waypoints {}", path.display()))?;
    let file: WaypointsFile =
        serde_json::from_str(&text).with_context(|| format!("waypoints file {}", path.display()))?;
    if file.waypoints.is_empty() {
        bail!("waypoints file {}: no waypoints", path.display());
    }
    Ok(file)
}

/// Set once SIGINT or SIGTERM arrives; the loops check it between control steps.
pub fn stop_on_signal() -> Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    let flag = Arc::clone(&stop);
    let runtime =
        tokio::runtime::Builder::new_current_thread().enable_all().build().context("signal runtime")?;
    std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || {
            runtime.block_on(async {
                let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {}
                    _ = async { match term.as_mut() { Some(t) => { t.recv().await; } None => std::future::pending().await } } => {}
                }
            });
            flag.store(true, Ordering::Relaxed);
        })
        .context("starting the signal thread")?;
    Ok(stop)
}

/// A JSON-lines file, or nothing.
struct Record(Option<std::io::BufWriter<std::fs::File>>);

impl Record {
    fn create(path: Option<&Path>) -> Result<Self> {
        Ok(Self(match path {
            Some(p) => Some(std::io::BufWriter::new(
                std::fs::File::create(p).with_context(|| format!("creating {}", p.display()))?,
            )),
            None => None,
        }))
    }

    fn line(&mut self, value: &impl Serialize) {
        if let Some(w) = self.0.as_mut()
            && let Err(e) = serde_json::to_writer(&mut *w, value)
                .map_err(std::io::Error::other)
                .and_then(|_| w.write_all(b"\n"))
        {
            tracing::warn!(error = %e, "could not write the record; it stops here");
            self.0 = None;
        }
    }

    fn finish(&mut self) -> Result<()> {
        if let Some(w) = self.0.as_mut() {
            w.flush().context("flushing the record")?;
        }
        Ok(())
    }
}

pub struct DriveOptions {
    pub sim: SimConfig,
    pub controller: String,
    pub robot: RobotConfig,
    pub seed: u64,
    pub record: Option<PathBuf>,
}

pub fn drive(opts: DriveOptions) -> Result<()> {
    let DriveOptions { sim, controller, robot, seed, record } = opts;
    robot.validate().map_err(|e| anyhow::anyhow!("robot configuration: {e}"))?;
    let spec = ControllerSpec::parse(&controller)?;
    let built = spec.build(&sim).with_context(|| format!("controller {controller}"))?;
    let driver = Driver::new(sim.clone(), built, robot.mount(), robot.v_max, seed)?;
    let mut out = Record::create(record.as_deref())?;
    if let Some(path) = &record {
        write_resolved_config(&sim, path)?;
        let text = toml::to_string(&robot).context("serialising the robot configuration")?;
        write_beside(path, ".robot.toml", &text)?;
    }
    let stop = stop_on_signal()?;
    tracing::info!(controller = %spec.label, v_max = robot.v_max, "driving");
    let summary = run_driver(driver, &robot, &stop, |tick| out.line(tick))?;
    out.finish()?;
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}

pub struct SimRobotOptions {
    pub sim: SimConfig,
    pub scenarios: ScenarioArgs,
    pub seed: u64,
    pub episode: u64,
    pub v_max: f32,
    pub max_goal_distance: f32,
    pub robot: SimRobotConfig,
    pub waypoints_out: Option<PathBuf>,
    pub record: Option<PathBuf>,
}

pub fn sim(opts: SimRobotOptions) -> Result<()> {
    let SimRobotOptions {
        mut sim,
        scenarios,
        seed,
        episode,
        v_max,
        max_goal_distance,
        robot,
        waypoints_out,
        record,
    } = opts;
    robot.validate().map_err(|e| anyhow::anyhow!("simulated robot configuration: {e}"))?;
    if !(v_max.is_finite() && v_max > 0.0) {
        bail!("--vmax must be positive, got {v_max}");
    }
    sim.episode.vmax_override = Some([v_max, v_max]);
    let (model, name) = scenarios.model(sim)?;
    let settings = model.settings_for(&[name.as_str()], max_goal_distance)?;
    let mut env = Env::new(Arc::clone(&model), seed, episode);
    let mut obs = vec![0.0; model.cfg.observation_len()];
    env.reset(&settings, &mut obs)?;
    let waypoints = WaypointsFile {
        frame: WaypointFrame::Odom,
        waypoints: env.remaining_waypoints().iter().map(|w| [w.x, w.y]).collect(),
    };
    if let Some(path) = &waypoints_out {
        let text = serde_json::to_string(&waypoints)?;
        // Written whole under a temporary name first: a driver waiting for the file never
        // reads half of it.
        let partial = path.with_extension("partial");
        std::fs::write(&partial, text).with_context(|| format!("writing {}", partial.display()))?;
        std::fs::rename(&partial, path).with_context(|| format!("writing {}", path.display()))?;
    }
    let mut out = Record::create(record.as_deref())?;
    if let Some(path) = &record {
        write_resolved_config(&model.cfg, path)?;
        let text = toml::to_string(&robot).context("serialising the simulated robot configuration")?;
        write_beside(path, ".robot.toml", &text)?;
    }
    let stop = stop_on_signal()?;
    tracing::info!(scenario = %name, seed, v_max, lockstep = robot.lockstep, waypoints = ?waypoints.waypoints, "simulated robot up");
    let summary = run_sim_robot(&mut env, &robot, &stop, |step| out.line(step))?;
    out.finish()?;
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}

/// What both ends of the robot link take on the command line (each overrides its file).
#[derive(Clone, Debug, clap::Args)]
pub struct LinkArgs {
    /// geometry_msgs/TwistStamped instead of Twist on the command topic.
    #[arg(long)]
    pub stamped: bool,
    /// The LiDAR's yaw on the robot, radians (TurtleBot 4: 1.5708); `sim` publishes its scan
    /// as such a LiDAR would see it.
    #[arg(long, allow_hyphen_values = true)]
    pub lidar_yaw: Option<f32>,
    /// ROS 2 domain (default: the robot file's, else $ROS_DOMAIN_ID, else 0).
    #[arg(long)]
    pub domain_id: Option<u16>,
}

/// `--tick` on the command line.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum TickArg {
    Timer,
    Scan,
}

impl From<TickArg> for TickSource {
    fn from(t: TickArg) -> Self {
        match t {
            TickArg::Timer => TickSource::Timer,
            TickArg::Scan => TickSource::Scan,
        }
    }
}

/// `--waypoint-frame` on the command line.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum FrameArg {
    Start,
    Odom,
}

impl From<FrameArg> for WaypointFrame {
    fn from(f: FrameArg) -> Self {
        match f {
            FrameArg::Start => WaypointFrame::Start,
            FrameArg::Odom => WaypointFrame::Odom,
        }
    }
}

/// `X,Y` as two numbers.
pub fn parse_point(text: &str) -> Result<[f32; 2], String> {
    let (x, y) = text.split_once(',').ok_or_else(|| format!("expected X,Y (metres), got {text:?}"))?;
    let num = |s: &str| s.trim().parse::<f32>().map_err(|e| format!("{s:?} in {text:?}: {e}"));
    let p = [num(x)?, num(y)?];
    if p.iter().any(|v| !v.is_finite()) {
        return Err(format!("{text:?} is not a finite point"));
    }
    Ok(p)
}

/// The robot configuration: the file if given, else the defaults; then `ROS_DOMAIN_ID`.
pub fn load_robot_config(path: Option<&Path>) -> Result<RobotConfig> {
    let mut cfg = match path {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            RobotConfig::from_toml(&text, &p.display().to_string())?
        }
        None => RobotConfig::default(),
    };
    if path.is_none()
        && let Some(id) = ros_domain_id()?
    {
        cfg.domain_id = id;
    }
    Ok(cfg)
}

/// `$ROS_DOMAIN_ID`, as every ROS 2 tool reads it.
pub fn ros_domain_id() -> Result<Option<u16>> {
    match std::env::var("ROS_DOMAIN_ID") {
        Ok(v) if v.trim().is_empty() => Ok(None),
        Ok(v) => {
            v.trim().parse().map(Some).with_context(|| format!("ROS_DOMAIN_ID={v:?} is not a domain id"))
        }
        Err(_) => Ok(None),
    }
}

#[derive(clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub what: RobotCommand,
}

#[derive(clap::Subcommand)]
pub enum RobotCommand {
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
        #[arg(long = "goal", value_name = "X,Y", value_parser = parse_point)]
        goals: Vec<[f32; 2]>,
        /// Waypoints from a JSON file (`legnav robot sim --waypoints-out` writes one).
        #[arg(long, value_name = "FILE", conflicts_with = "goals")]
        waypoints: Option<PathBuf>,
        /// The frame of --goal: `start` (relative to the robot's pose at the first control step) or `odom`.
        #[arg(long, value_enum)]
        waypoint_frame: Option<FrameArg>,
        /// The speed limit the policy is conditioned on, m/s.
        #[arg(long)]
        vmax: Option<f32>,
        /// Act every control period (`timer`) or on every new scan (`scan`).
        #[arg(long, value_enum)]
        tick: Option<TickArg>,
        #[command(flatten)]
        link: LinkArgs,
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
        link: LinkArgs,
        /// Write the episode's waypoints (odometry frame) as JSON for `legnav robot drive --waypoints`.
        #[arg(long, value_name = "FILE")]
        waypoints_out: Option<PathBuf>,
        /// Write one JSON line per step (pose, command, outcome).
        #[arg(long, value_name = "FILE")]
        record: Option<PathBuf>,
    },
}

pub fn run(args: Args) -> Result<()> {
    let what = args.what;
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
            let mut cfg = load_robot_config(robot_file.as_deref())?;
            if let Some(file) = waypoints {
                let w = read_waypoints(&file)?;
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
            drive(DriveOptions { sim: config.load()?, controller: policy, robot: cfg, seed, record })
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
                    domain_id: ros_domain_id()?.unwrap_or(0),
                    ..Default::default()
                },
            };
            cfg.lockstep |= lockstep;
            cfg.stamped |= link.stamped || lockstep;
            cfg.lidar_yaw = link.lidar_yaw.unwrap_or(cfg.lidar_yaw);
            cfg.domain_id = link.domain_id.unwrap_or(cfg.domain_id);
            sim(SimRobotOptions {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_parse_or_say_why() {
        assert_eq!(parse_point("3,-1.5"), Ok([3.0, -1.5]));
        assert_eq!(parse_point(" 2 , 0 "), Ok([2.0, 0.0]));
        for bad in ["3", "a,1", "1,inf", ""] {
            assert!(parse_point(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn waypoint_files_are_checked() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("w.json");
        std::fs::write(&path, r#"{"frame": "odom", "waypoints": [[1.0, 2.0]]}"#).expect("write");
        assert_eq!(read_waypoints(&path).expect("reads").waypoints, vec![[1.0, 2.0]]);
        for (text, needle) in [
            (r#"{"frame": "odom", "waypoints": []}"#, "no waypoints"),
            (r#"{"frame": "map", "waypoints": [[1, 2]]}"#, "unknown variant"),
            (r#"{"frame": "odom", "waypoints": [[1, 2]], "extra": 1}"#, "unknown field"),
        ] {
            std::fs::write(&path, text).expect("write");
            let e = format!("{:#}", read_waypoints(&path).unwrap_err());
            assert!(e.contains(needle) && e.contains("w.json"), "{text}: {e}");
        }
    }
}
