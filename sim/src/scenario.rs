//! Scenarios: what an episode starts from (room, obstacles, robot, goal chain, pedestrians).
//!
//! A scenario fills an [`EpisodeSpec`] from the episode's RNG and the curriculum's settings.
//! Spawning never silently places anything in collision: each draw is retried a bounded number
//! of times and then the reset fails with the scenario's name and what could not be placed.

use std::f32::consts::PI;

use rand::{Rng, RngExt};

use crate::config::MAX_PEDESTRIANS;
use crate::crowd::{Behaviour, MAX_WAYPOINTS, Rect};
use crate::geometry::{Circle, OrientedBox, Segment, Vec2};

/// Draws per placement before a reset gives up.
pub const SPAWN_TRIES: usize = 512;

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ScenarioKind {
    Train,
    Test,
}

/// Curriculum inputs that may change between episodes.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeSettings {
    /// Indices (into the scenario registry) to draw each episode's scenario from, uniformly.
    pub scenarios: Vec<usize>,
    /// Upper end of the goal distance in scenarios that use the curriculum distance.
    pub max_goal_distance: f32,
    pub ghost_probability: f32,
}

/// One pedestrian to place.
#[derive(Clone, Copy, Debug)]
pub struct PedSpawn {
    pub pos: Vec2,
    pub theta: f32,
    pub route: [Vec2; MAX_WAYPOINTS],
    pub route_len: usize,
    pub behaviour: Behaviour,
    pub respawn: Rect,
}

impl PedSpawn {
    pub fn route(&self) -> &[Vec2] {
        &self.route[..self.route_len]
    }
}

/// Everything a reset needs; buffers are reused across episodes.
#[derive(Clone, Debug, Default)]
pub struct EpisodeSpec {
    pub width: f32,
    pub height: f32,
    pub segments: Vec<Segment>,
    pub circles: Vec<Circle>,
    pub boxes: Vec<OrientedBox>,
    pub robot: Vec2,
    pub robot_theta: f32,
    /// The robot's goal chain; the episode succeeds at the last one.
    pub waypoints: Vec<Vec2>,
    pub peds: Vec<PedSpawn>,
    /// v_max ~ U[lo, hi] unless the profile overrides it.
    pub vmax_range: [f32; 2],
    pub stop_and_go: bool,
}

impl EpisodeSpec {
    pub fn clear(&mut self, width: f32, height: f32) {
        self.width = width;
        self.height = height;
        self.segments.clear();
        self.circles.clear();
        self.boxes.clear();
        self.waypoints.clear();
        self.peds.clear();
        self.robot = Vec2::ZERO;
        self.robot_theta = 0.0;
        self.vmax_range = [0.2, 2.0];
        self.stop_and_go = true;
    }

    /// Distance from `p` to the nearest obstacle surface or room wall (negative inside).
    pub fn clearance(&self, p: Vec2) -> f32 {
        let mut d = p.x.min(self.width - p.x).min(p.y).min(self.height - p.y);
        for c in &self.circles {
            d = d.min(c.signed_distance(p));
        }
        for b in &self.boxes {
            d = d.min(b.distance(p));
        }
        for s in &self.segments {
            d = d.min(s.distance(p));
        }
        d
    }

    pub fn push_ped(&mut self, pos: Vec2, route: &[Vec2], behaviour: Behaviour, respawn: Rect) {
        let mut r = [Vec2::ZERO; MAX_WAYPOINTS];
        r[..route.len()].copy_from_slice(route);
        let theta = (route[0] - pos).angle();
        self.peds.push(PedSpawn { pos, theta, route: r, route_len: route.len(), behaviour, respawn });
    }
}

/// Why a reset could not place something.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("scenario {scenario:?}: could not place {what} after {tries} draws")]
pub struct SpawnError {
    pub scenario: String,
    pub what: String,
    pub tries: usize,
}

/// A family of episodes.
pub trait Scenario: Send + Sync {
    fn name(&self) -> &str;
    fn kind(&self) -> ScenarioKind;
    /// A one-line description for listings.
    fn summary(&self) -> &str;
    /// Fills `spec` for a new episode.
    fn generate(
        &self,
        spec: &mut EpisodeSpec,
        rng: &mut dyn Rng,
        settings: &EpisodeSettings,
    ) -> Result<(), SpawnError>;
}

/// Draws from `sample` until `accept` holds, at most [`SPAWN_TRIES`] times.
pub fn draw_until(
    scenario: &str,
    what: impl FnOnce() -> String,
    rng: &mut dyn Rng,
    mut sample: impl FnMut(&mut dyn Rng) -> Vec2,
    accept: impl Fn(Vec2) -> bool,
) -> Result<Vec2, SpawnError> {
    for _ in 0..SPAWN_TRIES {
        let p = sample(rng);
        if accept(p) {
            return Ok(p);
        }
    }
    Err(SpawnError { scenario: scenario.to_string(), what: what(), tries: SPAWN_TRIES })
}

fn uniform(rng: &mut dyn Rng, lo: f32, hi: f32) -> f32 {
    lo + (hi - lo) * rng.random::<f32>()
}

fn uniform_in(rng: &mut dyn Rng, lo: Vec2, hi: Vec2) -> Vec2 {
    Vec2::new(uniform(rng, lo.x, hi.x), uniform(rng, lo.y, hi.y))
}

/// Training scenario 0 of the paper: random discs and boxes, 12 patrolling pedestrians, and a
/// goal at a curriculum-controlled distance (legnav-sim-code.md §8, row 0).
#[derive(Clone, Debug)]
pub struct RandomScenario {
    pub pedestrians: usize,
    pub circles: usize,
    pub boxes: usize,
}

impl Default for RandomScenario {
    fn default() -> Self {
        Self { pedestrians: 12, circles: 6, boxes: 6 }
    }
}

impl RandomScenario {
    const ROOM: f32 = 12.0;
    const ROBOT_CLEARANCE: f32 = 0.7;
    const GOAL_CLEARANCE: f32 = 0.6;
    const GOAL_MIN_DISTANCE: f32 = 0.8;
    const PED_CLEARANCE: f32 = 0.55;
    const PED_FROM_ROBOT: f32 = 1.2;
    const PED_FROM_GOAL: f32 = 1.0;
    const PED_SPACING: f32 = 0.8;
}

impl Scenario for RandomScenario {
    fn name(&self) -> &str {
        "random"
    }
    fn kind(&self) -> ScenarioKind {
        ScenarioKind::Train
    }
    fn summary(&self) -> &str {
        "12x12 m room, 6 random discs and 6 random boxes, 12 patrolling pedestrians, curriculum goal distance"
    }

    fn generate(
        &self,
        spec: &mut EpisodeSpec,
        rng: &mut dyn Rng,
        settings: &EpisodeSettings,
    ) -> Result<(), SpawnError> {
        assert!(self.pedestrians <= MAX_PEDESTRIANS);
        let name = self.name();
        let room = Self::ROOM;
        spec.clear(room, room);
        let (lo, hi) = (Vec2::new(1.5, 1.5), Vec2::new(10.5, 10.5));
        for _ in 0..self.circles {
            let c = uniform_in(rng, lo, hi);
            spec.circles.push(Circle::new(c, uniform(rng, 0.15, 0.45)));
        }
        for _ in 0..self.boxes {
            let c = uniform_in(rng, lo, hi);
            let half = Vec2::new(uniform(rng, 0.2, 0.7), uniform(rng, 0.2, 0.7));
            spec.boxes.push(OrientedBox::axis_aligned(c, half));
        }
        let (inner_lo, inner_hi) = (Vec2::new(1.0, 1.0), Vec2::new(room - 1.0, room - 1.0));
        let inside =
            |p: Vec2| p.x >= inner_lo.x && p.x <= inner_hi.x && p.y >= inner_lo.y && p.y <= inner_hi.y;
        let s = &*spec;
        let robot = draw_until(
            name,
            || "the robot".into(),
            rng,
            |r| uniform_in(r, inner_lo, inner_hi),
            |p| s.clearance(p) >= Self::ROBOT_CLEARANCE,
        )?;
        let max_d = settings.max_goal_distance.max(Self::GOAL_MIN_DISTANCE);
        let goal = draw_until(
            name,
            || format!("a goal {:.2}–{max_d:.2} m from the robot", Self::GOAL_MIN_DISTANCE),
            rng,
            |r| {
                let d = uniform(r, Self::GOAL_MIN_DISTANCE, max_d);
                robot + Vec2::from_angle(uniform(r, -PI, PI)) * d
            },
            |p| inside(p) && s.clearance(p) >= Self::GOAL_CLEARANCE,
        )?;
        spec.robot = robot;
        spec.robot_theta = uniform(rng, -PI, PI);
        spec.waypoints.push(goal);
        spec.vmax_range = [0.2, 2.0];
        for k in 0..self.pedestrians {
            let s = &*spec;
            let pos = draw_until(
                name,
                || format!("pedestrian {k}"),
                rng,
                |r| uniform_in(r, inner_lo, inner_hi),
                |p| {
                    s.clearance(p) >= Self::PED_CLEARANCE
                        && (p - robot).norm() >= Self::PED_FROM_ROBOT
                        && (p - goal).norm() >= Self::PED_FROM_GOAL
                        && s.peds.iter().all(|q| (q.pos - p).norm() >= Self::PED_SPACING)
                },
            )?;
            let a = uniform_in(rng, inner_lo, inner_hi);
            let b = uniform_in(rng, inner_lo, inner_hi);
            spec.push_ped(pos, &[a, b], Behaviour::Patrol, Rect::default());
        }
        Ok(())
    }
}

/// The scenarios built into the simulator, in registry order.
pub fn builtin_scenarios() -> Vec<Box<dyn Scenario>> {
    vec![Box::new(RandomScenario::default())]
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_pcg::Pcg64Mcg;

    fn settings(d: f32) -> EpisodeSettings {
        EpisodeSettings { scenarios: vec![0], max_goal_distance: d, ghost_probability: 0.0 }
    }

    #[test]
    fn random_resets_are_collision_free_and_respect_the_goal_distance() {
        let sc = RandomScenario::default();
        let mut spec = EpisodeSpec::default();
        for seed in 0..1000u64 {
            let mut rng = Pcg64Mcg::seed_from_u64(seed);
            let d = [1.5f32, 4.0, 9.0][seed as usize % 3];
            sc.generate(&mut spec, &mut rng, &settings(d)).unwrap();
            assert_eq!(spec.circles.len(), 6);
            assert_eq!(spec.boxes.len(), 6);
            assert_eq!(spec.peds.len(), 12);
            assert!(spec.clearance(spec.robot) >= 0.7);
            let goal = spec.waypoints[0];
            let gd = (goal - spec.robot).norm();
            assert!((0.8..=d + 1e-4).contains(&gd), "goal distance {gd} outside [0.8, {d}]");
            assert!(spec.clearance(goal) >= 0.6);
            for (k, p) in spec.peds.iter().enumerate() {
                assert!(spec.clearance(p.pos) >= 0.55);
                assert!((p.pos - spec.robot).norm() >= 1.2 && (p.pos - goal).norm() >= 1.0);
                for q in &spec.peds[..k] {
                    assert!((q.pos - p.pos).norm() >= 0.8, "pedestrians do not overlap");
                }
                for w in p.route() {
                    assert!((1.0..=11.0).contains(&w.x) && (1.0..=11.0).contains(&w.y));
                }
            }
        }
    }

    #[test]
    fn impossible_placement_fails_loudly() {
        let sc = RandomScenario { pedestrians: 24, circles: 0, boxes: 0 };
        let mut spec = EpisodeSpec::default();
        let mut rng = Pcg64Mcg::seed_from_u64(1);
        // A robot clearance that nothing in the room can satisfy.
        spec.clear(12.0, 12.0);
        let err = draw_until(
            "random",
            || "the robot".into(),
            &mut rng,
            |r| uniform_in(r, Vec2::ZERO, Vec2::new(12.0, 12.0)),
            |p| spec.clearance(p) > 7.0,
        )
        .unwrap_err();
        assert_eq!(err.tries, SPAWN_TRIES);
        assert!(err.to_string().contains("random") && err.to_string().contains("the robot"));
        // And the scenario itself still places 24 people in an empty room.
        sc.generate(&mut spec, &mut rng, &settings(9.0)).unwrap();
        assert_eq!(spec.peds.len(), 24);
    }
}
