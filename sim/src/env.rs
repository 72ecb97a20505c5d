//! One LegNav environment: robot, crowd, sensor, reward and the stacked observation.

use std::sync::Arc;

use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;

use crate::SimError;
use crate::config::{PedestrianModel, SimConfig};
use crate::crowd::{Crowd, ForceObstacles, ForceScratch, HsfmParams, RobotAgent};
use crate::gait::{GaitParams, LEFT, RIGHT};
use crate::geometry::{Circle, OrientedBox, Vec2, wrap_angle};
use crate::lidar::{Lidar, LidarScene, RayCorruption, apply_noise};
use crate::observation::{EgoState, FrameStack};
use crate::reward::{self, Events, Outcome, PedView, RewardInputs, RewardParts};
use crate::robot::{clip_action, unicycle_step};
use crate::scenario::{EpisodeSettings, EpisodeSpec, Scenario};
use crate::scenario_file::builtin_scenarios;

/// Everything shared, read-only, by all environments of a batch.
pub struct SimModel {
    pub cfg: SimConfig,
    pub lidar: Lidar,
    pub hsfm: HsfmParams,
    pub gait: GaitParams,
    pub scenarios: Vec<Box<dyn Scenario>>,
}

impl SimModel {
    /// The model with the built-in scenarios.
    pub fn new(cfg: SimConfig) -> Result<Arc<Self>, SimError> {
        Self::with_scenarios(cfg, builtin_scenarios())
    }

    /// The model with a custom scenario registry (user scenarios, tests).
    pub fn with_scenarios(cfg: SimConfig, scenarios: Vec<Box<dyn Scenario>>) -> Result<Arc<Self>, SimError> {
        cfg.validate()?;
        if scenarios.is_empty() {
            return Err(SimError::UnknownScenario("the scenario registry is empty".into()));
        }
        Ok(Arc::new(Self {
            lidar: Lidar::new(cfg.lidar.rays, cfg.lidar.range),
            hsfm: HsfmParams::new(&cfg.hsfm, cfg.pedestrians.body_radius),
            gait: GaitParams::new(&cfg.gait, &cfg.pedestrians),
            scenarios,
            cfg,
        }))
    }

    /// Registry index of a scenario by name, or by its index written as a number.
    pub fn scenario_index(&self, name: &str) -> Result<usize, SimError> {
        if let Ok(i) = name.parse::<usize>() {
            return if i < self.scenarios.len() {
                Ok(i)
            } else {
                Err(SimError::UnknownScenario(format!(
                    "index {i}; there are {} scenarios",
                    self.scenarios.len()
                )))
            };
        }
        self.scenarios.iter().position(|s| s.name() == name).ok_or_else(|| {
            let known: Vec<&str> = self.scenarios.iter().map(|s| s.name()).collect();
            SimError::UnknownScenario(format!("{name:?}; known: {}", known.join(", ")))
        })
    }

    /// Settings for the named scenarios with the profile's ghost probability.
    pub fn settings_for(&self, names: &[&str], max_goal_distance: f32) -> Result<EpisodeSettings, SimError> {
        let scenarios = names.iter().map(|n| self.scenario_index(n)).collect::<Result<Vec<_>, _>>()?;
        Ok(EpisodeSettings {
            scenarios,
            max_goal_distance,
            ghost_probability: self.cfg.episode.ghost_probability,
        })
    }
}

/// A seed derived from (seed, stream) with SplitMix64, so neighbouring env indices get
/// unrelated RNG states.
pub fn derive_seed(seed: u64, stream: u64) -> u64 {
    fn mix(mut z: u64) -> u64 {
        z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    mix(seed ^ mix(stream))
}

/// The robot's state.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct RobotState {
    pub x: f32,
    pub y: f32,
    pub theta: f32,
    /// Linear and angular velocity applied in the last step.
    pub v: f32,
    pub omega: f32,
    pub v_max: f32,
}

/// What one step produced beyond the observation, for metrics, traces and rendering.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct StepInfo {
    pub step: u32,
    pub reward: RewardParts,
    pub events: Events,
    pub outcome: Option<Outcome>,
    pub goal_distance: f32,
    /// Gap between the robot disc and the nearest shoe (legs) or body (discs) edge, ≥ 0.
    pub min_shoe_gap: f32,
    /// Robot centre to the nearest pedestrian body centre, and its bearing.
    pub closest_body: f32,
    pub closest_bearing: f32,
    /// A pedestrian body centre is inside the Yielding Score's frontal zone (`[metrics]`),
    /// which is not the reward's yield zone in the `legnav-sim` profile.
    pub yield_zone_occupied: bool,
    pub ghost: bool,
}

/// One environment. All state lives in fixed-size arrays or buffers reused across episodes,
/// so stepping allocates nothing.
pub struct Env {
    model: Arc<SimModel>,
    rng: Pcg64Mcg,
    seed: u64,
    index: u64,
    episode: u64,
    scenario: usize,
    spec: EpisodeSpec,
    obstacles: ForceObstacles,
    crowd: Crowd,
    scratch: ForceScratch,
    robot: RobotState,
    waypoint: usize,
    ghost: bool,
    step: u32,
    goal_distance: f32,
    ranges: Vec<f32>,
    marks: Vec<RayCorruption>,
    legs: Vec<Circle>,
    peds_view: Vec<PedView>,
    frames: FrameStack,
    info: StepInfo,
}

impl Env {
    /// Environment `index` of a batch seeded with `seed`; its RNG is Pcg64Mcg seeded from
    /// [`derive_seed`]. Call [`Env::reset`] before stepping.
    pub fn new(model: Arc<SimModel>, seed: u64, index: u64) -> Self {
        let rays = model.cfg.lidar.rays;
        Self {
            rng: Pcg64Mcg::seed_from_u64(derive_seed(seed, index)),
            seed,
            index,
            episode: 0,
            scenario: 0,
            spec: EpisodeSpec::default(),
            obstacles: ForceObstacles::default(),
            crowd: Crowd::default(),
            scratch: ForceScratch::default(),
            robot: RobotState::default(),
            waypoint: 0,
            ghost: false,
            step: 0,
            goal_distance: 0.0,
            ranges: vec![0.0; rays],
            marks: vec![RayCorruption::None; rays],
            legs: Vec::with_capacity(2 * crate::config::MAX_PEDESTRIANS),
            peds_view: Vec::with_capacity(crate::config::MAX_PEDESTRIANS),
            frames: FrameStack::new(&model.cfg),
            info: StepInfo::default(),
            model,
        }
    }

    pub fn config(&self) -> &SimConfig {
        &self.model.cfg
    }
    pub fn model(&self) -> &Arc<SimModel> {
        &self.model
    }
    pub fn robot(&self) -> RobotState {
        self.robot
    }
    pub fn crowd(&self) -> &Crowd {
        &self.crowd
    }
    pub fn spec(&self) -> &EpisodeSpec {
        &self.spec
    }
    pub fn goal(&self) -> Vec2 {
        self.spec.waypoints[self.waypoint]
    }
    /// The robot's remaining waypoints, the current goal first.
    pub fn remaining_waypoints(&self) -> &[Vec2] {
        &self.spec.waypoints[self.waypoint..]
    }
    pub fn is_ghost(&self) -> bool {
        self.ghost
    }
    pub fn scenario_name(&self) -> &str {
        self.model.scenarios[self.scenario].name()
    }
    pub fn episode(&self) -> u64 {
        self.episode
    }
    pub fn step_count(&self) -> u32 {
        self.step
    }
    pub fn info(&self) -> &StepInfo {
        &self.info
    }
    /// The latest ranges as measured (noise included) and which rays the noise corrupted.
    pub fn ranges(&self) -> &[f32] {
        &self.ranges
    }
    pub fn ray_marks(&self) -> &[RayCorruption] {
        &self.marks
    }
    /// Leg discs (or body discs) the LiDAR saw in the latest scan.
    pub fn sensed_discs(&self) -> &[Circle] {
        &self.legs
    }

    /// The shoe rectangle of a pedestrian's foot.
    pub fn shoe(&self, i: usize, foot: usize) -> OrientedBox {
        let g = &self.model.gait;
        let p = &self.model.cfg.pedestrians;
        OrientedBox::new(
            self.crowd.gait.shoe_centre(i, foot, g),
            Vec2::new(0.5 * p.shoe_length, 0.5 * p.shoe_width),
            self.crowd.gait.heading[foot][i],
        )
    }

    /// Starts a new episode and writes its first observation into `obs`.
    pub fn reset(&mut self, settings: &EpisodeSettings, obs: &mut [f32]) -> Result<(), SimError> {
        if settings.scenarios.is_empty() {
            return Err(SimError::UnknownScenario("the set of unlocked scenarios is empty".into()));
        }
        let model = Arc::clone(&self.model);
        let cfg = &model.cfg;
        let pick = self.rng.random_range(0..settings.scenarios.len());
        self.scenario = settings.scenarios[pick];
        let scenario = model.scenarios.get(self.scenario).ok_or_else(|| {
            SimError::UnknownScenario(format!("scenario index {} is not registered", self.scenario))
        })?;
        scenario.generate(&mut self.spec, &mut self.rng, settings).map_err(|e| SimError::Spawn {
            source: e,
            seed: self.seed,
            env: self.index,
            episode: self.episode,
        })?;
        if cfg.episode.first_waypoint_only {
            self.spec.waypoints.truncate(1);
        }
        let [lo, hi] = cfg.episode.vmax_override.unwrap_or(self.spec.vmax_range);
        let v_max = lo + (hi - lo) * self.rng.random::<f32>();
        self.robot = RobotState {
            x: self.spec.robot.x,
            y: self.spec.robot.y,
            // Scenario expressions may give any angle; the observation carries θ/π in (−1, 1].
            theta: wrap_angle(self.spec.robot_theta),
            v: 0.0,
            omega: 0.0,
            v_max,
        };
        self.ghost = self.rng.random::<f32>() < settings.ghost_probability;
        self.waypoint = 0;
        self.step = 0;
        self.obstacles.rebuild(
            self.spec.width,
            self.spec.height,
            &self.spec.segments,
            &self.spec.circles,
            &self.spec.boxes,
            &model.hsfm,
        );
        self.crowd.clear();
        self.crowd.stop_and_go = self.spec.stop_and_go;
        for ped in &self.spec.peds {
            self.crowd.push(
                ped.pos,
                ped.theta,
                ped.route(),
                ped.behaviour,
                ped.respawn,
                &model.gait,
                &mut self.rng,
            );
        }
        self.goal_distance = (self.goal() - self.position()).norm();
        self.sense();
        let ego = self.ego();
        self.frames.fill(cfg, &ego, &self.ranges);
        self.info = StepInfo { goal_distance: self.goal_distance, ghost: self.ghost, ..StepInfo::default() };
        self.update_pedestrian_view();
        let (gap, closest, bearing) = self.nearest_pedestrian();
        self.info.min_shoe_gap = gap;
        self.info.closest_body = closest;
        self.info.closest_bearing = bearing;
        self.write_observation(obs);
        self.episode += 1;
        Ok(())
    }

    fn position(&self) -> Vec2 {
        Vec2::new(self.robot.x, self.robot.y)
    }

    /// Advances one control step with the command `[v, ω]` (clipped to the action bounds) and
    /// writes the new observation into `obs`. Does not reset; see [`crate::VecEnv`].
    pub fn step(&mut self, action: [f32; 2], obs: &mut [f32]) -> &StepInfo {
        let model = Arc::clone(&self.model);
        let cfg = &model.cfg;
        let r = cfg.robot.radius;
        let (v, omega) = clip_action(action[0], action[1], self.robot.v_max, cfg.robot.omega_max);
        let omega_before = self.robot.omega;
        let from = self.position();
        let (nx, ny, theta) = unicycle_step(self.robot.x, self.robot.y, self.robot.theta, v, omega, cfg.dt);
        let (w, h) = (self.spec.width, self.spec.height);
        let mut events = Events { wall: nx < r || nx > w - r || ny < r || ny > h - r, ..Events::default() };
        self.robot = RobotState {
            x: nx.clamp(r, w - r),
            y: ny.clamp(r, h - r),
            theta,
            v,
            omega,
            v_max: self.robot.v_max,
        };
        let to = self.position();
        let agent =
            (!self.ghost).then(|| RobotAgent { from, to, velocity: Vec2::from_angle(theta) * v, radius: r });
        self.crowd.step(
            cfg.substeps(),
            cfg.hsfm_substep,
            agent,
            &self.obstacles,
            &model.hsfm,
            &model.gait,
            &mut self.scratch,
            &mut self.rng,
        );

        let spec = &self.spec;
        events.obstacle = spec.circles.iter().any(|c| c.signed_distance(to) < r)
            || spec.boxes.iter().any(|b| b.distance(to) < r)
            || spec.segments.iter().any(|s| s.distance(to) < r);
        self.update_pedestrian_view();
        let (active, passive) = self.pedestrian_contacts(v);
        events.active = active;
        events.passive = passive;

        let before = self.goal_distance;
        let mut goal_distance = (self.goal() - to).norm();
        if goal_distance < cfg.goal_radius {
            if self.waypoint + 1 < self.spec.waypoints.len() {
                events.waypoint = true;
                self.waypoint += 1;
                goal_distance = (self.goal() - to).norm();
            } else {
                events.goal = true;
            }
        }
        events.timeout = self.step + 1 >= cfg.max_episode_steps;
        let progress_from = if events.waypoint { goal_distance } else { before };
        let goal_bearing = wrap_angle((self.goal() - to).angle() - theta);
        let (mut parts, _) = reward::dense_reward(
            &cfg.reward,
            &RewardInputs {
                goal_distance_before: progress_from,
                goal_distance,
                goal_bearing,
                v,
                omega,
                omega_before,
                v_max: self.robot.v_max,
                peds: &self.peds_view,
            },
        );
        let outcome = events.outcome();
        reward::finish(&cfg.reward, &mut parts, outcome);
        self.goal_distance = goal_distance;

        self.sense();
        let ego = self.ego();
        self.frames.push(cfg, &ego, &self.ranges);
        self.step += 1;
        let (gap, closest, bearing) = self.nearest_pedestrian();
        let m = &cfg.metrics;
        let occupied = self
            .peds_view
            .iter()
            .any(|p| reward::in_frontal_zone(p, m.yield_score_radius, m.yield_score_half_angle_deg));
        self.info = StepInfo {
            step: self.step,
            reward: parts,
            events,
            outcome,
            goal_distance,
            min_shoe_gap: gap,
            closest_body: closest,
            closest_bearing: bearing,
            yield_zone_occupied: occupied,
            ghost: self.ghost,
        };
        self.write_observation(obs);
        &self.info
    }

    /// Body-centre distance and bearing of every pedestrian from the robot.
    fn update_pedestrian_view(&mut self) {
        let p = self.position();
        self.peds_view.clear();
        for i in 0..self.crowd.n {
            let d = self.crowd.position(i) - p;
            self.peds_view
                .push(PedView { distance: d.norm(), bearing: wrap_angle(d.angle() - self.robot.theta) });
        }
    }

    /// (any active contact, any passive contact) with the robot moving at `v`.
    fn pedestrian_contacts(&self, v: f32) -> (bool, bool) {
        let cfg = &self.model.cfg;
        let r = cfg.robot.radius;
        let p = self.position();
        let (mut active, mut passive) = (false, false);
        for i in 0..self.crowd.n {
            let view = self.peds_view[i];
            let contact = match cfg.pedestrians.model {
                PedestrianModel::Discs => view.distance < cfg.pedestrians.body_radius + r,
                PedestrianModel::Legs => {
                    view.distance < cfg.collision.body_contact_radius
                        || [LEFT, RIGHT].iter().any(|&f| self.shoe(i, f).distance(p) < r)
                }
            };
            if contact {
                if reward::is_active_contact(&cfg.collision, v, view.distance, view.bearing) {
                    active = true;
                } else {
                    passive = true;
                }
            }
        }
        (active, passive && !active)
    }

    /// (gap to the nearest shoe or body edge, nearest body-centre distance, its bearing).
    fn nearest_pedestrian(&self) -> (f32, f32, f32) {
        let cfg = &self.model.cfg;
        let p = self.position();
        let r = cfg.robot.radius;
        let (mut gap, mut closest, mut bearing) = (f32::INFINITY, f32::INFINITY, 0.0);
        for (i, view) in self.peds_view.iter().enumerate() {
            if view.distance < closest {
                closest = view.distance;
                bearing = view.bearing;
            }
            let g = match cfg.pedestrians.model {
                PedestrianModel::Discs => view.distance - cfg.pedestrians.body_radius - r,
                PedestrianModel::Legs => {
                    self.shoe(i, LEFT).distance(p).min(self.shoe(i, RIGHT).distance(p)) - r
                }
            };
            gap = gap.min(g.max(0.0));
        }
        (gap, closest, bearing)
    }

    /// Casts the scan from the current robot pose, with noise when enabled.
    fn sense(&mut self) {
        let model = &self.model;
        let cfg = &model.cfg;
        self.legs.clear();
        for i in 0..self.crowd.n {
            match cfg.pedestrians.model {
                PedestrianModel::Legs => {
                    for foot in [LEFT, RIGHT] {
                        self.legs.push(Circle::new(
                            self.crowd.gait.heel(i, foot, &model.gait),
                            cfg.pedestrians.leg_radius,
                        ));
                    }
                }
                PedestrianModel::Discs => {
                    self.legs.push(Circle::new(self.crowd.position(i), cfg.pedestrians.body_radius));
                }
            }
        }
        let origin = self.position();
        let scene = LidarScene {
            room: Some((self.spec.width, self.spec.height)),
            segments: &self.spec.segments,
            circles: &self.spec.circles,
            boxes: &self.spec.boxes,
            legs: &self.legs,
        };
        model.lidar.cast(origin, self.robot.theta, &scene, &mut self.ranges);
        if cfg.lidar.noise {
            apply_noise(
                &mut self.ranges,
                &mut self.marks,
                cfg.lidar.range,
                cfg.lidar.gaussian_sigma,
                cfg.lidar.salt_pepper_fraction,
                &mut self.rng,
            );
        } else {
            self.marks.fill(RayCorruption::None);
        }
    }

    /// What the observation says about the robot now.
    pub fn ego(&self) -> EgoState {
        let r = &self.robot;
        EgoState {
            position: self.position(),
            theta: r.theta,
            goal: self.goal(),
            v: r.v,
            omega: r.omega,
            v_max: r.v_max,
        }
    }

    /// Writes the stacked observation of the current state into `obs`.
    fn write_observation(&self, obs: &mut [f32]) {
        self.frames.write(&self.model.cfg, &self.ego(), obs);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::PedestrianModel;
    use crate::crowd::{Behaviour, Rect};
    use crate::geometry::Circle;
    use crate::scenario::{ScenarioKind, SpawnError};
    use std::f32::consts::{FRAC_PI_2, PI};

    /// A scenario that builds one hand-made scene.
    struct Fixed(Box<dyn Fn(&mut EpisodeSpec) + Send + Sync>);

    impl Scenario for Fixed {
        fn name(&self) -> &str {
            "fixed"
        }
        fn kind(&self) -> ScenarioKind {
            ScenarioKind::Test
        }
        fn summary(&self) -> &str {
            "a hand-made scene"
        }
        fn generate(
            &self,
            spec: &mut EpisodeSpec,
            _: &mut dyn rand::Rng,
            _: &EpisodeSettings,
        ) -> Result<(), SpawnError> {
            spec.clear(12.0, 12.0);
            (self.0)(spec);
            Ok(())
        }
    }

    /// An env in a noiseless copy of `profile` with v_max fixed to 1.1 and humans reacting.
    fn env_with(
        profile: &str,
        tweak: impl Fn(&mut SimConfig),
        scene: impl Fn(&mut EpisodeSpec) + Send + Sync + 'static,
    ) -> (Env, Vec<f32>) {
        let mut cfg = SimConfig::profile(profile).unwrap();
        cfg.lidar.noise = false;
        cfg.episode.vmax_override = Some([1.1, 1.1]);
        tweak(&mut cfg);
        let model = SimModel::with_scenarios(cfg, vec![Box::new(Fixed(Box::new(scene)))]).unwrap();
        let settings = EpisodeSettings { scenarios: vec![0], max_goal_distance: 9.0, ghost_probability: 0.0 };
        let mut env = Env::new(model.clone(), 7, 0);
        let mut obs = vec![0.0; model.cfg.observation_len()];
        env.reset(&settings, &mut obs).unwrap();
        (env, obs)
    }

    fn robot_at(x: f32, y: f32, theta: f32, goal: Vec2) -> impl Fn(&mut EpisodeSpec) + Send + Sync + 'static {
        move |s: &mut EpisodeSpec| {
            s.robot = Vec2::new(x, y);
            s.robot_theta = theta;
            s.waypoints.push(goal);
        }
    }

    fn close(a: f32, b: f32) -> bool {
        (a - b).abs() < 1e-5
    }

    /// Robot at (2, 3) facing +y, goal at (5, 7): offset (3, 4), ego (4, −3), d = 5,
    /// ρ = atan2(4, 3) − π/2.
    #[test]
    fn observation_layouts_by_hand() {
        let rho = 4f32.atan2(3.0) - FRAC_PI_2;
        let scale = 16.970563;
        for profile in ["paper", "legnav-sim"] {
            let (_, obs) = env_with(profile, |_| {}, robot_at(2.0, 3.0, FRAC_PI_2, Vec2::new(5.0, 7.0)));
            assert_eq!(obs.len(), 662);
            for f in 0..3 {
                assert!(close(obs[3 * f], 4.0 / scale) && close(obs[3 * f + 1], -3.0 / scale));
            }
            let (third_p, last_k) = if profile == "paper" { (rho / PI, 0.5) } else { (0.5, rho / PI) };
            assert!(close(obs[8], third_p), "{profile}: third goal-vector entry {}", obs[8]);
            let k = &obs[9..14];
            assert_eq!((k[0], k[1]), (0.0, 0.0), "no command yet");
            assert!(close(k[2], 0.5), "(1.1 − 0.2)/1.8");
            assert!(close(k[3], 5.0 / scale));
            assert!(close(k[4], last_k), "{profile}: last kin entry {}", k[4]);
            // Newest scan: ray 108 looks ahead to the wall 9 m away, ray 0 back 3 m.
            let newest = &obs[14 + 2 * 216..];
            assert!(close(newest[108], 3.0 / 11.8) && close(newest[0], 9.0 / 11.8));
            assert_eq!(&obs[14..14 + 216], newest, "reset fills the stack with copies");
        }
    }

    /// The same scene under `paper-goal-4m`: the goal (3, −4 in the robot frame, 5 m away)
    /// reads over 4 m; the angle, kinematics and scans are paper's.
    #[test]
    fn the_goal_4m_profile_observes_the_goal_over_4_m() {
        let scene = || robot_at(2.0, 3.0, FRAC_PI_2, Vec2::new(5.0, 7.0));
        let (_, paper) = env_with("paper", |_| {}, scene());
        let (_, fine) = env_with("paper-goal-4m", |_| {}, scene());
        for f in 0..3 {
            assert!(close(fine[3 * f], 1.0) && close(fine[3 * f + 1], -0.75), "4/4 and −3/4");
        }
        assert!(close(fine[12], 1.25), "5 m over 4 m");
        let goal_entries = [0, 1, 3, 4, 6, 7, 12];
        for (i, (a, b)) in paper.iter().zip(&fine).enumerate() {
            if !goal_entries.contains(&i) {
                assert_eq!(a, b, "entry {i} does not depend on the distance scale");
            }
        }
    }

    #[test]
    fn stacks_are_fifo_and_kinematics_exact() {
        let (mut env, first) = env_with("paper", |_| {}, robot_at(2.0, 3.0, FRAC_PI_2, Vec2::new(5.0, 7.0)));
        let mut obs = first.clone();
        env.step([1.0, 0.0], &mut obs);
        let r = env.robot();
        assert!(close(r.x, 2.0) && close(r.y, 3.15) && close(r.theta, FRAC_PI_2));
        assert!(close(obs[9], 1.0 / 1.1), "v/v_max of the applied command");
        let mut obs2 = obs.clone();
        env.step([0.5, 0.4], &mut obs2);
        // FIFO: frame t−1 of the new stack is frame t of the previous one.
        assert_eq!(&obs2[0..6], &obs[3..9]);
        assert_eq!(&obs2[14..14 + 432], &obs[14 + 216..]);
        assert!(close(obs2[10], 0.4));
    }

    type SceneFn = Box<dyn Fn(&mut EpisodeSpec) + Send + Sync>;

    #[test]
    fn terminal_events_in_the_step() {
        let cases: [(&str, SceneFn, [f32; 2], Outcome, f32); 3] = [
            (
                "wall",
                Box::new(robot_at(0.25, 6.0, PI, Vec2::new(6.0, 6.0))),
                [1.0, 0.0],
                Outcome::Wall,
                -30.0,
            ),
            (
                "obstacle",
                Box::new(|s: &mut EpisodeSpec| {
                    robot_at(2.2, 6.0, 0.0, Vec2::new(9.0, 6.0))(s);
                    s.circles.push(Circle::new(Vec2::new(3.0, 6.0), 0.5));
                }),
                [1.0, 0.0],
                Outcome::Obstacle,
                -30.0,
            ),
            ("goal", Box::new(robot_at(2.0, 3.0, 0.0, Vec2::new(2.0, 3.1))), [0.0, 0.0], Outcome::Goal, 20.0),
        ];
        for (name, scene, action, outcome, reward) in cases {
            let (mut env, mut obs) = env_with("paper", |_| {}, scene);
            let info = *env.step(action, &mut obs);
            assert_eq!(info.outcome, Some(outcome), "{name}");
            assert_eq!(info.reward.total, reward, "{name}");
        }
        let (mut env, mut obs) =
            env_with("paper", |c| c.max_episode_steps = 3, robot_at(2.0, 3.0, 0.0, Vec2::new(9.0, 9.0)));
        for _ in 0..2 {
            assert_eq!(env.step([0.0, 0.0], &mut obs).outcome, None);
        }
        let info = *env.step([0.0, 0.0], &mut obs);
        assert_eq!((info.outcome, info.reward.total), (Some(Outcome::Timeout), -9.0));
    }

    #[test]
    fn active_and_passive_contacts_in_the_step() {
        // Driving at 1 m/s into a standing pedestrian straight ahead: active, −50.
        let (mut env, mut obs) = env_with(
            "paper",
            |_| {},
            |s: &mut EpisodeSpec| {
                robot_at(2.0, 3.0, FRAC_PI_2, Vec2::new(2.0, 11.0))(s);
                s.push_ped(Vec2::new(2.0, 3.6), &[Vec2::new(2.0, 0.0)], Behaviour::Static, Rect::default());
            },
        );
        let mut outcome = None;
        for _ in 0..5 {
            outcome = env.step([1.0, 0.0], &mut obs).outcome;
            if outcome.is_some() {
                break;
            }
        }
        assert_eq!(outcome, Some(Outcome::ActiveCollision));
        assert_eq!(env.info().reward.total, -50.0);
        // Standing still while a pedestrian (ghost mode: it ignores the robot) walks in: passive.
        let (mut env, mut obs) = env_with(
            "paper",
            |_| {},
            |s: &mut EpisodeSpec| {
                robot_at(2.0, 3.0, FRAC_PI_2, Vec2::new(2.0, 11.0))(s);
                s.push_ped(Vec2::new(2.0, 6.0), &[Vec2::new(2.0, 0.5)], Behaviour::Patrol, Rect::default());
                s.stop_and_go = false;
            },
        );
        env.ghost = true;
        let mut outcome = None;
        for _ in 0..100 {
            outcome = env.step([0.0, 0.0], &mut obs).outcome;
            if outcome.is_some() {
                break;
            }
        }
        assert_eq!(outcome, Some(Outcome::PassiveCollision));
        assert_eq!(env.info().reward.total, -3.5);
    }

    /// The Yielding Score's zone comes from `[metrics]`, not from the reward's yield term: a
    /// standing pedestrian 1.7 m ahead is in the `legnav-sim` reward's 1.8 m zone (the yield
    /// term charges the moving robot) but outside the score's 1.5 m cone; at 1.2 m and 60°
    /// off the heading it is outside the ±45° cone too.
    #[test]
    fn the_yield_score_zone_is_the_metrics_cone() {
        let step_with_ped_at = |distance: f32, bearing: f32| {
            let (mut env, mut obs) = env_with(
                "legnav-sim",
                |_| {},
                move |s: &mut EpisodeSpec| {
                    robot_at(2.0, 3.0, 0.0, Vec2::new(11.0, 3.0))(s);
                    let at = Vec2::new(2.0, 3.0) + Vec2::from_angle(bearing) * distance;
                    s.push_ped(at, &[at], Behaviour::Static, Rect::default());
                },
            );
            // Standing still keeps the pedestrian where it was put.
            *env.step([0.0, 0.0], &mut obs)
        };
        let far = step_with_ped_at(1.7, 0.0);
        assert!(!far.yield_zone_occupied);
        let moving = {
            let (mut env, mut obs) = env_with(
                "legnav-sim",
                |_| {},
                |s: &mut EpisodeSpec| {
                    robot_at(2.0, 3.0, 0.0, Vec2::new(11.0, 3.0))(s);
                    s.push_ped(
                        Vec2::new(3.7, 3.0),
                        &[Vec2::new(3.7, 3.0)],
                        Behaviour::Static,
                        Rect::default(),
                    );
                },
            );
            *env.step([0.5, 0.0], &mut obs)
        };
        assert!(moving.reward.yield_ < 0.0, "the reward's 1.8 m zone sees it: {}", moving.reward.yield_);
        assert!(!moving.yield_zone_occupied, "the score's 1.5 m cone does not");
        assert!(!step_with_ped_at(1.2, 60f32.to_radians()).yield_zone_occupied);
        assert!(step_with_ped_at(1.2, 30f32.to_radians()).yield_zone_occupied);
    }

    #[test]
    fn scenarios_by_name_or_index() {
        let model = SimModel::new(SimConfig::default()).unwrap();
        assert_eq!(model.scenario_index("s-corridor").unwrap(), 7);
        assert_eq!(model.scenario_index("7").unwrap(), 7);
        assert_eq!(model.scenario_index("0").unwrap(), model.scenario_index("random").unwrap());
        assert!(model.scenario_index("13").unwrap_err().to_string().contains("13 scenarios"));
        assert!(model.scenario_index("nowhere").unwrap_err().to_string().contains("s-corridor"));
        // The curriculum's unlocked set: resets draw uniformly from it.
        let settings =
            EpisodeSettings { scenarios: vec![0, 1, 2], max_goal_distance: 3.0, ghost_probability: 1.0 };
        let mut env = Env::new(model.clone(), 3, 0);
        let mut obs = vec![0.0; model.cfg.observation_len()];
        let mut seen = [0usize; 3];
        for _ in 0..300 {
            env.reset(&settings, &mut obs).unwrap();
            seen[model.scenario_index(env.scenario_name()).unwrap()] += 1;
        }
        assert!(seen.iter().all(|&n| n > 70), "{seen:?}");
    }

    #[test]
    fn vmax_and_ghost_are_drawn_per_episode() {
        for (profile, lo, hi) in [("paper", 0.2, 2.0), ("legnav-sim", 0.2, 2.0)] {
            let mut cfg = SimConfig::profile(profile).unwrap();
            cfg.episode.ghost_probability = 0.3;
            let model = SimModel::new(cfg).unwrap();
            let mut settings = model.settings_for(&["random"], 3.0).unwrap();
            settings.ghost_probability = 0.3;
            let mut env = Env::new(model.clone(), 11, 0);
            let mut obs = vec![0.0; model.cfg.observation_len()];
            let (mut vmin, mut vmax, mut ghosts) = (f32::INFINITY, 0.0f32, 0);
            for _ in 0..400 {
                env.reset(&settings, &mut obs).unwrap();
                let v = env.robot().v_max;
                assert!((lo..=hi).contains(&v));
                vmin = vmin.min(v);
                vmax = vmax.max(v);
                ghosts += env.is_ghost() as usize;
            }
            assert!(vmin < lo + 0.1 && vmax > hi - 0.1, "{profile}: v_max spans [{vmin}, {vmax}]");
            assert!((90..=150).contains(&ghosts), "{profile}: {ghosts}/400 ghost episodes at p = 0.3");
        }
        // Outside Random the public code draws v_max from U[0.5, 1.5]; the paper overrides it.
        let mut cfg = SimConfig::profile("legnav-sim").unwrap();
        cfg.lidar.noise = false;
        let model = SimModel::with_scenarios(
            cfg,
            vec![Box::new(Fixed(Box::new(|s: &mut EpisodeSpec| {
                s.robot = Vec2::new(2.0, 2.0);
                s.waypoints.push(Vec2::new(9.0, 9.0));
                s.vmax_range = [0.5, 1.5];
            })))],
        )
        .unwrap();
        let settings = EpisodeSettings { scenarios: vec![0], max_goal_distance: 9.0, ghost_probability: 0.0 };
        let mut env = Env::new(model.clone(), 1, 0);
        let mut obs = vec![0.0; model.cfg.observation_len()];
        for _ in 0..100 {
            env.reset(&settings, &mut obs).unwrap();
            assert!((0.5..=1.5).contains(&env.robot().v_max));
        }
    }

    /// The LiDAR sees two leg discs (a ray between them passes), or one 0.4 m body disc in
    /// the ablation.
    #[test]
    fn legs_versus_discs_in_the_scan() {
        let scene = |s: &mut EpisodeSpec| {
            robot_at(2.0, 3.0, FRAC_PI_2, Vec2::new(9.0, 9.0))(s);
            s.push_ped(Vec2::new(2.0, 6.0), &[Vec2::new(2.0, 0.0)], Behaviour::Static, Rect::default());
        };
        let (legs, _) = env_with("paper", |_| {}, scene);
        assert!(
            close(legs.ranges()[108], 9.0),
            "the ray between the legs reaches the wall: {}",
            legs.ranges()[108]
        );
        assert_eq!(legs.sensed_discs().len(), 2);
        // Heels: the shoe centres at the hips (2 ± 0.15, 6), moved back by half a shoe along
        // the heading −y, i.e. (2 ± 0.15, 6.15), radius 0.08.
        let heel = legs.sensed_discs()[0];
        assert!(close(heel.c.y, 6.15) && close((heel.c.x - 2.0).abs(), 0.15) && heel.r == 0.08);
        let (discs, _) = env_with("paper", |c| c.pedestrians.model = PedestrianModel::Discs, scene);
        assert!(
            close(discs.ranges()[108], 2.6),
            "3 m to the centre minus the 0.4 m body: {}",
            discs.ranges()[108]
        );
    }
}
