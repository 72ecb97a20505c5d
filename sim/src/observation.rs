//! Reading an observation row back into physical units.
//!
//! Classical planners (DWA, MPPI) and deployment code must see exactly what a learned policy
//! sees and nothing more, so they decode the policy's own observation instead of peeking at the
//! simulator state.

use crate::SimConfig;
use crate::geometry::Vec2;

/// The newest frame of one observation, in metres, radians and m/s, robot frame (x ahead, y left).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ObservationView {
    /// The current goal in the robot frame.
    pub goal: Vec2,
    pub goal_distance: f32,
    /// The velocity applied in the last step.
    pub v: f32,
    pub omega: f32,
    pub v_max: f32,
}

/// Relative angle of LiDAR ray `i` of `rays`: ray 0 looks backwards, ray `rays/2` ahead.
pub fn ray_angle(i: usize, rays: usize) -> f32 {
    -std::f32::consts::PI + i as f32 * std::f32::consts::TAU / rays as f32
}

/// Decodes `obs` (one row of `cfg`'s layout) and writes the newest scan's ranges in metres into
/// `ranges` (length `cfg.lidar.rays`). Ranges are only as exact as the normalisation allows:
/// anything at or beyond d_max reads as d_max, and a zeroed (pepper) ray reads as the robot radius.
pub fn decode(cfg: &SimConfig, obs: &[f32], ranges: &mut [f32]) -> ObservationView {
    let o = &cfg.observation;
    let (n, rays) = (o.frames, cfg.lidar.rays);
    assert_eq!(obs.len(), cfg.observation_len(), "observation row length");
    assert_eq!(ranges.len(), rays, "range buffer length");
    let pose = &obs[3 * (n - 1)..3 * n];
    let kin = &obs[3 * n..3 * n + 5];
    let v_max = kin[2] * o.vmax_span + o.vmax_offset;
    let span = cfg.lidar.range - cfg.robot.radius;
    for (d, inv) in ranges.iter_mut().zip(&obs[3 * n + 5 + (n - 1) * rays..]) {
        *d = cfg.lidar.range - inv * span;
    }
    ObservationView {
        goal: Vec2::new(pose[0], pose[1]) * o.distance_scale,
        goal_distance: kin[3] * o.distance_scale,
        v: kin[0] * v_max.max(1e-3),
        omega: kin[1] * cfg.robot.omega_max,
        v_max,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Env, SimModel};

    /// Stepping a real env and decoding its observation gives back the robot's state.
    #[test]
    fn decode_inverts_the_observation() {
        for profile in ["paper", "legnav-sim"] {
            let mut cfg = SimConfig::profile(profile).unwrap();
            cfg.lidar.noise = false;
            cfg.episode.vmax_override = Some([1.3, 1.3]);
            let model = SimModel::new(cfg).unwrap();
            let settings = model.settings_for(&["random"], 6.0).unwrap();
            let mut env = Env::new(model.clone(), 5, 0);
            let mut obs = vec![0.0; model.cfg.observation_len()];
            env.reset(&settings, &mut obs).unwrap();
            env.step([0.8, -0.4], &mut obs);
            let mut ranges = vec![0.0; model.cfg.lidar.rays];
            let view = decode(&model.cfg, &obs, &mut ranges);
            let r = env.robot();
            let close = |a: f32, b: f32| (a - b).abs() < 1e-4 * (1.0 + b.abs());
            assert!(close(view.v_max, 1.3) && close(view.v, 0.8) && close(view.omega, -0.4), "{view:?}");
            let world = env.goal() - Vec2::new(r.x, r.y);
            assert!(close(view.goal_distance, world.norm()));
            let (s, c) = r.theta.sin_cos();
            let ego = world.rotate_cs(c, -s);
            assert!(close(view.goal.x, ego.x) && close(view.goal.y, ego.y), "{view:?} vs {ego:?}");
            for (a, b) in ranges.iter().zip(env.ranges()) {
                assert!((a - b).abs() < 1e-4, "range {a} vs {b}");
            }
        }
    }

    #[test]
    fn ray_angles_by_hand() {
        assert_eq!(ray_angle(0, 216), -std::f32::consts::PI);
        assert!((ray_angle(108, 216)).abs() < 1e-6, "ray 108 looks ahead");
        assert!((ray_angle(54, 216) + std::f32::consts::FRAC_PI_2).abs() < 1e-6, "ray 54 looks right");
    }
}
