//! `legnav bench sim`: environment steps per second of the batched simulator.

use std::time::{Duration, Instant};

use anyhow::{Result, bail};
use legnav_sim::{SimConfig, VecEnv};
use serde::Serialize;

use super::step::{ActionMode, ActionSampler};

#[derive(Debug, Serialize)]
pub struct SimBenchResult {
    pub envs: usize,
    pub threads: usize,
    pub env_steps_per_s: f64,
    pub steps_timed: u64,
    pub seconds: f64,
    pub pedestrians: usize,
}

#[derive(Debug, Serialize)]
pub struct SimBench {
    pub bench: &'static str,
    pub profile: String,
    pub scenario: String,
    pub results: Vec<SimBenchResult>,
}

/// Number of pre-drawn action batches cycled through, so that drawing actions is not timed.
const ACTION_BATCHES: usize = 16;

pub fn run_sim(
    cfg: &SimConfig,
    scenarios: &crate::profile::ScenarioArgs,
    env_counts: &[usize],
    seconds: f64,
    seed: u64,
) -> Result<SimBench> {
    if env_counts.is_empty() {
        bail!("--envs needs at least one batch size");
    }
    let mut results = Vec::new();
    let (model, scenario) = scenarios.model(cfg.clone())?;
    for &n in env_counts {
        let settings = model.settings_for(&[scenario.as_str()], 9.0)?;
        let model = model.clone();
        let mut venv = VecEnv::with_model(model, n, seed, settings)?;
        venv.reset()?;
        let omega_max = cfg.robot.omega_max;
        let batches: Vec<Vec<f32>> = (0..ACTION_BATCHES)
            .map(|b| {
                let mut a = Vec::with_capacity(2 * n);
                for (i, env) in venv.envs().iter().enumerate() {
                    let mut s = ActionSampler::new(ActionMode::Random, seed + b as u64, i as u64);
                    a.extend_from_slice(&s.sample(env.robot().v_max, omega_max));
                }
                a
            })
            .collect();
        for b in batches.iter().take(4) {
            venv.step(b)?;
        }
        let pedestrians = venv.envs().iter().map(|e| e.crowd().n).max().unwrap_or(0);
        let budget = Duration::from_secs_f64(seconds);
        let start = Instant::now();
        let mut iterations = 0u64;
        while iterations < 3 || start.elapsed() < budget {
            venv.step(&batches[iterations as usize % ACTION_BATCHES])?;
            iterations += 1;
        }
        let elapsed = start.elapsed().as_secs_f64();
        let steps = iterations * n as u64;
        results.push(SimBenchResult {
            envs: n,
            threads: rayon::current_num_threads(),
            env_steps_per_s: steps as f64 / elapsed,
            steps_timed: steps,
            seconds: elapsed,
            pedestrians,
        });
    }
    Ok(SimBench { bench: "sim", profile: cfg.profile.clone(), scenario, results })
}
