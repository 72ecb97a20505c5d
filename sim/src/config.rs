//! Simulator configuration: every number of the model is data, grouped by subsystem.
//!
//! Two profiles ship as TOML inside the crate (`profiles/*.toml`): `paper` (default) and
//! `legnav-sim` (the public JAX code). Each difference between the two (docs/model.md) is one field here; the formula
//! variants are enum fields, so both behaviours run through the same code paths. A third,
//! `paper-goal-4m`, is `paper` observed differently (its goal offsets and distance over 4 m,
//! [`GOAL_4M_DISTANCE_SCALE`]): the same world, episodes and rewards.

use serde::{Deserialize, Serialize};

use crate::SimError;

const PAPER_TOML: &str = include_str!("../profiles/paper.toml");
const LEGNAV_SIM_TOML: &str = include_str!("../profiles/legnav-sim.toml");

/// Names of the built-in profiles, the default first.
pub const PROFILE_NAMES: [&str; 3] = ["paper", "legnav-sim", "paper-goal-4m"];

/// `paper-goal-4m`'s observation distance scale, metres. `paper` divides the goal offsets and
/// distance by the 12 m room's diagonal (16.97 m), so the 0.3 m goal disc and a robot 0.5 m
/// from its goal differ by 0.012 in the inputs; policies trained on it time out circling
/// their goal (models/README.md, "Why the snapshots dip"). Over 4 m the difference is 0.05,
/// and a 9 m goal reads as 2.25.
pub const GOAL_4M_DISTANCE_SCALE: f32 = 4.0;

/// Fixed capacity of pedestrian slots per environment (paper and code: 24).
pub const MAX_PEDESTRIANS: usize = 24;
/// Values per frame of the goal stack: the goal in the robot frame (x, y) and an angle.
pub const GOAL_VALUES_PER_FRAME: usize = 3;
/// Values of the kin vector: v, ω, v_max, the goal distance and an angle.
pub const KIN_VALUES: usize = 5;

/// Values before the first scan of an observation row: the goal stack and the kin vector.
/// The one place the layout `[goals | kin | scans]` is spelled.
pub const fn global_len(frames: usize) -> usize {
    GOAL_VALUES_PER_FRAME * frames + KIN_VALUES
}

/// Values per observation row: [`global_len`] and one scan of `rays` values per frame.
pub const fn observation_len(frames: usize, rays: usize) -> usize {
    global_len(frames) + frames * rays
}
/// The largest side of a scenario's room, in metres.
pub const MAX_ROOM_SIDE: f32 = 200.0;
/// The highest robot speed limit a scenario or a config may set, in m/s.
pub const MAX_SPEED_LIMIT: f32 = 10.0;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimConfig {
    /// Name of the profile this configuration started from.
    pub profile: String,
    /// Control step Δt, seconds.
    pub dt: f32,
    /// HSFM integration sub-step, seconds; `dt / hsfm_substep` sub-steps per control step.
    pub hsfm_substep: f32,
    /// Episode limit T_max in control steps; reaching it truncates the episode.
    pub max_episode_steps: u32,
    /// The goal counts as reached when the robot centre is closer than this, metres.
    pub goal_radius: f32,
    pub robot: RobotConfig,
    pub lidar: LidarConfig,
    pub pedestrians: PedestrianConfig,
    pub gait: GaitConfig,
    pub hsfm: HsfmConfig,
    pub collision: CollisionConfig,
    pub reward: RewardConfig,
    pub observation: ObservationConfig,
    pub episode: EpisodeConfig,
    /// What the evaluation metrics measure beyond the reward (files without it: the paper's).
    #[serde(default)]
    pub metrics: MetricsConfig,
}

/// The frontal zone of the Yielding Score (YS). It is the reward's yield zone in the paper;
/// the public code scores yielding in a 1.5 m, ±45° cone while its reward looks 1.8 m, ±90°.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MetricsConfig {
    pub yield_score_radius: f32,
    pub yield_score_half_angle_deg: f32,
}

impl Default for MetricsConfig {
    fn default() -> Self {
        Self { yield_score_radius: 1.5, yield_score_half_angle_deg: 45.0 }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotConfig {
    pub radius: f32,
    pub omega_max: f32,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LidarConfig {
    pub rays: usize,
    /// d_max, metres.
    pub range: f32,
    pub noise: bool,
    /// σ of the additive Gaussian range noise, metres.
    pub gaussian_sigma: f32,
    /// Share of rays corrupted per scan: half are forced to `range`, half to 0.
    pub salt_pepper_fraction: f32,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PedestrianModel {
    /// Two leg discs per pedestrian seen by the LiDAR, two shoe rectangles for contact.
    Legs,
    /// The ablation: one body disc seen by the LiDAR and used for contact, no shoes.
    Discs,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PedestrianConfig {
    pub model: PedestrianModel,
    pub body_radius: f32,
    pub leg_radius: f32,
    pub shoe_length: f32,
    pub shoe_width: f32,
    pub hip_width: f32,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SwingTarget {
    /// The paper: forward reach ℓ(φ̂) = (3/4 − φ̂/2)·|v|/c to the shoe centre, landing at the
    /// exact moment the phase crosses its half-cycle boundary.
    PaperReach,
    /// The public code: a constant |v|/(2c) − L_shoe/2 to the heel, landing at the target of
    /// the step in which the crossing is noticed.
    ConstantStride,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GaitConfig {
    /// Maximum stepping frequency f_max, 1/s.
    pub f_max: f32,
    /// Reference walking speed v_ref, m/s.
    pub v_ref: f32,
    /// Bounds of |v|/v_ref in the cadence law.
    pub cadence_clip: [f32; 2],
    pub swing_target: SwingTarget,
    /// An anchor farther than this from the body centre snaps back to its hip; 0 disables.
    pub leash: f32,
    /// At or below this body speed the whole gait state is frozen; 0 disables.
    pub freeze_speed: f32,
    /// A swinging foot tracks the body heading only above this speed.
    pub heading_track_min_speed: f32,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum HeadingTarget {
    /// Farina 2017's original: the heading is steered toward the goal force; gains use |F_goal|.
    GoalForce,
    /// The paper's §3.2 and JHSFM: the heading is steered toward the net (total) force; gains
    /// use |F|.
    TotalForce,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ObstacleForce {
    /// Sum the force of every obstacle element.
    Sum,
    /// JHSFM as coded in LegNav-Sim: divide the summed obstacle force by a fixed slot count.
    AverageOverSlots { slots: u32 },
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum WallTangential {
    /// Farina 2017: contact friction −k₂·g·(v·t)·t opposes sliding along the wall.
    Friction,
    /// JHSFM as coded: (C_w·e^{r/D_w} + k₂·g)·(v·t)·t.
    Jhsfm,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CircleModel {
    /// The closest point on the true circle.
    Exact,
    /// The code: each circle is an octagon split into two groups of four edges.
    Octagon,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HsfmConfig {
    pub mass: f32,
    /// v⁰, the speed of the goal force.
    pub desired_speed: f32,
    /// The integrator caps |(u, v)| here after each sub-step (a guard of the public code, not
    /// an HSFM equation); 0 disables it.
    pub speed_limit: f32,
    pub tau: f32,
    pub a_agent: f32,
    pub b_agent: f32,
    pub a_wall: f32,
    pub b_wall: f32,
    /// Amplitude of the JHSFM tangential term between agents (0 = Farina).
    pub c_agent: f32,
    pub d_agent: f32,
    pub c_wall: f32,
    pub d_wall: f32,
    pub k1: f32,
    pub k2: f32,
    pub k_o: f32,
    pub k_d: f32,
    pub alpha: f32,
    pub k_lambda: f32,
    pub heading_target: HeadingTarget,
    pub obstacle_force: ObstacleForce,
    pub wall_tangential: WallTangential,
    pub circle_model: CircleModel,
    /// |τ_z| bound, N·m (`inf` in TOML: no bound).
    pub torque_limit: f32,
    /// |ω| bound, rad/s.
    pub omega_limit: f32,
    /// No goal force closer than this to the current waypoint, metres.
    pub goal_force_cutoff: f32,
    /// A pedestrian this close to its waypoint moves on to the next one, metres.
    pub waypoint_radius: f32,
    /// Pedestrian centres are kept this far inside the room walls, metres.
    pub room_margin: f32,
    /// Per-step probability that a walking pedestrian starts a pause.
    pub stop_probability: f32,
    /// Pause length in control steps, both ends included.
    pub stop_steps: [u32; 2],
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CollisionConfig {
    /// Robot centre to body centre distance that also counts as contact (legs model); 0 = shoes only.
    pub body_contact_radius: f32,
    /// A contact is active when the pedestrian is within this distance...
    pub active_radius: f32,
    /// ...within this bearing of the robot heading...
    pub active_half_angle_deg: f32,
    /// ...and the robot moves faster than this (or as fast, when inclusive).
    pub active_min_speed: f32,
    pub active_speed_inclusive: bool,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum YieldModel {
    /// The paper: +coef·u when v ≤ v_stop, −coef·u·v otherwise, u the zone penetration.
    Urgency,
    /// The code: −coef·v·max_i[max(0, 1 − d_i/radius)²] over pedestrians in the cone.
    Quadratic,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct YieldConfig {
    pub model: YieldModel,
    pub coef: f32,
    pub radius: f32,
    pub half_angle_deg: f32,
    pub v_stop: f32,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TerminalMode {
    /// A terminal event's value replaces the dense reward of that step (the public code).
    Replace,
    /// A terminal event's value is added to the dense reward.
    Add,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TerminalRewards {
    pub goal: f32,
    pub obstacle: f32,
    pub wall: f32,
    pub active: f32,
    pub passive: f32,
    pub timeout: f32,
}

/// Terminal rewards a training run sets over its profile's (a preset's `[sim.terminal_rewards]`):
/// each value given replaces the profile's, the others stay. Training only: the evaluation
/// scores outcomes, not rewards, so a policy trained under them is measured as any other.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TerminalRewardOverrides {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub goal: Option<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub obstacle: Option<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wall: Option<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub active: Option<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub passive: Option<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub timeout: Option<f32>,
}

/// The largest terminal reward magnitude an override may set: the profiles' are at most 50,
/// and a value far beyond it would swamp the dense terms (and the critic's scale).
pub const MAX_TERMINAL_REWARD: f32 = 1000.0;

impl TerminalRewardOverrides {
    pub fn is_empty(&self) -> bool {
        self.fields().iter().all(|(_, v)| v.is_none())
    }

    fn fields(&self) -> [(&'static str, Option<f32>); 6] {
        [
            ("goal", self.goal),
            ("obstacle", self.obstacle),
            ("wall", self.wall),
            ("active", self.active),
            ("passive", self.passive),
            ("timeout", self.timeout),
        ]
    }

    /// Every value given is a finite number within ±[`MAX_TERMINAL_REWARD`]; the error names
    /// the first that is not.
    pub fn validate(&self) -> Result<(), SimError> {
        for (name, value) in self.fields() {
            if let Some(v) = value
                && !(v.is_finite() && v.abs() <= MAX_TERMINAL_REWARD)
            {
                return Err(SimError::Config(format!(
                    "terminal_rewards.{name} must be a finite number within ±{MAX_TERMINAL_REWARD} (got {v})"
                )));
            }
        }
        Ok(())
    }
}

impl SimConfig {
    /// This configuration with `overrides` set over its terminal rewards (checked first).
    pub fn with_terminal_rewards(mut self, overrides: &TerminalRewardOverrides) -> Result<Self, SimError> {
        overrides.validate()?;
        let t = &mut self.reward.terminal;
        let o = overrides;
        for (slot, value) in [
            (&mut t.goal, o.goal),
            (&mut t.obstacle, o.obstacle),
            (&mut t.wall, o.wall),
            (&mut t.active, o.active),
            (&mut t.passive, o.passive),
            (&mut t.timeout, o.timeout),
        ] {
            if let Some(v) = value {
                *slot = v;
            }
        }
        Ok(self)
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RewardConfig {
    pub progress: f32,
    pub step: f32,
    pub smooth: f32,
    /// 1: −smooth·|Δω| (paper); 2: −smooth·Δω² (code).
    pub smooth_exponent: u8,
    pub speed: f32,
    pub heading: f32,
    pub comfort: f32,
    pub comfort_distance: f32,
    pub rotation: f32,
    pub spin: f32,
    /// The spin penalty applies below this linear speed.
    pub spin_speed: f32,
    pub terminal_mode: TerminalMode,
    pub yield_term: YieldConfig,
    pub terminal: TerminalRewards,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ObservationLayout {
    /// p = [g_x, g_y, ρ], k = [v, ω, v_max, d, θ].
    Paper,
    /// p = [g_x, g_y, θ], k = [v, ω, v_max, d, ρ].
    LegnavSim,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObservationConfig {
    pub layout: ObservationLayout,
    /// N, the stack depth of goal vectors and LiDAR scans.
    pub frames: usize,
    /// Goal offsets and distance are divided by this (the 12 m room diagonal).
    pub distance_scale: f32,
    /// v_max is observed as (v_max − offset) / span.
    pub vmax_offset: f32,
    pub vmax_span: f32,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeConfig {
    /// When set, v_max ~ U[lo, hi] in every scenario; otherwise each scenario's own range.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vmax_override: Option<[f32; 2]>,
    /// Probability that an episode runs in ghost mode (pedestrians ignore the robot).
    pub ghost_probability: f32,
    /// Keep only the first waypoint of multi-waypoint chains (the public code's evaluation
    /// table); by default an episode succeeds at the last waypoint.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub first_waypoint_only: bool,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self::profile("paper").expect("the built-in paper profile parses")
    }
}

impl SimConfig {
    /// One of the built-in profiles by name ([`PROFILE_NAMES`]).
    pub fn profile(name: &str) -> Result<Self, SimError> {
        let text = match name {
            "paper" => PAPER_TOML,
            "paper-goal-4m" => {
                let mut cfg = Self::profile("paper")?;
                cfg.profile = name.to_string();
                cfg.observation.distance_scale = GOAL_4M_DISTANCE_SCALE;
                cfg.validate()?;
                return Ok(cfg);
            }
            "legnav-sim" => LEGNAV_SIM_TOML,
            other => {
                return Err(SimError::Config(format!(
                    "unknown profile {other:?}; known profiles: {}",
                    PROFILE_NAMES.join(", ")
                )));
            }
        };
        Self::from_toml_str(text)
    }

    /// Parses a complete configuration; unknown or missing fields are errors.
    pub fn from_toml_str(text: &str) -> Result<Self, SimError> {
        let cfg: SimConfig =
            toml::from_str(text).map_err(|e| SimError::Config(format!("invalid config: {e}")))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The resolved configuration as TOML, for writing next to a run's outputs.
    pub fn to_toml_string(&self) -> String {
        toml::to_string_pretty(self).expect("SimConfig serialises to TOML")
    }

    /// Number of HSFM sub-steps per control step.
    pub fn substeps(&self) -> usize {
        (self.dt / self.hsfm_substep).round() as usize
    }

    /// Length of the stacked observation vector (662 for the defaults).
    pub fn observation_len(&self) -> usize {
        observation_len(self.observation.frames, self.lidar.rays)
    }

    /// Values before the first scan (the goal stack and the kin vector).
    pub fn global_len(&self) -> usize {
        global_len(self.observation.frames)
    }

    /// Checks ranges that would make the model meaningless or divide by zero.
    pub fn validate(&self) -> Result<(), SimError> {
        let mut problems = Vec::new();
        let mut positive = |name: &str, v: f32| {
            if !(v.is_finite() && v > 0.0) {
                problems.push(format!("{name} must be a positive number (got {v})"));
            }
        };
        positive("dt", self.dt);
        positive("hsfm_substep", self.hsfm_substep);
        positive("goal_radius", self.goal_radius);
        positive("robot.radius", self.robot.radius);
        positive("robot.omega_max", self.robot.omega_max);
        positive("lidar.range", self.lidar.range);
        positive("pedestrians.body_radius", self.pedestrians.body_radius);
        positive("pedestrians.leg_radius", self.pedestrians.leg_radius);
        positive("pedestrians.shoe_length", self.pedestrians.shoe_length);
        positive("pedestrians.shoe_width", self.pedestrians.shoe_width);
        positive("gait.f_max", self.gait.f_max);
        positive("gait.v_ref", self.gait.v_ref);
        positive("gait.cadence_clip[0]", self.gait.cadence_clip[0]);
        positive("hsfm.mass", self.hsfm.mass);
        positive("hsfm.desired_speed", self.hsfm.desired_speed);
        positive("hsfm.tau", self.hsfm.tau);
        positive("hsfm.b_agent", self.hsfm.b_agent);
        positive("hsfm.b_wall", self.hsfm.b_wall);
        positive("hsfm.d_agent", self.hsfm.d_agent);
        positive("hsfm.d_wall", self.hsfm.d_wall);
        positive("hsfm.alpha", self.hsfm.alpha);
        positive("observation.distance_scale", self.observation.distance_scale);
        positive("observation.vmax_span", self.observation.vmax_span);
        positive("reward.yield_term.radius", self.reward.yield_term.radius);
        positive("reward.comfort_distance", self.reward.comfort_distance);
        positive("metrics.yield_score_radius", self.metrics.yield_score_radius);
        positive("metrics.yield_score_half_angle_deg", self.metrics.yield_score_half_angle_deg);
        if self.hsfm.speed_limit.is_nan() || self.hsfm.speed_limit < 0.0 {
            problems.push("hsfm.speed_limit must be ≥ 0 (0 disables the cap)".into());
        }
        let not_positive = |x: f32| x.is_nan() || x <= 0.0;
        if not_positive(self.hsfm.torque_limit) || not_positive(self.hsfm.omega_limit) {
            problems
                .push("hsfm.torque_limit and hsfm.omega_limit must be positive (inf disables them)".into());
        }
        if self.lidar.rays == 0 || self.lidar.rays > 4096 {
            problems.push(format!("lidar.rays must be in 1..=4096 (got {})", self.lidar.rays));
        }
        if !(0.0..=1.0).contains(&self.lidar.salt_pepper_fraction) {
            problems.push("lidar.salt_pepper_fraction must be in [0, 1]".into());
        }
        if self.lidar.gaussian_sigma.is_nan() || self.lidar.gaussian_sigma < 0.0 {
            problems.push("lidar.gaussian_sigma must be ≥ 0".into());
        }
        if self.gait.cadence_clip[0] > self.gait.cadence_clip[1] {
            problems.push("gait.cadence_clip must be [low, high] with low ≤ high".into());
        }
        if self.gait.f_max * self.gait.cadence_clip[1] * self.dt >= 1.0 {
            problems.push("gait: f_max · cadence_clip[1] · dt must stay below one cycle per step".into());
        }
        if self.hsfm_substep > self.dt {
            problems.push("hsfm_substep must not exceed dt".into());
        }
        if self.observation.frames == 0 || self.observation.frames > 16 {
            problems.push("observation.frames must be in 1..=16".into());
        }
        if !matches!(self.reward.smooth_exponent, 1 | 2) {
            problems.push("reward.smooth_exponent must be 1 or 2".into());
        }
        if self.hsfm.stop_steps[0] > self.hsfm.stop_steps[1] {
            problems.push("hsfm.stop_steps must be [min, max] with min ≤ max".into());
        }
        if !(0.0..=1.0).contains(&self.episode.ghost_probability) {
            problems.push("episode.ghost_probability must be in [0, 1]".into());
        }
        if let Some([lo, hi]) = self.episode.vmax_override
            && !(lo > 0.0 && lo <= hi && hi <= MAX_SPEED_LIMIT)
        {
            problems.push(format!(
                "episode.vmax_override must be [lo, hi] with 0 < lo ≤ hi ≤ {} m/s (got [{lo}, {hi}])",
                MAX_SPEED_LIMIT
            ));
        }
        if let ObstacleForce::AverageOverSlots { slots: 0 } = self.hsfm.obstacle_force {
            problems.push("hsfm.obstacle_force average-over-slots needs slots ≥ 1".into());
        }
        if self.max_episode_steps == 0 {
            problems.push("max_episode_steps must be ≥ 1".into());
        }
        if problems.is_empty() { Ok(()) } else { Err(SimError::Config(problems.join("; "))) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn terminal_reward_overrides_replace_only_the_values_given() {
        let o = TerminalRewardOverrides { passive: Some(-9.0), goal: Some(25.0), ..Default::default() };
        let c = SimConfig::profile("paper-goal-4m").unwrap().with_terminal_rewards(&o).unwrap();
        assert_eq!(
            c.reward.terminal,
            TerminalRewards {
                goal: 25.0,
                obstacle: -30.0,
                wall: -30.0,
                active: -50.0,
                passive: -9.0,
                timeout: -9.0
            }
        );
        assert!(TerminalRewardOverrides::default().is_empty() && !o.is_empty());
        let parsed: TerminalRewardOverrides = toml::from_str("passive = -9.0").unwrap();
        assert_eq!(parsed, TerminalRewardOverrides { passive: Some(-9.0), ..Default::default() });
        assert!(toml::from_str::<TerminalRewardOverrides>("pasive = -9.0").is_err());
        for bad in [f32::NAN, f32::INFINITY, -1000.5] {
            let o = TerminalRewardOverrides { timeout: Some(bad), ..Default::default() };
            let e = SimConfig::profile("paper").unwrap().with_terminal_rewards(&o).unwrap_err();
            assert!(e.to_string().contains("terminal_rewards.timeout"), "{e}");
        }
    }

    /// Pins every value of the `paper` profile (paper Tables 3–4; docs/model.md).
    #[test]
    fn paper_profile_values() {
        let c = SimConfig::profile("paper").unwrap();
        assert_eq!(c.profile, "paper");
        assert_eq!((c.dt, c.hsfm_substep, c.substeps()), (0.15, 0.01, 15));
        assert_eq!(c.max_episode_steps, 500);
        assert_eq!(c.goal_radius, 0.3);
        assert_eq!(c.robot, RobotConfig { radius: 0.2, omega_max: 1.0 });
        assert_eq!(
            c.lidar,
            LidarConfig {
                rays: 216,
                range: 12.0,
                noise: true,
                gaussian_sigma: 0.05,
                salt_pepper_fraction: 0.06
            }
        );
        assert_eq!(
            c.pedestrians,
            PedestrianConfig {
                model: PedestrianModel::Legs,
                body_radius: 0.4,
                leg_radius: 0.08,
                shoe_length: 0.30,
                shoe_width: 0.12,
                hip_width: 0.30
            }
        );
        assert_eq!(
            c.gait,
            GaitConfig {
                f_max: 3.5,
                v_ref: 2.5,
                cadence_clip: [0.3, 1.0],
                swing_target: SwingTarget::PaperReach,
                leash: 0.0,
                freeze_speed: 0.0,
                heading_track_min_speed: 0.0
            }
        );
        let h = &c.hsfm;
        assert_eq!((h.mass, h.desired_speed, h.tau), (75.0, 1.0, 0.5));
        assert_eq!((h.a_agent, h.b_agent, h.a_wall, h.b_wall), (2000.0, 0.08, 2000.0, 0.08));
        assert_eq!((h.c_agent, h.d_agent, h.c_wall, h.d_wall), (0.0, 0.6, 0.0, 0.6));
        assert_eq!((h.k1, h.k2, h.k_o, h.k_d, h.alpha, h.k_lambda), (1.2e5, 2.4e5, 1.0, 500.0, 3.0, 0.3));
        assert_eq!(h.heading_target, HeadingTarget::TotalForce);
        assert_eq!(h.obstacle_force, ObstacleForce::Sum);
        assert_eq!(h.wall_tangential, WallTangential::Friction);
        assert_eq!(h.circle_model, CircleModel::Exact);
        assert_eq!((h.torque_limit, h.omega_limit, h.goal_force_cutoff), (f32::INFINITY, 10.0, 0.4));
        assert_eq!(h.speed_limit, 1.0);
        assert_eq!((h.waypoint_radius, h.room_margin, h.stop_probability), (0.5, 0.1, 0.003));
        assert_eq!(h.stop_steps, [25, 60]);
        assert_eq!(
            c.collision,
            CollisionConfig {
                body_contact_radius: 0.0,
                active_radius: 1.5,
                active_half_angle_deg: 45.0,
                active_min_speed: 0.1,
                active_speed_inclusive: false
            }
        );
        let r = &c.reward;
        assert_eq!((r.progress, r.step, r.smooth, r.smooth_exponent), (1.0, 0.02, 0.5, 1));
        assert_eq!((r.speed, r.heading, r.comfort, r.comfort_distance), (0.02, 0.005, 0.15, 0.5));
        assert_eq!((r.rotation, r.spin, r.spin_speed), (0.0, 0.0, 0.1));
        assert_eq!(r.terminal_mode, TerminalMode::Replace);
        assert_eq!(
            r.yield_term,
            YieldConfig {
                model: YieldModel::Urgency,
                coef: 0.1,
                radius: 1.5,
                half_angle_deg: 45.0,
                v_stop: 0.1
            }
        );
        assert_eq!(
            r.terminal,
            TerminalRewards {
                goal: 20.0,
                obstacle: -30.0,
                wall: -30.0,
                active: -50.0,
                passive: -3.5,
                timeout: -9.0
            }
        );
        assert_eq!(
            c.observation,
            ObservationConfig {
                layout: ObservationLayout::Paper,
                frames: 3,
                distance_scale: 16.970563,
                vmax_offset: 0.2,
                vmax_span: 1.8
            }
        );
        assert_eq!(
            c.episode,
            EpisodeConfig {
                vmax_override: Some([0.2, 2.0]),
                ghost_probability: 1.0,
                first_waypoint_only: false
            }
        );
        assert_eq!(c.observation_len(), 662);
        assert_eq!(c.metrics, MetricsConfig { yield_score_radius: 1.5, yield_score_half_angle_deg: 45.0 });
    }

    /// Pins every value of the `legnav-sim` profile (the public code's values; docs/model.md).
    #[test]
    fn legnav_sim_profile_values() {
        let c = SimConfig::profile("legnav-sim").unwrap();
        assert_eq!(c.profile, "legnav-sim");
        assert_eq!((c.dt, c.hsfm_substep, c.substeps()), (0.15, 0.01, 15));
        assert_eq!(c.max_episode_steps, 600);
        assert_eq!(c.goal_radius, 0.3);
        assert_eq!(c.robot, RobotConfig { radius: 0.2, omega_max: 1.0 });
        assert_eq!(
            c.lidar,
            LidarConfig {
                rays: 216,
                range: 12.0,
                noise: true,
                gaussian_sigma: 0.05,
                salt_pepper_fraction: 0.03
            }
        );
        assert_eq!(c.pedestrians.model, PedestrianModel::Legs);
        assert_eq!(
            (c.pedestrians.body_radius, c.pedestrians.leg_radius, c.pedestrians.hip_width),
            (0.4, 0.08, 0.32)
        );
        assert_eq!((c.pedestrians.shoe_length, c.pedestrians.shoe_width), (0.30, 0.12));
        assert_eq!(
            c.gait,
            GaitConfig {
                f_max: 3.5,
                v_ref: 2.5,
                cadence_clip: [0.3, 1.0],
                swing_target: SwingTarget::ConstantStride,
                leash: 0.6,
                freeze_speed: 0.1,
                heading_track_min_speed: 0.05
            }
        );
        let h = &c.hsfm;
        assert_eq!((h.mass, h.desired_speed, h.tau), (75.0, 1.0, 0.5));
        assert_eq!((h.a_agent, h.b_agent, h.a_wall, h.b_wall), (2000.0, 0.08, 2000.0, 0.08));
        assert_eq!((h.c_agent, h.d_agent, h.c_wall, h.d_wall), (120.0, 0.6, 120.0, 0.6));
        assert_eq!((h.k1, h.k2, h.k_o, h.k_d, h.alpha, h.k_lambda), (1.2e5, 2.4e5, 1.0, 500.0, 3.0, 0.1));
        assert_eq!(h.heading_target, HeadingTarget::TotalForce);
        assert_eq!(h.obstacle_force, ObstacleForce::AverageOverSlots { slots: 19 });
        assert_eq!(h.wall_tangential, WallTangential::Jhsfm);
        assert_eq!(h.circle_model, CircleModel::Octagon);
        assert_eq!((h.torque_limit, h.omega_limit, h.goal_force_cutoff), (100.0, 10.0, 0.4));
        assert_eq!(h.speed_limit, 1.0);
        assert_eq!((h.waypoint_radius, h.room_margin, h.stop_probability), (0.5, 0.1, 0.003));
        assert_eq!(h.stop_steps, [25, 60]);
        assert_eq!(
            c.collision,
            CollisionConfig {
                body_contact_radius: 0.28,
                active_radius: 1.5,
                active_half_angle_deg: 90.0,
                active_min_speed: 0.1,
                active_speed_inclusive: true
            }
        );
        let r = &c.reward;
        assert_eq!((r.progress, r.step, r.smooth, r.smooth_exponent), (2.0, 0.075, 0.08, 2));
        assert_eq!((r.speed, r.heading, r.comfort), (0.0, 0.0, 0.0));
        assert_eq!((r.rotation, r.spin, r.spin_speed), (0.03, 0.5, 0.1));
        assert_eq!(r.terminal_mode, TerminalMode::Replace);
        assert_eq!(
            r.yield_term,
            YieldConfig {
                model: YieldModel::Quadratic,
                coef: 10.0,
                radius: 1.8,
                half_angle_deg: 90.0,
                v_stop: 0.1
            }
        );
        assert_eq!(
            r.terminal,
            TerminalRewards {
                goal: 30.0,
                obstacle: -30.0,
                wall: -30.0,
                active: -50.0,
                passive: -3.5,
                timeout: -9.0
            }
        );
        assert_eq!(c.observation.layout, ObservationLayout::LegnavSim);
        assert_eq!((c.observation.frames, c.observation.distance_scale), (3, 16.970563));
        assert_eq!(
            c.episode,
            EpisodeConfig { vmax_override: None, ghost_probability: 0.0, first_waypoint_only: false }
        );
        // The public code's Yielding Score cone, narrower than its reward's (1.8 m, ±90°).
        assert_eq!(c.metrics, MetricsConfig { yield_score_radius: 1.5, yield_score_half_angle_deg: 45.0 });
        assert_eq!((c.reward.yield_term.radius, c.reward.yield_term.half_angle_deg), (1.8, 90.0));
    }

    /// `paper-goal-4m` is `paper` but for its name and the observation's distance scale, and
    /// so writes paper's observation values with the goal entries × 16.97/4.
    #[test]
    fn the_goal_4m_profile_is_paper_observed_over_4_m() {
        let (paper, fine) =
            (SimConfig::profile("paper").unwrap(), SimConfig::profile("paper-goal-4m").unwrap());
        assert_eq!(fine.profile, "paper-goal-4m");
        assert_eq!(fine.observation.distance_scale, 4.0);
        let mut undone = fine.clone();
        undone.profile = paper.profile.clone();
        undone.observation.distance_scale = paper.observation.distance_scale;
        assert_eq!(undone, paper);
    }

    #[test]
    fn resolved_config_round_trips() {
        for name in PROFILE_NAMES {
            let c = SimConfig::profile(name).unwrap();
            let again = SimConfig::from_toml_str(&c.to_toml_string()).unwrap();
            assert_eq!(c, again);
        }
    }

    #[test]
    fn unknown_fields_and_bad_values_are_named() {
        let text = PAPER_TOML.replace("goal_radius = 0.3", "goal_radius = 0.3\ngoal_radus = 1.0");
        let err = SimConfig::from_toml_str(&text).unwrap_err().to_string();
        assert!(err.contains("goal_radus"), "{err}");
        let text = PAPER_TOML.replace("rays = 216", "rays = 0");
        let err = SimConfig::from_toml_str(&text).unwrap_err().to_string();
        assert!(err.contains("lidar.rays"), "{err}");
        let text = PAPER_TOML.replace("tau = 0.5", "tau = -1.0");
        let err = SimConfig::from_toml_str(&text).unwrap_err().to_string();
        assert!(err.contains("hsfm.tau"), "{err}");
        assert!(SimConfig::profile("nope").unwrap_err().to_string().contains("legnav-sim"));
    }
}
