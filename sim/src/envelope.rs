//! The ranges the simulator writes its values in, so that whoever receives them (the learner,
//! from actors it does not control) can refuse what the simulator cannot have produced: a
//! reward of 3·10³⁸ is finite, and it still turns the critic's loss infinite.
//!
//! Tight where the value is clipped or normalised (scans, speeds, angles, actions); an envelope
//! where it depends on a scene: rooms are at most [`MAX_ROOM_SIDE`] a side and every placement
//! lies inside its room, so no goal is farther than the room's diagonal, and no speed limit is
//! above [`MAX_SPEED_LIMIT`] (scenario files and configs beyond either are refused at load).
//! Every bound carries a small slack for rounding (chunks may travel as f16).

use crate::SimConfig;
use crate::config::{MAX_PEDESTRIANS, MAX_ROOM_SIDE, MAX_SPEED_LIMIT, YieldModel};
use crate::observation::ObservationScale;

/// Relative and absolute slack on every bound (f16 keeps 11 significant bits: 5e-4).
const SLACK: f32 = 2e-3;

fn widen([lo, hi]: [f32; 2]) -> [f32; 2] {
    [lo - SLACK * (1.0 + lo.abs()), hi + SLACK * (1.0 + hi.abs())]
}

/// For each value of an observation row of `cfg`, the closed range it lies in.
pub fn observation_ranges(cfg: &SimConfig) -> Vec<[f32; 2]> {
    let s = ObservationScale::of(cfg);
    let unit = [-1.0, 1.0];
    let goal = MAX_ROOM_SIDE * std::f32::consts::SQRT_2 / s.distance_scale;
    let mut ranges = Vec::with_capacity(s.observation_len());
    for _ in 0..s.frames {
        // p: the goal in the robot frame over the distance scale, an angle over π.
        ranges.extend([[-goal, goal], [-goal, goal], unit]);
    }
    // k: v/v_max (v is clipped to [0, v_max]), ω/ω_max, the normalised v_max, the goal
    // distance, an angle over π.
    ranges.extend([
        [0.0, 1.0],
        unit,
        [-s.vmax_offset / s.vmax_span, (MAX_SPEED_LIMIT - s.vmax_offset) / s.vmax_span],
        [0.0, goal],
        unit,
    ]);
    // l: inverted, normalised ranges, clipped to [0, 1].
    ranges.extend(std::iter::repeat_n([0.0, 1.0], s.frames * s.rays));
    ranges.into_iter().map(widen).collect()
}

/// Normalised actions: v = (a₀ + 1)/2 · v_max, ω = a₁ · ω_max.
pub fn action_range() -> [f32; 2] {
    widen([-1.0, 1.0])
}

/// The range of one step's reward under `cfg`: the sum of each dense term's largest magnitude
/// and the largest terminal value (`Add` mode adds them; `Replace` takes one, which this covers).
pub fn reward_range(cfg: &SimConfig) -> [f32; 2] {
    let r = &cfg.reward;
    let w = cfg.robot.omega_max;
    let v = MAX_SPEED_LIMIT;
    let d_omega = 2.0 * w;
    let smooth = if r.smooth_exponent == 1 { d_omega } else { d_omega * d_omega };
    let yield_ = match r.yield_term.model {
        // Urgency ∈ [0, 1], times the speed when the robot moves on.
        YieldModel::Urgency => r.yield_term.coef.abs() * v.max(1.0),
        YieldModel::Quadratic => r.yield_term.coef.abs() * v,
    };
    let dense = [
        // |Δd| ≤ the distance driven in one step (0 when the waypoint switches).
        r.progress.abs() * v * cfg.dt,
        r.step.abs(),
        r.smooth.abs() * smooth,
        r.speed.abs(),
        r.heading.abs(),
        // Σ over every pedestrian of max(0, 1 − d/d_c) ≤ 1, times 1 + v/v_max ≤ 2.
        r.comfort.abs() * MAX_PEDESTRIANS as f32 * 2.0,
        yield_,
        r.rotation.abs() * w * w,
        r.spin.abs() * w * w,
    ];
    let t = &r.terminal;
    let terminal = [t.goal, t.obstacle, t.wall, t.active, t.passive, t.timeout]
        .into_iter()
        .map(f32::abs)
        .fold(0.0, f32::max);
    let bound = dense.iter().sum::<f32>() + terminal;
    widen([-bound, bound])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::batch::BatchEnv;
    use crate::{EpisodeSettings, VecEnv};
    use rand::{RngExt, SeedableRng};

    #[test]
    fn the_paper_profile_ranges_by_hand() {
        let cfg = SimConfig::profile("paper").unwrap();
        let o = observation_ranges(&cfg);
        assert_eq!(o.len(), cfg.observation_len());
        let close = |a: [f32; 2], b: [f32; 2]| (a[0] - b[0]).abs() < 1e-4 && (a[1] - b[1]).abs() < 1e-4;
        // 200·√2 / 16.970563 = 16.667, widened by 2e-3·(1 + 16.667) = 0.0353.
        assert!(close(o[0], [-16.7020, 16.7020]), "{:?}", o[0]);
        assert!(close(o[2], [-1.004, 1.004]), "{:?}", o[2]);
        let k = 3 * cfg.observation.frames;
        // v_max: (0 − 0.2)/1.8 = −0.1111 and (10 − 0.2)/1.8 = 5.4444, widened.
        assert!(close(o[k + 2], [-0.111_111 - 0.002_222, 5.444_444 + 0.012_889]), "{:?}", o[k + 2]);
        assert!(close(o[k + 5], [-0.002, 1.004]), "{:?}", o[k + 5]);
        assert!(close(*o.last().unwrap(), [-0.002, 1.004]));
        assert!(close(action_range(), [-1.004, 1.004]));
    }

    /// Every value the simulator writes, in every built-in scenario under both profiles over
    /// random actions, lies in its range; a value outside the ranges would be refused.
    #[test]
    fn the_simulator_stays_inside_its_ranges() {
        for profile in ["paper", "legnav-sim"] {
            let cfg = SimConfig::profile(profile).unwrap();
            let ranges = observation_ranges(&cfg);
            let [r_lo, r_hi] = reward_range(&cfg);
            let scenarios = crate::scenario_file::BUILTIN_FILES.len();
            let settings = EpisodeSettings {
                scenarios: (0..scenarios).collect(),
                max_goal_distance: 9.0,
                ghost_probability: 0.2,
            };
            let n = 16;
            let mut env = VecEnv::new(cfg.clone(), n, 5, settings).unwrap();
            env.reset_all().unwrap();
            let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(3);
            let mut actions = vec![0.0; 2 * n];
            let (mut rewards, mut ended) = ([f32::INFINITY, f32::NEG_INFINITY], 0);
            for step in 0..1500 {
                for a in &mut actions {
                    // Mostly random, sometimes saturated: full speed and full turns.
                    *a = if step % 7 == 0 {
                        [-1.0f32, 1.0][rng.random_range(0..2)]
                    } else {
                        rng.random_range(-1.0..1.0)
                    };
                }
                env.step_normalised(&actions).unwrap();
                let out = env.buffers();
                for rows in [&out.obs, &out.final_obs] {
                    for (row, values) in rows.chunks_exact(ranges.len()).enumerate() {
                        for (j, (&x, [lo, hi])) in values.iter().zip(&ranges).enumerate() {
                            assert!(
                                (*lo..=*hi).contains(&x),
                                "{profile}: row {row} value {j} = {x} outside [{lo}, {hi}]"
                            );
                        }
                    }
                }
                for &r in &out.rewards {
                    assert!((r_lo..=r_hi).contains(&r), "{profile}: reward {r} outside [{r_lo}, {r_hi}]");
                    rewards = [rewards[0].min(r), rewards[1].max(r)];
                }
                ended += out.terminated.iter().chain(&out.truncated).filter(|&&e| e).count();
            }
            assert!(ended > 50, "{profile}: only {ended} episodes ended");
            println!(
                "{profile}: rewards in [{}, {}], bound ±{r_hi}; {ended} episodes",
                rewards[0], rewards[1]
            );
        }
    }
}
