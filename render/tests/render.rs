//! Rendering: a pixel snapshot of a small frame, and GIFs that decode.
#![allow(clippy::unwrap_used)]

use legnav_render::{GifWriter, Renderer, Snapshot, fingerprint};
use legnav_sim::reward::RewardParts;
use legnav_sim::{Env, SimConfig, SimModel};

/// Env 0 of seed 1 on `scenario`, after `steps` steps driving at (0.5, 0.3).
fn env_after(scenario: &str, steps: usize) -> Env {
    let model = SimModel::new(SimConfig::default()).unwrap();
    let settings = model.settings_for(&[scenario], 9.0).unwrap();
    let mut env = Env::new(model.clone(), 1, 0);
    let mut obs = vec![0.0; model.cfg.observation_len()];
    env.reset(&settings, &mut obs).unwrap();
    for _ in 0..steps {
        if env.step([0.5, 0.3], &mut obs).outcome.is_some() {
            env.reset(&settings, &mut obs).unwrap();
        }
    }
    env
}

/// The fingerprint of a 360×240 frame is committed; a change in drawing, font or simulation
/// shows up here. Regenerate with `LEGNAV_UPDATE_SNAPSHOTS=1` after checking the picture.
#[test]
fn frame_snapshot() {
    let env = env_after("random", 10);
    let mut r = Renderer::new(360, 240).unwrap();
    r.draw(&Snapshot::from_env(&env, &RewardParts::default()));
    let got = format!("{:016x}\n", fingerprint(r.pixmap()));
    // The crate's directory at run time: `env!` would bake in the checkout that compiled the
    // test, and CI shares one target directory between checkouts.
    let dir = std::env::var_os("CARGO_MANIFEST_DIR")
        .map_or_else(|| std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")), std::path::PathBuf::from);
    let path = dir.join("tests/snapshots/random_seed1_step10.fnv");
    if std::env::var_os("LEGNAV_UPDATE_SNAPSHOTS").is_some() {
        std::fs::write(&path, &got).unwrap();
        std::fs::write(dir.join("tests/snapshots/random_seed1_step10.png"), r.png().unwrap()).unwrap();
    }
    let want = std::fs::read_to_string(path).expect("committed snapshot");
    assert_eq!(got, want, "the frame changed; look at it, then update the snapshot");
}

#[test]
fn gif_decodes_with_the_expected_frames() {
    let model = SimModel::new(SimConfig::default()).unwrap();
    let settings = model.settings_for(&["u-turn-corridor"], 9.0).unwrap();
    let mut env = Env::new(model.clone(), 2, 0);
    let mut obs = vec![0.0; model.cfg.observation_len()];
    env.reset(&settings, &mut obs).unwrap();
    let mut r = Renderer::new(240, 160).unwrap();
    let mut bytes = Vec::new();
    {
        let mut gif = GifWriter::new(&mut bytes, 240, 160).unwrap();
        for _ in 0..12 {
            r.draw(&Snapshot::from_env(&env, &RewardParts::default()));
            gif.add(r.pixmap(), 15).unwrap();
            env.step([0.6, 0.0], &mut obs);
        }
        assert_eq!(gif.frames(), 12);
    }
    let mut options = gif::DecodeOptions::new();
    options.set_color_output(gif::ColorOutput::RGBA);
    let mut decoder = options.read_info(bytes.as_slice()).unwrap();
    let mut frames = 0;
    while let Some(f) = decoder.read_next_frame().unwrap() {
        assert_eq!((f.width, f.height, f.delay), (240, 160, 15));
        frames += 1;
    }
    assert_eq!(frames, 12);
}

#[test]
fn every_scenario_draws() {
    let model = SimModel::new(SimConfig::default()).unwrap();
    let mut r = Renderer::new(360, 240).unwrap();
    for s in &model.scenarios {
        let settings = model.settings_for(&[s.name()], 9.0).unwrap();
        let mut env = Env::new(model.clone(), 0, 0);
        let mut obs = vec![0.0; model.cfg.observation_len()];
        env.reset(&settings, &mut obs).unwrap();
        let blank = fingerprint(r.pixmap());
        r.draw(&Snapshot::from_env(&env, &RewardParts::default()));
        assert_ne!(fingerprint(r.pixmap()), blank);
    }
}
