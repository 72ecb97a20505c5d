//! Scenario files: a scenario as TOML data (room, obstacles, robot, waypoint chain, pedestrian
//! groups), with numbers that may be expressions (see [`crate::expr`]).
//!
//! Order of evaluation in an episode: top-level `let`, walls, circles, boxes, the robot, the
//! waypoints, then each pedestrian group (its `group_let` once, then per pedestrian `let`,
//! `position`, `heading`, `route`, `respawn`). Placements with constraints are redrawn (their
//! `let` included) up to [`SPAWN_TRIES`] times. Built-in names: `k` and `n` (index and count
//! inside a repeated item), `x`, `y` (the pedestrian just placed), `rx`, `ry` (the robot),
//! `room_w`, `room_h`, `max_goal_distance`, and the constant `pi`.

use std::collections::VecDeque;

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};

use crate::config::MAX_PEDESTRIANS;
use crate::crowd::{Behaviour, MAX_WAYPOINTS, Rect};
use crate::expr::{Expr, MAX_REGISTERS, Names, is_identifier};
use crate::geometry::{Circle, OrientedBox, Segment, Vec2};
use crate::scenario::{EpisodeSettings, EpisodeSpec, SPAWN_TRIES, Scenario, ScenarioKind, SpawnError};

/// A number or an expression.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Num {
    Lit(f32),
    Expr(String),
}

fn default_count() -> u32 {
    1
}
fn yes() -> bool {
    true
}
fn zero() -> Num {
    Num::Lit(0.0)
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioFile {
    pub name: String,
    pub kind: ScenarioKind,
    pub summary: String,
    /// Width and height of the room, metres.
    pub room: [f32; 2],
    /// v_max ~ U[lo, hi] (unless the profile overrides it).
    pub vmax: [f32; 2],
    #[serde(default = "yes")]
    pub stop_and_go: bool,
    /// `"name = expression"` definitions, evaluated once per episode, in order.
    #[serde(default, rename = "let", skip_serializing_if = "Vec::is_empty")]
    pub lets: Vec<String>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub walls: Vec<WallSpec>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub circles: Vec<CircleSpec>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub boxes: Vec<BoxSpec>,
    pub robot: PlacementSpec,
    pub waypoints: Vec<PlacementSpec>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub pedestrians: Vec<GroupSpec>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WallSpec {
    pub from: [Num; 2],
    pub to: [Num; 2],
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CircleSpec {
    #[serde(default = "default_count")]
    pub count: u32,
    #[serde(default, rename = "let", skip_serializing_if = "Vec::is_empty")]
    pub lets: Vec<String>,
    pub center: [Num; 2],
    pub radius: Num,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoxSpec {
    #[serde(default = "default_count")]
    pub count: u32,
    #[serde(default, rename = "let", skip_serializing_if = "Vec::is_empty")]
    pub lets: Vec<String>,
    pub center: [Num; 2],
    pub half: [Num; 2],
    #[serde(default = "zero")]
    pub angle: Num,
}

/// Where the robot or a waypoint goes, and what it must keep clear of.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlacementSpec {
    #[serde(default, rename = "let", skip_serializing_if = "Vec::is_empty")]
    pub lets: Vec<String>,
    pub position: [Num; 2],
    /// Robot only: initial heading (radians).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub heading: Option<Num>,
    /// Minimum distance from any obstacle or wall, metres.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clearance: Option<f32>,
    /// `[x_min, y_min, x_max, y_max]` the point must lie in.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bounds: Option<[f32; 4]>,
    /// `[[x, y, r], …]`: stay farther than r from each (x, y).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub keep_away: Vec<[Num; 3]>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GroupSpec {
    pub name: String,
    pub count: u32,
    pub behaviour: Behaviour,
    /// Definitions evaluated once per group per episode.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub group_let: Vec<String>,
    /// Definitions evaluated for each pedestrian at each draw.
    #[serde(default, rename = "let", skip_serializing_if = "Vec::is_empty")]
    pub lets: Vec<String>,
    pub position: [Num; 2],
    /// Initial heading; by default toward the first route point.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub heading: Option<Num>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clearance: Option<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_distance_to_robot: Option<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_distance_to_waypoints: Option<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_spacing: Option<f32>,
    /// Waypoints (may use `x`, `y`); static groups may leave it empty.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub route: Vec<[Num; 2]>,
    /// Streams: `[x_min, y_min, x_max, y_max]` where a pedestrian reappears.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub respawn: Option<[Num; 4]>,
}

const ROBOT_CLEARANCE: f32 = 0.5;
const WAYPOINT_CLEARANCE: f32 = 0.4;
const PED_CLEARANCE: f32 = 0.55;
const PED_FROM_ROBOT: f32 = 1.0;
const PED_FROM_WAYPOINTS: f32 = 1.0;
const PED_SPACING: f32 = 0.8;
/// Robot radius used for the reachability check of validation.
const ROBOT_RADIUS: f32 = 0.2;

/// Built-in register names, defined in this order.
const BUILTINS: [&str; 9] = ["k", "n", "x", "y", "rx", "ry", "room_w", "room_h", "max_goal_distance"];
const K: usize = 0;
const N: usize = 1;
const X: usize = 2;
const Y: usize = 3;
const RX: usize = 4;
const RY: usize = 5;
const ROOM_W: usize = 6;
const ROOM_H: usize = 7;
const MAX_GOAL: usize = 8;

type Lets = Vec<(usize, Expr)>;

struct CPoint([Expr; 2]);

struct CPlacement {
    lets: Lets,
    position: CPoint,
    heading: Option<Expr>,
    clearance: f32,
    bounds: Option<[f32; 4]>,
    keep_away: Vec<[Expr; 3]>,
}

struct CRepeated<T> {
    count: u32,
    lets: Lets,
    item: T,
}

struct CGroup {
    name: String,
    count: u32,
    behaviour: Behaviour,
    group_lets: Lets,
    lets: Lets,
    position: CPoint,
    heading: Option<Expr>,
    clearance: f32,
    from_robot: f32,
    from_waypoints: f32,
    spacing: f32,
    route: Vec<CPoint>,
    respawn: Option<[Expr; 4]>,
}

/// A loaded, validated scenario file.
pub struct FileScenario {
    file: ScenarioFile,
    text: String,
    lets: Lets,
    walls: Vec<[CPoint; 2]>,
    circles: Vec<CRepeated<(CPoint, Expr)>>,
    boxes: Vec<CRepeated<(CPoint, CPoint, Expr)>>,
    robot: CPlacement,
    waypoints: Vec<CPlacement>,
    groups: Vec<CGroup>,
}

/// Why a scenario file was rejected.
#[derive(Debug, thiserror::Error)]
#[error("scenario file {origin}: {message}")]
pub struct ScenarioFileError {
    pub origin: String,
    pub message: String,
}

struct Compiler {
    names: Names,
}

impl Compiler {
    fn expr(&self, n: &Num, field: &str) -> Result<Expr, String> {
        match n {
            Num::Lit(v) if v.is_finite() => Ok(Expr::Num(*v)),
            Num::Lit(v) => Err(format!("{field}: {v} is not a finite number")),
            Num::Expr(text) => Expr::parse(text, &self.names).map_err(|e| format!("{field}: {e}")),
        }
    }
    fn point(&self, p: &[Num; 2], field: &str) -> Result<CPoint, String> {
        Ok(CPoint([self.expr(&p[0], &format!("{field}[0]"))?, self.expr(&p[1], &format!("{field}[1]"))?]))
    }
    fn lets(&mut self, lets: &[String], field: &str) -> Result<Lets, String> {
        let mut out = Vec::new();
        for (i, line) in lets.iter().enumerate() {
            let (name, body) = line
                .split_once('=')
                .ok_or_else(|| format!("{field}[{i}]: expected \"name = expression\", got {line:?}"))?;
            let name = name.trim();
            if !is_identifier(name) || name == "pi" || BUILTINS.contains(&name) {
                return Err(format!("{field}[{i}]: {name:?} is not a name that can be defined"));
            }
            let e = Expr::parse(body.trim(), &self.names).map_err(|e| format!("{field}[{i}]: {e}"))?;
            out.push((self.names.define(name).map_err(|e| format!("{field}[{i}]: {e}"))?, e));
        }
        Ok(out)
    }
    fn placement(
        &mut self,
        p: &PlacementSpec,
        field: &str,
        default_clearance: f32,
    ) -> Result<CPlacement, String> {
        let lets = self.lets(&p.lets, &format!("{field}.let"))?;
        let keep_away = p
            .keep_away
            .iter()
            .enumerate()
            .map(|(i, k)| {
                let f = format!("{field}.keep_away[{i}]");
                Ok([self.expr(&k[0], &f)?, self.expr(&k[1], &f)?, self.expr(&k[2], &f)?])
            })
            .collect::<Result<_, String>>()?;
        Ok(CPlacement {
            lets,
            position: self.point(&p.position, &format!("{field}.position"))?,
            heading: p.heading.as_ref().map(|h| self.expr(h, &format!("{field}.heading"))).transpose()?,
            clearance: p.clearance.unwrap_or(default_clearance),
            bounds: p.bounds,
            keep_away,
        })
    }
}

fn check_count(count: u32, what: &str, max: u32) -> Result<(), String> {
    if count == 0 || count > max {
        Err(format!("{what}: count {count} must be in 1..={max}"))
    } else {
        Ok(())
    }
}

impl FileScenario {
    /// Parses and validates a scenario file; `origin` names it in errors.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self, ScenarioFileError> {
        let err = |message: String| ScenarioFileError { origin: origin.to_string(), message };
        let file: ScenarioFile = toml::from_str(text).map_err(|e| err(e.to_string()))?;
        let scenario = Self::compile(file, text).map_err(err)?;
        scenario.validate().map_err(|m| ScenarioFileError { origin: origin.to_string(), message: m })?;
        Ok(scenario)
    }

    /// Parses without the trial episodes of validation (for the shipped files, which the
    /// tests validate).
    pub(crate) fn from_toml_unvalidated(text: &str, origin: &str) -> Result<Self, ScenarioFileError> {
        let err = |message: String| ScenarioFileError { origin: origin.to_string(), message };
        let file: ScenarioFile = toml::from_str(text).map_err(|e| err(e.to_string()))?;
        Self::compile(file, text).map_err(err)
    }

    /// The file as loaded.
    pub fn file(&self) -> &ScenarioFile {
        &self.file
    }
    /// The file's text, as shipped or loaded.
    pub fn text(&self) -> &str {
        &self.text
    }

    fn compile(file: ScenarioFile, text: &str) -> Result<Self, String> {
        if !is_identifier(&file.name.replace('-', "_")) {
            return Err(format!("name {:?} must be letters, digits, '-' and '_'", file.name));
        }
        let [w, h] = file.room;
        let side = crate::config::MAX_ROOM_SIDE;
        if !(w > 1.0 && h > 1.0 && w <= side && h <= side) {
            return Err(format!("room {w} × {h}: sides must be in (1, {side}] m"));
        }
        let [lo, hi] = file.vmax;
        if !(lo > 0.0 && lo <= hi && hi <= crate::config::MAX_SPEED_LIMIT) {
            return Err(format!(
                "vmax [{lo}, {hi}] must satisfy 0 < lo ≤ hi ≤ {} m/s",
                crate::config::MAX_SPEED_LIMIT
            ));
        }
        let total: u32 = file.pedestrians.iter().map(|g| g.count).sum();
        if total as usize > MAX_PEDESTRIANS {
            return Err(format!("{total} pedestrians in all groups, above the {MAX_PEDESTRIANS} slots"));
        }
        if file.waypoints.is_empty() || file.waypoints.len() > 16 {
            return Err("waypoints: the robot needs 1..=16 waypoints".into());
        }
        let mut c = Compiler { names: Names::default() };
        for b in BUILTINS {
            c.names.define(b)?;
        }
        let lets = c.lets(&file.lets, "let")?;
        let walls = file
            .walls
            .iter()
            .enumerate()
            .map(|(i, w)| {
                Ok([
                    c.point(&w.from, &format!("walls[{i}].from"))?,
                    c.point(&w.to, &format!("walls[{i}].to"))?,
                ])
            })
            .collect::<Result<_, String>>()?;
        let mut circles = Vec::new();
        for (i, s) in file.circles.iter().enumerate() {
            check_count(s.count, &format!("circles[{i}]"), 64)?;
            let lets = c.lets(&s.lets, &format!("circles[{i}].let"))?;
            let item = (
                c.point(&s.center, &format!("circles[{i}].center"))?,
                c.expr(&s.radius, &format!("circles[{i}].radius"))?,
            );
            circles.push(CRepeated { count: s.count, lets, item });
        }
        let mut boxes = Vec::new();
        for (i, s) in file.boxes.iter().enumerate() {
            check_count(s.count, &format!("boxes[{i}]"), 64)?;
            let lets = c.lets(&s.lets, &format!("boxes[{i}].let"))?;
            let item = (
                c.point(&s.center, &format!("boxes[{i}].center"))?,
                c.point(&s.half, &format!("boxes[{i}].half"))?,
                c.expr(&s.angle, &format!("boxes[{i}].angle"))?,
            );
            boxes.push(CRepeated { count: s.count, lets, item });
        }
        let robot = c.placement(&file.robot, "robot", ROBOT_CLEARANCE)?;
        if robot.heading.is_none() {
            return Err("robot.heading is required".into());
        }
        let waypoints = file
            .waypoints
            .iter()
            .enumerate()
            .map(|(i, w)| c.placement(w, &format!("waypoints[{i}]"), WAYPOINT_CLEARANCE))
            .collect::<Result<_, String>>()?;
        let mut groups = Vec::new();
        for (i, g) in file.pedestrians.iter().enumerate() {
            let f = format!("pedestrians[{i}] ({:?})", g.name);
            check_count(g.count, &f, MAX_PEDESTRIANS as u32)?;
            if g.route.len() > MAX_WAYPOINTS {
                return Err(format!("{f}: a route has at most {MAX_WAYPOINTS} points"));
            }
            if g.route.is_empty() && g.behaviour != Behaviour::Static {
                return Err(format!("{f}: walking pedestrians need a route"));
            }
            if (g.behaviour == Behaviour::Stream) != g.respawn.is_some() {
                return Err(format!("{f}: `respawn` is required for streams and only for streams"));
            }
            let group_lets = c.lets(&g.group_let, &format!("{f}.group_let"))?;
            let lets = c.lets(&g.lets, &format!("{f}.let"))?;
            let position = c.point(&g.position, &format!("{f}.position"))?;
            let heading = g.heading.as_ref().map(|h| c.expr(h, &format!("{f}.heading"))).transpose()?;
            let route = g
                .route
                .iter()
                .enumerate()
                .map(|(k, p)| c.point(p, &format!("{f}.route[{k}]")))
                .collect::<Result<_, String>>()?;
            let respawn = match &g.respawn {
                Some(r) => {
                    let e = |k: usize| c.expr(&r[k], &format!("{f}.respawn[{k}]"));
                    Some([e(0)?, e(1)?, e(2)?, e(3)?])
                }
                None => None,
            };
            groups.push(CGroup {
                name: g.name.clone(),
                count: g.count,
                behaviour: g.behaviour,
                group_lets,
                lets,
                position,
                heading,
                clearance: g.clearance.unwrap_or(PED_CLEARANCE),
                from_robot: g.min_distance_to_robot.unwrap_or(PED_FROM_ROBOT),
                from_waypoints: g.min_distance_to_waypoints.unwrap_or(PED_FROM_WAYPOINTS),
                spacing: g.min_spacing.unwrap_or(PED_SPACING),
                route,
                respawn,
            });
        }
        Ok(Self { file, text: text.to_string(), lets, walls, circles, boxes, robot, waypoints, groups })
    }

    /// Trial episodes over several seeds and curriculum distances: every placement must
    /// succeed, every waypoint must be reachable from the previous one.
    fn validate(&self) -> Result<(), String> {
        let mut spec = EpisodeSpec::default();
        for seed in 0..24u64 {
            let mut rng = Pcg64Mcg::seed_from_u64(seed);
            let settings = EpisodeSettings {
                scenarios: vec![0],
                max_goal_distance: if seed % 2 == 0 { 1.5 } else { 9.0 },
                ghost_probability: 0.0,
            };
            self.generate(&mut spec, &mut rng, &settings).map_err(|e| {
                format!("{} (trial seed {seed}); the spawn regions may leave no free space", e.what)
            })?;
            let mut from = spec.robot;
            for (i, &w) in spec.waypoints.iter().enumerate() {
                if !path_exists(&spec, from, w, ROBOT_RADIUS) {
                    return Err(format!(
                        "waypoint {i} at ({:.2}, {:.2}) cannot be reached (trial seed {seed})",
                        w.x, w.y
                    ));
                }
                from = w;
            }
        }
        Ok(())
    }

    fn name_err(&self, what: String) -> SpawnError {
        SpawnError { scenario: self.file.name.clone(), what, tries: SPAWN_TRIES }
    }
}

fn run_lets(lets: &Lets, regs: &mut [f32; MAX_REGISTERS], rng: &mut dyn Rng) {
    for (r, e) in lets {
        regs[*r] = e.eval(regs, rng);
    }
}

fn eval_point(p: &CPoint, regs: &[f32; MAX_REGISTERS], rng: &mut dyn Rng) -> Vec2 {
    Vec2::new(p.0[0].eval(regs, rng), p.0[1].eval(regs, rng))
}

fn inside(p: Vec2, b: [f32; 4]) -> bool {
    p.x >= b[0] && p.y >= b[1] && p.x <= b[2] && p.y <= b[3]
}

impl FileScenario {
    /// Draws a placement satisfying its constraints; `extra` adds checks of the caller.
    fn place(
        &self,
        p: &CPlacement,
        spec: &EpisodeSpec,
        regs: &mut [f32; MAX_REGISTERS],
        rng: &mut dyn Rng,
        margin: f32,
        what: &dyn Fn() -> String,
    ) -> Result<Vec2, SpawnError> {
        let room = [margin, margin, spec.width - margin, spec.height - margin];
        for _ in 0..SPAWN_TRIES {
            run_lets(&p.lets, regs, rng);
            let q = eval_point(&p.position, regs, rng);
            let ok = q.x.is_finite()
                && q.y.is_finite()
                && inside(q, room)
                && p.bounds.is_none_or(|b| inside(q, b))
                && spec.clearance(q) >= p.clearance
                && p.keep_away.iter().all(|k| {
                    let c = Vec2::new(k[0].eval(regs, rng), k[1].eval(regs, rng));
                    (q - c).norm() > k[2].eval(regs, rng)
                });
            if ok {
                return Ok(q);
            }
        }
        Err(self.name_err(what()))
    }
}

impl Scenario for FileScenario {
    fn name(&self) -> &str {
        &self.file.name
    }
    fn kind(&self) -> ScenarioKind {
        self.file.kind
    }
    fn summary(&self) -> &str {
        &self.file.summary
    }

    /// Placements depend on earlier ones (a goal near the robot, pedestrians clear of both),
    /// so a failed placement redraws the whole episode, at most [`EPISODE_TRIES`] times.
    fn generate(
        &self,
        spec: &mut EpisodeSpec,
        rng: &mut dyn Rng,
        settings: &EpisodeSettings,
    ) -> Result<(), SpawnError> {
        let mut last = None;
        for _ in 0..EPISODE_TRIES {
            match self.generate_once(spec, rng, settings) {
                Ok(()) => return Ok(()),
                Err(e) => last = Some(e),
            }
        }
        Err(last.unwrap_or_else(|| self.name_err("the episode".into())))
    }
}

/// Whole-episode redraws before a reset fails.
pub const EPISODE_TRIES: usize = 8;

impl FileScenario {
    fn generate_once(
        &self,
        spec: &mut EpisodeSpec,
        rng: &mut dyn Rng,
        settings: &EpisodeSettings,
    ) -> Result<(), SpawnError> {
        let [w, h] = self.file.room;
        spec.clear(w, h);
        spec.vmax_range = self.file.vmax;
        spec.stop_and_go = self.file.stop_and_go;
        let mut regs = [0.0f32; MAX_REGISTERS];
        regs[ROOM_W] = w;
        regs[ROOM_H] = h;
        regs[MAX_GOAL] = settings.max_goal_distance;
        run_lets(&self.lets, &mut regs, rng);
        for [a, b] in &self.walls {
            spec.segments.push(Segment::new(eval_point(a, &regs, rng), eval_point(b, &regs, rng)));
        }
        for c in &self.circles {
            regs[N] = c.count as f32;
            for k in 0..c.count {
                regs[K] = k as f32;
                run_lets(&c.lets, &mut regs, rng);
                let r = c.item.1.eval(&regs, rng);
                spec.circles.push(Circle::new(eval_point(&c.item.0, &regs, rng), r.max(0.01)));
            }
        }
        for b in &self.boxes {
            regs[N] = b.count as f32;
            for k in 0..b.count {
                regs[K] = k as f32;
                run_lets(&b.lets, &mut regs, rng);
                let centre = eval_point(&b.item.0, &regs, rng);
                let half = eval_point(&b.item.1, &regs, rng);
                let half = Vec2::new(half.x.max(0.01), half.y.max(0.01));
                spec.boxes.push(OrientedBox::new(centre, half, b.item.2.eval(&regs, rng)));
            }
        }
        let robot =
            self.place(&self.robot, spec, &mut regs, rng, ROBOT_RADIUS + 0.05, &|| "the robot".into())?;
        regs[RX] = robot.x;
        regs[RY] = robot.y;
        spec.robot = robot;
        spec.robot_theta = self.robot.heading.as_ref().map_or(0.0, |e| e.eval(&regs, rng));
        for (i, wp) in self.waypoints.iter().enumerate() {
            let q = self.place(wp, spec, &mut regs, rng, 0.3, &|| format!("waypoint {i}"))?;
            spec.waypoints.push(q);
        }
        for g in &self.groups {
            run_lets(&g.group_lets, &mut regs, rng);
            regs[N] = g.count as f32;
            for k in 0..g.count {
                regs[K] = k as f32;
                self.place_pedestrian(g, k, spec, &mut regs, rng)?;
            }
        }
        Ok(())
    }
}

impl FileScenario {
    fn place_pedestrian(
        &self,
        g: &CGroup,
        k: u32,
        spec: &mut EpisodeSpec,
        regs: &mut [f32; MAX_REGISTERS],
        rng: &mut dyn Rng,
    ) -> Result<(), SpawnError> {
        let margin = 0.3;
        let room = [margin, margin, spec.width - margin, spec.height - margin];
        let mut route = [Vec2::ZERO; MAX_WAYPOINTS];
        for _ in 0..SPAWN_TRIES {
            run_lets(&g.lets, regs, rng);
            let q = eval_point(&g.position, regs, rng);
            let ok = q.x.is_finite()
                && inside(q, room)
                && spec.clearance(q) >= g.clearance
                && (q - spec.robot).norm() >= g.from_robot
                && spec.waypoints.iter().all(|w| (*w - q).norm() >= g.from_waypoints)
                && spec.peds.iter().all(|p| (p.pos - q).norm() >= g.spacing);
            if !ok {
                continue;
            }
            regs[X] = q.x;
            regs[Y] = q.y;
            let mut route_ok = true;
            for (slot, p) in route.iter_mut().zip(&g.route) {
                *slot = eval_point(p, regs, rng);
                route_ok &=
                    slot.x.is_finite() && inside(*slot, [0.1, 0.1, spec.width - 0.1, spec.height - 0.1]);
            }
            if !route_ok {
                continue;
            }
            let route = if g.route.is_empty() { &[q][..] } else { &route[..g.route.len()] };
            let respawn = match &g.respawn {
                Some(r) => {
                    let v: [f32; 4] = std::array::from_fn(|i| r[i].eval(regs, rng));
                    Rect { min: Vec2::new(v[0], v[1]), max: Vec2::new(v[2], v[3]) }
                }
                None => Rect::default(),
            };
            spec.push_ped(q, route, g.behaviour, respawn);
            if let Some(hd) = &g.heading {
                let theta = hd.eval(regs, rng);
                if let Some(last) = spec.peds.last_mut() {
                    last.theta = theta;
                }
            }
            return Ok(());
        }
        Err(self.name_err(format!("pedestrian {k} of group {:?}", g.name)))
    }
}

/// Whether a disc of `radius` can move from `from` to `to` through free space: a 4-connected
/// search on a grid of 0.15 m cells whose centres keep `radius` from every obstacle and wall.
pub fn path_exists(spec: &EpisodeSpec, from: Vec2, to: Vec2, radius: f32) -> bool {
    const CELL: f32 = 0.15;
    let (nx, ny) = ((spec.width / CELL).ceil() as usize, (spec.height / CELL).ceil() as usize);
    let cell = |p: Vec2| {
        let cx = ((p.x / CELL) as usize).min(nx - 1);
        let cy = ((p.y / CELL) as usize).min(ny - 1);
        (cx, cy)
    };
    let centre = |cx: usize, cy: usize| Vec2::new((cx as f32 + 0.5) * CELL, (cy as f32 + 0.5) * CELL);
    let free = |cx: usize, cy: usize| spec.clearance(centre(cx, cy)) >= radius;
    let start = cell(from);
    let goal = cell(to);
    let mut seen = vec![false; nx * ny];
    let mut queue = VecDeque::new();
    seen[start.1 * nx + start.0] = true;
    queue.push_back(start);
    while let Some((cx, cy)) = queue.pop_front() {
        if (cx, cy) == goal {
            return true;
        }
        let neighbours = [(cx.wrapping_sub(1), cy), (cx + 1, cy), (cx, cy.wrapping_sub(1)), (cx, cy + 1)];
        for (x, y) in neighbours {
            if x < nx && y < ny && !seen[y * nx + x] {
                seen[y * nx + x] = true;
                // The goal cell counts as free: the goal may sit closer to a wall than the grid.
                if (x, y) == goal || free(x, y) {
                    queue.push_back((x, y));
                }
            }
        }
    }
    false
}

/// The built-in scenario files, in registry order (7 training, then 6 test scenarios).
pub const BUILTIN_FILES: [(&str, &str); 13] = [
    ("random.toml", include_str!("../scenarios/random.toml")),
    ("parallel-traffic.toml", include_str!("../scenarios/parallel-traffic.toml")),
    ("perpendicular-traffic.toml", include_str!("../scenarios/perpendicular-traffic.toml")),
    ("circular-traffic.toml", include_str!("../scenarios/circular-traffic.toml")),
    ("bottleneck.toml", include_str!("../scenarios/bottleneck.toml")),
    ("intersection.toml", include_str!("../scenarios/intersection.toml")),
    ("static-groups.toml", include_str!("../scenarios/static-groups.toml")),
    ("s-corridor.toml", include_str!("../scenarios/s-corridor.toml")),
    ("converging-crowds.toml", include_str!("../scenarios/converging-crowds.toml")),
    ("sequential-rooms.toml", include_str!("../scenarios/sequential-rooms.toml")),
    ("zig-zag-counterflow.toml", include_str!("../scenarios/zig-zag-counterflow.toml")),
    ("long-corridor.toml", include_str!("../scenarios/long-corridor.toml")),
    ("u-turn-corridor.toml", include_str!("../scenarios/u-turn-corridor.toml")),
];

/// The scenarios built into the simulator, in registry order: the 7 training scenarios
/// (0–6), then the 6 test scenarios (7–12), each from its embedded file.
pub fn builtin_scenarios() -> Vec<Box<dyn Scenario>> {
    BUILTIN_FILES
        .iter()
        .map(|(file, text)| {
            let s = FileScenario::from_toml_unvalidated(text, file)
                .unwrap_or_else(|e| panic!("built-in scenario {file} is broken: {e}"));
            Box::new(s) as Box<dyn Scenario>
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SimConfig;
    use crate::env::{Env, SimModel};

    fn builtin(name: &str) -> FileScenario {
        let (file, text) = BUILTIN_FILES.iter().find(|(f, _)| f.trim_end_matches(".toml") == name).unwrap();
        FileScenario::from_toml(text, file).unwrap()
    }

    #[test]
    fn every_builtin_file_validates_and_the_registry_is_ordered() {
        let mut kinds = Vec::new();
        for (file, text) in BUILTIN_FILES {
            let s = FileScenario::from_toml(text, file).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(format!("{}.toml", s.name()), file);
            kinds.push(s.kind());
        }
        assert_eq!(kinds.iter().filter(|k| **k == ScenarioKind::Train).count(), 7);
        assert!(kinds[..7].iter().all(|k| *k == ScenarioKind::Train), "training scenarios come first");
        let names: Vec<String> = super::builtin_scenarios().iter().map(|s| s.name().to_string()).collect();
        assert_eq!(names[0], "random");
        assert_eq!(names[7], "s-corridor");
    }

    /// 1 000 seeded resets of every scenario.
    #[test]
    fn a_thousand_resets_of_every_scenario() {
        for (file, text) in BUILTIN_FILES {
            let s = FileScenario::from_toml(text, file).unwrap();
            let expected: usize = s.file().pedestrians.iter().map(|g| g.count as usize).sum();
            let mut spec = EpisodeSpec::default();
            for seed in 0..1000u64 {
                let mut rng = Pcg64Mcg::seed_from_u64(seed);
                let settings = EpisodeSettings {
                    scenarios: vec![0],
                    max_goal_distance: [1.5, 4.0, 9.0][seed as usize % 3],
                    ghost_probability: 0.0,
                };
                s.generate(&mut spec, &mut rng, &settings)
                    .unwrap_or_else(|e| panic!("{file} seed {seed}: {e}"));
                let ctx = format!("{file} seed {seed}");
                assert!(
                    spec.clearance(spec.robot) >= 0.5,
                    "{ctx}: robot spawned within 0.5 m of an obstacle"
                );
                assert_eq!(spec.peds.len(), expected, "{ctx}: pedestrian count");
                let (w, h) = (spec.width, spec.height);
                let mut from = spec.robot;
                for (i, &g) in spec.waypoints.iter().enumerate() {
                    assert!(
                        g.x > 0.0 && g.x < w && g.y > 0.0 && g.y < h,
                        "{ctx}: waypoint {i} outside the room"
                    );
                    assert!(spec.clearance(g) >= 0.3, "{ctx}: waypoint {i} in an obstacle");
                    assert!(path_exists(&spec, from, g, 0.2), "{ctx}: waypoint {i} unreachable");
                    from = g;
                }
                for (k, p) in spec.peds.iter().enumerate() {
                    assert!(spec.clearance(p.pos) >= 0.45, "{ctx}: pedestrian {k} overlaps an obstacle");
                    assert!((p.pos - spec.robot).norm() >= 0.65, "{ctx}: pedestrian {k} on the robot");
                    for q in &spec.peds[..k] {
                        assert!((q.pos - p.pos).norm() >= 0.79, "{ctx}: pedestrians {k} overlap");
                    }
                    for r in p.route() {
                        assert!(
                            r.x > 0.0 && r.x < w && r.y > 0.0 && r.y < h,
                            "{ctx}: route point outside the room"
                        );
                    }
                }
            }
        }
    }

    /// The public code draws these offsets from U[−a, a]; `choose(−a, a)` once collapsed them
    /// to two points. Over 1 000 resets each offset stays inside [−a, a] and fills its four
    /// quarters about equally (a two-point draw puts everything in the outer two).
    #[test]
    fn spawn_offsets_are_uniform_over_a_thousand_resets() {
        type Offset = fn(&EpisodeSpec) -> Vec<f32>;
        let cases: [(&str, f32, Offset); 3] = [
            ("bottleneck", 0.4, |s| vec![s.robot.x - s.waypoints[0].x]),
            ("bottleneck", 0.5, |s| s.peds.iter().map(|p| p.route()[0].x - s.waypoints[0].x).collect()),
            ("sequential-rooms", 1.2, |s| vec![s.robot.y - s.waypoints[0].y]),
        ];
        for (name, a, offset) in cases {
            let scenario = builtin(name);
            let mut spec = EpisodeSpec::default();
            let mut quarters = [0usize; 4];
            let mut count = 0;
            for seed in 0..1000u64 {
                let mut rng = Pcg64Mcg::seed_from_u64(seed);
                let settings =
                    EpisodeSettings { scenarios: vec![0], max_goal_distance: 9.0, ghost_probability: 0.0 };
                scenario.generate(&mut spec, &mut rng, &settings).unwrap();
                for d in offset(&spec) {
                    assert!(d.abs() <= a + 1e-4, "{name}: offset {d} outside ±{a}");
                    quarters[(((d + a) / (2.0 * a) * 4.0) as usize).min(3)] += 1;
                    count += 1;
                }
            }
            for q in quarters {
                let share = q as f64 / count as f64;
                assert!((0.19..=0.31).contains(&share), "{name} ±{a}: quarters {quarters:?} of {count}");
            }
        }
    }

    /// Streams reappear at their source, patrols turn, and nobody leaves the room or walks
    /// into an obstacle over a long run.
    #[test]
    fn streams_and_patrols_over_a_long_run() {
        let cfg = SimConfig { max_episode_steps: 100_000, ..SimConfig::default() };
        let model = SimModel::new(cfg).unwrap();
        for (name, expect_respawns) in
            [("parallel-traffic", true), ("long-corridor", true), ("perpendicular-traffic", false)]
        {
            let settings = model.settings_for(&[name], 9.0).unwrap();
            let settings = EpisodeSettings { ghost_probability: 1.0, ..settings };
            let mut env = Env::new(model.clone(), 5, 0);
            let mut obs = vec![0.0; model.cfg.observation_len()];
            env.reset(&settings, &mut obs).unwrap();
            let first_ids: Vec<u32> = env.crowd().id[..env.crowd().n].to_vec();
            let mut turns = 0;
            let mut last_idx: Vec<u8> = env.crowd().route_idx[..env.crowd().n].to_vec();
            for _ in 0..1500 {
                env.step([0.0, 0.0], &mut obs);
                let c = env.crowd();
                for (i, last) in last_idx.iter_mut().enumerate() {
                    let p = c.position(i);
                    assert!(
                        env.spec().clearance(p) > 0.1,
                        "{name}: pedestrian {i} inside an obstacle at {p:?}"
                    );
                    if c.route_idx[i] != *last {
                        turns += 1;
                        *last = c.route_idx[i];
                    }
                }
            }
            let c = env.crowd();
            let respawned = (0..c.n).filter(|&i| c.id[i] != first_ids[i]).count();
            if expect_respawns {
                assert!(respawned > 0, "{name}: no pedestrian reappeared");
            } else {
                assert!(turns > 12, "{name}: patrols turned only {turns} times");
            }
        }
    }

    #[test]
    fn files_round_trip() {
        for (file, text) in BUILTIN_FILES {
            let parsed: ScenarioFile = toml::from_str(text).unwrap();
            let written = toml::to_string_pretty(&parsed).unwrap();
            let again: ScenarioFile = toml::from_str(&written).unwrap();
            assert_eq!(parsed, again, "{file}");
            FileScenario::from_toml(&written, file).unwrap();
        }
    }

    fn rejected(edit: impl Fn(&str) -> String) -> String {
        let text = edit(BUILTIN_FILES[7].1);
        match FileScenario::from_toml(&text, "user.toml") {
            Ok(_) => panic!("accepted:\n{text}"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn bad_files_give_clear_errors() {
        let e = rejected(|t| t.replace("vmax = [0.5, 1.5]", "vmax = [0.5, 1.5]\nvmx = 1"));
        assert!(e.contains("user.toml") && e.contains("unknown field") && e.contains("vmx"), "{e}");
        let e = rejected(|t| {
            t.replace(
                "count = 3\nbehaviour = \"patrol\"\nposition = [\"U(1, 7)\"",
                "count = 20\nbehaviour = \"patrol\"\nposition = [\"U(1, 7)\"",
            )
        });
        assert!(e.contains("above the 24 slots"), "{e}");
        // A waypoint inside the first wall.
        let e = rejected(|t| t.replace("position = [10.0, 4.0]", "position = [4.0, 4.0]"));
        assert!(e.contains("waypoint 0") && e.contains("no free space"), "{e}");
        // A spawn region entirely inside a wall.
        let e = rejected(|t| {
            t.replace("position = [\"U(1, 7)\", \"U(1, 3)\"]", "position = [\"U(1, 7)\", \"U(3.9, 4.1)\"]")
        });
        assert!(e.contains("group \\\"bottom\\\"") || e.contains("group \"bottom\""), "{e}");
        let e = rejected(|t| {
            t.replace("heading = \"atan2(4 - ry, 10 - rx)\"", "heading = \"atan2(4 - ry, 10 - qx)\"")
        });
        assert!(e.contains("robot.heading") && e.contains("unknown name \"qx\""), "{e}");
        // Hostile nesting is a named error at load, not a stack overflow.
        for (depth, needle) in [(100_000, "longer than the limit"), (70, "nested deeper than 64")] {
            let heading = format!("{}1{}", "(".repeat(depth), ")".repeat(depth));
            let e = rejected(|t| {
                t.replace("heading = \"atan2(4 - ry, 10 - rx)\"", &format!("heading = \"{heading}\""))
            });
            assert!(e.contains("robot.heading") && e.contains(needle), "{}", &e[..e.len().min(300)]);
        }
        let e = rejected(|t| t.replacen("behaviour = \"patrol\"", "behaviour = \"stream\"", 1));
        assert!(e.contains("respawn"), "{e}");
        let e = rejected(|t| {
            t.replace(
                "[[waypoints]]\nposition = [2.0, 8.0]",
                "[[waypoints]]\nposition = [2.0, 8.0]\nclearance = \"far\"",
            )
        });
        assert!(e.contains("clearance"), "{e}");
    }

    #[test]
    fn unreachable_goals_are_rejected() {
        // Close the bottleneck's gap: the goal above the wall cannot be reached.
        let text = BUILTIN_FILES[4].1.replace(
            "(gx - 1.4) / 2\", 6.0]\nhalf = [\"(gx - 1.4) / 2\"",
            "(gx + 1.5) / 2\", 6.0]\nhalf = [\"(gx + 1.5) / 2\"",
        );
        let e = FileScenario::from_toml(&text, "closed.toml")
            .err()
            .expect("a closed wall is rejected")
            .to_string();
        assert!(e.contains("cannot be reached"), "{e}");
        let s = builtin("bottleneck");
        assert_eq!(s.kind(), ScenarioKind::Train);
    }
}
