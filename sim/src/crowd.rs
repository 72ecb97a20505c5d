//! Pedestrians: Headed Social Force Model dynamics (Farina et al. 2017, and the JHSFM variant
//! of the public code), routes, stop-and-go pauses and respawning streams.
//!
//! State is structure-of-arrays over packed slots `0..n`: there are no inactive slots inside
//! the range, so padding never takes part in forces, rays or contacts.

use rand::{Rng, RngExt};

use crate::config::{
    CircleModel, HeadingTarget, HsfmConfig, MAX_PEDESTRIANS, ObstacleForce, WallTangential,
};
use crate::gait::{Gait, GaitParams};
use crate::geometry::{Circle, OrientedBox, Segment, Vec2, fast_exp, wrap_angle};

/// Waypoints a pedestrian route may hold.
pub const MAX_WAYPOINTS: usize = 8;
/// Agents in the force computation: every pedestrian plus the robot.
const MAX_AGENTS: usize = MAX_PEDESTRIANS + 1;
/// Guards divisions by a distance (the public code's ε).
const DIST_EPS: f32 = 1e-3;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Behaviour {
    /// Walks its waypoints in a loop (two waypoints: back and forth).
    #[default]
    Patrol,
    /// Walks its waypoints once, then respawns inside its spawn region and starts again.
    Stream,
    /// Stands still for the whole episode.
    Static,
}

/// An axis-aligned region, used for respawning.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct Rect {
    pub min: Vec2,
    pub max: Vec2,
}

impl Rect {
    pub fn sample<R: Rng + ?Sized>(&self, rng: &mut R) -> Vec2 {
        Vec2::new(
            self.min.x + (self.max.x - self.min.x) * rng.random::<f32>(),
            self.min.y + (self.max.y - self.min.y) * rng.random::<f32>(),
        )
    }
}

/// The constants of the force model, resolved from the configuration.
#[derive(Clone, Copy, Debug)]
pub struct HsfmParams {
    pub radius: f32,
    pub mass: f32,
    pub inertia: f32,
    pub v0: f32,
    pub tau: f32,
    pub a_agent: f32,
    pub inv_b_agent: f32,
    pub a_wall: f32,
    pub inv_b_wall: f32,
    pub c_agent: f32,
    pub inv_d_agent: f32,
    pub c_wall: f32,
    pub inv_d_wall: f32,
    pub k1: f32,
    pub k2: f32,
    pub k_o: f32,
    pub k_d: f32,
    pub alpha: f32,
    pub k_lambda: f32,
    pub heading_target: HeadingTarget,
    pub obstacle_scale: f32,
    pub wall_tangential: WallTangential,
    pub circle_model: CircleModel,
    pub torque_limit: f32,
    pub omega_limit: f32,
    pub goal_force_cutoff: f32,
    pub waypoint_radius: f32,
    pub room_margin: f32,
    pub stop_probability: f32,
    pub stop_steps: [u32; 2],
}

impl HsfmParams {
    pub fn new(h: &HsfmConfig, body_radius: f32) -> Self {
        Self {
            radius: body_radius,
            mass: h.mass,
            inertia: 0.5 * h.mass * body_radius * body_radius,
            v0: h.desired_speed,
            tau: h.tau,
            a_agent: h.a_agent,
            inv_b_agent: 1.0 / h.b_agent,
            a_wall: h.a_wall,
            inv_b_wall: 1.0 / h.b_wall,
            c_agent: h.c_agent,
            inv_d_agent: 1.0 / h.d_agent,
            c_wall: h.c_wall,
            inv_d_wall: 1.0 / h.d_wall,
            k1: h.k1,
            k2: h.k2,
            k_o: h.k_o,
            k_d: h.k_d,
            alpha: h.alpha,
            k_lambda: h.k_lambda,
            heading_target: h.heading_target,
            obstacle_scale: match h.obstacle_force {
                ObstacleForce::Sum => 1.0,
                ObstacleForce::AverageOverSlots { slots } => 1.0 / slots as f32,
            },
            wall_tangential: h.wall_tangential,
            circle_model: h.circle_model,
            torque_limit: h.torque_limit,
            omega_limit: h.omega_limit,
            goal_force_cutoff: h.goal_force_cutoff,
            waypoint_radius: h.waypoint_radius,
            room_margin: h.room_margin,
            stop_probability: h.stop_probability,
            stop_steps: h.stop_steps,
        }
    }
}

/// Static geometry as the force model sees it, rebuilt at each reset.
#[derive(Clone, Debug, Default)]
pub struct ForceObstacles {
    pub width: f32,
    pub height: f32,
    /// Room walls as one obstacle (closest of the four) instead of four.
    pub room_as_one: bool,
    pub segments: Vec<Segment>,
    /// Groups of four edges that act as one obstacle (octagon halves).
    pub edge_groups: Vec<[Segment; 4]>,
    pub circles: Vec<Circle>,
    pub boxes: Vec<OrientedBox>,
}

impl ForceObstacles {
    /// Rebuilds from a layout, reusing the buffers.
    pub fn rebuild(
        &mut self,
        width: f32,
        height: f32,
        segments: &[Segment],
        circles: &[Circle],
        boxes: &[OrientedBox],
        p: &HsfmParams,
    ) {
        self.width = width;
        self.height = height;
        self.room_as_one = p.circle_model == CircleModel::Octagon;
        self.segments.clear();
        self.segments.extend_from_slice(segments);
        self.boxes.clear();
        self.boxes.extend_from_slice(boxes);
        self.circles.clear();
        self.edge_groups.clear();
        match p.circle_model {
            CircleModel::Exact => self.circles.extend_from_slice(circles),
            CircleModel::Octagon => {
                for c in circles {
                    let v: [Vec2; 8] = std::array::from_fn(|k| {
                        c.c + Vec2::from_angle(k as f32 * std::f32::consts::FRAC_PI_4) * c.r
                    });
                    let edge = |k: usize| Segment::new(v[k], v[(k + 1) % 8]);
                    self.edge_groups.push([edge(0), edge(1), edge(2), edge(3)]);
                    self.edge_groups.push([edge(4), edge(5), edge(6), edge(7)]);
                }
            }
        }
    }
}

/// Pedestrian state (structure of arrays over slots `0..n`).
#[derive(Clone, Debug)]
pub struct Crowd {
    pub n: usize,
    pub x: [f32; MAX_PEDESTRIANS],
    pub y: [f32; MAX_PEDESTRIANS],
    pub theta: [f32; MAX_PEDESTRIANS],
    /// Body-frame forward velocity.
    pub u: [f32; MAX_PEDESTRIANS],
    /// Body-frame lateral velocity.
    pub v: [f32; MAX_PEDESTRIANS],
    pub omega: [f32; MAX_PEDESTRIANS],
    pub route: [[Vec2; MAX_WAYPOINTS]; MAX_PEDESTRIANS],
    pub route_len: [u8; MAX_PEDESTRIANS],
    pub route_idx: [u8; MAX_PEDESTRIANS],
    pub behaviour: [Behaviour; MAX_PEDESTRIANS],
    pub respawn: [Rect; MAX_PEDESTRIANS],
    /// Remaining control steps of the current pause (0 = walking).
    pub pause: [u16; MAX_PEDESTRIANS],
    /// Stable identity of the person in a slot; a respawn gives a new one.
    pub id: [u32; MAX_PEDESTRIANS],
    pub stop_and_go: bool,
    pub next_id: u32,
    pub gait: Gait,
}

impl Default for Crowd {
    fn default() -> Self {
        let z = [0.0; MAX_PEDESTRIANS];
        Self {
            n: 0,
            x: z,
            y: z,
            theta: z,
            u: z,
            v: z,
            omega: z,
            route: [[Vec2::ZERO; MAX_WAYPOINTS]; MAX_PEDESTRIANS],
            route_len: [0; MAX_PEDESTRIANS],
            route_idx: [0; MAX_PEDESTRIANS],
            behaviour: [Behaviour::Patrol; MAX_PEDESTRIANS],
            respawn: [Rect::default(); MAX_PEDESTRIANS],
            pause: [0; MAX_PEDESTRIANS],
            id: [0; MAX_PEDESTRIANS],
            stop_and_go: true,
            next_id: 0,
            gait: Gait::default(),
        }
    }
}

/// The robot as the crowd sees it during one control step (absent in ghost mode).
#[derive(Clone, Copy, Debug)]
pub struct RobotAgent {
    pub from: Vec2,
    pub to: Vec2,
    pub velocity: Vec2,
    pub radius: f32,
}

/// Scratch space for one sub-step's forces, kept to avoid allocation.
#[derive(Clone, Debug)]
pub struct ForceScratch {
    ax: [f32; MAX_AGENTS],
    ay: [f32; MAX_AGENTS],
    avx: [f32; MAX_AGENTS],
    avy: [f32; MAX_AGENTS],
    ar: [f32; MAX_AGENTS],
    fx: [f32; MAX_PEDESTRIANS],
    fy: [f32; MAX_PEDESTRIANS],
}

impl Default for ForceScratch {
    fn default() -> Self {
        let a = [0.0; MAX_AGENTS];
        let p = [0.0; MAX_PEDESTRIANS];
        Self { ax: a, ay: a, avx: a, avy: a, ar: a, fx: p, fy: p }
    }
}

impl Crowd {
    pub fn clear(&mut self) {
        self.n = 0;
    }

    /// Adds a pedestrian standing still at `pos`; returns its slot.
    #[allow(clippy::too_many_arguments)]
    pub fn push<R: Rng + ?Sized>(
        &mut self,
        pos: Vec2,
        theta: f32,
        route: &[Vec2],
        behaviour: Behaviour,
        respawn: Rect,
        gait: &GaitParams,
        rng: &mut R,
    ) -> usize {
        assert!(self.n < MAX_PEDESTRIANS, "pedestrian slots exhausted");
        assert!(!route.is_empty() && route.len() <= MAX_WAYPOINTS, "a route has 1..=8 waypoints");
        let i = self.n;
        self.n += 1;
        self.x[i] = pos.x;
        self.y[i] = pos.y;
        self.theta[i] = theta;
        self.u[i] = 0.0;
        self.v[i] = 0.0;
        self.omega[i] = 0.0;
        self.route[i][..route.len()].copy_from_slice(route);
        self.route_len[i] = route.len() as u8;
        self.route_idx[i] = 0;
        self.behaviour[i] = behaviour;
        self.respawn[i] = respawn;
        self.pause[i] = 0;
        self.id[i] = self.next_id;
        self.next_id += 1;
        self.gait.reset(i, pos, theta, rng.random::<f32>(), gait);
        i
    }

    #[inline]
    pub fn position(&self, i: usize) -> Vec2 {
        Vec2::new(self.x[i], self.y[i])
    }

    /// World-frame velocity R(θ)·[u, v].
    #[inline]
    pub fn world_velocity(&self, i: usize) -> Vec2 {
        let (s, c) = self.theta[i].sin_cos();
        Vec2::new(self.u[i], self.v[i]).rotate_cs(c, s)
    }

    #[inline]
    pub fn waypoint(&self, i: usize) -> Vec2 {
        self.route[i][self.route_idx[i] as usize]
    }

    #[inline]
    fn moves(&self, i: usize) -> bool {
        self.behaviour[i] != Behaviour::Static && self.pause[i] == 0
    }

    /// One control step: `substeps` HSFM sub-steps of `h` seconds with the robot moving
    /// linearly from `robot.from` to `robot.to`, then routes, respawns, pauses and the gait.
    #[allow(clippy::too_many_arguments)]
    pub fn step<R: Rng + ?Sized>(
        &mut self,
        substeps: usize,
        h: f32,
        robot: Option<RobotAgent>,
        obstacles: &ForceObstacles,
        p: &HsfmParams,
        gait: &GaitParams,
        scratch: &mut ForceScratch,
        rng: &mut R,
    ) {
        for k in 0..substeps {
            let robot_now = robot.map(|r| {
                let s = (k + 1) as f32 / substeps as f32;
                (r.from + (r.to - r.from) * s, r.velocity, r.radius)
            });
            self.substep(h, robot_now, obstacles, p, scratch);
        }
        self.after_step(obstacles, p, gait, rng, h * substeps as f32);
    }

    /// One semi-implicit Euler sub-step of every moving pedestrian (forces first, from the
    /// state at the start of the sub-step, then the update).
    pub fn substep(
        &mut self,
        h: f32,
        robot: Option<(Vec2, Vec2, f32)>,
        obstacles: &ForceObstacles,
        p: &HsfmParams,
        s: &mut ForceScratch,
    ) {
        let n = self.n;
        for i in 0..n {
            let vel = self.world_velocity(i);
            s.ax[i] = self.x[i];
            s.ay[i] = self.y[i];
            s.avx[i] = vel.x;
            s.avy[i] = vel.y;
            s.ar[i] = p.radius;
        }
        let mut agents = n;
        if let Some((pos, vel, r)) = robot {
            s.ax[n] = pos.x;
            s.ay[n] = pos.y;
            s.avx[n] = vel.x;
            s.avy[n] = vel.y;
            s.ar[n] = r;
            agents += 1;
        }
        for i in 0..n {
            if !self.moves(i) {
                continue;
            }
            let (fx, fy) = agent_forces(i, agents, s, p);
            let pos = Vec2::new(s.ax[i], s.ay[i]);
            let vel = Vec2::new(s.avx[i], s.avy[i]);
            let fo = obstacle_force(pos, vel, obstacles, p) * p.obstacle_scale;
            s.fx[i] = fx + fo.x;
            s.fy[i] = fy + fo.y;
        }
        let (lo_x, hi_x) = (p.room_margin, obstacles.width - p.room_margin);
        let (lo_y, hi_y) = (p.room_margin, obstacles.height - p.room_margin);
        for i in 0..n {
            if !self.moves(i) {
                continue;
            }
            let pos = Vec2::new(s.ax[i], s.ay[i]);
            let vel = Vec2::new(s.avx[i], s.avy[i]);
            let to_goal = self.waypoint(i) - pos;
            let dist = to_goal.norm();
            let goal_force = if dist > p.goal_force_cutoff {
                (to_goal * (p.v0 / dist) - vel) * (p.mass / p.tau)
            } else {
                Vec2::ZERO
            };
            let social = Vec2::new(s.fx[i], s.fy[i]);
            let total = goal_force + social;
            let steer = match p.heading_target {
                HeadingTarget::GoalForce => goal_force,
                HeadingTarget::TotalForce => total,
            };
            let steer_mag = steer.norm();
            let k_theta = p.inertia * p.k_lambda * steer_mag;
            let k_omega = p.inertia * (1.0 + p.alpha) * (p.k_lambda * steer_mag / p.alpha).sqrt();
            let heading_error = if steer_mag > 0.0 { wrap_angle(self.theta[i] - steer.angle()) } else { 0.0 };
            let torque = (-k_theta * heading_error - k_omega * self.omega[i]).clamp(-p.torque_limit, p.torque_limit);
            let (st, ct) = self.theta[i].sin_cos();
            let fwd = Vec2::new(ct, st);
            let f_u = total.dot(fwd);
            let f_v = p.k_o * social.dot(fwd.perp()) - p.k_d * self.v[i];
            let omega = (self.omega[i] + h * torque / p.inertia).clamp(-p.omega_limit, p.omega_limit);
            let mut u = self.u[i] + h * f_u / p.mass;
            let mut v = self.v[i] + h * f_v / p.mass;
            let speed = (u * u + v * v).sqrt();
            if speed > p.v0 {
                let k = p.v0 / speed;
                u *= k;
                v *= k;
            }
            let theta = wrap_angle(self.theta[i] + h * omega);
            let (st, ct) = theta.sin_cos();
            let step = Vec2::new(u, v).rotate_cs(ct, st) * h;
            self.x[i] = (pos.x + step.x).clamp(lo_x, hi_x);
            self.y[i] = (pos.y + step.y).clamp(lo_y, hi_y);
            self.theta[i] = theta;
            self.u[i] = u;
            self.v[i] = v;
            self.omega[i] = omega;
        }
    }

    fn after_step<R: Rng + ?Sized>(
        &mut self,
        obstacles: &ForceObstacles,
        p: &HsfmParams,
        gait: &GaitParams,
        rng: &mut R,
        dt: f32,
    ) {
        for i in 0..self.n {
            match self.behaviour[i] {
                Behaviour::Static => {
                    self.u[i] = 0.0;
                    self.v[i] = 0.0;
                    self.omega[i] = 0.0;
                    continue;
                }
                Behaviour::Patrol | Behaviour::Stream => {}
            }
            if (self.waypoint(i) - self.position(i)).norm() < p.waypoint_radius {
                let next = self.route_idx[i] + 1;
                if next < self.route_len[i] {
                    self.route_idx[i] = next;
                } else if self.behaviour[i] == Behaviour::Stream {
                    self.respawn_at(i, self.respawn[i].sample(rng), obstacles, gait, rng);
                    continue;
                } else {
                    self.route_idx[i] = 0;
                }
            }
            if self.pause[i] > 0 {
                self.pause[i] -= 1;
            } else if self.stop_and_go && rng.random::<f32>() < p.stop_probability {
                let [lo, hi] = p.stop_steps;
                self.pause[i] = rng.random_range(lo..=hi) as u16;
            }
            if self.pause[i] > 0 {
                self.u[i] = 0.0;
                self.v[i] = 0.0;
                self.omega[i] = 0.0;
            }
            self.gait.update(i, self.position(i), self.theta[i], self.world_velocity(i), dt, gait);
        }
    }

    /// Restarts slot `i` as a new person at `pos`, facing its first waypoint.
    pub fn respawn_at<R: Rng + ?Sized>(
        &mut self,
        i: usize,
        pos: Vec2,
        obstacles: &ForceObstacles,
        gait: &GaitParams,
        rng: &mut R,
    ) {
        let margin = 0.1;
        let pos = Vec2::new(
            pos.x.clamp(margin, obstacles.width - margin),
            pos.y.clamp(margin, obstacles.height - margin),
        );
        self.x[i] = pos.x;
        self.y[i] = pos.y;
        self.route_idx[i] = 0;
        self.theta[i] = (self.route[i][0] - pos).angle();
        self.u[i] = 0.0;
        self.v[i] = 0.0;
        self.omega[i] = 0.0;
        self.pause[i] = 0;
        self.id[i] = self.next_id;
        self.next_id += 1;
        self.gait.reset(i, pos, self.theta[i], rng.random::<f32>(), gait);
    }
}

/// Σ_j f_ij on agent `i` from every other agent (pedestrians and the robot).
#[inline]
fn agent_forces(i: usize, agents: usize, s: &ForceScratch, p: &HsfmParams) -> (f32, f32) {
    let (xi, yi, vxi, vyi, ri) = (s.ax[i], s.ay[i], s.avx[i], s.avy[i], s.ar[i]);
    let mut fx = 0.0f32;
    let mut fy = 0.0f32;
    let with_tangential = p.c_agent != 0.0;
    // Branch-free body so that the loop vectorises; the agent itself (and any coincident
    // agent) is masked out by its zero distance.
    for j in 0..agents {
        let dx = xi - s.ax[j];
        let dy = yi - s.ay[j];
        let d = (dx * dx + dy * dy).sqrt();
        let mask = if d >= 1e-4 { 1.0 } else { 0.0 };
        let inv = 1.0 / (d + DIST_EPS);
        let nx = dx * inv;
        let ny = dy * inv;
        let (tx, ty) = (-ny, nx);
        let overlap = ri + s.ar[j] - d;
        let g = overlap.max(0.0);
        let dv_t = (s.avx[j] - vxi) * tx + (s.avy[j] - vyi) * ty;
        let normal = p.a_agent * fast_exp(overlap * p.inv_b_agent) + p.k1 * g;
        let mut tangential = p.k2 * g * dv_t;
        if with_tangential {
            tangential += p.c_agent * fast_exp(overlap * p.inv_d_agent);
        }
        fx += mask * (normal * nx + tangential * tx);
        fy += mask * (normal * ny + tangential * ty);
    }
    (fx, fy)
}

/// The force of one obstacle element whose closest point is `cp`; `signed` is the distance
/// from the pedestrian centre to the surface (negative when the centre is inside).
#[inline]
fn wall_force(pos: Vec2, vel: Vec2, cp: Vec2, inside: bool, p: &HsfmParams) -> Vec2 {
    let diff = pos - cp;
    let d = diff.norm();
    let (n, signed) = if inside { (-diff * (1.0 / (d + DIST_EPS)), -d) } else { (diff * (1.0 / (d + DIST_EPS)), d) };
    let t = n.perp();
    let penetration = p.radius - signed;
    let g = penetration.max(0.0);
    let normal = p.a_wall * fast_exp(penetration * p.inv_b_wall) + p.k1 * g;
    let v_t = vel.dot(t);
    let tangential = match p.wall_tangential {
        WallTangential::Friction => -p.k2 * g * v_t,
        WallTangential::Jhsfm => (p.c_wall * fast_exp(penetration * p.inv_d_wall) + p.k2 * g) * v_t,
    };
    n * normal + t * tangential
}

/// The summed (unscaled) force of all static obstacles on a pedestrian at `pos`.
fn obstacle_force(pos: Vec2, vel: Vec2, o: &ForceObstacles, p: &HsfmParams) -> Vec2 {
    let mut f = Vec2::ZERO;
    let (w, h) = (o.width, o.height);
    let walls = [
        (pos.x, Vec2::new(0.0, pos.y)),
        (w - pos.x, Vec2::new(w, pos.y)),
        (pos.y, Vec2::new(pos.x, 0.0)),
        (h - pos.y, Vec2::new(pos.x, h)),
    ];
    if o.room_as_one {
        let nearest = walls.iter().fold(walls[0], |a, b| if b.0 < a.0 { *b } else { a });
        f = f + wall_force(pos, vel, nearest.1, false, p);
    } else {
        for (_, cp) in walls {
            f = f + wall_force(pos, vel, cp, false, p);
        }
    }
    for s in &o.segments {
        f = f + wall_force(pos, vel, s.closest_point(pos), false, p);
    }
    for group in &o.edge_groups {
        let mut best = group[0].closest_point(pos);
        let mut best_d = (pos - best).norm_sq();
        for e in &group[1..] {
            let c = e.closest_point(pos);
            let d = (pos - c).norm_sq();
            if d < best_d {
                best = c;
                best_d = d;
            }
        }
        f = f + wall_force(pos, vel, best, false, p);
    }
    for c in &o.circles {
        let diff = pos - c.c;
        let d = diff.norm();
        let dir = if d > 0.0 { diff * (1.0 / d) } else { Vec2::new(1.0, 0.0) };
        f = f + wall_force(pos, vel, c.c + dir * c.r, d < c.r, p);
    }
    for b in &o.boxes {
        let inside = b.distance(pos) == 0.0;
        f = f + wall_force(pos, vel, b.closest_boundary_point(pos), inside, p);
    }
    f
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SimConfig;
    use rand::SeedableRng;
    use rand_pcg::Pcg64Mcg;

    fn setup(profile: &str) -> (HsfmParams, GaitParams, ForceObstacles) {
        let c = SimConfig::profile(profile).unwrap();
        let p = HsfmParams::new(&c.hsfm, c.pedestrians.body_radius);
        let g = GaitParams::new(&c.gait, &c.pedestrians);
        let mut o = ForceObstacles::default();
        o.rebuild(12.0, 12.0, &[], &[], &[], &p);
        (p, g, o)
    }

    #[test]
    fn pair_force_by_hand() {
        // Two agents at rest 1 m apart on the x axis: agent 0 at the origin is pushed along −x,
        // away from agent 1, by A·e^{(0.8−1)/0.08} (times d/(d+ε) from the guarded normal).
        let (p, _, _) = setup("paper");
        let mut s = ForceScratch::default();
        s.ax[1] = 1.0;
        s.ar[0] = 0.4;
        s.ar[1] = 0.4;
        let (fx, fy) = agent_forces(0, 2, &s, &p);
        let expected = 2000.0 * (-0.2f32 / 0.08).exp() * (1.0 / 1.001);
        assert!((fx + expected).abs() < 1e-3 && fy.abs() < 1e-6, "{fx} {expected}");
        // JHSFM adds C·e^{(0.8−1)/0.6} along t = (−n_y, n_x) with n = (−1, 0): t = (0, −1).
        let (p, _, _) = setup("legnav-sim");
        let (_, fy) = agent_forces(0, 2, &s, &p);
        let tangential = 120.0 * (-0.2f32 / 0.6).exp() * (-1.0 / 1.001);
        assert!((fy - tangential).abs() < 1e-2, "{fy} {tangential}");
    }

    #[test]
    fn wall_force_by_hand() {
        let (p, _, _) = setup("paper");
        // 0.5 m from a wall: A_w·e^{(0.4 − 0.5)/0.08}, pointing away from it.
        let f = wall_force(Vec2::new(0.5, 6.0), Vec2::ZERO, Vec2::new(0.0, 6.0), false, &p);
        let expected = 2000.0 * (-0.1f32 / 0.08).exp() * (0.5 / 0.501);
        assert!((f.x - expected).abs() < 1e-2 && f.y.abs() < 1e-6);
        // In contact (0.3 m) and sliding at 1 m/s along the wall: friction opposes the motion.
        let f = wall_force(Vec2::new(0.3, 6.0), Vec2::new(0.0, 1.0), Vec2::new(0.0, 6.0), false, &p);
        let friction = -2.4e5 * 0.1 * (0.3f32 / 0.301).powi(2);
        assert!((f.y - friction).abs() < 5.0, "{} vs {friction}", f.y);
    }

    fn walker(crowd: &mut Crowd, from: Vec2, to: Vec2, g: &GaitParams, rng: &mut Pcg64Mcg) {
        crowd.push(from, (to - from).angle(), &[to], Behaviour::Patrol, Rect::default(), g, rng);
    }

    /// Head-on: two pedestrians swap places along nearly the same line and never overlap.
    /// Farina's model has no symmetry-breaking term, so two walkers on the same line stall at a
    /// 1 m standoff and only slowly slide apart; it is tested on lanes 0.3 m apart. JHSFM's
    /// constant tangential push resolves lanes 5 cm apart.
    #[test]
    fn head_on_pass_without_overlap() {
        for (profile, offset) in [("paper", 0.3), ("legnav-sim", 0.05)] {
            let (p, g, o) = setup(profile);
            let mut rng = Pcg64Mcg::seed_from_u64(1);
            let mut crowd = Crowd { stop_and_go: false, ..Default::default() };
            // Opposite directions on two parallel lanes `offset` apart.
            walker(&mut crowd, Vec2::new(2.0, 6.0), Vec2::new(10.0, 6.0), &g, &mut rng);
            walker(&mut crowd, Vec2::new(10.0, 6.0 + offset), Vec2::new(2.0, 6.0 + offset), &g, &mut rng);
            let mut s = ForceScratch::default();
            let mut min_gap = f32::INFINITY;
            for _ in 0..1500 {
                crowd.substep(0.01, None, &o, &p, &mut s);
                min_gap = min_gap.min((crowd.position(0) - crowd.position(1)).norm());
            }
            assert!(min_gap > 0.8, "{profile}: bodies overlapped, closest {min_gap}");
            assert!(crowd.x[0] > 8.0 && crowd.x[1] < 4.0, "{profile}: they passed each other: {} {}", crowd.x[0], crowd.x[1]);
        }
    }

    /// A dense crowd in a closed room over 10 000 sub-steps: no energy blow-up, everybody
    /// stays in the room, speeds stay bounded by v⁰ and turn rates by the limit.
    #[test]
    fn dense_crowd_stays_bounded() {
        for profile in ["paper", "legnav-sim"] {
            let (p, g, o) = setup(profile);
            let mut rng = Pcg64Mcg::seed_from_u64(2);
            let mut crowd = Crowd::default();
            for k in 0..MAX_PEDESTRIANS {
                let a = Vec2::new(2.0 + (k % 6) as f32 * 1.6, 2.0 + (k / 6) as f32 * 2.5);
                let b = Vec2::new(12.0 - a.x, 12.0 - a.y);
                crowd.push(a, 0.0, &[b, a], Behaviour::Patrol, Rect::default(), &g, &mut rng);
            }
            let mut s = ForceScratch::default();
            let robot = RobotAgent { from: Vec2::new(6.0, 6.0), to: Vec2::new(6.0, 6.0), velocity: Vec2::ZERO, radius: 0.2 };
            for _ in 0..10_000 / 15 {
                crowd.step(15, 0.01, Some(robot), &o, &p, &g, &mut s, &mut rng);
                for i in 0..crowd.n {
                    let speed = (crowd.u[i].powi(2) + crowd.v[i].powi(2)).sqrt();
                    assert!(speed <= p.v0 * 1.0001, "{profile}: speed {speed}");
                    assert!(crowd.omega[i].abs() <= p.omega_limit);
                    assert!((0.1..=11.9).contains(&crowd.x[i]) && (0.1..=11.9).contains(&crowd.y[i]));
                    assert!(crowd.x[i].is_finite() && crowd.theta[i].is_finite());
                }
            }
        }
    }

    #[test]
    fn patrol_stream_static_and_pauses() {
        let (mut p, g, o) = setup("paper");
        let mut rng = Pcg64Mcg::seed_from_u64(3);
        let mut crowd = Crowd { stop_and_go: false, ..Default::default() };
        let a = Vec2::new(2.0, 2.0);
        let b = Vec2::new(2.0, 8.0);
        crowd.push(a, std::f32::consts::FRAC_PI_2, &[b, a], Behaviour::Patrol, Rect::default(), &g, &mut rng);
        let spawn = Rect { min: Vec2::new(9.0, 1.0), max: Vec2::new(10.0, 1.5) };
        crowd.push(Vec2::new(9.5, 1.2), 1.57, &[Vec2::new(9.5, 9.0)], Behaviour::Stream, spawn, &g, &mut rng);
        crowd.push(Vec2::new(6.0, 6.0), 0.0, &[Vec2::new(6.0, 11.0)], Behaviour::Static, Rect::default(), &g, &mut rng);
        let mut s = ForceScratch::default();
        let (mut turns, mut respawns, mut last_id) = (0, 0, crowd.id[1]);
        let mut last_idx = crowd.route_idx[0];
        for _ in 0..400 {
            crowd.step(15, 0.01, None, &o, &p, &g, &mut s, &mut rng);
            if crowd.route_idx[0] != last_idx {
                turns += 1;
                last_idx = crowd.route_idx[0];
            }
            if crowd.id[1] != last_id {
                respawns += 1;
                last_id = crowd.id[1];
                assert!(crowd.y[1] <= 1.5 && crowd.x[1] >= 9.0, "respawned inside its region");
            }
            assert_eq!(crowd.position(2), Vec2::new(6.0, 6.0), "static pedestrians never move");
        }
        assert!(turns >= 4, "patrol turned {turns} times in 60 s over 6 m");
        assert!(respawns >= 3, "stream respawned {respawns} times");
        // Pauses: with p = 1 a pedestrian stops at once and stays put for 25–60 steps.
        p.stop_probability = 1.0;
        crowd.stop_and_go = true;
        crowd.step(15, 0.01, None, &o, &p, &g, &mut s, &mut rng);
        let held = crowd.position(0);
        let steps = crowd.pause[0];
        assert!((25..=60).contains(&steps));
        for _ in 0..steps - 1 {
            crowd.step(15, 0.01, None, &o, &p, &g, &mut s, &mut rng);
            assert_eq!(crowd.position(0), held);
            assert_eq!((crowd.u[0], crowd.v[0]), (0.0, 0.0));
        }
    }

    #[test]
    fn pedestrians_avoid_a_reacting_robot_and_ignore_a_ghost() {
        let (p, g, o) = setup("paper");
        let mut rng = Pcg64Mcg::seed_from_u64(4);
        let mut s = ForceScratch::default();
        let robot = RobotAgent { from: Vec2::new(6.0, 6.0), to: Vec2::new(6.0, 6.0), velocity: Vec2::ZERO, radius: 0.2 };
        let mut gaps = Vec::new();
        for seen in [Some(robot), None] {
            let mut crowd = Crowd { stop_and_go: false, ..Default::default() };
            walker(&mut crowd, Vec2::new(2.0, 6.02), Vec2::new(10.0, 6.02), &g, &mut rng);
            let mut gap = f32::INFINITY;
            for _ in 0..80 {
                crowd.step(15, 0.01, seen, &o, &p, &g, &mut s, &mut rng);
                gap = gap.min((crowd.position(0) - Vec2::new(6.0, 6.0)).norm());
            }
            gaps.push(gap);
        }
        assert!(gaps[0] > 0.55, "a reacting crowd keeps off the robot: {}", gaps[0]);
        assert!(gaps[1] < 0.1, "ghost mode: walks straight through: {}", gaps[1]);
    }
}
