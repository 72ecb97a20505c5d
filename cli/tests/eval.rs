//! `legnav eval` end to end: a learned policy file and the planners over the dashboard suite,
//! reproducible tables, and clear errors for bad policies.
#![allow(clippy::unwrap_used)]

use std::path::Path;
use std::process::{Command, Output};

use legnav_eval::metrics::OutcomeClass;
use legnav_eval::runner::EpisodeRecord;
use legnav_policy::calf::CalfConfig;
use legnav_policy::offpolicy::{OffPolicy, OffPolicyConfig};
use legnav_policy::tagd::TagdConfig;
use legnav_sim::SimConfig;
use legnav_sim::observation::ObservationScale;

fn legnav(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_legnav")).args(args).output().expect("legnav runs")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// An untrained CALF-SAC policy file for the `profile` observation (662 values).
fn policy_file(dir: &Path, name: &str, profile: &str, obs_len: usize) -> String {
    let frames = 3;
    let global = 3 * frames + 5;
    let calf = CalfConfig::paper((obs_len - global) / frames, frames, global);
    let learner = OffPolicy::new(OffPolicyConfig::calf_sac(calf), obs_len, 2, 5).unwrap();
    let path = dir.join(name);
    std::fs::write(&path, learner.policy_bytes(0, Some(profile)).unwrap()).unwrap();
    path.to_str().unwrap().to_string()
}

#[test]
fn dashboard_suite_with_a_learned_policy_and_planners() {
    let dir = tempfile::tempdir().unwrap();
    let calf = policy_file(dir.path(), "calf.safetensors", "paper", 662);
    let out = dir.path().join("eval");
    let out_s = out.to_str().unwrap();
    let calf_spec = format!("CALF={calf}");
    let args = [
        "eval",
        "--policy",
        &calf_spec,
        "--policy",
        "mppi",
        "--policy",
        "zero",
        "--suite",
        "dashboard",
        "--scenarios",
        "converging-crowds,u-turn-corridor",
        "--episodes",
        "2",
        "--seed",
        "3",
        "--out",
        out_s,
    ];
    let o = legnav(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    let lines = std::fs::read_to_string(out.join("episodes.jsonl")).unwrap();
    let records: Vec<EpisodeRecord> = lines.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(records.len(), 3 * 2 * 7 * 2, "3 methods × 2 scenarios × 7 v_max × 2 episodes");
    for r in records.iter().filter(|r| r.controller == "CALF") {
        assert_eq!(r.vmax_range[0], r.v_max, "the dashboard fixes v_max per cell");
    }
    // The u-turn chain (27 m) cannot be driven in 500 steps of 0.15 s at 0.2 m/s (15 m); the
    // converging-crowds chain (10 m) can, and no episode succeeds that the bound rules out.
    for r in &records {
        let slowest = r.v_max == 0.2;
        let expected = !(slowest && r.scenario == "u-turn-corridor");
        assert_eq!(r.metrics.reachable_in_time, expected, "{} at {} m/s", r.scenario, r.v_max);
        assert!(!r.metrics.success || r.metrics.reachable_in_time, "{r:?}");
        // A success ends inside the last goal's 0.3 m disc, a timeout outside its waypoint's
        // (inside it, the waypoint would have been taken).
        if r.metrics.success {
            assert!(r.metrics.final_goal_distance.is_some_and(|d| d < 0.3), "{r:?}");
        }
        if r.metrics.outcome == OutcomeClass::Timeout {
            assert!(r.metrics.final_goal_distance.is_some_and(|d| d >= 0.3), "{r:?}");
        }
    }
    assert!(records.iter().any(|r| r.metrics.outcome == OutcomeClass::Timeout), "`zero` times out");
    let table = std::fs::read_to_string(out.join("table.md")).unwrap();
    for method in ["| CALF | E2E RL |", "| MPPI | Model-Based |", "| zero | Reference |"] {
        assert!(table.contains(method), "{method} missing from\n{table}");
    }
    assert!(!table.contains("by the episode's v_max"), "the grid's fixed v_max has no bands:\n{table}");
    let csv = std::fs::read_to_string(out.join("table.csv")).unwrap();
    assert_eq!(csv.lines().count(), 4, "header + 3 methods");
    assert!(csv.starts_with("method,type,episodes,sr,sr_lo,sr_hi,acr"));
    for png in ["dashboard.png", "vmax-study-CALF.png", "vmax-study-MPPI.png"] {
        let bytes = std::fs::read(out.join(png)).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{png}");
        assert!(bytes.len() > 20_000, "{png} is {} bytes: an empty picture?", bytes.len());
    }
    let resolved: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("eval-config.json")).unwrap()).unwrap();
    assert_eq!(resolved["suite"]["kind"], "dashboard");
    assert_eq!(resolved["controllers"][1]["spec"]["config"]["samples"], 256);
    assert!(out.join("sim-config.toml").exists() && out.join("throughput.json").exists());

    // The same seed gives the same tables, byte for byte.
    let again = dir.path().join("again");
    let mut args2 = args.to_vec();
    let last = args2.len() - 1;
    args2[last] = again.to_str().unwrap();
    assert!(legnav(&args2).status.success());
    for f in ["table.md", "table.csv", "table.json", "episodes.jsonl"] {
        assert_eq!(
            std::fs::read(out.join(f)).unwrap(),
            std::fs::read(again.join(f)).unwrap(),
            "{f} differs between two runs with the same seed"
        );
    }

    // Any evaluated episode replays with its controller: one frame per step plus the start,
    // and the replayed metrics equal the record.
    for (label, cell, episode) in [("CALF", 3, 1), ("MPPI", 9, 0)] {
        let rec =
            records.iter().find(|r| r.controller == label && r.cell == cell && r.episode == episode).unwrap();
        let frames = dir.path().join(format!("frames-{label}"));
        let cell_s = cell.to_string();
        let episode_s = episode.to_string();
        let o = legnav(&[
            "render",
            "--eval",
            out_s,
            "--controller",
            label,
            "--cell",
            &cell_s,
            "--episode",
            &episode_s,
            "--frames",
            frames.to_str().unwrap(),
            "--width",
            "160",
            "--height",
            "120",
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        assert!(stderr(&o).contains("matches episodes.jsonl"), "{}", stderr(&o));
        assert_eq!(std::fs::read_dir(&frames).unwrap().count(), rec.metrics.steps as usize + 1, "{label}");
    }
    // A record that the replay does not reproduce is reported, not silently drawn.
    let edited: String = lines
        .lines()
        .map(|l| {
            let mut r: EpisodeRecord = serde_json::from_str(l).unwrap();
            if r.controller == "MPPI" && r.cell == 9 && r.episode == 0 {
                r.metrics.steps += 1;
            }
            serde_json::to_string(&r).unwrap() + "\n"
        })
        .collect();
    std::fs::write(out.join("episodes.jsonl"), edited).unwrap();
    let gif = dir.path().join("mppi.gif");
    let o = legnav(&[
        "render",
        "--eval",
        out_s,
        "--controller",
        "MPPI",
        "--cell",
        "9",
        "--out",
        gif.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("differs from episodes.jsonl"), "{}", stderr(&o));
    let o = legnav(&["render", "--eval", out_s, "--controller", "DWA", "--out", gif.to_str().unwrap()]);
    assert!(!o.status.success() && stderr(&o).contains("no controller \"DWA\""), "{}", stderr(&o));
}

/// An untrained TAGD-SAC policy file for `sim`'s observation.
fn tagd_file(dir: &Path, name: &str, sim: &SimConfig) -> String {
    let tagd = TagdConfig::public_code(ObservationScale::of(sim));
    let learner = OffPolicy::new(OffPolicyConfig::tagd_sac(tagd), sim.observation_len(), 2, 7).unwrap();
    let path = dir.join(name);
    std::fs::write(&path, learner.policy_bytes(0, Some("paper")).unwrap()).unwrap();
    path.to_str().unwrap().to_string()
}

/// TAGD, VanillaE2E and CALF-PPO policy files evaluate; a TAGD policy that decodes the
/// observation with another control period is refused.
#[test]
fn tagd_and_mlp_policies_evaluate() {
    let dir = tempfile::tempdir().unwrap();
    let paper = SimConfig::profile("paper").unwrap();
    // A training run directory stands for its latest policy file.
    let run_dir = dir.path().join("tagd-run");
    std::fs::create_dir(&run_dir).unwrap();
    tagd_file(&run_dir, "policy.safetensors", &paper);
    let tagd = format!("TAGD={}", run_dir.display());
    let mlp_learner = OffPolicy::new(
        OffPolicyConfig {
            encoder: legnav_policy::encoder::EncoderSpec::Flat,
            actor_hidden: vec![128, 128],
            critic_hidden: vec![128, 128],
            ..OffPolicyConfig::sac()
        },
        662,
        2,
        1,
    )
    .unwrap();
    let mlp_path = dir.path().join("mlp.safetensors");
    std::fs::write(&mlp_path, mlp_learner.policy_bytes(0, Some("paper")).unwrap()).unwrap();
    let mlp = format!("VanillaE2E={}", mlp_path.display());
    let calf = CalfConfig::paper(216, 3, 14);
    let ppo = legnav_policy::ppo::Ppo::new(legnav_policy::ppo::PpoConfig::calf(calf), 662, 2, 2).unwrap();
    let ppo_path = dir.path().join("calf-ppo.safetensors");
    std::fs::write(&ppo_path, ppo.policy_bytes(0, Some("paper")).unwrap()).unwrap();
    let ppo = format!("CALF_PPO={}", ppo_path.display());
    let out = dir.path().join("eval");
    let o = legnav(&[
        "eval",
        "--policy",
        &tagd,
        "--policy",
        &mlp,
        "--policy",
        &ppo,
        "--suite",
        "custom",
        "--scenarios",
        "s-corridor",
        "--vmax",
        "1.0",
        "--episodes",
        "2",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let table = std::fs::read_to_string(out.join("table.md")).unwrap();
    for row in ["| TAGD | E2E RL |", "| VanillaE2E | E2E RL |", "| CALF_PPO | E2E RL |"] {
        assert!(table.contains(row), "{row} missing from\n{table}");
    }
    assert!(!table.contains("by the episode's v_max"), "a fixed v_max has no bands:\n{table}");

    // Drawn from the table's range, v_max splits the outcomes into bands, in both outputs.
    let drawn = dir.path().join("drawn");
    let o = legnav(&[
        "eval",
        "--policy",
        &mlp,
        "--suite",
        "custom",
        "--scenarios",
        "converging-crowds",
        "--episodes",
        "6",
        "--out",
        drawn.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let table = std::fs::read_to_string(drawn.join("table.md")).unwrap();
    assert!(table.contains("Outcomes (%) by the episode's v_max"), "{table}");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(drawn.join("table.json")).unwrap()).unwrap();
    let bands = json["by_vmax_band"]["VanillaE2E"].as_array().unwrap();
    let episodes: u64 = bands.iter().map(|b| b["summary"]["episodes"].as_u64().unwrap()).sum();
    assert_eq!(episodes, 6, "every episode in one band: {bands:?}");
    for b in bands {
        let (lo, hi) = (b["lo"].as_f64().unwrap(), b["hi"].as_f64().unwrap());
        assert!((0.2 - 1e-6..2.0 + 1e-6).contains(&lo) && hi > lo && (hi - lo - 0.3).abs() < 1e-5, "{b}");
        let row = format!("| VanillaE2E | {lo:.2}–{hi:.2} | {} |", b["summary"]["episodes"]);
        assert!(table.contains(&row), "{row} missing from\n{table}");
    }

    let mut slow = paper.clone();
    slow.dt *= 2.0;
    let other = tagd_file(dir.path(), "tagd-slow.safetensors", &slow);
    let o = legnav(&["eval", "--policy", &other, "--episodes", "1", "--out", out.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("TAGD encoder decodes observations"), "{}", stderr(&o));
}

#[test]
fn bad_policies_are_refused_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("eval");
    let out_s = out.to_str().unwrap();
    let run = |policy: &str| legnav(&["eval", "--policy", policy, "--episodes", "1", "--out", out_s]);

    let o = run("/nonexistent/policy.safetensors");
    assert!(!o.status.success());
    assert!(stderr(&o).contains("nor a training run directory"), "{}", stderr(&o));

    let garbage = dir.path().join("garbage.safetensors");
    std::fs::write(&garbage, b"not a policy").unwrap();
    let o = run(garbage.to_str().unwrap());
    assert!(!o.status.success());
    assert!(stderr(&o).contains("garbage.safetensors"), "{}", stderr(&o));

    let small = policy_file(dir.path(), "small.safetensors", "paper", 3 * 24 + 14);
    let o = run(&small);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("reads 86 observation values") && stderr(&o).contains("662"),
        "{}",
        stderr(&o)
    );

    let other = policy_file(dir.path(), "code.safetensors", "legnav-sim", 662);
    let o = run(&other);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--profile legnav-sim"), "{}", stderr(&o));

    // The same layout and length, only the goal's distance scale differs: still refused.
    let fine = policy_file(dir.path(), "goal-4m.safetensors", "paper-goal-4m", 662);
    let o = run(&fine);
    assert!(!o.status.success());
    let why = stderr(&o);
    assert!(why.contains("--profile paper-goal-4m") && why.contains("distance_scale: 4.0"), "{why}");

    let dwa_cfg = dir.path().join("dwa.toml");
    std::fs::write(&dwa_cfg, "v_sampels = 3\n").unwrap();
    let o = run(&format!("dwa:{}", dwa_cfg.display()));
    assert!(!o.status.success());
    assert!(stderr(&o).contains("v_sampels"), "{}", stderr(&o));
    assert!(!out.join("table.md").exists(), "nothing is written when a policy is refused");
}
