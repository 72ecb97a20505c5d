//! Batched environment semantics: determinism across thread counts and auto-reset.
#![allow(clippy::unwrap_used)]

use legnav::commands::step::{ActionMode, ActionSampler};
use legnav_sim::batch::BatchEnv;
use legnav_sim::{Env, EpisodeSettings, SimConfig, SimModel, VecEnv};

fn settings(model: &SimModel) -> EpisodeSettings {
    model.settings_for(&["random"], 4.0).unwrap()
}

/// Runs `steps` random-action steps of a 48-env batch inside a pool of `threads` threads and
/// returns every observation, reward and flag it produced.
fn rollout(threads: usize, steps: usize) -> (Vec<f32>, Vec<f32>, Vec<bool>) {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    pool.install(|| {
        let mut cfg = SimConfig::default();
        cfg.episode.ghost_probability = 0.5;
        let model = SimModel::new(cfg).unwrap();
        let mut venv = VecEnv::with_model(model.clone(), 48, 123, settings(&model)).unwrap();
        venv.reset().unwrap();
        let mut samplers: Vec<ActionSampler> =
            (0..48).map(|i| ActionSampler::new(ActionMode::Random, 5, i)).collect();
        let (mut obs, mut rewards, mut flags) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..steps {
            let actions: Vec<f32> = venv
                .envs()
                .iter()
                .zip(samplers.iter_mut())
                .flat_map(|(e, s)| s.sample(e.robot().v_max, 1.0))
                .collect();
            venv.step(&actions).unwrap();
            obs.extend_from_slice(venv.observations());
            rewards.extend_from_slice(venv.rewards());
            flags.extend(venv.terminated().iter().chain(venv.truncated()).copied());
        }
        (obs, rewards, flags)
    })
}

#[test]
fn bit_identical_for_one_and_two_threads() {
    let one = rollout(1, 120);
    let two = rollout(2, 120);
    assert!(one.2.iter().any(|&f| f), "episodes ended during the rollout");
    let same_bits =
        |a: &[f32], b: &[f32]| a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
    assert!(same_bits(&one.0, &two.0), "observations differ between 1 and 2 threads");
    assert!(same_bits(&one.1, &two.1), "rewards differ");
    assert_eq!(one.2, two.2);
}

/// A truncated episode keeps its true last observation in `final_observations` and the
/// batch row already holds the next episode's first observation; both match a lone `Env`
/// driven by hand with the same seed.
#[test]
fn auto_reset_keeps_the_final_observation() {
    let cfg = SimConfig { max_episode_steps: 4, ..SimConfig::default() };
    let model = SimModel::new(cfg).unwrap();
    let s = settings(&model);
    let mut venv = VecEnv::with_model(model.clone(), 3, 9, s.clone()).unwrap();
    venv.reset().unwrap();
    let mut lone = Env::new(model.clone(), 9, 1);
    let n = model.cfg.observation_len();
    let mut obs = vec![0.0; n];
    lone.reset(&s, &mut obs).unwrap();
    assert_eq!(&venv.observations()[n..2 * n], &obs[..]);
    for k in 1..=4 {
        venv.step(&[0.0; 6]).unwrap();
        lone.step([0.0, 0.0], &mut obs);
        if k < 4 {
            assert!(!venv.truncated()[1] && !venv.terminated()[1]);
        }
    }
    assert!(venv.truncated()[1] && !venv.terminated()[1], "a timeout truncates, it does not terminate");
    assert_eq!(venv.rewards()[1], -9.0);
    assert_eq!(&venv.final_observations()[n..2 * n], &obs[..], "the true final observation is kept");
    lone.reset(&s, &mut obs).unwrap();
    assert_eq!(&venv.observations()[n..2 * n], &obs[..], "the row holds the new episode's first observation");
    assert_eq!(venv.envs()[1].step_count(), 0);
}

#[test]
fn bad_action_shapes_are_rejected() {
    let model = SimModel::new(SimConfig::default()).unwrap();
    let mut venv = VecEnv::with_model(model.clone(), 2, 0, settings(&model)).unwrap();
    venv.reset().unwrap();
    let err = venv.step(&[0.0; 3]).unwrap_err().to_string();
    assert!(err.contains("expected 4"), "{err}");
}

/// Normalised actions map to the paper's squashing: v = (a₀+1)/2·v_max, ω = a₁·ω_max.
#[test]
fn normalised_actions_scale_to_each_envs_vmax() {
    let model = SimModel::new(SimConfig::default()).unwrap();
    let mut venv = VecEnv::with_model(model.clone(), 3, 4, settings(&model)).unwrap();
    venv.reset_all().unwrap();
    let vmax: Vec<f32> = venv.envs().iter().map(|e| e.robot().v_max).collect();
    venv.step_normalised(&[1.0, -1.0, 0.0, 0.5, -1.0, 2.0]).unwrap();
    let r: Vec<(f32, f32)> = venv.envs().iter().map(|e| (e.robot().v, e.robot().omega)).collect();
    assert_eq!(r[0], (vmax[0], -1.0));
    assert_eq!(r[1], (0.5 * vmax[1], 0.5));
    assert_eq!(r[2], (0.0, 1.0), "out-of-range actions are clipped");
}
