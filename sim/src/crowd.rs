//! Pedestrians: Headed Social Force Model dynamics (Farina et al. 2017, and the JHSFM variant
//! of the public code), routes, stop-and-go pauses and respawning streams.
//!
//! State is structure-of-arrays over packed slots `0..n`: there are no inactive slots inside
//! the range, so padding never takes part in forces, rays or contacts.

use rand::{Rng, RngExt};

use crate::config::{CircleModel, HeadingTarget, HsfmConfig, MAX_PEDESTRIANS, ObstacleForce, WallTangential};
use crate::gait::{Gait, GaitParams};
use crate::geometry::{Circle, OrientedBox, Segment, Vec2, fast_exp, wrap_angle};

/// Waypoints a pedestrian route may hold.
pub const MAX_WAYPOINTS: usize = 8;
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
    /// |(u, v)| is capped here after each sub-step; 0 disables the cap.
    pub speed_limit: f32,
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
            speed_limit: h.speed_limit,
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
    /// (sin, cos) of each box angle.
    box_sin_cos: Vec<(f32, f32)>,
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
        self.box_sin_cos.clear();
        self.box_sin_cos.extend(boxes.iter().map(|b| b.angle.sin_cos()));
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
    /// cos θ and sin θ, kept in step with `theta`.
    cos_theta: [f32; MAX_PEDESTRIANS],
    sin_theta: [f32; MAX_PEDESTRIANS],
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
            cos_theta: z,
            sin_theta: z,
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

/// Pedestrian lanes of the force kernels: slots padded to a multiple of the vector width.
pub const LANES: usize = 32;
const _: () = assert!(LANES >= MAX_PEDESTRIANS);

/// Scratch space for one sub-step's forces, kept to avoid allocation. The force kernels loop
/// over the pushed pedestrian `i` (the vector axis) for one source at a time, so every lane
/// accumulates its own sum in a fixed order: vectorised and bit-reproducible.
#[derive(Clone, Debug)]
pub struct ForceScratch {
    /// Lanes in use: the pedestrian count rounded up to a multiple of 8.
    used: usize,
    x: [f32; LANES],
    y: [f32; LANES],
    vx: [f32; LANES],
    vy: [f32; LANES],
    /// Σ_j f_ij from agents.
    fx: [f32; LANES],
    fy: [f32; LANES],
    /// Σ_e f_e from obstacles, before the obstacle scale.
    ox: [f32; LANES],
    oy: [f32; LANES],
}

impl Default for ForceScratch {
    fn default() -> Self {
        let z = [0.0; LANES];
        Self { used: 0, x: z, y: z, vx: z, vy: z, fx: z, fy: z, ox: z, oy: z }
    }
}

impl ForceScratch {
    /// Loads the pushed pedestrians; padding lanes sit far away from everything.
    fn load(&mut self, crowd: &Crowd) {
        self.used = crowd.n.div_ceil(8) * 8;
        for i in 0..LANES {
            if i < crowd.n {
                let vel = crowd.world_velocity(i);
                self.x[i] = crowd.x[i];
                self.y[i] = crowd.y[i];
                self.vx[i] = vel.x;
                self.vy[i] = vel.y;
            } else {
                self.x[i] = 1.0e4 + 10.0 * i as f32;
                self.y[i] = -1.0e4;
                self.vx[i] = 0.0;
                self.vy[i] = 0.0;
            }
        }
        self.fx = [0.0; LANES];
        self.fy = [0.0; LANES];
        self.ox = [0.0; LANES];
        self.oy = [0.0; LANES];
    }

    /// Adds the force of agent j (position, world velocity, radius) on every lane.
    #[inline(always)]
    fn add_agent<const TANGENTIAL: bool>(
        &mut self,
        xj: f32,
        yj: f32,
        vxj: f32,
        vyj: f32,
        radius_sum: f32,
        p: &HsfmParams,
    ) {
        let (a, inv_b, c, inv_d, k1, k2) = (p.a_agent, p.inv_b_agent, p.c_agent, p.inv_d_agent, p.k1, p.k2);
        let n = self.used;
        let (x, y, vx, vy) = (&self.x[..n], &self.y[..n], &self.vx[..n], &self.vy[..n]);
        let (fxs, fys) = (&mut self.fx[..n], &mut self.fy[..n]);
        for i in 0..n {
            let dx = x[i] - xj;
            let dy = y[i] - yj;
            let d = (dx * dx + dy * dy).sqrt();
            // The agent itself (and any coincident agent) is masked out by its zero distance.
            let mask = if d >= 1e-4 { 1.0 } else { 0.0 };
            let inv = 1.0 / (d + DIST_EPS);
            let (nx, ny) = (dx * inv, dy * inv);
            let (tx, ty) = (-ny, nx);
            let overlap = radius_sum - d;
            let g = overlap.max(0.0);
            let dv_t = (vxj - vx[i]) * tx + (vyj - vy[i]) * ty;
            let normal = a * fast_exp(overlap * inv_b) + k1 * g;
            let mut tangential = k2 * g * dv_t;
            if TANGENTIAL {
                tangential += c * fast_exp(overlap * inv_d);
            }
            fxs[i] += mask * (normal * nx + tangential * tx);
            fys[i] += mask * (normal * ny + tangential * ty);
        }
    }

    /// Adds the force of one obstacle element on every lane; `closest(x, y)` gives the
    /// element's closest point and whether (x, y) is inside it.
    #[inline(always)]
    fn add_element<const JHSFM: bool>(
        &mut self,
        k: WallConstants,
        closest: impl Fn(f32, f32) -> (f32, f32, bool),
    ) {
        let n = self.used;
        let (x, y, vx, vy) = (&self.x[..n], &self.y[..n], &self.vx[..n], &self.vy[..n]);
        let (ox, oy) = (&mut self.ox[..n], &mut self.oy[..n]);
        for i in 0..n {
            let (cx, cy, inside) = closest(x[i], y[i]);
            let (fx, fy) = wall_force::<JHSFM>(x[i], y[i], vx[i], vy[i], cx, cy, inside, k);
            ox[i] += fx;
            oy[i] += fy;
        }
    }

    #[inline(always)]
    fn add_obstacles<const JHSFM: bool>(&mut self, o: &ForceObstacles, p: &HsfmParams) {
        let (w, h) = (o.width, o.height);
        let p = WallConstants::new(p);
        if o.room_as_one {
            self.add_element::<JHSFM>(p, |x, y| {
                // The nearest of the four walls; ties keep the earlier wall.
                let (mut best, mut cx, mut cy) = (x, 0.0, y);
                if w - x < best {
                    (best, cx, cy) = (w - x, w, y);
                }
                if y < best {
                    (best, cx, cy) = (y, x, 0.0);
                }
                if h - y < best {
                    (cx, cy) = (x, h);
                }
                (cx, cy, false)
            });
        } else {
            self.add_element::<JHSFM>(p, |_, y| (0.0, y, false));
            self.add_element::<JHSFM>(p, |_, y| (w, y, false));
            self.add_element::<JHSFM>(p, |x, _| (x, 0.0, false));
            self.add_element::<JHSFM>(p, |x, _| (x, h, false));
        }
        for seg in &o.segments {
            self.add_element::<JHSFM>(p, |x, y| {
                let c = seg.closest_point(Vec2::new(x, y));
                (c.x, c.y, false)
            });
        }
        for group in &o.edge_groups {
            self.add_element::<JHSFM>(p, |x, y| {
                let q = Vec2::new(x, y);
                let mut best = group[0].closest_point(q);
                let mut best_d = (q - best).norm_sq();
                for e in &group[1..] {
                    let c = e.closest_point(q);
                    let d = (q - c).norm_sq();
                    if d < best_d {
                        best = c;
                        best_d = d;
                    }
                }
                (best.x, best.y, false)
            });
        }
        for c in &o.circles {
            self.add_element::<JHSFM>(p, |x, y| {
                let (dx, dy) = (x - c.c.x, y - c.c.y);
                let d = (dx * dx + dy * dy).sqrt();
                let (ux, uy) = if d > 0.0 { (dx / d, dy / d) } else { (1.0, 0.0) };
                (c.c.x + ux * c.r, c.c.y + uy * c.r, d < c.r)
            });
        }
        for (b, &(s, co)) in o.boxes.iter().zip(&o.box_sin_cos) {
            let (hx, hy) = (b.half.x, b.half.y);
            self.add_element::<JHSFM>(p, |x, y| {
                let (dx, dy) = (x - b.c.x, y - b.c.y);
                let (qx, qy) = (co * dx + s * dy, -s * dx + co * dy);
                let inside = qx.abs() <= hx && qy.abs() <= hy;
                let (lx, ly) = if inside {
                    if hx - qx.abs() < hy - qy.abs() { (hx.copysign(qx), qy) } else { (qx, hy.copysign(qy)) }
                } else {
                    (qx.max(-hx).min(hx), qy.max(-hy).min(hy))
                };
                (b.c.x + co * lx - s * ly, b.c.y + s * lx + co * ly, inside)
            });
        }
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
        self.set_theta(i, theta);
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
        Vec2::new(self.u[i], self.v[i]).rotate_cs(self.cos_theta[i], self.sin_theta[i])
    }

    #[inline]
    fn set_theta(&mut self, i: usize, theta: f32) {
        let (s, c) = theta.sin_cos();
        self.theta[i] = theta;
        self.cos_theta[i] = c;
        self.sin_theta[i] = s;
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
        accumulate_forces(s, self, robot, obstacles, p);
        let (lo_x, hi_x) = (p.room_margin, obstacles.width - p.room_margin);
        let (lo_y, hi_y) = (p.room_margin, obstacles.height - p.room_margin);
        for i in 0..n {
            if !self.moves(i) {
                continue;
            }
            let pos = Vec2::new(s.x[i], s.y[i]);
            let vel = Vec2::new(s.vx[i], s.vy[i]);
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
            let fwd = Vec2::new(self.cos_theta[i], self.sin_theta[i]);
            // wrap(θ − atan2(F)) as the angle from F to the heading, already in (−π, π].
            let heading_error = fwd.cross(steer).atan2(fwd.dot(steer));
            let heading_error = if steer_mag > 0.0 { -heading_error } else { 0.0 };
            let torque =
                (-k_theta * heading_error - k_omega * self.omega[i]).clamp(-p.torque_limit, p.torque_limit);
            let f_u = total.dot(fwd);
            let f_v = p.k_o * social.dot(fwd.perp()) - p.k_d * self.v[i];
            let omega = (self.omega[i] + h * torque / p.inertia).clamp(-p.omega_limit, p.omega_limit);
            let mut u = self.u[i] + h * f_u / p.mass;
            let mut v = self.v[i] + h * f_v / p.mass;
            let speed = (u * u + v * v).sqrt();
            if p.speed_limit > 0.0 && speed > p.speed_limit {
                let k = p.speed_limit / speed;
                u *= k;
                v *= k;
            }
            self.set_theta(i, wrap_angle(self.theta[i] + h * omega));
            let step = Vec2::new(u, v).rotate_cs(self.cos_theta[i], self.sin_theta[i]) * h;
            self.x[i] = (pos.x + step.x).clamp(lo_x, hi_x);
            self.y[i] = (pos.y + step.y).clamp(lo_y, hi_y);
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
        self.set_theta(i, (self.route[i][0] - pos).angle());
        self.u[i] = 0.0;
        self.v[i] = 0.0;
        self.omega[i] = 0.0;
        self.pause[i] = 0;
        self.id[i] = self.next_id;
        self.next_id += 1;
        self.gait.reset(i, pos, self.theta[i], rng.random::<f32>(), gait);
    }
}

/// Loads the lanes and sums every force of one sub-step: Σ_j f_ij plus the scaled obstacle
/// force, into `s.fx`/`s.fy`. Compiled for AVX2+FMA and SSE4.1 with runtime dispatch (the
/// kernels use no fused operations, so every version gives the same bits).
#[multiversion::multiversion(targets("x86_64+avx2+fma", "x86_64+sse4.1"))]
fn accumulate_forces(
    s: &mut ForceScratch,
    crowd: &Crowd,
    robot: Option<(Vec2, Vec2, f32)>,
    obstacles: &ForceObstacles,
    p: &HsfmParams,
) {
    s.load(crowd);
    let with_tangential = p.c_agent != 0.0;
    let r = 2.0 * p.radius;
    for j in 0..crowd.n {
        let (xj, yj, vxj, vyj) = (s.x[j], s.y[j], s.vx[j], s.vy[j]);
        if with_tangential {
            s.add_agent::<true>(xj, yj, vxj, vyj, r, p);
        } else {
            s.add_agent::<false>(xj, yj, vxj, vyj, r, p);
        }
    }
    if let Some((pos, vel, r)) = robot {
        if with_tangential {
            s.add_agent::<true>(pos.x, pos.y, vel.x, vel.y, p.radius + r, p);
        } else {
            s.add_agent::<false>(pos.x, pos.y, vel.x, vel.y, p.radius + r, p);
        }
    }
    match p.wall_tangential {
        WallTangential::Friction => s.add_obstacles::<false>(obstacles, p),
        WallTangential::Jhsfm => s.add_obstacles::<true>(obstacles, p),
    }
    for i in 0..crowd.n {
        s.fx[i] += s.ox[i] * p.obstacle_scale;
        s.fy[i] += s.oy[i] * p.obstacle_scale;
    }
}

/// The constants of the obstacle force, copied out of [`HsfmParams`] so that the lane loops
/// hold them in registers.
#[derive(Clone, Copy, Debug)]
struct WallConstants {
    radius: f32,
    a: f32,
    inv_b: f32,
    c: f32,
    inv_d: f32,
    k1: f32,
    k2: f32,
}

impl WallConstants {
    fn new(p: &HsfmParams) -> Self {
        Self {
            radius: p.radius,
            a: p.a_wall,
            inv_b: p.inv_b_wall,
            c: p.c_wall,
            inv_d: p.inv_d_wall,
            k1: p.k1,
            k2: p.k2,
        }
    }
}

/// The force of one obstacle element whose closest point is (cx, cy) on a pedestrian at
/// (x, y) moving at (vx, vy); `inside` when the centre is inside the element. Branch-free, so
/// that the lane loops vectorise.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn wall_force<const JHSFM: bool>(
    x: f32,
    y: f32,
    vx: f32,
    vy: f32,
    cx: f32,
    cy: f32,
    inside: bool,
    k: WallConstants,
) -> (f32, f32) {
    let (dx, dy) = (x - cx, y - cy);
    let d = (dx * dx + dy * dy).sqrt();
    let sign = if inside { -1.0 } else { 1.0 };
    let inv = sign / (d + DIST_EPS);
    let (nx, ny) = (dx * inv, dy * inv);
    let (tx, ty) = (-ny, nx);
    let penetration = k.radius - sign * d;
    let g = penetration.max(0.0);
    let normal = k.a * fast_exp(penetration * k.inv_b) + k.k1 * g;
    let v_t = vx * tx + vy * ty;
    let tangential =
        if JHSFM { (k.c * fast_exp(penetration * k.inv_d) + k.k2 * g) * v_t } else { -k.k2 * g * v_t };
    (normal * nx + tangential * tx, normal * ny + tangential * ty)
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

    /// Forces on pedestrian 0 at rest at the origin from a pedestrian at rest at (1, 0).
    fn pair_force(profile: &str) -> (f32, f32) {
        let (p, g, o) = setup(profile);
        let mut rng = Pcg64Mcg::seed_from_u64(0);
        let mut crowd = Crowd::default();
        crowd.push(Vec2::ZERO, 0.0, &[Vec2::ZERO], Behaviour::Static, Rect::default(), &g, &mut rng);
        crowd.push(Vec2::new(1.0, 0.0), 0.0, &[Vec2::ZERO], Behaviour::Static, Rect::default(), &g, &mut rng);
        let mut s = ForceScratch::default();
        s.load(&crowd);
        s.add_agent::<false>(1.0, 0.0, 0.0, 0.0, 0.8, &p);
        let _ = o;
        if p.c_agent != 0.0 {
            s.load(&crowd);
            s.add_agent::<true>(1.0, 0.0, 0.0, 0.0, 0.8, &p);
        }
        (s.fx[0], s.fy[0])
    }

    #[test]
    fn pair_force_by_hand() {
        // Agent 0 is pushed along −x, away from agent 1, by A·e^{(0.8−1)/0.08} (times d/(d+ε)
        // from the guarded normal).
        let (fx, fy) = pair_force("paper");
        let expected = 2000.0 * (-0.2f32 / 0.08).exp() * (1.0 / 1.001);
        assert!((fx + expected).abs() < 1e-3 && fy.abs() < 1e-6, "{fx} {expected}");
        // JHSFM adds C·e^{(0.8−1)/0.6} along t = (−n_y, n_x) with n = (−1, 0): t = (0, −1).
        let (_, fy) = pair_force("legnav-sim");
        let tangential = 120.0 * (-0.2f32 / 0.6).exp() * (-1.0 / 1.001);
        assert!((fy - tangential).abs() < 1e-2, "{fy} {tangential}");
    }

    #[test]
    fn wall_force_by_hand() {
        let (p, _, _) = setup("paper");
        // 0.5 m from a wall: A_w·e^{(0.4 − 0.5)/0.08}, pointing away from it.
        let (fx, fy) = wall_force::<false>(0.5, 6.0, 0.0, 0.0, 0.0, 6.0, false, WallConstants::new(&p));
        let expected = 2000.0 * (-0.1f32 / 0.08).exp() * (0.5 / 0.501);
        assert!((fx - expected).abs() < 1e-2 && fy.abs() < 1e-6);
        // In contact (0.3 m) and sliding at 1 m/s along the wall: friction opposes the motion.
        let (_, fy) = wall_force::<false>(0.3, 6.0, 0.0, 1.0, 0.0, 6.0, false, WallConstants::new(&p));
        let friction = -2.4e5 * 0.1 * (0.3f32 / 0.301).powi(2);
        assert!((fy - friction).abs() < 5.0, "{fy} vs {friction}");
        // A centre inside an obstacle (which lies at x < 1) leaves through its nearest face.
        let (fx, _) = wall_force::<false>(0.9, 6.0, 0.0, 0.0, 1.0, 6.0, true, WallConstants::new(&p));
        assert!(fx > 2000.0, "pushed toward +x, out through the face at x = 1: {fx}");
    }

    /// The vectorised obstacle kernels agree with the scalar geometry.
    #[test]
    fn obstacle_closest_points_match_geometry() {
        let (p, g, _) = setup("paper");
        let circles = [Circle::new(Vec2::new(4.0, 4.0), 0.5)];
        let boxes = [OrientedBox::new(Vec2::new(8.0, 5.0), Vec2::new(0.7, 0.3), 0.6)];
        let segments = [Segment::new(Vec2::new(2.0, 9.0), Vec2::new(6.0, 10.0))];
        let mut o = ForceObstacles::default();
        o.rebuild(12.0, 12.0, &segments, &circles, &boxes, &p);
        let mut rng = Pcg64Mcg::seed_from_u64(5);
        let mut crowd = Crowd::default();
        let spots = [Vec2::new(4.9, 4.2), Vec2::new(8.3, 5.1), Vec2::new(3.0, 9.6), Vec2::new(7.9, 4.9)];
        for q in spots {
            crowd.push(q, 0.0, &[q], Behaviour::Static, Rect::default(), &g, &mut rng);
        }
        let mut s = ForceScratch::default();
        s.load(&crowd);
        s.add_obstacles::<false>(&o, &p);
        for (i, q) in spots.iter().enumerate() {
            let mut expected = (0.0, 0.0);
            let mut add = |c: Vec2, inside: bool| {
                let f = wall_force::<false>(q.x, q.y, 0.0, 0.0, c.x, c.y, inside, WallConstants::new(&p));
                expected = (expected.0 + f.0, expected.1 + f.1);
            };
            for c in [Vec2::new(0.0, q.y), Vec2::new(12.0, q.y), Vec2::new(q.x, 0.0), Vec2::new(q.x, 12.0)] {
                add(c, false);
            }
            add(segments[0].closest_point(*q), false);
            let c = circles[0];
            add(c.c + (*q - c.c) * (c.r / (*q - c.c).norm()), c.signed_distance(*q) < 0.0);
            add(boxes[0].closest_boundary_point(*q), boxes[0].distance(*q) == 0.0);
            let tol = 1e-3 * (1.0 + expected.0.abs() + expected.1.abs());
            assert!(
                (s.ox[i] - expected.0).abs() < tol && (s.oy[i] - expected.1).abs() < tol,
                "spot {i}: kernel ({}, {}) vs scalar {expected:?}",
                s.ox[i],
                s.oy[i]
            );
        }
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
            assert!(
                crowd.x[0] > 8.0 && crowd.x[1] < 4.0,
                "{profile}: they passed each other: {} {}",
                crowd.x[0],
                crowd.x[1]
            );
        }
    }

    /// One sub-step of a lone pedestrian at rest at the room centre whose goal lies 10° to its
    /// left (walls are 6 m away: their force underflows to 0). By hand, with m = 75, τ = 0.5,
    /// v⁰ = 1, I = ½·75·0.4² = 6, k_λ = 0.3, α = 3, h = 0.01:
    /// F = m·v⁰·e/τ = 150 N along 10°; k_θ = I·k_λ·|F| = 270; τ_z = −k_θ·(0 − 10°) = 47.12;
    /// ω' = h·τ_z/I = 0.078540; u' = h·|F|·cos 10°/m = 0.0196962; v' = 0 (no interaction);
    /// θ' = h·ω'; p' = p + h·R(θ')·(u', 0).
    #[test]
    fn single_substep_by_hand() {
        let (p, g, o) = setup("paper");
        let mut rng = Pcg64Mcg::seed_from_u64(0);
        let mut crowd = Crowd { stop_and_go: false, ..Default::default() };
        let a = 10f32.to_radians();
        let start = Vec2::new(6.0, 6.0);
        crowd.push(
            start,
            0.0,
            &[start + Vec2::from_angle(a) * 3.0],
            Behaviour::Patrol,
            Rect::default(),
            &g,
            &mut rng,
        );
        let mut s = ForceScratch::default();
        crowd.substep(0.01, None, &o, &p, &mut s);
        let torque = 270.0 * a;
        let omega = 0.01 * torque / 6.0;
        let u = 0.01 * 150.0 * a.cos() / 75.0;
        let theta = 0.01 * omega;
        assert!((crowd.omega[0] - omega).abs() < 1e-6, "{} vs {omega}", crowd.omega[0]);
        assert!((crowd.u[0] - u).abs() < 1e-7 && crowd.v[0].abs() < 1e-9);
        assert!((crowd.theta[0] - theta).abs() < 1e-8);
        assert!((crowd.x[0] - (6.0 + 0.01 * u * theta.cos())).abs() < 1e-6);
        assert!((crowd.y[0] - (6.0 + 0.01 * u * theta.sin())).abs() < 1e-7);
        // The next sub-step adds the damping k_ω = I·(1 + α)·sqrt(k_λ·|F|/α), with F from the
        // new position and velocity: τ_z = −I·k_λ·|F|·(θ' − ∠F) − k_ω·ω'.
        let goal = start + Vec2::from_angle(a) * 3.0;
        let to_goal = goal - crowd.position(0);
        let vel = Vec2::new(u, 0.0).rotate_cs(theta.cos(), theta.sin());
        let f = (to_goal * (1.0 / to_goal.norm()) - vel) * (75.0 / 0.5);
        let k_omega = 6.0 * 4.0 * (0.3 * f.norm() / 3.0).sqrt();
        let torque2 = -0.3 * 6.0 * f.norm() * (theta - f.angle()) - k_omega * omega;
        crowd.substep(0.01, None, &o, &p, &mut s);
        let omega2 = omega + 0.01 * torque2 / 6.0;
        assert!((crowd.omega[0] - omega2).abs() < 1e-5, "{} vs {omega2}", crowd.omega[0]);
    }

    /// A dense crowd in a closed room over 10 000 sub-steps: no energy blow-up. The integrator
    /// clamps speed and turn rate, so the checks are on what the clamps do not bound: bodies do
    /// not interpenetrate, the turn rate does not sit at its limit (a sign of the heading loop
    /// ringing), the mean speed stays below v⁰ and everything stays finite and in the room.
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
            let robot = RobotAgent {
                from: Vec2::new(6.0, 6.0),
                to: Vec2::new(6.0, 6.0),
                velocity: Vec2::ZERO,
                radius: 0.2,
            };
            let (mut saturated, mut samples, mut speed_sum) = (0usize, 0usize, 0.0f64);
            let mut min_gap = f32::INFINITY;
            for _ in 0..10_000 / 15 {
                crowd.step(15, 0.01, Some(robot), &o, &p, &g, &mut s, &mut rng);
                for i in 0..crowd.n {
                    let speed = (crowd.u[i].powi(2) + crowd.v[i].powi(2)).sqrt();
                    assert!(speed <= p.v0 * 1.0001, "{profile}: speed {speed}");
                    assert!((0.1..=11.9).contains(&crowd.x[i]) && (0.1..=11.9).contains(&crowd.y[i]));
                    assert!(
                        crowd.x[i].is_finite() && crowd.theta[i].is_finite() && crowd.omega[i].is_finite()
                    );
                    saturated += (crowd.omega[i].abs() >= p.omega_limit * 0.999) as usize;
                    samples += 1;
                    speed_sum += speed as f64;
                    for j in 0..i {
                        min_gap = min_gap.min((crowd.position(i) - crowd.position(j)).norm());
                    }
                }
            }
            assert!(min_gap > 0.5, "{profile}: bodies interpenetrated to {min_gap} m (contact at 0.8)");
            assert!(
                (saturated as f64) < 0.01 * samples as f64,
                "{profile}: turn rate saturated {saturated}/{samples}"
            );
            assert!(
                speed_sum / (samples as f64) < 0.95 * p.v0 as f64,
                "{profile}: crowding slows people down"
            );
        }
    }

    /// §3.2: the torque aligns the heading with the **net** force. A walker facing its goal
    /// (+x) with a neighbour 0.9 m to its left is pushed toward −y, so the net force points
    /// right of the heading and the first sub-step turns it clockwise; steered by the goal
    /// force alone (Farina's original) it would not turn at all.
    #[test]
    fn the_paper_profile_turns_toward_the_net_force() {
        let (p, g, o) = setup("paper");
        assert_eq!(p.heading_target, HeadingTarget::TotalForce);
        let first_turn = |p: &HsfmParams| {
            let mut rng = Pcg64Mcg::seed_from_u64(0);
            let mut crowd = Crowd { stop_and_go: false, ..Default::default() };
            let (me, neighbour) = (Vec2::new(6.0, 6.0), Vec2::new(6.0, 6.9));
            crowd.push(me, 0.0, &[Vec2::new(11.0, 6.0)], Behaviour::Patrol, Rect::default(), &g, &mut rng);
            crowd.push(neighbour, 0.0, &[neighbour], Behaviour::Static, Rect::default(), &g, &mut rng);
            crowd.set_theta(0, 0.0);
            crowd.substep(0.01, None, &o, p, &mut ForceScratch::default());
            crowd.omega[0]
        };
        let net = first_turn(&p);
        // By hand: F_goal = m/τ·v⁰ x̂ = 150 N, F_social = −A·e^{(0.8 − 0.9)/B}·d/(d + ε) ŷ ≈ −572 N
        // (the guarded normal, as in `pair_force_by_hand`), so the heading error is
        // atan2(572, 150) ≈ 1.315 rad; k_θ = I·k_λ·|F| with I = m·r²/2, so
        // ω = −h·k_λ·|F|·1.315 ≈ −2.33 rad/s (the torque is not clipped any more).
        let social = 2000.0 * (-0.1f32 / 0.08).exp() * (0.9 / (0.9 + DIST_EPS));
        let force = (150f32.powi(2) + social.powi(2)).sqrt();
        let expected = -0.01 * 0.3 * force * social.atan2(150.0);
        assert!((net - expected).abs() < 1e-3 * expected.abs(), "ω = {net}, by hand {expected}");
        let goal_only = first_turn(&HsfmParams { heading_target: HeadingTarget::GoalForce, ..p });
        assert_eq!(goal_only, 0.0);
    }

    /// The dense crowd and a U-turn under one set of parameters: (finite, min body gap, mean
    /// speed / v⁰, max speed / v⁰, share of samples with |ω| at its limit, max |ω|, seconds to
    /// turn by π).
    fn crowd_and_turn(
        p: &HsfmParams,
        g: &GaitParams,
        o: &ForceObstacles,
    ) -> (bool, f32, f64, f32, f64, f32, f32) {
        let mut rng = Pcg64Mcg::seed_from_u64(2);
        let mut crowd = Crowd::default();
        for k in 0..MAX_PEDESTRIANS {
            let a = Vec2::new(2.0 + (k % 6) as f32 * 1.6, 2.0 + (k / 6) as f32 * 2.5);
            let b = Vec2::new(12.0 - a.x, 12.0 - a.y);
            crowd.push(a, 0.0, &[b, a], Behaviour::Patrol, Rect::default(), g, &mut rng);
        }
        let mut s = ForceScratch::default();
        let (mut finite, mut min_gap, mut speed_sum, mut saturated, mut samples, mut max_omega) =
            (true, f32::INFINITY, 0.0f64, 0usize, 0usize, 0.0f32);
        let mut max_speed = 0.0f32;
        for _ in 0..10_000 / 15 {
            crowd.step(15, 0.01, None, o, p, g, &mut s, &mut rng);
            for i in 0..crowd.n {
                let speed = (crowd.u[i].powi(2) + crowd.v[i].powi(2)).sqrt();
                finite &= speed.is_finite() && crowd.theta[i].is_finite() && crowd.omega[i].is_finite();
                speed_sum += speed as f64;
                max_speed = max_speed.max(speed);
                saturated += (crowd.omega[i].abs() >= p.omega_limit * 0.999) as usize;
                max_omega = max_omega.max(crowd.omega[i].abs());
                samples += 1;
                for j in 0..i {
                    min_gap = min_gap.min((crowd.position(i) - crowd.position(j)).norm());
                }
            }
        }
        // One person at rest facing away from a waypoint 5 m behind it.
        let mut one = Crowd { stop_and_go: false, ..Default::default() };
        one.push(
            Vec2::new(6.0, 6.0),
            0.0,
            &[Vec2::new(1.0, 6.0)],
            Behaviour::Patrol,
            Rect::default(),
            g,
            &mut rng,
        );
        one.set_theta(0, 0.0);
        let mut turn = f32::INFINITY;
        for k in 1..=2000 {
            one.substep(0.01, None, o, p, &mut s);
            if wrap_angle(one.theta[0] - std::f32::consts::PI).abs() < 0.1 {
                turn = k as f32 * 0.01;
                break;
            }
        }
        let mean_speed = speed_sum / samples as f64 / p.v0 as f64;
        (finite, min_gap, mean_speed, max_speed / p.v0, saturated as f64 / samples as f64, max_omega, turn)
    }

    /// The public code's numerical guards, each switched off in turn (run with `--ignored
    /// --nocapture`; docs/model.md quotes the table).
    #[test]
    #[ignore = "a measurement that prints a table"]
    fn guards_measured() {
        for profile in ["paper", "legnav-sim"] {
            let (p0, g, o) = setup(profile);
            for target in [HeadingTarget::GoalForce, HeadingTarget::TotalForce] {
                let base = HsfmParams { heading_target: target, ..p0 };
                let variants = [
                    ("all guards", base),
                    ("no torque clip", HsfmParams { torque_limit: f32::INFINITY, ..base }),
                    ("no omega clip", HsfmParams { omega_limit: f32::INFINITY, ..base }),
                    ("no speed cap", HsfmParams { speed_limit: 0.0, ..base }),
                    ("no goal cutoff", HsfmParams { goal_force_cutoff: 0.0, ..base }),
                    (
                        "no torque/omega clip",
                        HsfmParams { torque_limit: f32::INFINITY, omega_limit: f32::INFINITY, ..base },
                    ),
                ];
                for (name, p) in variants {
                    let (finite, gap, speed, top, sat, max_omega, turn) = crowd_and_turn(&p, &g, &o);
                    println!(
                        "{profile:10} {target:?} {name:22} finite {finite} min gap {gap:.3} speed/v0 {speed:.3} \
                         max {top:.2} |ω| at limit {sat:.4} max |ω| {max_omega:.2} U-turn {turn:.2} s"
                    );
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
        crowd.push(
            Vec2::new(6.0, 6.0),
            0.0,
            &[Vec2::new(6.0, 11.0)],
            Behaviour::Static,
            Rect::default(),
            &g,
            &mut rng,
        );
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
        let robot = RobotAgent {
            from: Vec2::new(6.0, 6.0),
            to: Vec2::new(6.0, 6.0),
            velocity: Vec2::ZERO,
            radius: 0.2,
        };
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
