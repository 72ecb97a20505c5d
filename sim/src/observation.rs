//! The observation row: writing it ([`FrameStack`]) and reading it back into physical units.
//!
//! The simulator and the code that drives a real robot write observations with the same
//! [`FrameStack`], so a policy sees on the robot what it saw in training. Classical planners
//! (DWA, MPPI) must see exactly what a learned policy sees and nothing more, so they decode the
//! policy's own observation instead of peeking at the simulator state.

use crate::SimConfig;
use crate::config::ObservationLayout;
use crate::geometry::{Vec2, wrap_angle};

/// What one observation says about the robot itself, in the world (or odometry) frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EgoState {
    pub position: Vec2,
    pub theta: f32,
    /// The current waypoint.
    pub goal: Vec2,
    /// The command applied in the last step (after clipping) and the episode's speed limit.
    pub v: f32,
    pub omega: f32,
    pub v_max: f32,
}

impl EgoState {
    /// The goal's bearing from the heading, in (−π, π].
    pub fn goal_bearing(&self) -> f32 {
        wrap_angle((self.goal - self.position).angle() - self.theta)
    }

    /// p_t: the goal in the robot frame over the distance scale, and the layout's angle over π.
    fn goal_frame(&self, cfg: &SimConfig) -> [f32; 3] {
        let o = &cfg.observation;
        let (s, c) = self.theta.sin_cos();
        let ego = (self.goal - self.position).rotate_cs(c, -s) * (1.0 / o.distance_scale);
        let third = match o.layout {
            ObservationLayout::Paper => self.goal_bearing(),
            ObservationLayout::LegnavSim => self.theta,
        };
        [ego.x, ego.y, third / std::f32::consts::PI]
    }
}

/// The last N frames of the observation: each frame's goal vector p and normalised scan l.
/// Allocates once, in [`FrameStack::new`].
#[derive(Clone, Debug)]
pub struct FrameStack {
    goals: Vec<f32>,
    scans: Vec<f32>,
}

impl FrameStack {
    pub fn new(cfg: &SimConfig) -> Self {
        let frames = cfg.observation.frames;
        Self { goals: vec![0.0; 3 * frames], scans: vec![0.0; frames * cfg.lidar.rays] }
    }

    /// Fills every frame with this one: the start of an episode has no history.
    pub fn fill(&mut self, cfg: &SimConfig, ego: &EgoState, ranges: &[f32]) {
        let goal = ego.goal_frame(cfg);
        for frame in self.goals.chunks_exact_mut(3) {
            frame.copy_from_slice(&goal);
        }
        for scan in self.scans.chunks_exact_mut(cfg.lidar.rays) {
            normalise_scan(ranges, scan, cfg.lidar.range, cfg.robot.radius);
        }
    }

    /// Drops the oldest frame and appends this one.
    pub fn push(&mut self, cfg: &SimConfig, ego: &EgoState, ranges: &[f32]) {
        let goal = ego.goal_frame(cfg);
        let n = self.goals.len();
        self.goals.copy_within(3.., 0);
        self.goals[n - 3..].copy_from_slice(&goal);
        let rays = cfg.lidar.rays;
        let n = self.scans.len();
        self.scans.copy_within(rays.., 0);
        normalise_scan(ranges, &mut self.scans[n - rays..], cfg.lidar.range, cfg.robot.radius);
    }

    /// `[p_{t−N+1} … p_t | k_t | l_{t−N+1} … l_t]`, oldest frame first, with the kin vector
    /// k_t = (v/v_max, ω/ω_max, normalised v_max, goal distance, layout angle) of `ego`.
    pub fn write(&self, cfg: &SimConfig, ego: &EgoState, obs: &mut [f32]) {
        assert_eq!(obs.len(), cfg.observation_len(), "observation buffer length");
        let o = &cfg.observation;
        let np = self.goals.len();
        obs[..np].copy_from_slice(&self.goals);
        let third = match o.layout {
            ObservationLayout::Paper => ego.theta,
            ObservationLayout::LegnavSim => ego.goal_bearing(),
        };
        let kin = [
            ego.v / ego.v_max.max(1e-3),
            ego.omega / cfg.robot.omega_max,
            (ego.v_max - o.vmax_offset) / o.vmax_span,
            (ego.goal - ego.position).norm() / o.distance_scale,
            third / std::f32::consts::PI,
        ];
        obs[np..np + 5].copy_from_slice(&kin);
        obs[np + 5..].copy_from_slice(&self.scans);
    }
}

/// inv = clip((d_max − d)/(d_max − r), 0, 1): 1 is near, 0 is far or nothing.
fn normalise_scan(ranges: &[f32], out: &mut [f32], range: f32, robot_radius: f32) {
    let k = 1.0 / (range - robot_radius);
    for (o, d) in out.iter_mut().zip(ranges) {
        *o = ((range - d) * k).clamp(0.0, 1.0);
    }
}

/// The newest frame of one observation, in metres, radians and m/s, robot frame (x ahead, y left).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ObservationView {
    /// The current goal in the robot frame.
    pub goal: Vec2,
    pub goal_distance: f32,
    /// The velocity applied in the last step.
    pub v: f32,
    pub omega: f32,
    pub v_max: f32,
}

/// Relative angle of LiDAR ray `i` of `rays`: ray 0 looks backwards, ray `rays/2` ahead.
pub fn ray_angle(i: usize, rays: usize) -> f32 {
    -std::f32::consts::PI + i as f32 * std::f32::consts::TAU / rays as f32
}

/// The numbers that turn an observation row back into physical units, without the rest of the
/// simulator configuration: what a network that decodes its own input (TAGD) carries in its
/// checkpoint header.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObservationScale {
    pub frames: usize,
    pub rays: usize,
    /// LiDAR d_max and the robot radius (a range r is stored as (d_max − r)/(d_max − radius)).
    pub range: f32,
    pub robot_radius: f32,
    /// Goal offsets and distances are stored divided by this.
    pub distance_scale: f32,
    pub vmax_span: f32,
    pub vmax_offset: f32,
    pub omega_max: f32,
    /// The control period: odometry from the applied velocity covers this time.
    pub dt: f32,
}

impl ObservationScale {
    pub fn of(cfg: &SimConfig) -> Self {
        let o = &cfg.observation;
        Self {
            frames: o.frames,
            rays: cfg.lidar.rays,
            range: cfg.lidar.range,
            robot_radius: cfg.robot.radius,
            distance_scale: o.distance_scale,
            vmax_span: o.vmax_span,
            vmax_offset: o.vmax_offset,
            omega_max: cfg.robot.omega_max,
            dt: cfg.dt,
        }
    }

    /// Values per observation row: the goal stack, the kin vector and the scans.
    pub fn observation_len(&self) -> usize {
        crate::config::observation_len(self.frames, self.rays)
    }

    /// Values before the first scan (goal stack + kin vector).
    pub fn global_len(&self) -> usize {
        crate::config::global_len(self.frames)
    }

    /// The goal in the robot frame of frame `k` (0 the oldest, `frames − 1` the newest).
    pub fn frame_goal(&self, obs: &[f32], k: usize) -> Vec2 {
        Vec2::new(obs[3 * k], obs[3 * k + 1]) * self.distance_scale
    }

    /// Frame `k`'s ranges in metres into `ranges` (length `rays`).
    pub fn frame_ranges(&self, obs: &[f32], k: usize, ranges: &mut [f32]) {
        let start = self.global_len() + k * self.rays;
        let span = self.range - self.robot_radius;
        for (d, inv) in ranges.iter_mut().zip(&obs[start..start + self.rays]) {
            *d = self.range - inv * span;
        }
    }

    /// The newest frame's goal and the kin vector.
    pub fn view(&self, obs: &[f32]) -> ObservationView {
        let kin = &obs[3 * self.frames..self.global_len()];
        let v_max = kin[2] * self.vmax_span + self.vmax_offset;
        ObservationView {
            goal: self.frame_goal(obs, self.frames - 1),
            goal_distance: kin[3] * self.distance_scale,
            v: kin[0] * v_max.max(1e-3),
            omega: kin[1] * self.omega_max,
            v_max,
        }
    }
}

/// Decodes `obs` (one row of `cfg`'s layout) and writes the newest scan's ranges in metres into
/// `ranges` (length `cfg.lidar.rays`). Ranges are only as exact as the normalisation allows:
/// anything at or beyond d_max reads as d_max, and a zeroed (pepper) ray reads as the robot radius.
pub fn decode(cfg: &SimConfig, obs: &[f32], ranges: &mut [f32]) -> ObservationView {
    let scale = ObservationScale::of(cfg);
    assert_eq!(obs.len(), scale.observation_len(), "observation row length");
    assert_eq!(ranges.len(), scale.rays, "range buffer length");
    scale.frame_ranges(obs, scale.frames - 1, ranges);
    scale.view(obs)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Env, SimModel};

    /// Stepping a real env and decoding its observation gives back the robot's state.
    #[test]
    fn decode_inverts_the_observation() {
        for profile in ["paper", "legnav-sim"] {
            let mut cfg = SimConfig::profile(profile).unwrap();
            cfg.lidar.noise = false;
            cfg.episode.vmax_override = Some([1.3, 1.3]);
            let model = SimModel::new(cfg).unwrap();
            let settings = model.settings_for(&["random"], 6.0).unwrap();
            let mut env = Env::new(model.clone(), 5, 0);
            let mut obs = vec![0.0; model.cfg.observation_len()];
            env.reset(&settings, &mut obs).unwrap();
            env.step([0.8, -0.4], &mut obs);
            let mut ranges = vec![0.0; model.cfg.lidar.rays];
            let view = decode(&model.cfg, &obs, &mut ranges);
            let r = env.robot();
            let close = |a: f32, b: f32| (a - b).abs() < 1e-4 * (1.0 + b.abs());
            assert!(close(view.v_max, 1.3) && close(view.v, 0.8) && close(view.omega, -0.4), "{view:?}");
            let world = env.goal() - Vec2::new(r.x, r.y);
            assert!(close(view.goal_distance, world.norm()));
            let (s, c) = r.theta.sin_cos();
            let ego = world.rotate_cs(c, -s);
            assert!(close(view.goal.x, ego.x) && close(view.goal.y, ego.y), "{view:?} vs {ego:?}");
            for (a, b) in ranges.iter().zip(env.ranges()) {
                assert!((a - b).abs() < 1e-4, "range {a} vs {b}");
            }
        }
    }

    #[test]
    fn ray_angles_by_hand() {
        assert_eq!(ray_angle(0, 216), -std::f32::consts::PI);
        assert!((ray_angle(108, 216)).abs() < 1e-6, "ray 108 looks ahead");
        assert!((ray_angle(54, 216) + std::f32::consts::FRAC_PI_2).abs() < 1e-6, "ray 54 looks right");
    }
}
