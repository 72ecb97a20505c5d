//! Every policy file shipped in `models/` loads, says which simulator profile it was trained
//! on, reads exactly the observation that profile writes today (a stale file fails here), is
//! described in `models/README.md`, and drives a real episode step with commands in bounds.

use std::path::PathBuf;

use legnav_control::Controller;
use legnav_control::{Learned, check_compatible};
use legnav_policy::policy_file::read_policy_header;
use legnav_sim::{Env, EpisodeSettings, SimConfig, SimModel};

fn models_dir() -> PathBuf {
    // The run-time variable first: the target directory is shared between checkouts.
    let crate_dir = std::env::var_os("CARGO_MANIFEST_DIR")
        .map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from);
    crate_dir.join("../models")
}

#[test]
fn every_shipped_policy_matches_the_simulator() {
    let dir = models_dir();
    let readme =
        std::fs::read_to_string(dir.join("README.md")).expect("models/README.md describes the models");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .expect("models/ exists")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
        .collect();
    files.sort();
    assert!(!files.is_empty(), "no policy file in {}", dir.display());
    for path in files {
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_string();
        assert!(readme.contains(&name), "models/README.md has no entry for {name}");
        let bytes = std::fs::read(&path).unwrap();
        let header = read_policy_header(&bytes, &name).unwrap_or_else(|e| panic!("{e}"));
        let profile = header.profile.clone().unwrap_or_else(|| panic!("{name} does not name its profile"));
        let cfg = SimConfig::profile(&profile).unwrap();
        check_compatible(&header, &cfg).unwrap_or_else(|why| panic!("{name}: {why}"));
        let mut controller = Learned::load(&path, &cfg).unwrap_or_else(|e| panic!("{name}: {e}"));

        let model = SimModel::new(cfg.clone()).unwrap();
        let settings = EpisodeSettings { scenarios: vec![0], max_goal_distance: 3.0, ghost_probability: 1.0 };
        let mut env = Env::new(model, 3, 0);
        let mut obs = vec![0.0; cfg.observation_len()];
        env.reset(&settings, &mut obs).unwrap();
        controller.begin(&[0], 0);
        let mut command = [[f32::NAN; 2]];
        controller.act(&obs, &[true], &mut command);
        let [v, omega] = command[0];
        assert!(v.is_finite() && omega.is_finite(), "{name}: command {command:?}");
        assert!(
            (0.0..=2.0).contains(&v) && omega.abs() <= cfg.robot.omega_max,
            "{name}: command {command:?}"
        );
    }
}
