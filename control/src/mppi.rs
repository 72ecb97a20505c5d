//! Model Predictive Path Integral control (Williams et al. 2017) on the newest LiDAR scan.
//!
//! K control sequences are sampled around the warm-started mean (Gaussian noise on v and ω,
//! clamped to the robot's limits), rolled out through the unicycle model against the scan's
//! points (static world), and costed per step by goal distance, an inflation-style obstacle
//! cost with a lethal contact cost, a small speed incentive and a smoothness cost, plus a terminal
//! goal cost. The new mean is the exp(−(S − S_min)/λ)-weighted average of the sampled sequences;
//! its first command is applied and the sequence shifted. Two samples are never perturbed: the
//! previous mean and standing still. When every sample hits something the robot turns in place
//! towards the goal and the mean is reset.

use legnav_sim::SimConfig;
use legnav_sim::geometry::Vec2;
use legnav_sim::observation::ObservationView;
use rand::RngExt;
use rand_distr::StandardNormal;
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};

use crate::{Controller, episode_rng, plan_rows, rotate_towards_goal, scan_points};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MppiConfig {
    pub samples: usize,
    /// Horizon in control periods.
    pub horizon_steps: usize,
    /// λ of the softmax over sample costs.
    pub temperature: f32,
    /// Standard deviations of the exploration noise on v (as a fraction of v_max) and ω (rad/s).
    pub sigma_v: f32,
    pub sigma_omega: f32,
    pub safety_margin: f32,
    /// Obstacle cost (1 − gap/inflation)² for gaps below `inflation`, in metres.
    pub inflation: f32,
    pub w_goal: f32,
    pub w_terminal: f32,
    pub w_obstacle: f32,
    pub w_speed: f32,
    pub w_smooth: f32,
    /// Added once per step spent in contact; the rest of that rollout is cut.
    pub collision_cost: f32,
}

impl Default for MppiConfig {
    /// Tuned on the planner checks (empty room, a disc on the straight line) and looked at on the
    /// training scenarios; never on the test scenarios.
    fn default() -> Self {
        Self {
            samples: 256,
            horizon_steps: 15,
            temperature: 0.3,
            sigma_v: 0.5,
            sigma_omega: 0.6,
            safety_margin: 0.15,
            inflation: 0.5,
            w_goal: 1.0,
            w_terminal: 4.0,
            w_obstacle: 1.5,
            w_speed: 0.2,
            w_smooth: 0.05,
            collision_cost: 1000.0,
        }
    }
}

/// Per-environment state: the warm-started mean sequence and the noise generator.
pub struct MppiState {
    mean: Vec<[f32; 2]>,
    rng: Pcg64Mcg,
    points: Vec<Vec2>,
    samples: Vec<[f32; 2]>,
    costs: Vec<f32>,
    weighted: Vec<[f64; 2]>,
}

pub struct Mppi {
    cfg: MppiConfig,
    sim: SimConfig,
    states: Vec<MppiState>,
}

impl Mppi {
    pub fn new(cfg: MppiConfig, sim: &SimConfig) -> Self {
        Self { cfg, sim: sim.clone(), states: Vec::new() }
    }
}

impl Controller for Mppi {
    fn begin(&mut self, episodes: &[u64], seed: u64) {
        let (h, k) = (self.cfg.horizon_steps.max(1), self.cfg.samples.max(2));
        self.states = episodes
            .iter()
            .map(|&e| MppiState {
                mean: vec![[0.0; 2]; h],
                rng: episode_rng(seed, e),
                points: Vec::new(),
                samples: vec![[0.0; 2]; k * h],
                costs: vec![0.0; k],
                weighted: vec![[0.0; 2]; h],
            })
            .collect();
    }
    fn act(&mut self, obs: &[f32], active: &[bool], out: &mut [[f32; 2]]) {
        let (c, sim) = (&self.cfg, &self.sim);
        plan_rows(sim, obs, active, &mut self.states, out, |state, view, ranges| {
            plan(c, sim, view, ranges, state)
        });
    }
}

fn plan(
    c: &MppiConfig,
    sim: &SimConfig,
    view: &ObservationView,
    ranges: &[f32],
    s: &mut MppiState,
) -> [f32; 2] {
    let (h, k) = (c.horizon_steps.max(1), c.samples.max(2));
    let (dt, w_max, v_max) = (sim.dt, sim.robot.omega_max, view.v_max);
    let r = sim.robot.radius;
    scan_points(sim, ranges, v_max * h as f32 * dt + r + c.inflation, &mut s.points);
    let d_scale = view.goal_distance.max(1.0);
    for j in 0..k {
        for t in 0..h {
            let u = &mut s.samples[j * h + t];
            *u = match j {
                0 => s.mean[t],
                1 => [0.0, 0.0],
                _ => {
                    let nv: f32 = s.rng.sample(StandardNormal);
                    let nw: f32 = s.rng.sample(StandardNormal);
                    [
                        (s.mean[t][0] + c.sigma_v * v_max * nv).clamp(0.0, v_max),
                        (s.mean[t][1] + c.sigma_omega * nw).clamp(-w_max, w_max),
                    ]
                }
            };
        }
        let seq = &s.samples[j * h..(j + 1) * h];
        let (mut x, mut y, mut th) = (0.0f32, 0.0f32, 0.0f32);
        let mut prev = [view.v, view.omega];
        let mut cost = 0.0;
        for (t, u) in seq.iter().enumerate() {
            (x, y, th) = legnav_sim::robot::unicycle_step(x, y, th, u[0], u[1], dt);
            let p = Vec2::new(x, y);
            let nearest = s.points.iter().map(|q| (*q - p).norm_sq()).fold(f32::INFINITY, f32::min).sqrt();
            let gap = nearest - r;
            if gap < c.safety_margin {
                // Contact: lethal, scaled by how early it comes so later hits rank better.
                cost += c.collision_cost * (h - t) as f32;
                break;
            }
            if gap < c.inflation {
                cost += c.w_obstacle * (1.0 - gap / c.inflation).powi(2);
            }
            cost += c.w_goal * (view.goal - p).norm() / d_scale;
            cost += c.w_speed * (1.0 - u[0] / v_max.max(1e-3));
            let (dv, dw) = ((u[0] - prev[0]) / v_max.max(1e-3), (u[1] - prev[1]) / w_max);
            cost += c.w_smooth * (dv * dv + dw * dw);
            prev = *u;
            if t + 1 == h {
                cost += c.w_terminal * (view.goal - p).norm() / d_scale;
            }
        }
        s.costs[j] = cost;
    }
    let best = s.costs.iter().copied().fold(f32::INFINITY, f32::min);
    if best >= c.collision_cost {
        s.mean.iter_mut().for_each(|u| *u = [0.0, 0.0]);
        return rotate_towards_goal(view, w_max);
    }
    let mut total = 0.0f64;
    let mean = &mut s.weighted;
    mean.iter_mut().for_each(|m| *m = [0.0; 2]);
    for j in 0..k {
        let w = (-((s.costs[j] - best) / c.temperature) as f64).exp();
        total += w;
        for (m, u) in mean.iter_mut().zip(&s.samples[j * h..(j + 1) * h]) {
            m[0] += w * u[0] as f64;
            m[1] += w * u[1] as f64;
        }
    }
    for (dst, m) in s.mean.iter_mut().zip(mean.iter()) {
        *dst = [(m[0] / total) as f32, (m[1] / total) as f32];
    }
    let command = s.mean[0];
    // Shift for the warm start; the last command is repeated.
    s.mean.rotate_left(1);
    if h >= 2 {
        s.mean[h - 1] = s.mean[h - 2];
    }
    command
}
