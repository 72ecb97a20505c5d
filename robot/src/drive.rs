//! The decision a robot takes at each control step, apart from any middleware.
//!
//! [`Driver`] holds what the simulator holds for one episode (the waypoint chain, the frame
//! stack, the last applied command, v_max) and writes the observation with the simulator's own
//! [`FrameStack`], so a policy reads on the robot exactly the row it was trained on, given the
//! same scan and pose. The ROS 2 node (`node.rs`) only feeds it messages and publishes what it
//! returns; tests drive it straight from a simulated `Env`.

use legnav_control::Controller;
use legnav_sim::SimConfig;
use legnav_sim::geometry::Vec2;
use legnav_sim::observation::{EgoState, FrameStack};
use legnav_sim::robot::clip_action;

use crate::RobotError;
use crate::scan::{LidarMount, ScanGeometry, ScanResampler};

/// The robot's planar pose in the odometry frame.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Pose2 {
    pub x: f32,
    pub y: f32,
    pub theta: f32,
}

impl Pose2 {
    /// `local` (x ahead, y left of this pose) in this pose's parent frame.
    pub fn apply(&self, local: Vec2) -> Vec2 {
        let (s, c) = self.theta.sin_cos();
        Vec2::new(self.x + c * local.x - s * local.y, self.y + s * local.x + c * local.y)
    }
}

/// Which frame waypoints are given in.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum WaypointFrame {
    /// Relative to the robot's pose when the goals are set (x ahead, y left): "3 m ahead,
    /// then 2 m to the left" without knowing where odometry started.
    Start,
    /// The odometry frame itself (`header.frame_id` of `/odom`).
    Odom,
}

/// What a control step decided, besides the command.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Status {
    /// No goals: standing still.
    Idle,
    Driving,
    /// Waypoint `i` was reached and the next one is the goal now.
    Waypoint(usize),
    /// The last waypoint was reached: standing still until new goals.
    Arrived,
}

/// The command `[v, ω]` (m/s, rad/s) to apply for the next control period, and why.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Decision {
    pub command: [f32; 2],
    pub status: Status,
}

/// One robot's controller, observation and goals.
pub struct Driver {
    cfg: SimConfig,
    controller: Box<dyn Controller>,
    resampler: ScanResampler,
    frames: FrameStack,
    ranges: Vec<f32>,
    obs: Vec<f32>,
    v_max: f32,
    /// Set by [`Driver::set_goals`], fixed in the odometry frame at the next step.
    requested: Option<(Vec<Vec2>, WaypointFrame)>,
    waypoints: Vec<Vec2>,
    waypoint: usize,
    /// The command applied since the last step, as the observation's kin vector reports it.
    applied: [f32; 2],
    /// False at the start of an episode and after an interruption: the next step fills the
    /// whole frame stack with its frame, as a reset does in the simulator.
    continuing: bool,
    episode: u64,
    seed: u64,
}

impl Driver {
    /// A driver for policies reading `cfg`'s observation, at speed limit `v_max` (inside the
    /// range the policy was trained on: the observation carries it).
    pub fn new(
        cfg: SimConfig,
        controller: Box<dyn Controller>,
        mount: LidarMount,
        v_max: f32,
        seed: u64,
    ) -> Result<Self, RobotError> {
        // The observation normalises v_max over the range the episodes drew it from.
        let (lo, hi) = (cfg.observation.vmax_offset, cfg.observation.vmax_offset + cfg.observation.vmax_span);
        if !(v_max.is_finite() && v_max > 0.0) {
            return Err(RobotError::Config(format!("v_max must be positive, got {v_max}")));
        }
        if v_max < lo - 1e-6 || v_max > hi + 1e-6 {
            tracing::warn!(v_max, lo, hi, "v_max lies outside the range the policy was trained on");
        }
        Ok(Self {
            resampler: ScanResampler::new(cfg.lidar.rays, cfg.lidar.range, mount),
            frames: FrameStack::new(&cfg),
            ranges: vec![0.0; cfg.lidar.rays],
            obs: vec![0.0; cfg.observation_len()],
            controller,
            v_max,
            requested: None,
            waypoints: Vec::new(),
            waypoint: 0,
            applied: [0.0; 2],
            continuing: false,
            episode: 0,
            seed,
            cfg,
        })
    }

    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }

    pub fn v_max(&self) -> f32 {
        self.v_max
    }

    /// A new chain of waypoints (the last is the goal): a new episode from the next step on.
    pub fn set_goals(&mut self, waypoints: Vec<Vec2>, frame: WaypointFrame) -> Result<(), RobotError> {
        if waypoints.is_empty() {
            return Err(RobotError::Config("a goal needs at least one waypoint".into()));
        }
        if let Some(w) = waypoints.iter().find(|w| !(w.x.is_finite() && w.y.is_finite())) {
            return Err(RobotError::Config(format!("waypoint {w:?} is not finite")));
        }
        self.requested = Some((waypoints, frame));
        Ok(())
    }

    /// The waypoints in the odometry frame, the current one first (empty before the first step
    /// after [`Driver::set_goals`]).
    pub fn remaining_waypoints(&self) -> &[Vec2] {
        &self.waypoints[self.waypoint.min(self.waypoints.len())..]
    }

    /// The data stopped (stale scan or odometry, a fault): stand still, and start the frame
    /// history afresh when it comes back, since the frames between are missing.
    pub fn interrupt(&mut self) -> Decision {
        self.continuing = false;
        self.applied = [0.0; 2];
        let status = if self.waypoint < self.waypoints.len() { Status::Driving } else { Status::Idle };
        Decision { command: [0.0; 2], status }
    }

    /// The observation row of the last step.
    pub fn observation(&self) -> &[f32] {
        &self.obs
    }

    /// The scan resampled onto the simulator's rays at the last step.
    pub fn ranges(&self) -> &[f32] {
        &self.ranges
    }

    /// One control step from the latest scan (`geometry`'s layout) and pose.
    pub fn step(&mut self, geometry: &ScanGeometry, scan: &[f32], pose: Pose2) -> Decision {
        if let Some((points, frame)) = self.requested.take() {
            self.waypoints = match frame {
                WaypointFrame::Odom => points,
                WaypointFrame::Start => points.iter().map(|p| pose.apply(*p)).collect(),
            };
            self.waypoint = 0;
            self.continuing = false;
            self.applied = [0.0; 2];
            self.episode += 1;
        }
        let position = Vec2::new(pose.x, pose.y);
        // The simulator moves to the next waypoint inside the step that reaches it, before it
        // observes; so does this, before the observation is written.
        let mut status = Status::Driving;
        while self.waypoint < self.waypoints.len()
            && (self.waypoints[self.waypoint] - position).norm() < self.cfg.goal_radius
        {
            status = Status::Waypoint(self.waypoint);
            self.waypoint += 1;
        }
        // Past the last waypoint (or none given): stand still; new goals start a new episode.
        if self.waypoint >= self.waypoints.len() {
            self.continuing = false;
            self.applied = [0.0; 2];
            let status = if self.waypoints.is_empty() { Status::Idle } else { Status::Arrived };
            return Decision { command: [0.0; 2], status };
        }
        self.resampler.resample(geometry, scan, &mut self.ranges);
        let ego = EgoState {
            position,
            theta: pose.theta,
            goal: self.waypoints[self.waypoint],
            v: self.applied[0],
            omega: self.applied[1],
            v_max: self.v_max,
        };
        if self.continuing {
            self.frames.push(&self.cfg, &ego, &self.ranges);
        } else {
            self.frames.fill(&self.cfg, &ego, &self.ranges);
            self.controller.begin(&[self.episode], self.seed);
            self.continuing = true;
        }
        self.frames.write(&self.cfg, &ego, &mut self.obs);
        let mut out = [[0.0f32; 2]];
        self.controller.act(&self.obs, &[true], &mut out);
        let (v, omega) = clip_action(out[0][0], out[0][1], self.v_max, self.cfg.robot.omega_max);
        self.applied = [v, omega];
        Decision { command: self.applied, status }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use legnav_control::ControllerSpec;
    use legnav_policy::calf::CalfConfig;
    use legnav_policy::offpolicy::{OffPolicy, OffPolicyConfig};
    use legnav_sim::{Env, SimModel};
    use std::f32::consts::{PI, TAU};

    fn native_geometry(cfg: &SimConfig) -> ScanGeometry {
        let l = cfg.lidar.rays;
        ScanGeometry {
            angle_min: -PI,
            angle_increment: TAU / l as f32,
            count: l,
            range_min: 0.0,
            range_max: cfg.lidar.range,
        }
    }

    /// Drives one simulated episode twice in lock-step: once as `legnav eval` does (the env's
    /// own observation into the controller), once through a `Driver` fed only the env's scan,
    /// pose and waypoints. Every observation row and command must be the same bits.
    /// Returns the steps, the waypoints passed and whether the goal was reached.
    fn lockstep(profile: &str, controller: &str, scenario: &str, seed: u64) -> (usize, usize, bool) {
        let mut cfg = SimConfig::profile(profile).expect("profile");
        cfg.lidar.noise = false;
        cfg.episode.vmax_override = Some([0.9, 0.9]);
        let model = SimModel::new(cfg.clone()).expect("model");
        let settings = model.settings_for(&[scenario], 8.0).expect("settings");
        let spec = ControllerSpec::parse(controller).expect("spec");
        let mut reference = spec.build(&cfg).expect("controller");
        let mut driver =
            Driver::new(cfg.clone(), spec.build(&cfg).expect("controller"), LidarMount::default(), 0.9, 3)
                .expect("driver");
        let mut env = Env::new(model.clone(), seed, 0);
        let mut obs = vec![0.0; cfg.observation_len()];
        env.reset(&settings, &mut obs).expect("reset");
        driver.set_goals(env.remaining_waypoints().to_vec(), WaypointFrame::Odom).expect("goals");
        reference.begin(&[1], 3);
        let geometry = native_geometry(&cfg);
        let mut steps = 0;
        let mut reached_waypoint = false;
        let mut passed = 0;
        loop {
            let r = env.robot();
            let decision = driver.step(&geometry, env.ranges(), Pose2 { x: r.x, y: r.y, theta: r.theta });
            assert_eq!(
                matches!(decision.status, Status::Waypoint(_)),
                reached_waypoint,
                "{profile} {controller}: step {steps} is {:?}",
                decision.status
            );
            assert_eq!(driver.observation(), &obs[..], "{profile} {controller}: observation of step {steps}");
            let mut want = [[0.0f32; 2]];
            reference.act(&obs, &[true], &mut want);
            let (v, w) = clip_action(want[0][0], want[0][1], 0.9, cfg.robot.omega_max);
            assert_eq!(decision.command, [v, w], "command of step {steps}");
            let info = *env.step(decision.command, &mut obs);
            steps += 1;
            reached_waypoint = info.events.waypoint;
            passed += usize::from(reached_waypoint);
            if let Some(outcome) = info.outcome {
                let r = env.robot();
                let last = driver.step(&geometry, env.ranges(), Pose2 { x: r.x, y: r.y, theta: r.theta });
                let arrived = last.status == Status::Arrived;
                assert_eq!(arrived, info.events.goal, "{outcome:?} but the driver says {last:?}");
                return (steps, passed, arrived);
            }
        }
    }

    #[test]
    fn the_driver_reads_what_the_simulator_wrote() {
        let dir = tempfile::tempdir().expect("tempdir");
        for profile in legnav_sim::config::PROFILE_NAMES {
            // An untrained CALF-SAC policy: the token cache and the v_max decoding take part.
            let cfg = SimConfig::profile(profile).expect("profile");
            let (frames, len) = (cfg.observation.frames, cfg.observation_len());
            let calf = CalfConfig::paper(cfg.lidar.rays, frames, cfg.global_len());
            let learner = OffPolicy::new(OffPolicyConfig::calf_sac(calf), len, 2, 5).expect("learner");
            let policy = dir.path().join(format!("{profile}.safetensors"));
            std::fs::write(&policy, learner.policy_bytes(0, Some(profile)).expect("bytes")).expect("write");
            let policy = policy.to_str().expect("utf-8 path").to_string();
            let (mut passed, mut arrivals) = (0, 0);
            for (controller, scenario, seed) in [
                ("straight", "random", 11),
                ("dwa", "random", 12),
                ("mppi", "sequential-rooms", 3),
                (policy.as_str(), "random", 5),
            ] {
                let (steps, p, arrived) = lockstep(profile, controller, scenario, seed);
                assert!(steps > 5, "{profile} {controller}: only {steps} steps");
                passed += p;
                arrivals += usize::from(arrived);
            }
            // The cases cover a waypoint switch and an arrival, so both paths were compared.
            assert!(passed >= 1 && arrivals >= 2, "{profile}: {passed} waypoints, {arrivals} arrivals");
        }
    }
}
