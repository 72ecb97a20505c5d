//! The Non-Slip Gait (NSG) model (paper §3.3): each foot is planted at its touchdown point for
//! the whole stance half-cycle and swings from that anchor toward a target that is recomputed
//! from the current body pose every step.
//!
//! Foot 0 is the left foot, foot 1 the right. For φ ∈ [0, 0.5) the left foot stands and the
//! right swings with progress φ̂ = 2φ; for φ ∈ [0.5, 1) the right stands and the left swings
//! with φ̂ = 2(φ − 0.5). The stored foot point is the model's reference point: the shoe centre
//! for [`SwingTarget::PaperReach`], the heel for [`SwingTarget::ConstantStride`].

use crate::config::{GaitConfig, MAX_PEDESTRIANS, PedestrianConfig, SwingTarget};
use crate::geometry::Vec2;

pub const LEFT: usize = 0;
pub const RIGHT: usize = 1;

/// The gait constants, resolved once from the configuration.
#[derive(Clone, Copy, Debug)]
pub struct GaitParams {
    pub f_max: f32,
    pub v_ref: f32,
    pub clip_lo: f32,
    pub clip_hi: f32,
    pub target: SwingTarget,
    pub leash: f32,
    pub freeze_speed: f32,
    pub heading_min_speed: f32,
    pub half_hip: f32,
    pub shoe_length: f32,
}

impl GaitParams {
    pub fn new(g: &GaitConfig, p: &PedestrianConfig) -> Self {
        Self {
            f_max: g.f_max,
            v_ref: g.v_ref,
            clip_lo: g.cadence_clip[0],
            clip_hi: g.cadence_clip[1],
            target: g.swing_target,
            leash: g.leash,
            freeze_speed: g.freeze_speed,
            heading_min_speed: g.heading_track_min_speed,
            half_hip: 0.5 * p.hip_width,
            shoe_length: p.shoe_length,
        }
    }

    /// Cadence c = f_max·clip(|v|/v_ref, lo, hi), in gait cycles per second.
    #[inline]
    pub fn cadence(&self, speed: f32) -> f32 {
        self.f_max * (speed / self.v_ref).clamp(self.clip_lo, self.clip_hi)
    }

    /// Lateral sign of a foot: the left foot sits at +l̂·w/2, the right at −l̂·w/2.
    #[inline]
    fn side(foot: usize) -> f32 {
        if foot == LEFT { 1.0 } else { -1.0 }
    }

    /// Where a swinging foot is heading, from the current body pose (paper eqs. 8–9 and ℓ(φ̂)).
    #[inline]
    fn target(&self, foot: usize, body: Vec2, fwd: Vec2, speed: f32, c: f32, swing: f32) -> Vec2 {
        let stride = speed / c;
        let reach = match self.target {
            SwingTarget::PaperReach => (0.75 - 0.5 * swing) * stride,
            SwingTarget::ConstantStride => 0.5 * stride - 0.5 * self.shoe_length,
        };
        body + fwd * reach + fwd.perp() * (Self::side(foot) * self.half_hip)
    }
}

/// Per-pedestrian foot state, structure of arrays over the pedestrian slots.
#[derive(Clone, Debug)]
pub struct Gait {
    pub phase: [f32; MAX_PEDESTRIANS],
    pub foot_x: [[f32; MAX_PEDESTRIANS]; 2],
    pub foot_y: [[f32; MAX_PEDESTRIANS]; 2],
    pub anchor_x: [[f32; MAX_PEDESTRIANS]; 2],
    pub anchor_y: [[f32; MAX_PEDESTRIANS]; 2],
    pub heading: [[f32; MAX_PEDESTRIANS]; 2],
}

impl Default for Gait {
    fn default() -> Self {
        let z = [0.0; MAX_PEDESTRIANS];
        Self { phase: z, foot_x: [z; 2], foot_y: [z; 2], anchor_x: [z; 2], anchor_y: [z; 2], heading: [z; 2] }
    }
}

impl Gait {
    /// Both feet planted at the hips, facing the body heading, at gait phase `phase`.
    pub fn reset(&mut self, i: usize, body: Vec2, theta: f32, phase: f32, p: &GaitParams) {
        let lat = Vec2::from_angle(theta).perp();
        self.phase[i] = phase;
        for foot in [LEFT, RIGHT] {
            let hip = body + lat * (GaitParams::side(foot) * p.half_hip);
            self.set_anchor(i, foot, hip);
            self.set_foot(i, foot, hip);
            self.heading[foot][i] = theta;
        }
    }

    #[inline]
    pub fn foot(&self, i: usize, foot: usize) -> Vec2 {
        Vec2::new(self.foot_x[foot][i], self.foot_y[foot][i])
    }
    #[inline]
    pub fn anchor(&self, i: usize, foot: usize) -> Vec2 {
        Vec2::new(self.anchor_x[foot][i], self.anchor_y[foot][i])
    }
    #[inline]
    fn set_foot(&mut self, i: usize, foot: usize, q: Vec2) {
        self.foot_x[foot][i] = q.x;
        self.foot_y[foot][i] = q.y;
    }
    #[inline]
    fn set_anchor(&mut self, i: usize, foot: usize, q: Vec2) {
        self.anchor_x[foot][i] = q.x;
        self.anchor_y[foot][i] = q.y;
    }

    /// True while `foot` is planted (left for φ < 0.5, right for φ ≥ 0.5).
    #[inline]
    pub fn in_stance(&self, i: usize, foot: usize) -> bool {
        (self.phase[i] < 0.5) == (foot == LEFT)
    }

    /// The heel point: the leg-disc centre seen by the LiDAR.
    #[inline]
    pub fn heel(&self, i: usize, foot: usize, p: &GaitParams) -> Vec2 {
        match p.target {
            SwingTarget::PaperReach => {
                self.foot(i, foot) - Vec2::from_angle(self.heading[foot][i]) * (0.5 * p.shoe_length)
            }
            SwingTarget::ConstantStride => self.foot(i, foot),
        }
    }

    /// The centre of the shoe rectangle used for contact.
    #[inline]
    pub fn shoe_centre(&self, i: usize, foot: usize, p: &GaitParams) -> Vec2 {
        match p.target {
            SwingTarget::PaperReach => self.foot(i, foot),
            SwingTarget::ConstantStride => {
                self.foot(i, foot) + Vec2::from_angle(self.heading[foot][i]) * (0.5 * p.shoe_length)
            }
        }
    }

    /// Advances pedestrian `i` by `dt`, given its body position, heading and world velocity
    /// at the end of the step.
    pub fn update(&mut self, i: usize, body: Vec2, theta: f32, vel: Vec2, dt: f32, p: &GaitParams) {
        let speed = vel.norm();
        if p.freeze_speed > 0.0 && speed <= p.freeze_speed {
            return;
        }
        let c = p.cadence(speed);
        let fwd = Vec2::from_angle(theta);
        let phi0 = self.phase[i];
        let mut phi1 = phi0 + c * dt;
        // Half-cycle crossings, in the order they happened: the right foot lands at φ = 0.5,
        // the left at φ = 1.
        if phi0 < 0.5 && phi1 >= 0.5 {
            self.touch_down(i, RIGHT, body, fwd, vel, speed, c, (phi1 - 0.5) / c, p);
        }
        if phi1 >= 1.0 {
            self.touch_down(i, LEFT, body, fwd, vel, speed, c, (phi1 - 1.0) / c, p);
            phi1 -= 1.0;
            if phi1 >= 0.5 {
                self.touch_down(i, RIGHT, body, fwd, vel, speed, c, (phi1 - 0.5) / c, p);
            }
        }
        self.phase[i] = phi1;
        if p.leash > 0.0 {
            for foot in [LEFT, RIGHT] {
                if (self.anchor(i, foot) - body).norm() > p.leash {
                    let hip = body + fwd.perp() * (GaitParams::side(foot) * p.half_hip);
                    self.set_anchor(i, foot, hip);
                }
            }
        }
        let (stance, swing, progress) =
            if phi1 < 0.5 { (LEFT, RIGHT, 2.0 * phi1) } else { (RIGHT, LEFT, 2.0 * (phi1 - 0.5)) };
        self.set_foot(i, stance, self.anchor(i, stance));
        let target = p.target(swing, body, fwd, speed, c, progress);
        let anchor = self.anchor(i, swing);
        self.set_foot(i, swing, anchor * (1.0 - progress) + target * progress);
        if p.heading_min_speed <= 0.0 || speed > p.heading_min_speed {
            self.heading[swing][i] = theta;
        }
    }

    /// Plants `foot`, which finished its swing `since` seconds ago.
    #[allow(clippy::too_many_arguments)]
    fn touch_down(
        &mut self,
        i: usize,
        foot: usize,
        body: Vec2,
        fwd: Vec2,
        vel: Vec2,
        speed: f32,
        c: f32,
        since: f32,
        p: &GaitParams,
    ) {
        let landing = match p.target {
            // The landing point is the target at φ̂ = 1, taken from where the body was at the
            // exact crossing instant, so strides do not depend on how Δt slices the cycle.
            SwingTarget::PaperReach => p.target(foot, body - vel * since, fwd, speed, c, 1.0),
            SwingTarget::ConstantStride => p.target(foot, body, fwd, speed, c, 1.0),
        };
        self.set_anchor(i, foot, landing);
        self.set_foot(i, foot, landing);
        // The heading is not touched: a landing foot keeps β(t−1), the value it tracked while
        // swinging (the paper's stance case of the β equation, as the public code does).
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SimConfig;

    fn params(profile: &str) -> GaitParams {
        let c = SimConfig::profile(profile).unwrap();
        GaitParams::new(&c.gait, &c.pedestrians)
    }

    /// Walks pedestrian 0 along +x at `speed` for `steps` steps of `dt`, recording touchdowns.
    fn walk(p: &GaitParams, speed: f32, dt: f32, steps: usize) -> (Gait, Vec<(usize, f32, Vec2)>) {
        let mut g = Gait::default();
        g.reset(0, Vec2::ZERO, 0.0, 0.1, p);
        let mut landings = Vec::new();
        for k in 1..=steps {
            let t = k as f32 * dt;
            let before = [g.in_stance(0, LEFT), g.in_stance(0, RIGHT)];
            let prev = [g.foot(0, LEFT), g.foot(0, RIGHT)];
            g.update(0, Vec2::new(speed * t, 0.0), 0.0, Vec2::new(speed, 0.0), dt, p);
            for foot in [LEFT, RIGHT] {
                if g.in_stance(0, foot) && before[foot] {
                    assert_eq!(g.foot(0, foot), prev[foot], "a stance foot must not move");
                }
                if g.in_stance(0, foot) && !before[foot] {
                    landings.push((foot, t, g.anchor(0, foot)));
                }
            }
        }
        (g, landings)
    }

    #[test]
    fn cadence_law_and_clipping() {
        let p = params("paper");
        assert!((p.cadence(1.0) - 3.5 * 0.4).abs() < 1e-6);
        assert!((p.cadence(0.2) - 3.5 * 0.3).abs() < 1e-6, "low clip 0.3");
        assert!((p.cadence(4.0) - 3.5).abs() < 1e-6, "high clip 1.0");
        assert!((p.cadence(0.0) - 1.05).abs() < 1e-6);
    }

    #[test]
    fn phase_advances_by_cadence_times_dt() {
        let p = params("paper");
        let mut g = Gait::default();
        g.reset(0, Vec2::ZERO, 0.0, 0.9, &p);
        g.update(0, Vec2::new(0.15, 0.0), 0.0, Vec2::new(1.0, 0.0), 0.15, &p);
        // 0.9 + 1.4·0.15 = 1.11 → 0.11 (mod 1).
        assert!((g.phase[0] - 0.11).abs() < 1e-5);
    }

    /// Over a straight constant-speed walk each foot advances exactly one stride s = |v|/c
    /// per cycle, and lands s/4 ahead of where the body is at the touchdown instant.
    #[test]
    fn strides_and_landing_points_paper() {
        let p = params("paper");
        for speed in [0.5f32, 1.0, 1.3] {
            let c = p.cadence(speed);
            let stride = speed / c;
            let (_, landings) = walk(&p, speed, 0.15, 400);
            for foot in [LEFT, RIGHT] {
                let xs: Vec<f32> = landings.iter().filter(|l| l.0 == foot).map(|l| l.2.x).collect();
                assert!(xs.len() > 20);
                for w in xs.windows(2) {
                    assert!(
                        (w[1] - w[0] - stride).abs() < 2e-3,
                        "speed {speed}: advance {} vs stride {stride}",
                        w[1] - w[0]
                    );
                }
                for &(f, _, q) in landings.iter().filter(|l| l.0 == foot) {
                    let lat = if f == LEFT { 0.15 } else { -0.15 };
                    assert!((q.y - lat).abs() < 1e-5, "feet sit half a hip width to the side");
                }
            }
            // Touchdown of the right foot happens when φ crosses 0.5: with φ(0) = 0.1 the n-th
            // crossing is at t_n = (0.4 + n)/c, when the body is at speed·t_n.
            let rights: Vec<f32> = landings.iter().filter(|l| l.0 == RIGHT).map(|l| l.2.x).collect();
            for (n, x) in rights.iter().enumerate() {
                let body = speed * (0.4 + n as f32) / c;
                assert!(
                    (x - body - stride / 4.0).abs() < 2e-3,
                    "lands s/4 ahead: {} vs {}",
                    x - body,
                    stride / 4.0
                );
            }
        }
    }

    #[test]
    fn swing_interpolates_from_anchor_to_moving_target() {
        let p = params("paper");
        let mut g = Gait::default();
        g.reset(0, Vec2::ZERO, 0.0, 0.0, &p);
        // φ: 0 → 0.21, the right foot swings with φ̂ = 0.42 from its hip anchor (0, −0.15).
        g.update(0, Vec2::new(0.15, 0.0), 0.0, Vec2::new(1.0, 0.0), 0.15, &p);
        let s = 1.0 / 1.4;
        let hat = 0.42f32;
        let target_x = 0.15 + (0.75 - 0.5 * hat) * s;
        let expected = 0.0 * (1.0 - hat) + target_x * hat;
        assert!((g.foot(0, RIGHT).x - expected).abs() < 1e-5);
        assert!((g.foot(0, RIGHT).y + 0.15).abs() < 1e-6);
        assert_eq!(g.foot(0, LEFT), Vec2::new(0.0, 0.15), "the left foot stands on its anchor");
    }

    /// Stance feet keep the heading they landed with; swinging feet follow the body. A foot
    /// that lands during a step keeps β(t−1), the heading it had before that step.
    #[test]
    fn foot_headings_frozen_in_stance_and_tracking_in_swing() {
        let p = params("paper");
        let mut g = Gait::default();
        g.reset(0, Vec2::ZERO, 0.0, 0.0, &p);
        let mut theta = 0.0f32;
        let mut pos = Vec2::ZERO;
        let mut landings = 0;
        for _ in 0..200 {
            let stance_before = [g.in_stance(0, LEFT), g.in_stance(0, RIGHT)];
            let heading_before = [g.heading[LEFT][0], g.heading[RIGHT][0]];
            theta += 0.05;
            let vel = Vec2::from_angle(theta);
            pos = pos + vel * 0.15;
            g.update(0, pos, theta, vel, 0.15, &p);
            for foot in [LEFT, RIGHT] {
                if g.in_stance(0, foot) {
                    assert_eq!(g.heading[foot][0], heading_before[foot]);
                    landings += usize::from(!stance_before[foot]);
                } else {
                    assert_eq!(g.heading[foot][0], theta);
                }
            }
        }
        assert!(landings > 20, "only {landings} touchdowns were checked");
    }

    #[test]
    fn heel_and_shoe_centre_are_half_a_shoe_apart() {
        for profile in ["paper", "legnav-sim"] {
            let p = params(profile);
            let mut g = Gait::default();
            g.reset(3, Vec2::new(2.0, 3.0), 0.7, 0.3, &p);
            let d = g.shoe_centre(3, LEFT, &p) - g.heel(3, LEFT, &p);
            assert!((d.norm() - 0.15).abs() < 1e-6);
            assert!((d.angle() - 0.7).abs() < 1e-5, "the shoe points along the foot heading");
        }
    }

    #[test]
    fn legnav_sim_variant_constant_stride_leash_and_freeze() {
        let p = params("legnav-sim");
        let speed = 1.0;
        let c = p.cadence(speed);
        let (g, landings) = walk(&p, speed, 0.15, 100);
        // Heels land at the target of the step that notices the crossing: body + |v|/(2c) − 0.15.
        for &(_, t, q) in &landings {
            assert!((q.x - (speed * t + 0.5 * speed / c - 0.15)).abs() < 1e-4);
        }
        // Freeze at or below 0.1 m/s: nothing changes.
        let mut frozen = g.clone();
        frozen.update(0, Vec2::new(20.0, 0.0), 0.0, Vec2::new(0.1, 0.0), 0.15, &p);
        assert_eq!(frozen.phase, g.phase);
        assert_eq!(frozen.foot_x, g.foot_x);
        // Leash: an anchor 0.6 m behind snaps to its hip point.
        let mut far = Gait::default();
        far.reset(0, Vec2::ZERO, 0.0, 0.1, &p);
        far.update(0, Vec2::new(5.0, 0.0), 0.0, Vec2::new(1.0, 0.0), 0.15, &p);
        assert!((far.anchor(0, LEFT) - Vec2::new(5.0, 0.16)).norm() < 1e-5);
    }
}
