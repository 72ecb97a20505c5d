//! Scenarios: what an episode starts from (room, obstacles, robot, goal chain, pedestrians).
//!
//! A scenario fills an [`EpisodeSpec`] from the episode's RNG and the curriculum's settings.
//! Spawning never silently places anything in collision: each draw is retried a bounded number
//! of times and then the reset fails with the scenario's name and what could not be placed.

use rand::Rng;

use crate::crowd::{Behaviour, MAX_WAYPOINTS, Rect};
use crate::geometry::{Circle, OrientedBox, Segment, Vec2};

/// Draws per placement before a reset gives up.
pub const SPAWN_TRIES: usize = 512;

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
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

impl ScenarioKind {
    pub fn name(self) -> &'static str {
        match self {
            ScenarioKind::Train => "train",
            ScenarioKind::Test => "test",
        }
    }
}
