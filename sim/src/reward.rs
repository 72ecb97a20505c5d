//! Reward terms (paper §4.3 and the public code's variant), terminal events and the
//! active/passive classification of pedestrian contacts.

use serde::Serialize;

use crate::config::{CollisionConfig, RewardConfig, TerminalMode, YieldModel};

/// Every reward term of one step, by name. `total` is what the learner receives.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct RewardParts {
    pub progress: f32,
    pub step: f32,
    pub smooth: f32,
    pub speed: f32,
    pub heading: f32,
    pub comfort: f32,
    #[serde(rename = "yield")]
    pub yield_: f32,
    pub rotation: f32,
    pub spin: f32,
    pub terminal: f32,
    pub total: f32,
}

impl RewardParts {
    /// Adds `other` term by term (episode totals).
    pub fn accumulate(&mut self, other: &RewardParts) {
        self.progress += other.progress;
        self.step += other.step;
        self.smooth += other.smooth;
        self.speed += other.speed;
        self.heading += other.heading;
        self.comfort += other.comfort;
        self.yield_ += other.yield_;
        self.rotation += other.rotation;
        self.spin += other.spin;
        self.terminal += other.terminal;
        self.total += other.total;
    }

    pub fn dense_sum(&self) -> f32 {
        self.progress
            + self.step
            + self.smooth
            + self.speed
            + self.heading
            + self.comfort
            + self.yield_
            + self.rotation
            + self.spin
    }
}

/// A pedestrian as the reward sees it: body-centre distance and bearing from the robot
/// heading (radians, in (−π, π]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PedView {
    pub distance: f32,
    pub bearing: f32,
}

/// Post-step quantities the dense reward depends on.
#[derive(Clone, Copy, Debug)]
pub struct RewardInputs<'a> {
    pub goal_distance_before: f32,
    pub goal_distance: f32,
    /// ρ: goal direction relative to the robot heading.
    pub goal_bearing: f32,
    pub v: f32,
    pub omega: f32,
    pub omega_before: f32,
    pub v_max: f32,
    pub peds: &'a [PedView],
}

/// Whether a pedestrian is inside the frontal zone of `radius` and ±`half_angle_deg`.
pub fn in_frontal_zone(p: &PedView, radius: f32, half_angle_deg: f32) -> bool {
    p.distance < radius && p.bearing.abs() < half_angle_deg.to_radians()
}

/// The dense reward terms and whether the yield zone is occupied.
pub fn dense_reward(cfg: &RewardConfig, x: &RewardInputs<'_>) -> (RewardParts, bool) {
    let speed_ratio = x.v / x.v_max.max(1e-3);
    let d_omega = x.omega - x.omega_before;
    let smooth = match cfg.smooth_exponent {
        1 => d_omega.abs(),
        _ => d_omega * d_omega,
    };
    let y = &cfg.yield_term;
    let in_zone = |p: &PedView| in_frontal_zone(p, y.radius, y.half_angle_deg);
    let nearest_in_zone =
        x.peds.iter().filter(|p| in_zone(p)).map(|p| p.distance).fold(f32::INFINITY, f32::min);
    let occupied = nearest_in_zone.is_finite();
    let yield_ = match y.model {
        YieldModel::Urgency if occupied => {
            let urgency = (y.radius - nearest_in_zone) / y.radius;
            if x.v <= y.v_stop { y.coef * urgency } else { -y.coef * urgency * x.v }
        }
        YieldModel::Urgency => 0.0,
        YieldModel::Quadratic => {
            let worst = x
                .peds
                .iter()
                .filter(|p| in_zone(p))
                .map(|p| (1.0 - p.distance / y.radius).max(0.0).powi(2))
                .fold(0.0, f32::max);
            -y.coef * x.v * worst
        }
    };
    let comfort_sum: f32 = x.peds.iter().map(|p| (1.0 - p.distance / cfg.comfort_distance).max(0.0)).sum();
    let parts = RewardParts {
        progress: cfg.progress * (x.goal_distance_before - x.goal_distance),
        step: -cfg.step,
        smooth: -cfg.smooth * smooth,
        speed: if occupied { 0.0 } else { cfg.speed * speed_ratio },
        heading: cfg.heading * x.goal_bearing.cos().max(0.0) * speed_ratio,
        comfort: -cfg.comfort * comfort_sum * (1.0 + speed_ratio),
        yield_,
        rotation: -cfg.rotation * x.omega * x.omega,
        spin: if x.v < cfg.spin_speed { -cfg.spin * x.omega * x.omega } else { 0.0 },
        terminal: 0.0,
        total: 0.0,
    };
    (parts, occupied)
}

/// How an episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Outcome {
    Goal,
    Obstacle,
    Wall,
    ActiveCollision,
    PassiveCollision,
    Timeout,
}

impl Outcome {
    pub const ALL: [Outcome; 6] = [
        Outcome::Goal,
        Outcome::Obstacle,
        Outcome::Wall,
        Outcome::ActiveCollision,
        Outcome::PassiveCollision,
        Outcome::Timeout,
    ];
    pub fn name(self) -> &'static str {
        match self {
            Outcome::Goal => "goal",
            Outcome::Obstacle => "obstacle",
            Outcome::Wall => "wall",
            Outcome::ActiveCollision => "active-collision",
            Outcome::PassiveCollision => "passive-collision",
            Outcome::Timeout => "timeout",
        }
    }
    /// Termination (no bootstrap) versus truncation (bootstrap from the final observation).
    pub fn is_truncation(self) -> bool {
        self == Outcome::Timeout
    }
}

/// The events of one step; several can happen at once.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct Events {
    pub goal: bool,
    /// An intermediate waypoint of the robot's chain was reached.
    pub waypoint: bool,
    pub obstacle: bool,
    pub wall: bool,
    pub active: bool,
    pub passive: bool,
    pub timeout: bool,
}

impl Events {
    /// The episode outcome by priority: goal, obstacle, wall, active, passive, timeout.
    pub fn outcome(&self) -> Option<Outcome> {
        if self.goal {
            Some(Outcome::Goal)
        } else if self.obstacle {
            Some(Outcome::Obstacle)
        } else if self.wall {
            Some(Outcome::Wall)
        } else if self.active {
            Some(Outcome::ActiveCollision)
        } else if self.passive {
            Some(Outcome::PassiveCollision)
        } else if self.timeout {
            Some(Outcome::Timeout)
        } else {
            None
        }
    }

    /// Names of the events that happened, for traces.
    pub fn names(&self) -> impl Iterator<Item = &'static str> {
        [
            (self.goal, "goal"),
            (self.waypoint, "waypoint"),
            (self.obstacle, "obstacle"),
            (self.wall, "wall"),
            (self.active, "active-collision"),
            (self.passive, "passive-collision"),
            (self.timeout, "timeout"),
        ]
        .into_iter()
        .filter_map(|(on, name)| on.then_some(name))
    }
}

/// Fills in `terminal` and `total` for the step's outcome.
pub fn finish(cfg: &RewardConfig, parts: &mut RewardParts, outcome: Option<Outcome>) {
    let t = &cfg.terminal;
    parts.terminal = match outcome {
        None => 0.0,
        Some(Outcome::Goal) => t.goal,
        Some(Outcome::Obstacle) => t.obstacle,
        Some(Outcome::Wall) => t.wall,
        Some(Outcome::ActiveCollision) => t.active,
        Some(Outcome::PassiveCollision) => t.passive,
        Some(Outcome::Timeout) => t.timeout,
    };
    parts.total = match (outcome, cfg.terminal_mode) {
        (None, _) => parts.dense_sum(),
        (Some(_), TerminalMode::Replace) => parts.terminal,
        (Some(_), TerminalMode::Add) => parts.dense_sum() + parts.terminal,
    };
}

/// Whether a contact with a pedestrian at `distance`/`bearing` is the robot's fault: the robot
/// was moving and the pedestrian was in its frontal zone.
pub fn is_active_contact(cfg: &CollisionConfig, v: f32, distance: f32, bearing: f32) -> bool {
    let moving =
        if cfg.active_speed_inclusive { v >= cfg.active_min_speed } else { v > cfg.active_min_speed };
    moving && distance < cfg.active_radius && bearing.abs() < cfg.active_half_angle_deg.to_radians()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SimConfig;

    fn cfg(profile: &str) -> SimConfig {
        SimConfig::profile(profile).unwrap()
    }

    fn inputs(peds: &[PedView]) -> RewardInputs<'_> {
        RewardInputs {
            goal_distance_before: 5.0,
            goal_distance: 4.8,
            goal_bearing: 0.5,
            v: 1.0,
            omega: 0.4,
            omega_before: -0.2,
            v_max: 2.0,
            peds,
        }
    }

    fn close(a: f32, b: f32) -> bool {
        (a - b).abs() < 1e-5
    }

    #[test]
    fn paper_dense_terms_by_hand() {
        let c = cfg("paper");
        let (r, occupied) = dense_reward(&c.reward, &inputs(&[]));
        assert!(!occupied);
        assert!(close(r.progress, 0.2), "1.0·(5 − 4.8)");
        assert!(close(r.step, -0.02));
        assert!(close(r.smooth, -0.3), "−0.5·|0.4 − (−0.2)|");
        assert!(close(r.speed, 0.01), "0.02·1/2");
        assert!(close(r.heading, 0.005 * 0.5f32.cos() * 0.5));
        assert_eq!((r.comfort, r.yield_, r.rotation, r.spin), (0.0, 0.0, 0.0, 0.0));
    }

    #[test]
    fn paper_comfort_and_yield_by_hand() {
        let c = cfg("paper");
        // One pedestrian 0.3 m ahead (in the zone, inside comfort), one 1.0 m at 80° (outside
        // the ±45° zone, outside comfort), one 0.4 m behind (inside comfort only).
        let peds = [
            PedView { distance: 0.3, bearing: 0.1 },
            PedView { distance: 1.0, bearing: 80f32.to_radians() },
            PedView { distance: 0.4, bearing: 3.0 },
        ];
        let (r, occupied) = dense_reward(&c.reward, &inputs(&peds));
        assert!(occupied);
        // Σ max(0, 1 − d/0.5) = 0.4 + 0 + 0.2 = 0.6; ×(1 + 0.5) ×0.15 = 0.135.
        assert!(close(r.comfort, -0.135), "{}", r.comfort);
        // u = (1.5 − 0.3)/1.5 = 0.8; moving at v = 1 > v_stop: −0.1·0.8·1.
        assert!(close(r.yield_, -0.08), "{}", r.yield_);
        assert_eq!(r.speed, 0.0, "the speed reward is suppressed while the zone is occupied");
        // Stopped (v = 0.05 ≤ v_stop): +0.1·u.
        let slow = RewardInputs { v: 0.05, ..inputs(&peds) };
        let (r, _) = dense_reward(&c.reward, &slow);
        assert!(close(r.yield_, 0.08), "{}", r.yield_);
    }

    #[test]
    fn legnav_sim_dense_terms_by_hand() {
        let c = cfg("legnav-sim");
        let peds = [PedView { distance: 0.9, bearing: 1.2 }, PedView { distance: 1.2, bearing: -0.3 }];
        let (r, _) = dense_reward(&c.reward, &inputs(&peds));
        assert!(close(r.progress, 0.4), "2.0·0.2");
        assert!(close(r.step, -0.075));
        assert!(close(r.smooth, -0.08 * 0.36), "−0.08·0.6²");
        assert!(close(r.rotation, -0.03 * 0.16));
        assert_eq!(r.spin, 0.0, "v = 1 ≥ 0.1");
        // max over the ±90° cone: (1 − 0.9/1.8)² = 0.25 and (1 − 1.2/1.8)² = 0.111: −10·1·0.25.
        assert!(close(r.yield_, -2.5), "{}", r.yield_);
        assert_eq!((r.speed, r.heading, r.comfort), (0.0, 0.0, 0.0));
        let (r, _) = dense_reward(&c.reward, &RewardInputs { v: 0.05, ..inputs(&peds) });
        assert!(close(r.spin, -0.5 * 0.16), "spinning in place below 0.1 m/s");
    }

    #[test]
    fn terminal_values_and_priority_both_profiles() {
        for (profile, goal) in [("paper", 20.0), ("legnav-sim", 30.0)] {
            let c = cfg(profile);
            let expect = [
                (
                    Events { goal: true, obstacle: true, active: true, ..Default::default() },
                    Outcome::Goal,
                    goal,
                ),
                (
                    Events { obstacle: true, wall: true, active: true, ..Default::default() },
                    Outcome::Obstacle,
                    -30.0,
                ),
                (
                    Events { wall: true, active: true, passive: true, ..Default::default() },
                    Outcome::Wall,
                    -30.0,
                ),
                (
                    Events { active: true, passive: true, timeout: true, ..Default::default() },
                    Outcome::ActiveCollision,
                    -50.0,
                ),
                (
                    Events { passive: true, timeout: true, ..Default::default() },
                    Outcome::PassiveCollision,
                    -3.5,
                ),
                (Events { timeout: true, ..Default::default() }, Outcome::Timeout, -9.0),
            ];
            for (events, outcome, value) in expect {
                assert_eq!(events.outcome(), Some(outcome));
                let (mut parts, _) = dense_reward(&c.reward, &inputs(&[]));
                finish(&c.reward, &mut parts, events.outcome());
                assert_eq!(parts.terminal, value);
                assert_eq!(parts.total, value, "{profile}: the terminal value replaces the dense reward");
            }
            let (mut parts, _) = dense_reward(&c.reward, &inputs(&[]));
            finish(&c.reward, &mut parts, None);
            assert!(close(parts.total, parts.dense_sum()));
            assert!(Outcome::Timeout.is_truncation() && !Outcome::Goal.is_truncation());
        }
        let mut c = cfg("paper");
        c.reward.terminal_mode = TerminalMode::Add;
        let (mut parts, _) = dense_reward(&c.reward, &inputs(&[]));
        finish(&c.reward, &mut parts, Some(Outcome::Goal));
        assert!(close(parts.total, 20.0 + parts.dense_sum()));
    }

    #[test]
    fn active_versus_passive() {
        let paper = cfg("paper").collision;
        let code = cfg("legnav-sim").collision;
        // Moving, pedestrian 1 m ahead: active in both.
        assert!(is_active_contact(&paper, 0.5, 1.0, 0.2) && is_active_contact(&code, 0.5, 1.0, 0.2));
        // At 60°: outside the paper's ±45° zone, inside the code's ±90° cone.
        let b = 60f32.to_radians();
        assert!(!is_active_contact(&paper, 0.5, 1.0, b) && is_active_contact(&code, 0.5, 1.0, b));
        // Robot nearly stopped: passive in both; exactly at 0.1 only the code's ≥ counts.
        assert!(!is_active_contact(&paper, 0.05, 0.5, 0.0) && !is_active_contact(&code, 0.05, 0.5, 0.0));
        assert!(!is_active_contact(&paper, 0.1, 0.5, 0.0) && is_active_contact(&code, 0.1, 0.5, 0.0));
        // From behind or beyond 1.5 m: passive.
        assert!(!is_active_contact(&paper, 1.0, 0.5, 3.0) && !is_active_contact(&code, 1.0, 0.5, 3.0));
        assert!(!is_active_contact(&paper, 1.0, 1.6, 0.0) && !is_active_contact(&code, 1.0, 1.6, 0.0));
    }
}
