//! The `legnav` binary as a user runs it.
#![allow(clippy::unwrap_used)]

mod common;

use std::path::Path;
use std::process::{Command, Output};

use serde_json::Value;

fn legnav(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_legnav")).args(args).output().expect("legnav runs")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// `legnav eval` of `what` (`--policy P`, `--snapshots RUN`) over two episodes of Random at
/// v_max 1 m/s, into `out`.
fn tiny_eval(what: &[&str], out: &Path) -> Output {
    let mut args = vec!["eval"];
    args.extend_from_slice(what);
    args.extend(["--suite", "custom", "--scenarios", "random", "--vmax", "1", "--episodes", "2"]);
    args.extend(["--out", out.to_str().unwrap()]);
    legnav(&args)
}

fn write(dir: &Path, name: &str, text: &str) -> String {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p.to_str().unwrap().to_string()
}

#[test]
fn scan_matches_hand_computed_ranges() {
    let dir = tempfile::tempdir().unwrap();
    // Robot at the origin facing +x: ray 4 (of 8) looks ahead at a wall 3 m away, ray 6 looks
    // left (+y) at a disc of radius 0.5 centred 2 m away, ray 0 looks back at a box whose
    // face is 1 m away; ray 2 (looking −y) sees a leg disc 4 m away.
    let scene = r#"{"rays": 8, "range": 12.0, "robot": {"x": 0, "y": 0, "theta": 0},
        "walls": [[3, -1, 3, 1]], "circles": [[0, 2, 0.5]], "boxes": [[-1.5, 0, 0.5, 0.5, 0]],
        "legs": [[0, -4.08, 0.08]]}"#;
    let path = write(dir.path(), "scene.json", scene);
    let out = legnav(&["scan", "--scene", &path]);
    assert!(out.status.success(), "{}", stderr(&out));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let r: Vec<f64> = v["ranges"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
    assert_eq!(r.len(), 8);
    let expect = [(4, 3.0), (6, 1.5), (0, 1.0), (2, 4.0), (1, 12.0)];
    for (i, d) in expect {
        assert!((r[i] - d).abs() < 1e-4, "ray {i}: {} vs {d}", r[i]);
    }
}

#[test]
fn scan_rejects_bad_scene_files_with_a_clear_message() {
    let dir = tempfile::tempdir().unwrap();
    let cases = [
        ("truncated.json", r#"{"rays": 8, "range": 12.0, "robot": {"#, "not a valid scene"),
        (
            "unknown.json",
            r#"{"rays": 8, "range": 12.0, "robot": {"x":0,"y":0,"theta":0}, "wals": []}"#,
            "wals",
        ),
        ("rays.json", r#"{"rays": 0, "range": 12.0, "robot": {"x":0,"y":0,"theta":0}}"#, "\"rays\""),
        (
            "radius.json",
            r#"{"rays": 8, "range": 12.0, "robot": {"x":0,"y":0,"theta":0}, "circles": [[1,1,-2]]}"#,
            "circles[0]",
        ),
        (
            "shape.json",
            r#"{"rays": 8, "range": 12.0, "robot": {"x":0,"y":0,"theta":0}, "boxes": [[1,1,1]]}"#,
            "not a valid scene",
        ),
    ];
    for (name, text, needle) in cases {
        let path = write(dir.path(), name, text);
        let out = legnav(&["scan", "--scene", &path]);
        assert!(!out.status.success(), "{name} was accepted");
        assert_eq!(out.status.code(), Some(1), "{name}: an error exit, not a panic");
        let err = stderr(&out);
        assert!(err.contains(needle) && err.contains(name), "{name}: {err}");
        assert!(!err.contains("panicked"), "{name}: {err}");
    }
    let out = legnav(&["scan", "--scene", "/nonexistent/scene.json"]);
    assert!(!out.status.success() && stderr(&out).contains("reading scene"));
}

#[test]
fn step_writes_a_trace_and_its_resolved_config() {
    let dir = tempfile::tempdir().unwrap();
    let trace = dir.path().join("t.jsonl");
    let t = trace.to_str().unwrap();
    let out = legnav(&[
        "step",
        "--scenario",
        "random",
        "--seed",
        "3",
        "--steps",
        "50",
        "--actions",
        "random",
        "--trace",
        t,
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = std::fs::read_to_string(&trace).unwrap();
    let lines: Vec<Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let ends = lines.iter().filter(|l| !l["outcome"].is_null()).count();
    assert_eq!(lines.len(), 51 + ends, "reset state, one line per step, one per auto-reset");
    let first = &lines[0];
    assert_eq!(first["t"], 0);
    assert!(first["layout"]["circles"].as_array().unwrap().len() == 6);
    let ped = &lines[10]["peds"][0];
    for key in ["id", "x", "y", "heading", "speed", "phase"] {
        assert!(ped[key].is_number(), "pedestrian field {key}");
    }
    assert_eq!(ped["feet"].as_array().unwrap().len(), 2);
    assert!(ped["feet"][0]["stance"].is_boolean() && ped["feet"][1]["x"].is_number());
    assert_eq!(lines[10]["peds"].as_array().unwrap().len(), 12);
    for key in ["progress", "step", "smooth", "speed", "heading", "comfort", "yield", "terminal", "total"] {
        assert!(lines[10]["reward"][key].is_number(), "reward term {key}");
    }
    for key in ["x", "y", "theta", "v", "omega"] {
        assert!(lines[10]["robot"][key].is_number(), "robot field {key}");
    }
    assert!(lines[10]["events"].is_array());
    let config = dir.path().join("t.jsonl.config.toml");
    let resolved = std::fs::read_to_string(config).unwrap();
    assert!(resolved.contains("profile = \"paper\""));
    // The same seed gives the same trace.
    let again = dir.path().join("u.jsonl");
    let out = legnav(&["step", "--seed", "3", "--steps", "50", "--trace", again.to_str().unwrap()]);
    assert!(out.status.success());
    assert_eq!(std::fs::read_to_string(again).unwrap(), text);
}

#[test]
fn step_rejects_unknown_scenarios_and_bad_configs() {
    let dir = tempfile::tempdir().unwrap();
    let t = dir.path().join("t.jsonl");
    let out = legnav(&["step", "--scenario", "nowhere", "--trace", t.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("nowhere") && stderr(&out).contains("random"), "{}", stderr(&out));
    let cfg = write(dir.path(), "bad.toml", "profile = \"paper\"\ndt = 0.15\n");
    let out = legnav(&["step", "--config", &cfg, "--trace", t.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("bad.toml") && stderr(&out).contains("missing field"), "{}", stderr(&out));
}

#[test]
fn bench_sim_prints_the_documented_json() {
    let out = legnav(&["bench", "sim", "--envs", "1,8", "--seconds", "0.2", "--json"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["bench"], "sim");
    let results = v["results"].as_array().unwrap();
    assert_eq!(results.len(), 2);
    assert_eq!(results[1]["envs"], 8);
    assert!(results[1]["threads"].as_u64().unwrap() >= 1);
    assert!(results[1]["env_steps_per_s"].as_f64().unwrap() > 0.0);
    assert_eq!(results[0]["pedestrians"], 12);
}

#[test]
fn scenarios_list_show_and_user_files() {
    let out = legnav(&["scenarios", "list"]);
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 13);
    assert!(lines[7].starts_with("s-corridor ") && lines[7].contains(" test "), "{}", lines[7]);
    assert!(lines[0].starts_with("random ") && lines[0].contains(" train "));
    let out = legnav(&["scenarios", "show", "bottleneck"]);
    assert!(out.status.success());
    let shown = String::from_utf8(out.stdout).unwrap();
    assert!(shown.contains("name = \"bottleneck\"") && shown.contains("gx = U(2.5, 9.5)"));
    let out = legnav(&["scenarios", "show", "nope"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(stderr(&out).contains("no built-in scenario \"nope\"") && !stderr(&out).contains("backtrace"));

    // A user file: the bottleneck with a wider gap, under its own name.
    let dir = tempfile::tempdir().unwrap();
    let user = shown.replace("name = \"bottleneck\"", "name = \"wide-gap\"").replace("1.4", "2.0");
    let path = write(dir.path(), "wide.toml", &user);
    let trace = dir.path().join("t.jsonl");
    let out = legnav(&["step", "--scenario-file", &path, "--steps", "5", "--trace", trace.to_str().unwrap()]);
    assert!(out.status.success(), "{}", stderr(&out));
    let first: Value =
        serde_json::from_str(std::fs::read_to_string(&trace).unwrap().lines().next().unwrap()).unwrap();
    assert_eq!(first["scenario"], "wide-gap");
    // A broken user file names itself and the problem.
    let broken = write(dir.path(), "broken.toml", &user.replace("count = 5", "count = 50"));
    let out = legnav(&["step", "--scenario-file", &broken, "--trace", trace.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(1));
    assert!(stderr(&out).contains("broken.toml") && stderr(&out).contains("slots"), "{}", stderr(&out));
    // A user file may not shadow a built-in.
    let clash = write(dir.path(), "clash.toml", &shown);
    let out = legnav(&["step", "--scenario-file", &clash, "--trace", trace.to_str().unwrap()]);
    assert!(!out.status.success() && stderr(&out).contains("already taken"));
}

fn gif_frames(path: &Path) -> usize {
    let file = std::fs::File::open(path).unwrap();
    let mut decoder = gif::DecodeOptions::new().read_info(file).unwrap();
    let mut n = 0;
    while decoder.read_next_frame().unwrap().is_some() {
        n += 1;
    }
    n
}

#[test]
fn render_live_replay_and_frames() {
    let dir = tempfile::tempdir().unwrap();
    let gif = dir.path().join("ep.gif");
    let out = legnav(&[
        "render",
        "--scenario",
        "s-corridor",
        "--seed",
        "2",
        "--steps",
        "20",
        "--width",
        "360",
        "--height",
        "240",
        "--out",
        gif.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(gif_frames(&gif), 21, "the reset state and one frame per step");

    // Replay a trace: one frame per record.
    let trace = dir.path().join("t.jsonl");
    let out =
        legnav(&["step", "--scenario", "bottleneck", "--steps", "30", "--trace", trace.to_str().unwrap()]);
    assert!(out.status.success());
    let records = std::fs::read_to_string(&trace).unwrap().lines().count();
    let replay = dir.path().join("replay.gif");
    let frames = dir.path().join("frames");
    let out = legnav(&[
        "render",
        "--trace",
        trace.to_str().unwrap(),
        "--width",
        "360",
        "--height",
        "240",
        "--out",
        replay.to_str().unwrap(),
        "--frames",
        frames.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(gif_frames(&replay), records);
    assert_eq!(std::fs::read_dir(&frames).unwrap().count(), records);
    let png = std::fs::read(frames.join("frame_00000.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");

    // One frame.
    let one = dir.path().join("one.png");
    let out = legnav(&["render", "--steps", "3", "--out", one.to_str().unwrap()]);
    assert!(out.status.success());
    assert_eq!(&std::fs::read(&one).unwrap()[1..4], b"PNG");

    // Bad arguments and bad traces are errors, not panics.
    let out = legnav(&["render", "--out", dir.path().join("x.bmp").to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(1));
    assert!(stderr(&out).contains(".gif") && stderr(&out).contains(".png"));
    let bad = write(dir.path(), "bad.jsonl", "{\"t\": 0}\n");
    let out = legnav(&["render", "--trace", &bad, "--out", replay.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(1));
    assert!(stderr(&out).contains("bad.jsonl line 1") && stderr(&out).contains("layout"), "{}", stderr(&out));
}

#[test]
fn model_summary_counts_match_the_public_code() {
    let out = legnav(&["model", "summary", "--model", "calf", "--algo", "tqc", "--json"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    // The public code's Flax summary: SharedEncoder 236,096; each TQC quantile critic 69,657.
    assert_eq!(v["encoder"], 236_096);
    assert_eq!(v["per_critic"], 69_657);
    assert_eq!(v["critics"], 5);
    assert_eq!(v["observation_len"], 662);
    // PPO's heads: the public code's state-independent-σ actor (128·2 + 2 + 2 log σ = 260) and
    // a value MLP 128 → 64 → 1 (8 256 + 65 = 8 321).
    let out = legnav(&["model", "summary", "--model", "calf", "--algo", "ppo", "--json"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        (v["encoder"].as_u64(), v["actor_head"].as_u64(), v["per_critic"].as_u64()),
        (Some(236_096), Some(260), Some(8_321))
    );
    assert_eq!(v["total"], 236_096 + 260 + 8_321);
}

/// `legnav bench learner` on DEVICE with a batch of 8, acting batch 2, three 50 ms windows per figure.
fn tiny_bench_learner(device: &str) -> Output {
    legnav(&[
        "bench",
        "learner",
        "--algo",
        "sac",
        "--device",
        device,
        "--batch",
        "8",
        "--act-batch",
        "2",
        "--seconds",
        "0.05",
        "--rounds",
        "3",
        "--json",
    ])
}

#[test]
fn bench_learner_prints_the_documented_json() {
    let out = tiny_bench_learner("flex");
    assert!(out.status.success(), "{}", stderr(&out));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["bench"], "learner");
    let r = v["results"].as_array().unwrap();
    assert_eq!(r[0]["algo"], "sac");
    assert_eq!(r[0]["batch"], 8);
    assert!(r[0]["grad_steps_per_s"].as_f64().unwrap() > 0.0);
    // Every measurement reports its three windows and their median.
    for x in r {
        let mut rounds: Vec<f64> =
            x["rounds"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        assert_eq!(rounds.len(), 3, "{x}");
        rounds.sort_by(f64::total_cmp);
        let rate = x.get("grad_steps_per_s").or(x.get("obs_per_s")).and_then(Value::as_f64).unwrap();
        assert_eq!(rate, rounds[1], "{x}");
    }
    let cached: Vec<bool> = r[1..].iter().map(|x| x["token_cache"].as_bool().unwrap()).collect();
    assert_eq!(cached, vec![false, true]);
    assert!(r[1..].iter().all(|x| x["act_batch"] == 2 && x["obs_per_s"].as_f64().unwrap() > 0.0));
}

/// `--no-acting` times the gradient steps alone; it cannot be combined with acting sizes.
#[test]
fn bench_learner_without_acting_times_updates_only() {
    let base = ["bench", "learner", "--algo", "sac", "--batch", "8", "--seconds", "0.05", "--no-acting"];
    let out = legnav(&[&base[..], &["--json"]].concat());
    assert!(out.status.success(), "{}", stderr(&out));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let r = v["results"].as_array().unwrap();
    assert_eq!(r.len(), 1, "{v}");
    assert_eq!(r[0]["batch"], 8);
    let out = legnav(&[&base[..], &["--act-batch", "2"]].concat());
    assert!(!out.status.success());
    assert!(stderr(&out).contains("--act-batch"), "{}", stderr(&out));
}

/// The learner's device is a runtime choice: a name that is no device, or a backend this
/// binary was built without, is an error that says what to do; LibTorch runs where built in.
#[test]
fn learner_devices_are_checked_and_run() {
    let bench = tiny_bench_learner;
    let out = bench("gpu");
    assert!(!out.status.success());
    assert!(stderr(&out).contains("unknown device \"gpu\""), "{}", stderr(&out));
    if cfg!(feature = "tch") {
        let out = bench("libtorch");
        assert!(out.status.success(), "{}", stderr(&out));
        let v: Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(v["backend"], "libtorch");
        assert!(v["results"][0]["grad_steps_per_s"].as_f64().unwrap() > 0.0);
    } else {
        for device in ["libtorch", "cuda:0"] {
            let out = bench(device);
            assert!(!out.status.success());
            let feature = if device == "libtorch" { "tch" } else { "cuda" };
            assert!(stderr(&out).contains(&format!("--features {feature}")), "{}", stderr(&out));
        }
    }
    let out = bench("cubecl-cuda:0");
    assert!(!out.status.success(), "no CubeCL CUDA build or GPU here");
    // A training on a GPU this machine lacks stops before it writes anything.
    if Path::new("/dev/nvidia0").exists() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let args = ["train", "--single-process", "--preset", "smoke", "--steps", "8", "--device", "cuda:0"];
    let out = legnav(&[&args[..], &["--run-dir", run.to_str().unwrap()]].concat());
    assert!(!out.status.success());
    let why = if cfg!(feature = "tch") { "sees 0 CUDA device" } else { "--features cuda" };
    assert!(stderr(&out).contains(why), "{}", stderr(&out));
    assert!(!run.exists(), "nothing was written");
}

/// PPO's single-process run: whole rollouts, a checkpoint between them, and a resume that
/// continues the counters; the service refuses the preset (PPO is on-policy).
#[test]
fn train_single_process_ppo_writes_a_run_and_resumes_it() {
    let dir = tempfile::tempdir().unwrap();
    let preset = include_str!("../../service/presets/ppo-quick.toml")
        .replace("envs = 16", "envs = 4")
        .replace("rollout_steps = 128", "rollout_steps = 8")
        .replace("minibatch_size = 512", "minibatch_size = 16")
        .replace("epochs = 6", "epochs = 2")
        .replace("total_env_steps = 500_000", "total_env_steps = 90")
        .replace("checkpoint_every_env_steps = 20_480", "checkpoint_every_env_steps = 64")
        .replace("log_every_env_steps = 2_048", "log_every_env_steps = 32")
        .replace("mlp = [256, 128]", "mlp = [32, 16]");
    let config = write(dir.path(), "tiny-ppo.toml", &preset);
    let run = dir.path().join("run");
    let run_s = run.to_str().unwrap();
    let out = legnav(&["train", "--single-process", "--config", &config, "--run-dir", run_s]);
    assert!(out.status.success(), "{}", stderr(&out));
    let lines = |p: &Path| -> Vec<Value> {
        std::fs::read_to_string(p).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
    };
    // 90 steps round up to three rollouts of 4 envs × 8 steps; two minibatches of 16 per epoch.
    let progress = lines(&run.join("progress.jsonl"));
    let at: Vec<(u64, u64, u64)> = progress
        .iter()
        .map(|l| {
            (
                l["env_steps"].as_u64().unwrap(),
                l["updates"].as_u64().unwrap(),
                l["grad_steps"].as_u64().unwrap(),
            )
        })
        .collect();
    assert_eq!(at, [(32, 1, 4), (64, 2, 8), (96, 3, 12)]);
    assert!(progress[2]["approx_kl"].as_f64().unwrap() >= 0.0, "{}", progress[2]);
    for f in [
        "config.toml",
        "sim.toml",
        "policy.safetensors",
        "checkpoint/state.postcard",
        "checkpoint/optim-model.bpk",
    ] {
        assert!(run.join(f).exists(), "{f} missing");
    }
    let policy = std::fs::read(run.join("policy.safetensors")).unwrap();
    let header = legnav_policy::policy_file::read_policy_header(&policy, "policy").unwrap();
    assert_eq!((header.algo.as_str(), header.updates), ("ppo", 3));
    // The run's config.toml is what a resume uses: a setting read at every iteration (the
    // epochs) may change, one that fixes the rollout is refused by name, nothing touched.
    let config_toml = run.join("config.toml");
    let written = std::fs::read_to_string(&config_toml).unwrap();
    assert!(written.contains("\nepochs = 2\n") && written.contains("\nrollout_steps = 8\n"), "{written}");
    let state = std::fs::read(run.join("checkpoint/state.postcard")).unwrap();
    std::fs::write(&config_toml, written.replace("\nrollout_steps = 8\n", "\nrollout_steps = 16\n")).unwrap();
    let out = legnav(&["train", "--single-process", "--resume", run_s, "--steps", "160"]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("ppo.rollout_steps: 8 → 16: this setting is fixed"), "{}", stderr(&out));
    assert_eq!(std::fs::read(run.join("checkpoint/state.postcard")).unwrap(), state);
    std::fs::write(&config_toml, written.replace("\nepochs = 2\n", "\nepochs = 1\n")).unwrap();
    let out = legnav(&["train", "--single-process", "--resume", run_s, "--steps", "160", "--seed", "5"]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(stderr(&out).contains("epochs: 2 → 1"), "{}", stderr(&out));
    let resolved = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(resolved.contains("\nseed = 5\n"), "the resume's --seed is not in config.toml:\n{resolved}");
    let progress = lines(&run.join("progress.jsonl"));
    let last = progress.last().unwrap();
    // Two more rollouts at one epoch of two minibatches each.
    assert_eq!(
        (last["env_steps"].as_u64(), last["updates"].as_u64(), last["grad_steps"].as_u64()),
        (Some(160), Some(5), Some(16))
    );
    assert_eq!(progress.len(), 5);
    if let Some(series) = common::read_tensorboard(&run.join("tensorboard")) {
        let steps: Vec<u64> = series["loss/value"]
            .as_array()
            .unwrap_or_else(|| panic!("no loss/value in {series}"))
            .iter()
            .map(|p| p[0].as_u64().unwrap())
            .collect();
        assert_eq!(steps, vec![32, 64, 96, 128, 160]);
    }
    // The policy evaluates like any other.
    let eval_dir = dir.path().join("eval");
    let out = tiny_eval(&["--policy", run_s], &eval_dir);
    assert!(out.status.success(), "{}", stderr(&out));
    // The service's learner is off-policy: it refuses the preset and says what to do.
    let out = legnav(&["train", "--config", &config, "--run-dir", dir.path().join("svc").to_str().unwrap()]);
    assert!(!out.status.success() && stderr(&out).contains("--single-process"), "{}", stderr(&out));
    let out = legnav(&["train", "--single-process", "--config", &config, "--run-dir", run_s]);
    assert!(!out.status.success() && stderr(&out).contains("--resume"), "{}", stderr(&out));
}

/// `sac-quick` shrunk to 4 envs and 480 env steps: checkpoints every 240, log lines every 160,
/// 100 updates of batch 8 after 80 warm-up steps.
fn tiny_sac_quick() -> String {
    include_str!("../../service/presets/sac-quick.toml")
        .replace("envs = 16", "envs = 4")
        .replace("total_env_steps = 200_000", "total_env_steps = 480")
        .replace("checkpoint_every_env_steps = 20_000", "checkpoint_every_env_steps = 240")
        .replace("log_every_env_steps = 2_000", "log_every_env_steps = 160")
        .replace("batch_size = 128", "batch_size = 8")
        .replace("learning_starts = 2_000", "learning_starts = 80")
        .replace("updates_per_transition = 0.0625", "updates_per_transition = 0.25")
}

/// A tiny CALF + SAC run: progress lines, checkpoint, policy file, resolved config; resuming
/// continues the step and update counters; a typo in the preset is a named error.
#[test]
fn train_single_process_writes_a_run_and_resumes_it() {
    let dir = tempfile::tempdir().unwrap();
    let preset = tiny_sac_quick();
    let config = write(dir.path(), "tiny.toml", &preset);
    let run = dir.path().join("run");
    let run_s = run.to_str().unwrap();
    let out = legnav(&["train", "--single-process", "--config", &config, "--run-dir", run_s]);
    assert!(out.status.success(), "{}", stderr(&out));
    let lines = |p: &Path| -> Vec<Value> {
        std::fs::read_to_string(p).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
    };
    let progress = lines(&run.join("progress.jsonl"));
    assert_eq!(progress.len(), 3);
    let last = &progress[2];
    assert_eq!(last["env_steps"], 480);
    assert_eq!(last["updates"], 100, "0.25 updates per transition after 80 warm-up steps");
    for f in ["config.toml", "sim.toml", "policy.safetensors", "checkpoint/state.postcard"] {
        assert!(run.join(f).exists(), "{f} missing");
    }
    let resolved = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(resolved.contains("batch_size = 8"), "{resolved}");
    assert!(!run.join("snapshots").exists(), "a preset without keep_policy_snapshots kept some");
    let out = legnav(&[
        "train",
        "--single-process",
        "--resume",
        run_s,
        "--steps",
        "640",
        "--keep-policy-snapshots",
        "--seed",
        "9",
        "--envs",
        "2",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let progress = lines(&run.join("progress.jsonl"));
    let last = progress.last().unwrap();
    assert_eq!(last["env_steps"], 640);
    assert_eq!(last["updates"], 140);
    // The resume's overrides are the run's config from now on (they were once dropped).
    let resolved = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(resolved.contains("\nseed = 9\n") && resolved.contains("\nenvs = 2\n"), "{resolved}");
    // TensorBoard's own reader sees the scalars of both sessions, at their env steps.
    if let Some(series) = common::read_tensorboard(&run.join("tensorboard")) {
        let steps = |tag: &str| -> Vec<u64> {
            series[tag]
                .as_array()
                .unwrap_or_else(|| panic!("no {tag} in {series}"))
                .iter()
                .map(|p| p[0].as_u64().unwrap())
                .collect()
        };
        assert_eq!(steps("loss/critic"), vec![160, 320, 480, 640]);
        assert_eq!(steps("throughput/env_steps_per_s"), vec![160, 320, 480, 640]);
        let alpha = series["train/alpha"][3][1].as_f64().unwrap();
        assert!(alpha > 0.0 && alpha < 1.0, "α {alpha}");
    }
    // From the resume with --keep-policy-snapshots on, each checkpoint keeps its policy (the
    // last at 640 env steps), named by its counts; the run's config.toml says so now.
    let kept = legnav_policy::run_dir::RunDir::new(&run).list_snapshots().unwrap();
    let counts: Vec<(u64, u64)> = kept.iter().map(|k| (k.updates, k.env_steps)).collect();
    assert_eq!(counts, [(140, 640)]);
    assert!(
        std::fs::read_to_string(run.join("config.toml")).unwrap().contains("keep_policy_snapshots = true")
    );
    for k in &kept {
        let header =
            legnav_policy::policy_file::read_policy_header(&std::fs::read(&k.path).unwrap(), "snapshot")
                .unwrap();
        assert_eq!(header.updates, k.updates, "{}", k.path.display());
    }
    // `eval --snapshots` scores each of them into the run's test-suite curve.
    let curve_dir = dir.path().join("curve");
    let out = tiny_eval(&["--snapshots", run_s], &curve_dir);
    assert!(out.status.success(), "{}", stderr(&out));
    let csv = std::fs::read_to_string(curve_dir.join("snapshots.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().skip(1).collect();
    assert_eq!(rows.len(), 1, "{csv}");
    for (row, (updates, steps)) in rows.iter().zip(counts) {
        assert!(row.starts_with(&format!("{updates},{steps},2,")), "{csv}");
    }
    let table = std::fs::read_to_string(curve_dir.join("table.md")).unwrap();
    assert!(table.contains("| run@140 |"), "{table}");
    assert_eq!(&std::fs::read(curve_dir.join("snapshots.png")).unwrap()[1..4], b"PNG");
    // A run that kept none says how to keep them.
    let out =
        legnav(&["eval", "--snapshots", dir.path().to_str().unwrap(), "--out", curve_dir.to_str().unwrap()]);
    assert!(!out.status.success() && stderr(&out).contains("keep_policy_snapshots"), "{}", stderr(&out));
    // The learning curves from the run's TensorBoard scalars.
    let out = legnav(&["report", run_s]);
    assert!(out.status.success(), "{}", stderr(&out));
    let png = std::fs::read(run.join("learning-curves.png")).unwrap();
    assert!(&png[1..4] == b"PNG" && png.len() > 10_000, "{} bytes", png.len());
    // Its milestones: the first and the last logged point with their env and gradient steps
    // (a single-process run has no curriculum).
    let milestones = std::fs::read_to_string(run.join("learning-curves.md")).unwrap();
    assert!(milestones.contains("| first logged | 160 | 20 | 0 s | 0 s |"), "{milestones}");
    assert!(milestones.contains("| last logged | 640 | 140 |"), "{milestones}");
    assert!(String::from_utf8_lossy(&out.stdout).starts_with(&milestones));
    let out = legnav(&["report", dir.path().to_str().unwrap()]);
    assert!(!out.status.success() && stderr(&out).contains("no tensorboard/ directory"), "{}", stderr(&out));
    // Starting over in the same directory is refused instead of overwriting the run.
    let out = legnav(&["train", "--single-process", "--config", &config, "--run-dir", run_s]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("--resume"), "{}", stderr(&out));
    let bad = write(dir.path(), "bad.toml", &preset.replace("batch_size", "batch_sise"));
    let out = legnav(&["train", "--single-process", "--config", &bad, "--run-dir", run_s]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("bad.toml") && stderr(&out).contains("batch_sise"), "{}", stderr(&out));
}

/// `legnav train --resume` on a run that never wrote a checkpoint is an error naming it; it
/// used to start over at step 0 silently.
/// `--single-process --init-policy`: the run starts from the shipped policy, acts with it from
/// its first step, and keeps it bit for bit while its critics warm up; a PPO preset refuses it.
#[test]
fn train_single_process_warm_starts_from_a_policy_file() {
    let dir = tempfile::tempdir().unwrap();
    let preset = common::on_the_shipped_profile(&tiny_sac_quick())
        .replace("learning_starts = 80", "learning_starts = 80\ncritic_warmup_updates = 1_000");
    let config = write(dir.path(), "warm.toml", &preset);
    let shipped = common::shipped_calf_sac();
    let run = dir.path().join("run");
    let out = legnav(&[
        "train",
        "--single-process",
        "--config",
        &config,
        "--init-policy",
        shipped.to_str().unwrap(),
        "--run-dir",
        run.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("warm start: the encoder and actor from a policy file"),
        "{}",
        stderr(&out)
    );
    let (header, _) = legnav_policy::policy_file::load_policy_file(&run.join("policy.safetensors")).unwrap();
    assert_eq!(header.updates, 100);
    assert!(common::policy_tensors(&run.join("policy.safetensors")) == common::policy_tensors(&shipped));
    let resolved = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(
        resolved.contains("init_policy = ") && resolved.contains("critic_warmup_updates = 1000"),
        "{resolved}"
    );
    let out = legnav(&[
        "train",
        "--single-process",
        "--preset",
        "ppo-quick",
        "--init-policy",
        shipped.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("a warm start is for SAC/TQC presets"), "{}", stderr(&out));
}

#[test]
fn resuming_a_run_without_a_checkpoint_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let preset =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../service/presets/smoke.toml"))
            .expect("the smoke preset");
    write(dir.path(), "config.toml", &preset);
    let run = dir.path().to_str().unwrap();
    let out = legnav(&["train", "--resume", run]);
    assert!(!out.status.success(), "{}", stderr(&out));
    assert!(stderr(&out).contains("holds no checkpoint to resume"), "{}", stderr(&out));
    assert!(!dir.path().join("checkpoint").exists());
}

/// An orchestrator state file that exists but cannot be read (here a directory) stops the
/// orchestrator with the path named; it used to start a fresh curriculum at level 0.
#[test]
fn an_unreadable_orchestrator_state_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir(dir.path().join("orchestrator-state.json")).unwrap();
    let run = dir.path().to_str().unwrap();
    let out = legnav(&[
        "orchestrator",
        "--preset",
        "smoke",
        "--run-dir",
        run,
        "--listen",
        "127.0.0.1:0",
        "--learner",
        "http://127.0.0.1:9",
        "--metrics-addr",
        "off",
    ]);
    assert!(!out.status.success(), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("reading the orchestrator state")
            && stderr(&out).contains("orchestrator-state.json"),
        "{}",
        stderr(&out)
    );
}

/// `--log-format json` makes every log line a JSON object with its level and fields.
#[test]
fn json_logs_are_one_object_per_line() {
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("x.png");
    let out = legnav(&[
        "--log-format",
        "json",
        "render",
        "--scenario",
        "random",
        "--steps",
        "3",
        "--out",
        png.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let lines: Vec<Value> = stderr(&out).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let rendered = lines.iter().find(|l| l["fields"]["message"] == "rendered").unwrap();
    assert_eq!(rendered["level"], "INFO");
    assert_eq!(rendered["fields"]["frames"], 4);
}

/// `legnav bench train` times the single-process loop and the service on the same preset and
/// prints the documented JSON; the service keeps the preset's samples-per-insert ratio.
#[test]
fn bench_train_compares_the_service_with_one_process() {
    let out = legnav(&["bench", "train", "--preset", "smoke", "--actors", "1", "--seconds", "3", "--json"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["bench"], "train");
    let r = v["results"].as_array().unwrap();
    let modes: Vec<_> = r.iter().map(|x| (x["mode"].as_str().unwrap(), x["transport"].as_str())).collect();
    assert_eq!(modes, [("single-process", None), ("service", Some("shm")), ("service", Some("grpc"))]);
    assert_eq!(r[0]["envs"], r[1]["envs"]);
    for x in r {
        let (steps, updates) = (x["env_steps"].as_u64().unwrap(), x["grad_steps"].as_u64().unwrap());
        assert!(steps > 0 && updates > 0, "{x}");
        let (rate, update_rate) =
            (x["env_steps_per_s"].as_f64().unwrap(), x["grad_steps_per_s"].as_f64().unwrap());
        // Both rates are their counts over the same window.
        let (window, update_window) = (steps as f64 / rate, updates as f64 / update_rate);
        assert!((window - update_window).abs() < 1e-9 * window, "rates and counts disagree in {x}");
        // smoke: 0.125 gradient steps per transition, held by the limiter in the service. Over
        // a window the debt it allows moves by at most one chunk's updates (4 envs × 16 steps
        // × 0.125 = 8) plus twice its tolerance (2), plus one for snapshots of a moving count.
        let debt_moved = updates as f64 - 0.125 * steps as f64;
        assert!(debt_moved.abs() <= 8.0 + 2.0 * 2.0 + 1.0, "{debt_moved} updates off the ratio in {x}");
    }
    assert!(r[1]["overhead"].as_f64().is_some() && r[2]["overhead"].as_f64().is_some());
}

/// `legnav bench transport` measures chunks and weights over both data planes.
#[test]
fn bench_transport_times_both_data_planes() {
    let out = legnav(&[
        "bench",
        "transport",
        "--clients",
        "1",
        "--subscribers",
        "2",
        "--envs",
        "8",
        "--steps",
        "4",
        "--weights-bytes",
        "100000",
        "--seconds",
        "0.5",
        "--json",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["bench"], "transport");
    let r = v["results"].as_array().unwrap();
    let seen: Vec<_> =
        r.iter().map(|x| (x["transport"].as_str().unwrap(), x["test"].as_str().unwrap())).collect();
    assert_eq!(seen, [("shm", "chunks"), ("shm", "weights"), ("grpc", "chunks"), ("grpc", "weights")]);
    for x in r {
        let p50 = x["p50_ms"].as_f64().unwrap();
        assert!(p50 > 0.0 && p50 < 1000.0, "{x}");
        if x["test"] == "chunks" {
            assert!(x["chunks_per_s"].as_f64().unwrap() > 1.0, "{x}");
            assert!(x["chunk_bytes"].as_u64().unwrap() > 8 * 662 * 4, "{x}");
        } else {
            assert_eq!(x["subscribers"], 2);
        }
    }
}

/// `legnav model average` of a run's last two snapshots (two shipped files of one network,
/// placed as snapshots): the average names its inputs' updates, evaluates, and the command
/// refuses what would lose a file or cannot be averaged, naming the problem.
#[test]
fn model_average_of_a_runs_last_snapshots() {
    let models = concat!(env!("CARGO_MANIFEST_DIR"), "/../models");
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    std::fs::create_dir_all(run.join("snapshots")).unwrap();
    for (file, updates) in
        [("calf-sac-run2-82k", 82_650u64), ("calf-sac-run2-150k", 150_620), ("calf-sac-run2-200k", 200_000)]
    {
        let bytes = std::fs::read(format!("{models}/{file}.safetensors")).unwrap();
        let header = legnav_policy::policy_file::read_policy_header(&bytes, file).unwrap();
        assert_eq!(header.updates, updates, "{file}");
        let name = legnav_policy::run_dir::Snapshot::file_name(updates, updates * 16);
        std::fs::write(run.join("snapshots").join(name), bytes).unwrap();
    }
    let (run_s, avg) = (run.to_str().unwrap(), dir.path().join("avg.safetensors"));
    let avg_s = avg.to_str().unwrap();
    let out = legnav(&["model", "average", "--run", run_s, "--last", "2", "--out", avg_s]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(
        String::from_utf8_lossy(&out.stdout).trim(),
        format!("averaged 2 policy files (updates 150620..=200000) into {avg_s}")
    );
    let header =
        legnav_policy::policy_file::read_policy_header(&std::fs::read(&avg).unwrap(), "avg").unwrap();
    assert_eq!((header.updates, header.averaged_from.clone()), (200_000, Some(vec![150_620, 200_000])));
    let eval_dir = dir.path().join("eval");
    let policy = format!("calf-sac={avg_s}");
    let e = tiny_eval(&["--policy", &policy], &eval_dir);
    assert!(e.status.success(), "{}", stderr(&e));

    let before = std::fs::read(&avg).unwrap();
    let refused = |args: &[&str], why: &str| {
        let out = legnav(args);
        assert!(!out.status.success() && stderr(&out).contains(why), "{args:?}: {}", stderr(&out));
    };
    refused(&["model", "average", "--run", run_s, "--last", "2", "--out", avg_s], "exists; pass --force");
    refused(
        &["model", "average", "--run", run_s, "--last", "4", "--out", avg_s],
        "has 3 policy snapshots, fewer than --last 4",
    );
    refused(&["model", "average", avg_s, "--out", avg_s, "--force"], "at least two policy files");
    let snapshot = legnav_policy::run_dir::RunDir::new(&run).list_snapshots().unwrap()[0].path.clone();
    let snapshot_s = snapshot.to_str().unwrap();
    refused(&["model", "average", snapshot_s, avg_s, "--out", avg_s, "--force"], "is one of the inputs");
    let junk = write(dir.path(), "junk.safetensors", "not a policy");
    refused(
        &["model", "average", snapshot_s, &junk, "--out", avg_s, "--force"],
        "junk.safetensors: not a safetensors file",
    );
    assert_eq!(std::fs::read(&avg).unwrap(), before, "a refused average changed the file there");
    // With --force, an average replaces it: the three snapshots now.
    let out = legnav(&["model", "average", "--run", run_s, "--last", "3", "--out", avg_s, "--force"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let header =
        legnav_policy::policy_file::read_policy_header(&std::fs::read(&avg).unwrap(), "avg").unwrap();
    assert_eq!(header.averaged_from, Some(vec![82_650, 150_620, 200_000]));
    // --every keeps the periodic snapshots: 150 620 is no multiple of 50 (a stop's count).
    let every =
        ["model", "average", "--run", run_s, "--every", "50", "--last", "2", "--out", avg_s, "--force"];
    let out = legnav(&every);
    assert!(out.status.success(), "{}", stderr(&out));
    let header =
        legnav_policy::policy_file::read_policy_header(&std::fs::read(&avg).unwrap(), "avg").unwrap();
    assert_eq!(header.averaged_from, Some(vec![82_650, 200_000]));
    refused(
        &["model", "average", "--run", run_s, "--every", "50000", "--last", "2", "--out", avg_s, "--force"],
        "has 1 policy snapshots at multiples of 50000 updates, fewer than --last 2",
    );
    refused(
        &["model", "average", "--run", run_s, "--every", "0", "--last", "2", "--out", avg_s],
        "--every 0",
    );
}
