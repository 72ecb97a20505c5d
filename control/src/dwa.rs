//! The Dynamic Window Approach (Fox, Burgard, Thrun 1997) on the newest LiDAR scan.
//!
//! Candidates (v, ω) are sampled inside the window the acceleration limits allow within one
//! control period, rolled out as constant-velocity arcs over the horizon against the scan's
//! points (the world is assumed static), rejected when any pose within the horizon comes within
//! the robot radius plus a margin of a point or when the robot could not brake before the first
//! contact along the arc, and scored by a weighted sum of normalised terms:
//! heading error at the end of the arc, progress (closest approach to the goal along the arc,
//! relative to what the fastest arc could make), the free arc length and speed. When every candidate collides the robot turns in place towards the goal.

use legnav_sim::SimConfig;
use legnav_sim::geometry::{Vec2, wrap_angle};
use legnav_sim::observation::ObservationView;
use serde::{Deserialize, Serialize};

use crate::{Controller, plan_rows, rotate_towards_goal, scan_points};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DwaConfig {
    pub v_samples: usize,
    pub omega_samples: usize,
    /// Rollout length in seconds, stepped at the control period.
    pub horizon_s: f32,
    /// The heading error is taken this far along the arc (a whole-horizon heading punishes every
    /// turn that goes around something).
    pub heading_horizon_s: f32,
    /// Acceleration limits that bound the window: |Δv| ≤ accel_v·Δt, |Δω| ≤ accel_omega·Δt.
    pub accel_v: f32,
    pub accel_omega: f32,
    /// Extra distance to keep from every scan point beyond the robot radius.
    pub safety_margin: f32,
    /// Free arc length (before the first contact) beyond which an arc counts as clear, in metres
    /// at v_max ≤ 1 m/s and proportionally longer above.
    pub clearance_cap: f32,
    /// How far ahead, in seconds, arcs are followed to measure their free length.
    pub lookahead_s: f32,
    /// Slower candidates are judged by the room ahead at this fraction of v_max.
    pub probe_speed: f32,
    /// Decisions in a row standing still short of the goal before the in-place recovery turn.
    pub stall_steps: u32,
    /// A gap counts as open when the scan is free this far, in metres.
    pub gap_range: f32,
    pub w_heading: f32,
    pub w_goal: f32,
    pub w_clearance: f32,
    pub w_speed: f32,
}

impl Default for DwaConfig {
    /// Tuned on the planner checks (empty room, a disc on the straight line) and looked at on the
    /// training scenarios; never on the test scenarios.
    fn default() -> Self {
        Self {
            v_samples: 9,
            omega_samples: 15,
            horizon_s: 2.0,
            heading_horizon_s: 0.6,
            accel_v: 2.5,
            accel_omega: 5.0,
            safety_margin: 0.15,
            clearance_cap: 2.0,
            lookahead_s: 4.0,
            probe_speed: 0.25,
            stall_steps: 3,
            gap_range: 1.5,
            w_heading: 0.4,
            w_goal: 1.0,
            w_clearance: 1.0,
            w_speed: 0.4,
        }
    }
}

pub struct Dwa {
    cfg: DwaConfig,
    sim: SimConfig,
    states: Vec<DwaState>,
}

/// Per-environment memory: the scan points and the stuck / recovery bookkeeping.
#[derive(Clone, Debug, Default)]
pub struct DwaState {
    points: Vec<Vec2>,
    stalled_steps: u32,
    /// Remaining steps of an in-place turn and its direction (±1).
    recovery: Option<(u32, f32)>,
}

impl Dwa {
    pub fn new(cfg: DwaConfig, sim: &SimConfig) -> Self {
        Self { cfg, sim: sim.clone(), states: Vec::new() }
    }
}

impl Controller for Dwa {
    fn begin(&mut self, episodes: &[u64], _: u64) {
        self.states = vec![DwaState::default(); episodes.len()];
    }
    fn act(&mut self, obs: &[f32], active: &[bool], out: &mut [[f32; 2]]) {
        let (c, sim) = (&self.cfg, &self.sim);
        plan_rows(sim, obs, active, &mut self.states, out, |state, view, ranges| {
            step(c, sim, view, ranges, state)
        });
    }
}

/// One decision with the recovery behaviour deployed DWA stacks add (Nav2's spin recovery):
/// after `stall_steps` decisions in a row that stand still short of the goal, the robot turns in
/// place towards the open gap in the scan nearest to the goal direction, then DWA resumes.
fn step(
    c: &DwaConfig,
    sim: &SimConfig,
    view: &ObservationView,
    ranges: &[f32],
    s: &mut DwaState,
) -> [f32; 2] {
    let w_max = sim.robot.omega_max;
    if let Some((left, sign)) = s.recovery {
        s.recovery = (left > 1).then_some((left - 1, sign));
        return [0.0, sign * w_max];
    }
    let cmd = plan(c, sim, view, ranges, &mut s.points);
    let stalled = cmd[0] <= 0.02 * view.v_max && view.goal_distance > sim.goal_radius;
    s.stalled_steps = if stalled { s.stalled_steps + 1 } else { 0 };
    if s.stalled_steps >= c.stall_steps {
        s.stalled_steps = 0;
        if let Some(turn) = open_gap(sim, view, ranges, c.gap_range) {
            let steps = (turn.abs() / (w_max * sim.dt)).ceil().max(1.0) as u32;
            s.recovery = (steps > 1).then_some((steps - 1, turn.signum()));
            return [0.0, turn.signum() * w_max];
        }
    }
    cmd
}

/// The turn (relative angle) to the ray nearest the goal direction whose neighbourhood, wide
/// enough for the robot at `clear` metres, is free out to `clear`.
fn open_gap(sim: &SimConfig, view: &ObservationView, ranges: &[f32], clear: f32) -> Option<f32> {
    let n = ranges.len();
    let half = ((sim.robot.radius + 0.1) / clear).atan();
    let span = ((half / (std::f32::consts::TAU / n as f32)).ceil() as usize).max(1);
    let goal = view.goal.angle();
    (0..n)
        .filter(|&i| (0..=2 * span).all(|k| ranges[(i + n + k - span) % n] >= clear))
        .map(|i| legnav_sim::observation::ray_angle(i, n))
        .filter(|a| a.abs() > 0.2)
        .min_by(|a, b| wrap_angle(a - goal).abs().total_cmp(&wrap_angle(b - goal).abs()))
}

/// One DWA decision.
pub fn plan(
    c: &DwaConfig,
    sim: &SimConfig,
    view: &ObservationView,
    ranges: &[f32],
    points: &mut Vec<Vec2>,
) -> [f32; 2] {
    let dt = sim.dt;
    let steps = ((c.horizon_s / dt).round() as usize).max(1);
    let lookahead = ((c.lookahead_s / dt).round() as usize).max(steps);
    let heading_steps = ((c.heading_horizon_s / dt).round() as usize).clamp(1, steps);
    let w_max = sim.robot.omega_max;
    let v_lo = (view.v - c.accel_v * dt).max(0.0);
    let v_hi = (view.v + c.accel_v * dt).min(view.v_max);
    let w_lo = (view.omega - c.accel_omega * dt).max(-w_max);
    let w_hi = (view.omega + c.accel_omega * dt).min(w_max);
    // A fast robot must veer earlier: the cap grows with v_max beyond 1 m/s.
    let cap = c.clearance_cap * view.v_max.max(1.0);
    let reach = v_hi * c.lookahead_s.max(c.horizon_s) + sim.robot.radius + cap;
    scan_points(sim, ranges, reach, points);
    let collide = sim.robot.radius + c.safety_margin;
    let d_now = view.goal_distance;
    // Progress is measured against what the fastest arc could make, so that it stays salient
    // far from the goal (normalising by the goal distance makes standing still look cheap).
    let best_progress = (view.v_max * c.horizon_s).max(1e-3);
    let lin = |lo: f32, hi: f32, n: usize, k: usize| {
        if n <= 1 { hi } else { lo + (hi - lo) * k as f32 / (n - 1) as f32 }
    };
    // Distance travelled along the arc (v, ω) before the first contact (the original DWA's
    // dist(v, ω)), capped at `clearance_cap`; ∞ for a robot that does not move.
    let free_length = |v: f32, w: f32| -> f32 {
        if v <= 0.0 {
            return f32::INFINITY;
        }
        let (mut x, mut y, mut th) = (0.0f32, 0.0f32, 0.0f32);
        for k in 0..lookahead {
            if v * dt * k as f32 >= cap {
                break;
            }
            (x, y, th) = legnav_sim::robot::unicycle_step(x, y, th, v, w, dt);
            let p = Vec2::new(x, y);
            if points.iter().any(|q| (*q - p).norm_sq() < collide * collide) {
                return v * dt * k as f32;
            }
        }
        cap
    };
    let probe = c.probe_speed * view.v_max;
    let mut best: Option<(f32, [f32; 2])> = None;
    for iv in 0..c.v_samples {
        let v = lin(v_lo, v_hi, c.v_samples, iv);
        for iw in 0..c.omega_samples {
            let w = lin(w_lo, w_hi, c.omega_samples, iw);
            let free = free_length(v, w);
            // Admissible: after this period's motion the robot can still brake to a stop before
            // the first contact along the arc.
            if free < v * dt || v * v > 2.0 * c.accel_v * (free - v * dt) {
                continue;
            }
            let (mut x, mut y, mut th) = (0.0f32, 0.0f32, 0.0f32);
            let mut closest_goal = d_now;
            let mut heading = 0.0;
            for k in 0..steps {
                (x, y, th) = legnav_sim::robot::unicycle_step(x, y, th, v, w, dt);
                closest_goal = closest_goal.min((view.goal - Vec2::new(x, y)).norm());
                if k + 1 == heading_steps {
                    heading =
                        wrap_angle((view.goal - Vec2::new(x, y)).angle() - th).abs() / std::f32::consts::PI;
                }
            }
            // A slow or stopped candidate is judged by the room ahead along its arc at the probe
            // speed, so that standing still facing an obstacle is not free.
            let room = if v < probe { free_length(probe, w) } else { free };
            let cost = c.w_heading * heading
                + c.w_goal * (1.0 - (d_now - closest_goal) / best_progress)
                + c.w_clearance * (1.0 - room.min(cap) / cap)
                + c.w_speed * (1.0 - v / view.v_max.max(1e-3));
            if best.is_none_or(|(b, _)| cost < b) {
                best = Some((cost, [v, w]));
            }
        }
    }
    best.map_or_else(|| rotate_towards_goal(view, w_max), |(_, cmd)| cmd)
}
