//! The ROS 2 node that drives a robot with a [`Driver`].
//!
//! It subscribes to the robot's `LaserScan` and `Odometry` (best effort, which matches both
//! best-effort and reliable publishers), optionally to `PoseStamped` goals (RViz's "2D Goal
//! Pose"), and publishes `Twist` or `TwistStamped` on the command topic (reliable, which every
//! base controller accepts). It acts every control period of the policy (`dt` of its simulator
//! configuration) on the newest scan and pose, or once per scan (`tick = "scan"`, for a
//! LiDAR triggering control, and the lock-step mode of the simulated robot). Stale data
//! stops the robot: no command is better than one computed from an old scan.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use legnav_sim::geometry::Vec2;
use ros2_client::dds::rustdds::mio1::{Events, Interest, Poll, Token};
use ros2_client::qos::{Durability, History, WhenFull};
use ros2_client::{
    Context, ContextOptions, MessageTypeName, Name, Node, NodeName, NodeOptions, Publisher, QosProfile,
    Subscription,
};
use serde::{Deserialize, Serialize};

use crate::RobotError;
use crate::drive::{Decision, Driver, Pose2, Status, WaypointFrame};
use crate::msgs::{Header, LaserScan, Odometry, PoseStamped, Time, Twist, TwistStamped};
use crate::scan::{LidarMount, ScanGeometry};

/// When the driver takes a control step.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TickSource {
    /// Every `dt` of the policy's simulator, on the newest scan and pose.
    Timer,
    /// On every scan with a new stamp, with odometry at least as new (or the newest after a
    /// quarter period). A scan repeated with the same stamp gets the same command again.
    Scan,
}

/// Everything about the robot that is not the policy: its topics, its LiDAR's mounting, its
/// speed limit and the goals. TOML (`deploy/robot/*.toml`), unknown fields rejected.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobotConfig {
    pub node_name: String,
    /// The node's namespace; relative topic names resolve in it.
    pub namespace: String,
    /// `ROS_DOMAIN_ID`.
    pub domain_id: u16,
    pub scan_topic: String,
    pub odom_topic: String,
    pub cmd_vel_topic: String,
    /// `geometry_msgs/TwistStamped` instead of `Twist` on the command topic (Jazzy's Nav2 and
    /// TurtleBot 4 with `stamped:=true`). A type mismatch matches nothing and says nothing.
    pub stamped: bool,
    /// The frame the stamped command names.
    pub base_frame: String,
    /// Goals from `geometry_msgs/PoseStamped` on this topic (empty: none), in the odometry
    /// frame; each replaces the current goal chain.
    pub goal_topic: String,
    /// The LiDAR's rotation about z in the base frame (TurtleBot 4's RPLIDAR: π/2) and its
    /// position (x ahead, y left), metres.
    pub lidar_yaw: f32,
    pub lidar_offset: [f32; 2],
    /// The speed limit the policy is conditioned on, m/s.
    pub v_max: f32,
    pub tick: TickSource,
    /// Older than this (seconds since they arrived), scan or odometry stop the robot.
    pub max_scan_age: f32,
    pub max_odom_age: f32,
    /// Waypoints to drive through, the last being the goal, in `waypoint_frame`.
    pub waypoints: Vec<[f32; 2]>,
    pub waypoint_frame: WaypointFrame,
    /// End the node once the last waypoint is reached (else it waits for a new goal).
    pub exit_on_arrival: bool,
}

impl Default for RobotConfig {
    fn default() -> Self {
        Self {
            node_name: "legnav_driver".into(),
            namespace: "/".into(),
            domain_id: 0,
            scan_topic: "/scan".into(),
            odom_topic: "/odom".into(),
            cmd_vel_topic: "/cmd_vel".into(),
            stamped: false,
            base_frame: "base_link".into(),
            goal_topic: "/goal_pose".into(),
            lidar_yaw: 0.0,
            lidar_offset: [0.0, 0.0],
            v_max: 0.5,
            tick: TickSource::Timer,
            max_scan_age: 0.5,
            max_odom_age: 0.5,
            waypoints: Vec::new(),
            waypoint_frame: WaypointFrame::Start,
            exit_on_arrival: false,
        }
    }
}

impl RobotConfig {
    pub fn from_toml(text: &str, origin: &str) -> Result<Self, RobotError> {
        let cfg: Self = toml::from_str(text).map_err(|e| RobotError::Config(format!("{origin}: {e}")))?;
        cfg.validate().map_err(|e| RobotError::Config(format!("{origin}: {e}")))?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<(), String> {
        for (what, age) in [("max_scan_age", self.max_scan_age), ("max_odom_age", self.max_odom_age)] {
            if !(age.is_finite() && age > 0.0) {
                return Err(format!("{what} must be a positive number of seconds, got {age}"));
            }
        }
        if !(self.v_max.is_finite() && self.v_max > 0.0) {
            return Err(format!("v_max must be positive, got {}", self.v_max));
        }
        if !self.lidar_yaw.is_finite() || self.lidar_offset.iter().any(|x| !x.is_finite()) {
            return Err("lidar_yaw and lidar_offset must be finite".into());
        }
        for topic in [&self.scan_topic, &self.odom_topic, &self.cmd_vel_topic] {
            topic_name(topic)?;
        }
        if !self.goal_topic.is_empty() {
            topic_name(&self.goal_topic)?;
        }
        NodeName::new(&self.namespace, &self.node_name)
            .map_err(|e| format!("node name {:?} in {:?}: {e:?}", self.node_name, self.namespace))?;
        Ok(())
    }

    pub fn mount(&self) -> LidarMount {
        LidarMount { yaw: self.lidar_yaw, offset: self.lidar_offset }
    }
}

/// `/a/b/scan` as ROS 2's (namespace, base name); a relative name keeps an empty namespace.
pub fn topic_name(topic: &str) -> Result<Name, String> {
    let (ns, base) = match topic.rsplit_once('/') {
        Some(("", base)) => ("/", base),
        Some((ns, base)) => (ns, base),
        None => ("", topic),
    };
    Name::new(ns, base).map_err(|e| format!("topic {topic:?}: {e:?}"))
}

/// The QoS of sensor streams as the robot's drivers publish them (best effort, newest only).
fn sensor_qos() -> QosProfile {
    QosProfile::subscription_default()
}

/// Commands and goals: reliable, a few kept.
fn command_qos() -> QosProfile {
    QosProfile::publisher_default()
        .reliability_reliable(WhenFull::DEFAULT)
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: 10 })
}

/// A ROS 2 context and node on `domain_id` (the node lives as long as its publishers need).
pub(crate) fn open_node(domain_id: u16, namespace: &str, name: &str) -> Result<Node, RobotError> {
    let context = Context::with_options(ContextOptions::new().domain_id(domain_id))
        .map_err(|e| RobotError::Ros(format!("DDS participant on domain {domain_id}: {e}")))?;
    let node_name = NodeName::new(namespace, name)
        .map_err(|e| RobotError::Config(format!("node name {name:?} in {namespace:?}: {e:?}")))?;
    context
        .new_node(node_name, NodeOptions::new())
        .map_err(|e| RobotError::Ros(format!("node {name}: {e:?}")))
}

fn ros_topic(
    node: &mut Node,
    topic: &str,
    package: &str,
    message: &str,
    qos: &QosProfile,
) -> Result<ros2_client::dds::rustdds::Topic, RobotError> {
    let name = topic_name(topic).map_err(RobotError::Config)?;
    node.create_topic(&name, MessageTypeName::new(package, message), qos)
        .map_err(|e| RobotError::Ros(format!("topic {topic}: {e}")))
}

pub(crate) fn subscribe<M: 'static + ros2_client::Message>(
    node: &mut Node,
    topic: &str,
    package: &str,
    message: &str,
    qos: QosProfile,
) -> Result<Subscription<M>, RobotError> {
    let t = ros_topic(node, topic, package, message, &qos)?;
    node.create_subscription(&t, Some(qos))
        .map_err(|e| RobotError::Ros(format!("subscribing to {topic}: {e}")))
}

pub(crate) fn advertise<M: serde::Serialize>(
    node: &mut Node,
    topic: &str,
    package: &str,
    message: &str,
    qos: QosProfile,
) -> Result<Publisher<M>, RobotError> {
    let t = ros_topic(node, topic, package, message, &qos)?;
    node.create_publisher(&t, Some(qos)).map_err(|e| RobotError::Ros(format!("advertising {topic}: {e}")))
}

/// Everything a subscription has received since the last call; the newest last.
pub(crate) fn drain<M: 'static + ros2_client::Message>(sub: &Subscription<M>, what: &str, into: &mut Vec<M>) {
    into.clear();
    loop {
        match sub.take() {
            Ok(Some((m, _))) => into.push(m),
            Ok(None) => return,
            Err(e) => {
                // A sample that does not decode (another type under the same name, a short
                // message) is dropped: the next one may be fine.
                tracing::warn!(topic = what, error = %e, "dropped a message that does not decode");
            }
        }
    }
}

/// One control step as the node took it, for a deployment record.
#[derive(Clone, Debug, Serialize)]
pub struct TickRecord {
    /// Seconds since the node started.
    pub t: f64,
    /// The stamp of the scan it acted on.
    pub scan_stamp: Time,
    pub pose: [f32; 3],
    pub command: [f32; 2],
    /// `driving`, `waypoint`, `arrived`, `idle` or `stale` (scan or odometry too old).
    pub status: &'static str,
    /// The current goal in the odometry frame (none when idle or arrived).
    pub goal: Option<[f32; 2]>,
    /// The nearest return of the resampled scan the controller saw: distance (m) and bearing
    /// in the base frame (rad); none when it saw no scan this step.
    pub nearest_return: Option<[f32; 2]>,
}

/// What a run of the node did.
#[derive(Clone, Debug, Default, Serialize)]
pub struct DriveSummary {
    pub ticks: u64,
    pub stale_ticks: u64,
    pub waypoints_reached: u64,
    pub arrivals: u64,
    pub scans_rejected: u64,
    pub goals_rejected: u64,
}

/// Runs the driver until `stop` is set (or, with `exit_on_arrival`, the goal is reached),
/// then commands a stop.
pub fn run_driver(
    mut driver: Driver,
    cfg: &RobotConfig,
    stop: &AtomicBool,
    mut on_tick: impl FnMut(&TickRecord),
) -> Result<DriveSummary, RobotError> {
    cfg.validate().map_err(RobotError::Config)?;
    let mut node = open_node(cfg.domain_id, &cfg.namespace, &cfg.node_name)?;
    let mut scans =
        subscribe::<LaserScan>(&mut node, &cfg.scan_topic, "sensor_msgs", "LaserScan", sensor_qos())?;
    let mut odoms = subscribe::<Odometry>(&mut node, &cfg.odom_topic, "nav_msgs", "Odometry", sensor_qos())?;
    let mut goals = if cfg.goal_topic.is_empty() {
        None
    } else {
        Some(subscribe::<PoseStamped>(
            &mut node,
            &cfg.goal_topic,
            "geometry_msgs",
            "PoseStamped",
            command_qos(),
        )?)
    };
    let out = CommandOut::new(&mut node, cfg)?;

    let mut poll = Poll::new().map_err(|e| RobotError::Ros(format!("poll: {e}")))?;
    let registry = poll.registry();
    let reg = |e: std::io::Error| RobotError::Ros(format!("registering a subscription: {e}"));
    registry.register(&mut scans, Token(0), Interest::READABLE).map_err(reg)?;
    registry.register(&mut odoms, Token(1), Interest::READABLE).map_err(reg)?;
    if let Some(g) = goals.as_mut() {
        registry.register(g, Token(2), Interest::READABLE).map_err(reg)?;
    }
    let mut events = Events::with_capacity(16);

    if !cfg.waypoints.is_empty() {
        let points = cfg.waypoints.iter().map(|&[x, y]| Vec2::new(x, y)).collect();
        driver.set_goals(points, cfg.waypoint_frame)?;
    }
    let period = Duration::from_secs_f32(driver.config().dt);
    let started = Instant::now();
    let mut next_tick = started + period;
    let mut summary = DriveSummary::default();
    let (mut scan_buf, mut odom_buf, mut goal_buf) = (Vec::new(), Vec::new(), Vec::new());
    let mut scan: Option<(LaserScan, ScanGeometry, Instant)> = None;
    let mut odom: Option<(Odometry, Instant)> = None;
    // The stamp of the scan acted on last and the command sent for it.
    let mut acted: Option<(Time, Decision)> = None;
    let mut stale = false;
    let mut last_status = Status::Idle;
    tracing::info!(
        scan = %cfg.scan_topic, odom = %cfg.odom_topic, cmd_vel = %cfg.cmd_vel_topic,
        stamped = cfg.stamped, period_s = period.as_secs_f32(), tick = ?cfg.tick, "driver node up"
    );

    while !stop.load(Ordering::Relaxed) {
        let wait = match cfg.tick {
            TickSource::Timer => next_tick.saturating_duration_since(Instant::now()),
            TickSource::Scan => period / 4,
        };
        wait_for_messages(&mut poll, &mut events, wait.min(Duration::from_millis(50)))?;
        let now = Instant::now();
        drain(&odoms, &cfg.odom_topic, &mut odom_buf);
        if let Some(m) = odom_buf.pop() {
            odom = Some((m, now));
        }
        drain(&scans, &cfg.scan_topic, &mut scan_buf);
        let mut scan_arrived = false;
        if let Some(m) = scan_buf.pop() {
            match ScanGeometry::of(&m) {
                Ok(g) => {
                    scan = Some((m, g, now));
                    scan_arrived = true;
                }
                Err(e) => {
                    summary.scans_rejected += 1;
                    tracing::warn!(error = %e, "dropped a scan");
                }
            }
        }
        if let Some(g) = &goals {
            drain(g, &cfg.goal_topic, &mut goal_buf);
            for goal in goal_buf.drain(..) {
                let odom_frame = odom.as_ref().map(|(o, _)| o.header.frame_id.as_str());
                let p = goal.pose.position;
                if let Some(why) = goal_refusal(&goal.header.frame_id, odom_frame, [p.x, p.y]) {
                    summary.goals_rejected += 1;
                    tracing::warn!(frame = %goal.header.frame_id, "ignored a goal: {why}");
                    continue;
                }
                // A goal from the network never ends the node: refused, it is counted and the
                // robot goes on (stopping, if it was idle) as before.
                match driver.set_goals(vec![Vec2::new(p.x as f32, p.y as f32)], WaypointFrame::Odom) {
                    Ok(()) => tracing::info!(x = p.x, y = p.y, "new goal"),
                    Err(e) => {
                        summary.goals_rejected += 1;
                        tracing::warn!("ignored a goal: {e}");
                    }
                }
            }
        }

        let due = match cfg.tick {
            TickSource::Timer => {
                if now < next_tick {
                    continue;
                }
                next_tick += period;
                if next_tick < now {
                    next_tick = now + period;
                }
                true
            }
            TickSource::Scan => {
                let fresh_scan = scan
                    .as_ref()
                    .filter(|(_, _, at)| now.duration_since(*at).as_secs_f32() <= cfg.max_scan_age);
                match fresh_scan {
                    // Nothing to wait for without scans: every period, the step below stops
                    // the robot.
                    None => {
                        if now < next_tick {
                            continue;
                        }
                        next_tick = now + period;
                        acted = None;
                        true
                    }
                    Some((s, _, received)) => {
                        // The same scan again (the lock-step robot re-sends it): the same answer.
                        if let Some((stamp, decision)) = &acted
                            && *stamp == s.header.stamp
                        {
                            if scan_arrived {
                                out.send(decision.command, s.header.stamp)?;
                            }
                            continue;
                        }
                        let odom_caught_up =
                            odom.as_ref().is_some_and(|(o, _)| !stamp_before(o.header.stamp, s.header.stamp));
                        odom_caught_up || now.duration_since(*received) >= period / 4
                    }
                }
            }
        };
        if !due {
            continue;
        }
        let fresh = |at: &Instant, max: f32| now.duration_since(*at).as_secs_f32() <= max;
        let inputs = match (&scan, &odom) {
            (Some((s, g, ts)), Some((o, to)))
                if fresh(ts, cfg.max_scan_age) && fresh(to, cfg.max_odom_age) =>
            {
                Some((s, g, o))
            }
            _ => None,
        };
        summary.ticks += 1;
        let (decision, pose, stamp) = match inputs {
            Some((s, g, o)) => {
                if stale {
                    tracing::info!("scan and odometry are back: driving again");
                    stale = false;
                }
                let pose = pose_of(o);
                (driver.step(g, &s.ranges, pose), pose, s.header.stamp)
            }
            None => {
                summary.stale_ticks += 1;
                if !stale {
                    tracing::warn!(
                        scan = scan.is_some(),
                        odom = odom.is_some(),
                        "no fresh scan or odometry: stopping until both are back"
                    );
                    stale = true;
                }
                let pose = odom.as_ref().map(|(o, _)| pose_of(o)).unwrap_or_default();
                (driver.interrupt(), pose, Time::now())
            }
        };
        out.send(decision.command, if cfg.tick == TickSource::Scan { stamp } else { Time::now() })?;
        if inputs.is_some() {
            acted = Some((stamp, decision));
        }
        let status = match (inputs.is_some(), decision.status) {
            (false, _) => "stale",
            (true, Status::Idle) => "idle",
            (true, Status::Driving) => "driving",
            (true, Status::Waypoint(_)) => {
                summary.waypoints_reached += 1;
                "waypoint"
            }
            (true, Status::Arrived) => "arrived",
        };
        on_tick(&TickRecord {
            t: now.duration_since(started).as_secs_f64(),
            scan_stamp: stamp,
            pose: [pose.x, pose.y, pose.theta],
            command: decision.command,
            status,
            goal: driver.remaining_waypoints().first().map(|g| [g.x, g.y]),
            nearest_return: match (inputs.is_some(), decision.status) {
                (true, Status::Driving | Status::Waypoint(_)) => nearest_return(driver.ranges()),
                _ => None,
            },
        });
        if inputs.is_some() {
            if decision.status == Status::Arrived && last_status != Status::Arrived {
                summary.arrivals += 1;
                tracing::info!("goal reached");
            }
            last_status = decision.status;
        }
        if decision.status == Status::Arrived && cfg.exit_on_arrival {
            break;
        }
    }
    // Leave the robot standing: a base controller keeps the last command until its timeout.
    for _ in 0..3 {
        out.send([0.0, 0.0], Time::now())?;
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(summary)
}

/// Sleeps until a registered subscription has data or `timeout` passes; a signal arriving
/// meanwhile (Ctrl-C is how a node is stopped) is a wake-up, not an error.
pub(crate) fn wait_for_messages(
    poll: &mut Poll,
    events: &mut Events,
    timeout: Duration,
) -> Result<(), RobotError> {
    match poll.poll(events, Some(timeout)) {
        Err(e) if e.kind() != std::io::ErrorKind::Interrupted => Err(RobotError::Ros(format!("poll: {e}"))),
        _ => Ok(()),
    }
}

/// Why a `PoseStamped` goal cannot be used, if it cannot: there is no TF here, so it must be
/// in the odometry frame (an empty frame is taken to mean that one), and that frame must be
/// known.
/// The farthest a goal may be from the odometry origin, in metres: far beyond any room, and
/// well inside f32 (a goal at 1e300 m was finite as f64 and infinite once the driver's f32).
pub const MAX_GOAL_COORDINATE: f64 = 1.0e6;

fn goal_refusal(goal_frame: &str, odom_frame: Option<&str>, [x, y]: [f64; 2]) -> Option<String> {
    if !(x.is_finite() && y.is_finite()) {
        return Some(format!("its position ({x}, {y}) is not finite"));
    }
    if x.abs() > MAX_GOAL_COORDINATE || y.abs() > MAX_GOAL_COORDINATE {
        return Some(format!("its position ({x}, {y}) is beyond ±{MAX_GOAL_COORDINATE} m"));
    }
    match odom_frame {
        None => Some("no odometry has arrived yet, so its frame cannot be checked; send it again".into()),
        Some(odom) if !goal_frame.is_empty() && goal_frame != odom => Some(format!(
            "it is in frame `{goal_frame}`, the odometry in `{odom}` (no TF here: publish goals in the odometry frame)"
        )),
        Some(_) => None,
    }
}

/// The nearest of the simulator's rays: its reading and its bearing.
fn nearest_return(ranges: &[f32]) -> Option<[f32; 2]> {
    let (i, d) = ranges.iter().enumerate().min_by(|a, b| a.1.total_cmp(b.1))?;
    Some([*d, legnav_sim::observation::ray_angle(i, ranges.len())])
}

/// `a` strictly earlier than `b`.
fn stamp_before(a: Time, b: Time) -> bool {
    (a.sec, a.nanosec) < (b.sec, b.nanosec)
}

fn pose_of(o: &Odometry) -> Pose2 {
    let p = &o.pose.pose;
    Pose2 { x: p.position.x as f32, y: p.position.y as f32, theta: p.orientation.yaw() as f32 }
}

/// The command publisher, `Twist` or `TwistStamped`.
enum CommandOut {
    Plain(Publisher<Twist>),
    Stamped(Publisher<TwistStamped>, String),
}

impl CommandOut {
    fn new(node: &mut Node, cfg: &RobotConfig) -> Result<Self, RobotError> {
        Ok(if cfg.stamped {
            Self::Stamped(
                advertise(node, &cfg.cmd_vel_topic, "geometry_msgs", "TwistStamped", command_qos())?,
                cfg.base_frame.clone(),
            )
        } else {
            Self::Plain(advertise(node, &cfg.cmd_vel_topic, "geometry_msgs", "Twist", command_qos())?)
        })
    }

    fn send(&self, [v, omega]: [f32; 2], stamp: Time) -> Result<(), RobotError> {
        let twist = Twist::unicycle(v, omega);
        let failed = |e: String| RobotError::Ros(format!("publishing the command: {e}"));
        match self {
            Self::Plain(p) => p.publish(twist).map_err(|e| failed(e.to_string())),
            Self::Stamped(p, frame) => p
                .publish(TwistStamped { header: Header { stamp, frame_id: frame.clone() }, twist })
                .map_err(|e| failed(e.to_string())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn topic_names_split_into_namespace_and_base() {
        for (topic, ok) in
            [("/scan", true), ("/turtlebot1/scan", true), ("scan", true), ("/bad-name", false), ("/", false)]
        {
            assert_eq!(topic_name(topic).is_ok(), ok, "{topic}");
        }
    }

    #[test]
    fn robot_config_rejects_what_it_cannot_use() {
        let ok = RobotConfig::from_toml(
            "scan_topic = \"/tb/scan\"\nlidar_yaw = 1.5708\nstamped = true\n",
            "t.toml",
        )
        .expect("valid");
        assert_eq!(ok.scan_topic, "/tb/scan");
        assert!(ok.stamped);
        for (text, needle) in [
            ("scan_topc = \"/scan\"", "unknown field"),
            ("max_scan_age = 0.0", "max_scan_age"),
            ("v_max = -1.0", "v_max"),
            ("cmd_vel_topic = \"/cmd vel\"", "cmd vel"),
            ("tick = \"sometimes\"", "tick"),
        ] {
            let e = RobotConfig::from_toml(text, "t.toml").unwrap_err().to_string();
            assert!(e.contains(needle) && e.contains("t.toml"), "{text}: {e}");
        }
    }

    /// The shipped robot file parses, names every field (so it documents them all) and
    /// carries the TurtleBot 4's LiDAR yaw.
    #[test]
    fn the_turtlebot4_file_is_complete() {
        let text = include_str!("../../deploy/robot/turtlebot4.toml");
        let cfg = RobotConfig::from_toml(text, "turtlebot4.toml").expect("valid");
        assert!((cfg.lidar_yaw - std::f32::consts::FRAC_PI_2).abs() < 1e-6 && cfg.stamped);
        let table: toml::Table = toml::from_str(text).expect("toml");
        let all = toml::Table::try_from(RobotConfig::default()).expect("serialises");
        for key in all.keys() {
            assert!(table.contains_key(key), "turtlebot4.toml leaves out {key}");
        }
    }

    #[test]
    fn goals_must_be_in_the_odometry_frame() {
        assert_eq!(goal_refusal("odom", Some("odom"), [1.0, 2.0]), None);
        assert_eq!(goal_refusal("", Some("odom"), [1.0, 2.0]), None, "an empty frame means the odometry's");
        let e = goal_refusal("map", Some("odom"), [1.0, 2.0]).expect("refused");
        assert!(e.contains("`map`") && e.contains("`odom`"), "{e}");
        assert!(goal_refusal("odom", None, [1.0, 2.0]).expect("refused").contains("no odometry"));
        assert!(goal_refusal("odom", Some("odom"), [f64::NAN, 0.0]).expect("refused").contains("not finite"));
        // Finite as f64, infinite as the driver's f32.
        assert!(goal_refusal("odom", Some("odom"), [1e300, 0.0]).expect("refused").contains("beyond"));
        assert!(goal_refusal("odom", Some("odom"), [0.0, -1e39]).expect("refused").contains("beyond"));
        assert_eq!(goal_refusal("odom", Some("odom"), [-999_999.0, 5.0]), None);
    }

    #[test]
    fn the_nearest_return_is_the_smallest_reading_with_its_ray_angle() {
        assert_eq!(nearest_return(&[]), None);
        // Ray 2 of 4 looks ahead (bearing 0), ray 3 to the left (π/2).
        assert_eq!(nearest_return(&[5.0, 4.0, 1.5, 3.0]), Some([1.5, 0.0]));
        let [d, b] = nearest_return(&[5.0, 4.0, 3.0, 1.0]).expect("some");
        assert!(d == 1.0 && (b - std::f32::consts::FRAC_PI_2).abs() < 1e-6);
    }

    #[test]
    fn stamps_order_by_seconds_then_nanoseconds() {
        let t = |sec, nanosec| Time { sec, nanosec };
        assert!(stamp_before(t(1, 999), t(2, 0)));
        assert!(stamp_before(t(2, 1), t(2, 2)));
        assert!(!stamp_before(t(2, 2), t(2, 2)));
        assert!(!stamp_before(t(3, 0), t(2, 5)));
    }
}
