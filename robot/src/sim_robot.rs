//! A LegNav environment posing as a ROS 2 robot: it publishes `/scan` (`LaserScan`) and
//! `/odom` (`Odometry`, in the world frame of the episode) and obeys `/cmd_vel`.
//!
//! In real time it steps every `dt` with the newest command (none for half a second: it
//! stops, as a base's watchdog does). In lock-step it publishes step k's scan and odometry
//! stamped k·dt, waits for the `TwistStamped` carrying that stamp (re-sending the scan while
//! it waits, since the first samples go out before discovery has matched anyone), and only
//! then steps: an episode then runs exactly as it would in process, whatever the network does.

use std::f32::consts::{PI, TAU};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use legnav_sim::Env;
use ros2_client::Node;
use ros2_client::dds::rustdds::mio1::{Events, Interest, Poll, Token};
use serde::{Deserialize, Serialize};

use crate::RobotError;
use crate::msgs::{
    Header, LaserScan, Odometry, Point, Pose, PoseWithCovariance, Quaternion, Time, Twist, TwistStamped,
    TwistWithCovariance,
};
use crate::node::{advertise, drain, open_node, subscribe, topic_name, wait_for_messages};

/// The simulated robot's side of the ROS 2 graph.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimRobotConfig {
    pub node_name: String,
    pub namespace: String,
    pub domain_id: u16,
    pub scan_topic: String,
    pub odom_topic: String,
    pub cmd_vel_topic: String,
    /// Take `TwistStamped` (else `Twist`) commands. Lock-step needs stamps.
    pub stamped: bool,
    pub lockstep: bool,
    /// Publish the scan as a LiDAR yawed this much on the robot would see it, to exercise the
    /// driver's `lidar_yaw`.
    pub lidar_yaw: f32,
    pub odom_frame: String,
    pub base_frame: String,
    pub lidar_frame: String,
    /// Lock-step: how long to wait for the command of one step before giving up, seconds.
    pub command_timeout: f32,
}

impl Default for SimRobotConfig {
    fn default() -> Self {
        Self {
            node_name: "legnav_sim_robot".into(),
            namespace: "/".into(),
            domain_id: 0,
            scan_topic: "/scan".into(),
            odom_topic: "/odom".into(),
            cmd_vel_topic: "/cmd_vel".into(),
            stamped: false,
            lockstep: false,
            lidar_yaw: 0.0,
            odom_frame: "odom".into(),
            base_frame: "base_link".into(),
            lidar_frame: "laser".into(),
            command_timeout: 30.0,
        }
    }
}

impl SimRobotConfig {
    pub fn validate(&self) -> Result<(), String> {
        for topic in [&self.scan_topic, &self.odom_topic, &self.cmd_vel_topic] {
            topic_name(topic)?;
        }
        if self.lockstep && !self.stamped {
            return Err(
                "lock-step needs stamped commands (stamped = true): a Twist says not which scan it answers"
                    .into(),
            );
        }
        if !(self.command_timeout.is_finite() && self.command_timeout > 0.0) {
            return Err(format!("command_timeout must be positive, got {}", self.command_timeout));
        }
        if !self.lidar_yaw.is_finite() {
            return Err("lidar_yaw must be finite".into());
        }
        Ok(())
    }
}

/// One step of the simulated robot.
#[derive(Clone, Debug, Serialize)]
pub struct SimStepRecord {
    pub step: u32,
    /// The pose before the step and the command it applied.
    pub pose: [f32; 3],
    pub command: [f32; 2],
    pub outcome: Option<String>,
}

/// How the episode ended.
#[derive(Clone, Debug, Serialize)]
pub struct SimRobotSummary {
    pub steps: u32,
    /// `None` when stopped from outside before a terminal event.
    pub outcome: Option<String>,
}

/// Runs the reset `env` as a robot until its episode ends or `stop` is set.
pub fn run_sim_robot(
    env: &mut Env,
    cfg: &SimRobotConfig,
    stop: &AtomicBool,
    mut on_step: impl FnMut(&SimStepRecord),
) -> Result<SimRobotSummary, RobotError> {
    cfg.validate().map_err(RobotError::Config)?;
    let mut node: Node = open_node(cfg.domain_id, &cfg.namespace, &cfg.node_name)?;
    let sensor = ros2_client::QosProfile::publisher_default().reliability_best_effort();
    let scans =
        advertise::<LaserScan>(&mut node, &cfg.scan_topic, "sensor_msgs", "LaserScan", sensor.clone())?;
    let odoms = advertise::<Odometry>(&mut node, &cfg.odom_topic, "nav_msgs", "Odometry", sensor)?;
    let commands_qos = ros2_client::QosProfile::subscription_default()
        .history(ros2_client::qos::History::KeepLast { depth: 16 });
    let mut commands = Commands::new(&mut node, cfg, commands_qos)?;
    let mut poll = Poll::new().map_err(|e| RobotError::Ros(format!("poll: {e}")))?;
    commands.register(&poll)?;
    let mut events = Events::with_capacity(8);

    let dt = env.config().dt;
    let period = Duration::from_secs_f32(dt);
    let mut obs = vec![0.0; env.config().observation_len()];
    let mut latest: Option<([f32; 2], Instant)> = None;
    let mut next = Instant::now() + period;
    loop {
        if stop.load(Ordering::Relaxed) {
            return Ok(SimRobotSummary { steps: env.step_count(), outcome: None });
        }
        let k = env.step_count();
        let stamp = Time::from_secs(f64::from(k) * f64::from(dt));
        let command = if cfg.lockstep {
            let asked = Instant::now();
            let mut resent = Instant::now();
            publish_state(env, cfg, stamp, &scans, &odoms)?;
            loop {
                if stop.load(Ordering::Relaxed) {
                    return Ok(SimRobotSummary { steps: k, outcome: None });
                }
                wait_for_messages(&mut poll, &mut events, Duration::from_millis(20))?;
                if let Some(c) = commands.take_for(stamp) {
                    break c;
                }
                if asked.elapsed().as_secs_f32() > cfg.command_timeout {
                    return Err(RobotError::Ros(format!(
                        "no command for step {k} (stamp {stamp:?}) within {} s on {}",
                        cfg.command_timeout, cfg.cmd_vel_topic
                    )));
                }
                if resent.elapsed() >= Duration::from_millis(250) {
                    publish_state(env, cfg, stamp, &scans, &odoms)?;
                    resent = Instant::now();
                }
            }
        } else {
            publish_state(env, cfg, stamp, &scans, &odoms)?;
            while Instant::now() < next {
                wait_for_messages(&mut poll, &mut events, next.saturating_duration_since(Instant::now()))?;
                if let Some(c) = commands.take_newest() {
                    latest = Some((c, Instant::now()));
                }
            }
            next += period;
            match latest {
                Some((c, at)) if at.elapsed() < Duration::from_millis(500) => c,
                _ => [0.0, 0.0],
            }
        };
        let r = env.robot();
        let info = env.step(command, &mut obs);
        let outcome = info.outcome.map(|o| o.name().to_string());
        on_step(&SimStepRecord { step: k, pose: [r.x, r.y, r.theta], command, outcome: outcome.clone() });
        if outcome.is_some() {
            // A robot goes on publishing after its episode: the driver sees the final state
            // (at the goal: its arrival) instead of silence.
            let stamp = Time::from_secs(f64::from(env.step_count()) * f64::from(dt));
            for _ in 0..4 {
                publish_state(env, cfg, stamp, &scans, &odoms)?;
                std::thread::sleep(period.min(Duration::from_millis(100)));
            }
            return Ok(SimRobotSummary { steps: env.step_count(), outcome });
        }
    }
}

fn publish_state(
    env: &Env,
    cfg: &SimRobotConfig,
    stamp: Time,
    scans: &ros2_client::Publisher<LaserScan>,
    odoms: &ros2_client::Publisher<Odometry>,
) -> Result<(), RobotError> {
    let r = env.robot();
    let lidar = &env.config().lidar;
    let odom = Odometry {
        header: Header { stamp, frame_id: cfg.odom_frame.clone() },
        child_frame_id: cfg.base_frame.clone(),
        pose: PoseWithCovariance {
            pose: Pose {
                position: Point { x: f64::from(r.x), y: f64::from(r.y), z: 0.0 },
                orientation: Quaternion::from_yaw(f64::from(r.theta)),
            },
            ..PoseWithCovariance::default()
        },
        twist: TwistWithCovariance { twist: Twist::unicycle(r.v, r.omega), ..TwistWithCovariance::default() },
    };
    let rays = lidar.rays;
    let increment = TAU / rays as f32;
    // The simulator's ray i looks at −π + i·2π/L in the base frame; in a sensor frame yawed by
    // `lidar_yaw` that is −π − yaw + i·2π/L.
    let angle_min = -PI - cfg.lidar_yaw;
    let scan = LaserScan {
        header: Header { stamp, frame_id: cfg.lidar_frame.clone() },
        angle_min,
        angle_max: angle_min + (rays - 1) as f32 * increment,
        angle_increment: increment,
        time_increment: 0.0,
        scan_time: env.config().dt,
        // The simulator's pepper noise reads 0: keep it a return, as the policy saw it.
        range_min: 0.0,
        range_max: lidar.range,
        ranges: env.ranges().to_vec(),
        intensities: Vec::new(),
    };
    let failed = |what: &str, e: String| RobotError::Ros(format!("publishing {what}: {e}"));
    // Odometry first: a driver acting on the scan then usually has the pose of the same instant.
    odoms.publish(odom).map_err(|e| failed(&cfg.odom_topic, e.to_string()))?;
    scans.publish(scan).map_err(|e| failed(&cfg.scan_topic, e.to_string()))?;
    Ok(())
}

enum Commands {
    Plain(ros2_client::Subscription<Twist>, Vec<Twist>),
    Stamped(ros2_client::Subscription<TwistStamped>, Vec<TwistStamped>),
}

impl Commands {
    fn new(node: &mut Node, cfg: &SimRobotConfig, qos: ros2_client::QosProfile) -> Result<Self, RobotError> {
        Ok(if cfg.stamped {
            Self::Stamped(
                subscribe(node, &cfg.cmd_vel_topic, "geometry_msgs", "TwistStamped", qos)?,
                Vec::new(),
            )
        } else {
            Self::Plain(subscribe(node, &cfg.cmd_vel_topic, "geometry_msgs", "Twist", qos)?, Vec::new())
        })
    }

    fn register(&mut self, poll: &Poll) -> Result<(), RobotError> {
        let r = match self {
            Self::Plain(s, _) => poll.registry().register(s, Token(0), Interest::READABLE),
            Self::Stamped(s, _) => poll.registry().register(s, Token(0), Interest::READABLE),
        };
        r.map_err(|e| RobotError::Ros(format!("registering the command subscription: {e}")))
    }

    fn unicycle(t: &Twist) -> [f32; 2] {
        [t.linear.x as f32, t.angular.z as f32]
    }

    fn take_newest(&mut self) -> Option<[f32; 2]> {
        match self {
            Self::Plain(s, buf) => {
                drain(s, "cmd_vel", buf);
                buf.last().map(Self::unicycle)
            }
            Self::Stamped(s, buf) => {
                drain(s, "cmd_vel", buf);
                buf.last().map(|c| Self::unicycle(&c.twist))
            }
        }
    }

    /// The command answering the scan stamped `stamp`, if it came; answers to earlier scans
    /// (re-sent duplicates) are dropped.
    fn take_for(&mut self, stamp: Time) -> Option<[f32; 2]> {
        match self {
            Self::Plain(..) => self.take_newest(),
            Self::Stamped(s, buf) => {
                drain(s, "cmd_vel", buf);
                buf.iter().rev().find(|c| c.header.stamp == stamp).map(|c| Self::unicycle(&c.twist))
            }
        }
    }
}
