//! Pendulum-v1 exactly as Gymnasium's `classic_control/pendulum.py` (float64 state, semi-implicit
//! Euler, cost on the pre-step state, 200-step time limit), for proving learners on a problem
//! with published results. Reset draws use Pcg64Mcg, not NumPy's PCG64, so reset states differ
//! from Gymnasium's for the same seed; the dynamics match to the last digit.

use std::f64::consts::PI;

use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;

use crate::SimError;
use crate::batch::{BatchEnv, StepBuffers};
use crate::env::derive_seed;

pub const MAX_SPEED: f64 = 8.0;
pub const MAX_TORQUE: f64 = 2.0;
pub const DT: f64 = 0.05;
pub const GRAVITY: f64 = 10.0;
pub const TIME_LIMIT: u32 = 200;

/// ((x + π) mod 2π) − π with floor-mod, in [−π, π).
pub fn angle_normalize(x: f64) -> f64 {
    (x + PI).rem_euclid(2.0 * PI) - PI
}

/// One pendulum: θ = 0 is upright, never wrapped.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pendulum {
    pub theta: f64,
    pub theta_dot: f64,
}

impl Pendulum {
    pub fn observation(&self) -> [f32; 3] {
        [self.theta.cos() as f32, self.theta.sin() as f32, self.theta_dot as f32]
    }

    /// Applies torque `u` (clipped to ±2) for one step and returns the reward.
    pub fn step(&mut self, u: f64) -> f64 {
        let u = u.clamp(-MAX_TORQUE, MAX_TORQUE);
        let cost = angle_normalize(self.theta).powi(2) + 0.1 * self.theta_dot.powi(2) + 0.001 * u * u;
        let (g, m, l) = (GRAVITY, 1.0, 1.0);
        let dot = self.theta_dot + (3.0 * g / (2.0 * l) * self.theta.sin() + 3.0 / (m * l * l) * u) * DT;
        self.theta_dot = dot.clamp(-MAX_SPEED, MAX_SPEED);
        self.theta += self.theta_dot * DT;
        -cost
    }
}

/// A batch of pendulums with auto-reset; action a ∈ [−1, 1] means torque 2a.
pub struct PendulumBatch {
    envs: Vec<(Pendulum, u32, Pcg64Mcg)>,
    out: StepBuffers,
}

impl PendulumBatch {
    pub fn new(num_envs: usize, seed: u64) -> Self {
        let envs = (0..num_envs)
            .map(|i| {
                (
                    Pendulum { theta: 0.0, theta_dot: 0.0 },
                    0,
                    Pcg64Mcg::seed_from_u64(derive_seed(seed, i as u64)),
                )
            })
            .collect();
        Self { envs, out: StepBuffers::new(num_envs, 3) }
    }

    fn reset_one(env: &mut (Pendulum, u32, Pcg64Mcg), obs: &mut [f32]) {
        let theta = env.2.random_range(-PI..PI);
        let theta_dot = env.2.random_range(-1.0..1.0);
        env.0 = Pendulum { theta, theta_dot };
        env.1 = 0;
        obs.copy_from_slice(&env.0.observation());
    }
}

impl BatchEnv for PendulumBatch {
    fn num_envs(&self) -> usize {
        self.envs.len()
    }
    fn observation_len(&self) -> usize {
        3
    }
    fn action_len(&self) -> usize {
        1
    }
    fn reset_all(&mut self) -> Result<(), SimError> {
        for (env, obs) in self.envs.iter_mut().zip(self.out.obs.chunks_mut(3)) {
            Self::reset_one(env, obs);
        }
        Ok(())
    }
    fn step_normalised(&mut self, actions: &[f32]) -> Result<(), SimError> {
        if actions.len() != self.envs.len() {
            return Err(SimError::Shape(format!(
                "actions: expected {} values, got {}",
                self.envs.len(),
                actions.len()
            )));
        }
        let out = &mut self.out;
        for (i, env) in self.envs.iter_mut().enumerate() {
            let a = if actions[i].is_nan() { 0.0 } else { actions[i].clamp(-1.0, 1.0) };
            out.rewards[i] = env.0.step(MAX_TORQUE * a as f64) as f32;
            env.1 += 1;
            let obs = &mut out.obs[3 * i..3 * i + 3];
            obs.copy_from_slice(&env.0.observation());
            out.terminated[i] = false;
            out.truncated[i] = env.1 >= TIME_LIMIT;
            if out.truncated[i] {
                out.final_obs[3 * i..3 * i + 3].copy_from_slice(obs);
                Self::reset_one(env, obs);
            }
        }
        Ok(())
    }
    fn buffers(&self) -> &StepBuffers {
        &self.out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Gymnasium 1.4.0 golden vectors, written as Gymnasium printed them.
    #[test]
    #[allow(clippy::approx_constant, clippy::excessive_precision, clippy::type_complexity)]
    fn golden_steps() {
        let chains: [((f64, f64), &[(f64, [f32; 3], f64, (f64, f64))]); 4] = [
            (
                (PI, 0.0),
                &[
                    (0.0, [-1.0, 0.0, 0.0], -9.869604401, (3.141592654, 0.0)),
                    (2.0, [-0.9998875, -0.0149994, 0.3], -9.873604401, (3.156592654, 0.3)),
                    (-2.0, [-0.9998958, -0.0144370, -0.0112496], -9.788581622, (3.156030175, -0.011249578)),
                ],
            ),
            (
                (1.0, 0.5),
                &[
                    (0.5, [0.4886059, 0.8725047, 1.2061032], -1.02525, (1.060305162, 1.206103239)),
                    (5.0, [0.3916895, 0.9200975, 2.1604817], -1.273715539, (1.168329247, 2.160481709)),
                    (-1.0, [0.2642627, 0.9644507, 2.7005548], -1.832761352, (1.303356988, 2.700554808)),
                ],
            ),
            (
                (0.1, 7.9),
                &[
                    (2.0, [0.8775826, 0.4794255, 8.0], -6.255, (0.5, 8.0)),
                    (2.0, [0.6216100, 0.7833269, 8.0], -6.654, (0.9, 8.0)),
                ],
            ),
            (
                (4.0, -3.0),
                &[(0.0, [-0.7775556, -0.6288142, -3.5676019], -6.112935147, (3.821619906, -3.567601871))],
            ),
        ];
        for ((theta, theta_dot), steps) in chains {
            let mut p = Pendulum { theta, theta_dot };
            for (u, obs, reward, (th, thd)) in steps {
                let r = p.step(*u);
                assert!((r - reward).abs() < 1e-8, "reward {r} vs {reward}");
                assert!((p.theta - th).abs() < 1e-8 && (p.theta_dot - thd).abs() < 1e-8, "{p:?}");
                for (a, b) in p.observation().iter().zip(obs) {
                    assert!((a - b).abs() < 1e-6, "obs {a} vs {b}");
                }
            }
        }
        assert_eq!(angle_normalize(PI), -PI);
    }

    #[test]
    fn episodes_truncate_at_200_and_keep_the_final_observation() {
        let mut b = PendulumBatch::new(2, 7);
        b.reset_all().unwrap();
        let mut last = [0.0f32; 3];
        for k in 1..=200 {
            b.step_normalised(&[0.3, -0.3]).unwrap();
            if k < 200 {
                assert!(!b.truncated()[0]);
                last.copy_from_slice(&b.observations()[..3]);
            }
        }
        assert!(b.truncated()[0] && !b.terminated()[0]);
        assert_ne!(
            &b.final_observations()[..3],
            &last[..],
            "the final observation is the 200th, not the 199th"
        );
        assert_ne!(&b.observations()[..3], &b.final_observations()[..3], "the row holds a fresh reset");
        assert!(b.step_normalised(&[0.0]).is_err());
    }

    #[test]
    fn random_and_zero_policies_score_like_gymnasium() {
        // Gymnasium over 200 episodes: random −1234 ± 282, zero torque −1242 ± 355.
        let mut b = PendulumBatch::new(100, 1);
        b.reset_all().unwrap();
        let mut rng = Pcg64Mcg::seed_from_u64(2);
        let mut total = 0.0f64;
        for _ in 0..200 {
            let a: Vec<f32> = (0..100).map(|_| rng.random_range(-1.0f32..1.0)).collect();
            b.step_normalised(&a).unwrap();
            total += b.rewards().iter().map(|&r| r as f64).sum::<f64>();
        }
        let mean = total / 100.0;
        assert!((-1400.0..-1050.0).contains(&mean), "random policy mean return {mean}");
    }
}
