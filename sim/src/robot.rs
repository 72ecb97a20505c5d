//! The differential-drive robot: exact unicycle arcs and action bounds.

use crate::geometry::wrap_angle;

/// The pose after driving at constant (v, ω) for `dt` along the exact arc (paper eqs. 2–4).
///
/// Written as Δx = v·Δt·sinc(ωΔt/2)·cos(θ + ωΔt/2), which equals (v/ω)[sin(θ+ωΔt) − sin θ]
/// and stays exact and continuous as ω → 0 (where the quotient form divides 0 by 0).
pub fn unicycle_step(x: f32, y: f32, theta: f32, v: f32, omega: f32, dt: f32) -> (f32, f32, f32) {
    let half = 0.5 * omega * dt;
    let sinc = if half.abs() < 1e-4 { 1.0 - half * half / 6.0 } else { half.sin() / half };
    let chord = v * dt * sinc;
    let (s, c) = (theta + half).sin_cos();
    (x + chord * c, y + chord * s, wrap_angle(theta + omega * dt))
}

/// Clips a commanded action to v ∈ [0, v_max], ω ∈ [−ω_max, ω_max]; NaN becomes 0.
pub fn clip_action(v: f32, omega: f32, v_max: f32, omega_max: f32) -> (f32, f32) {
    let v = if v.is_nan() { 0.0 } else { v.clamp(0.0, v_max) };
    let omega = if omega.is_nan() { 0.0 } else { omega.clamp(-omega_max, omega_max) };
    (v, omega)
}

/// A policy's action in [−1, 1]² as a command: v = (a₀ + 1)/2·v_max, ω = a₁·ω_max (clipped
/// first; NaN becomes 0).
pub fn command_from_normalised(a: [f32; 2], v_max: f32, omega_max: f32) -> [f32; 2] {
    let clip = |x: f32| if x.is_nan() { 0.0 } else { x.clamp(-1.0, 1.0) };
    [0.5 * (clip(a[0]) + 1.0) * v_max, clip(a[1]) * omega_max]
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::f32::consts::PI;

    #[test]
    fn normalised_actions_by_hand() {
        assert_eq!(command_from_normalised([0.0, 0.5], 1.2, 2.0), [0.6, 1.0]);
        assert_eq!(command_from_normalised([-3.0, f32::NAN], 1.2, 2.0), [0.0, 0.0]);
        assert_eq!(command_from_normalised([1.0, -1.0], 1.2, 2.0), [1.2, -2.0]);
    }

    #[test]
    fn quarter_circle_by_hand() {
        // v = 1, ω = π/2 for 1 s from the origin heading +x: a quarter of a circle of radius
        // 2/π, ending at (2/π, 2/π) heading +y.
        let (x, y, th) = unicycle_step(0.0, 0.0, 0.0, 1.0, PI / 2.0, 1.0);
        let r = 2.0 / PI;
        assert!((x - r).abs() < 1e-6 && (y - r).abs() < 1e-6 && (th - PI / 2.0).abs() < 1e-6);
    }

    #[test]
    fn straight_line_limit() {
        let (x, y, th) = unicycle_step(1.0, 2.0, PI / 6.0, 2.0, 0.0, 0.15);
        assert!((x - (1.0 + 0.3 * (PI / 6.0).cos())).abs() < 1e-6);
        assert!((y - (2.0 + 0.3 * (PI / 6.0).sin())).abs() < 1e-6);
        assert_eq!(th, PI / 6.0);
    }

    #[test]
    fn action_bounds() {
        assert_eq!(clip_action(3.0, -2.0, 1.5, 1.0), (1.5, -1.0));
        assert_eq!(clip_action(-1.0, 0.4, 1.5, 1.0), (0.0, 0.4));
        assert_eq!(clip_action(f32::NAN, f32::NAN, 1.5, 1.0), (0.0, 0.0));
    }

    proptest! {
        /// The sinc form agrees with the paper's quotient form wherever the latter is well
        /// conditioned, and the arc length equals v·Δt.
        #[test]
        fn matches_the_quotient_form(th in -3.1f32..3.1, v in 0f32..2.0, w in 0.05f32..1.0,
                sign in any::<bool>(), dt in 0.01f32..0.5) {
            let w = if sign { w } else { -w };
            let (x, y, _) = unicycle_step(0.0, 0.0, th, v, w, dt);
            let xq = v / w * ((th + w * dt).sin() - th.sin());
            let yq = v / w * (th.cos() - (th + w * dt).cos());
            prop_assert!((x - xq).abs() < 2e-5 && (y - yq).abs() < 2e-5);
            let chord = (x * x + y * y).sqrt();
            let expected = 2.0 * v / w.abs() * (0.5 * w.abs() * dt).sin();
            prop_assert!((chord - expected).abs() < 2e-5);
        }
    }
}
