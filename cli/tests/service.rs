//! The distributed service with real processes over real gRPC on 127.0.0.1.
#![allow(clippy::unwrap_used)]

mod common;

use common::{Killed, quiet_legnav as legnav, wait_file};

use std::path::Path;
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use legnav_proto::chunk::{ChunkBuilder, Layout};
use legnav_proto::v1 as pb;
use serde_json::Value;

fn wait_addr(dir: &Path) -> String {
    format!("http://{}", wait_file(&dir.join("learner.addr"), 60))
}

/// `legnav learner --preset smoke` in `run` on a free port of 127.0.0.1, plus `extra`, not
/// started yet (for a test that sets its environment).
fn smoke_learner_command(run: &Path, extra: &[&str]) -> Command {
    let mut c = legnav();
    c.args(["learner", "--preset", "smoke", "--run-dir", run.to_str().unwrap(), "--listen", "127.0.0.1:0"])
        .args(extra);
    c
}

/// [`smoke_learner_command`], started.
fn smoke_learner(run: &Path, extra: &[&str]) -> Child {
    smoke_learner_command(run, extra).spawn().unwrap()
}

/// The token the supervised runs of these tests are given (a server without a token admits it).
const SUPERVISED_TOKEN: &str = "tok-supervised-tests-5be1";

fn status(addr: &str) -> Option<Value> {
    let out = Command::new(env!("CARGO_BIN_EXE_legnav"))
        .args(["status", "--addr", addr, "--json"])
        .env("LEGNAV_TOKEN", SUPERVISED_TOKEN)
        .output()
        .ok()?;
    out.status.success().then(|| serde_json::from_slice(&out.stdout).ok()).flatten()
}

/// Polls the status until `ok` holds (or fails the test after `secs`).
fn wait_status(addr: &str, secs: u64, what: &str, ok: impl Fn(&Value) -> bool) -> Value {
    let start = Instant::now();
    let mut last = Value::Null;
    while start.elapsed() < Duration::from_secs(secs) {
        if let Some(s) = status(addr) {
            if ok(&s) {
                return s;
            }
            last = s;
        }
        std::thread::sleep(Duration::from_millis(250));
    }
    panic!("timed out waiting for {what}; last status: {last}");
}

fn signal(pid: u32, sig: nix::sys::signal::Signal) {
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid as i32), sig).unwrap();
}

/// Child processes of `pid` whose command line contains `needle` (from /proc, no pgrep).
fn children(pid: u32, needle: &str) -> Vec<u32> {
    let list = std::fs::read_to_string(format!("/proc/{pid}/task/{pid}/children")).unwrap_or_default();
    list.split_whitespace()
        .filter_map(|p| p.parse::<u32>().ok())
        .filter(|p| {
            let cmd = std::fs::read(format!("/proc/{p}/cmdline")).unwrap_or_default();
            String::from_utf8_lossy(&cmd).replace('\0', " ").contains(needle)
        })
        .collect()
}

fn terminate(child: &mut Child) {
    signal(child.id(), nix::sys::signal::Signal::SIGTERM);
    wait_stopped(child);
}

/// Waits (at most 60 s) for `child` to exit after a SIGTERM, and its status.
fn wait_stopped(child: &mut Child) -> std::process::ExitStatus {
    let start = Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        assert!(start.elapsed() < Duration::from_secs(60), "did not stop on SIGTERM");
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn u(v: &Value, k: &str) -> u64 {
    v[k].as_u64().unwrap_or(0)
}

/// Learner (orchestrator embedded) + one actor: trajectories flow, updates happen, weights
/// versions advance and reach the actor, the curriculum is visible; SIGTERM writes a final
/// checkpoint, and a restarted learner continues from it with monotone counters.
fn two_process_smoke_and_resume(transport: &str) {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let run_s = run.to_str().unwrap();
    let learner = smoke_learner(&run, &["--transport", transport]);
    let mut procs = Killed(vec![learner]);
    let addr = wait_addr(&run);
    let actor = legnav()
        .args(["actor", "--learner", &addr, "--envs", "4", "--chunk-steps", "16", "--transport", transport])
        .spawn()
        .unwrap();
    procs.0.push(actor);
    let s = wait_status(&addr, 80, "updates and weights at the actor", |s| {
        u(s, "learner_updates") > 0
            && u(s, "weights_version") >= 2
            && u(&s["actors"][0], "weights_version") >= 1
    });
    assert!(s["curriculum"]["unlocked"].as_array().unwrap().iter().any(|x| x == "random"));
    assert_eq!(s["rejected_messages"], 0, "{s}");
    assert!(s["actors"][0]["alive"].as_bool().unwrap());
    assert_eq!(s["learning_rate"], 3e-4, "the smoke preset's learning rate: {s}");
    terminate(&mut procs.0[0]);
    assert!(run.join("checkpoint/state.postcard").exists());
    assert!(run.join("policy.safetensors").exists());
    let before = (u(&s, "learner_updates"), u(&s, "weights_version"));
    // Restart with --resume on a new port; the actor reconnects on its own only to the same
    // address, so start a fresh one.
    let _ = std::fs::remove_file(run.join("learner.addr"));
    let learner = legnav()
        .args(["learner", "--run-dir", run_s, "--listen", "127.0.0.1:0", "--resume"])
        .spawn()
        .unwrap();
    procs.0.push(learner);
    let addr = wait_addr(&run);
    let s = status(&addr).unwrap_or(Value::Null);
    let s = if s.is_null() { wait_status(&addr, 20, "status", |_| true) } else { s };
    assert!(
        u(&s, "learner_updates") >= before.0,
        "resumed at {} updates, had {}",
        u(&s, "learner_updates"),
        before.0
    );
    assert!(u(&s, "weights_version") >= before.1, "weights version went back");
    assert!(u(&s, "replay_size") > 0, "replay came back with the checkpoint");
}

#[test]
fn two_process_smoke_over_grpc_and_resume() {
    two_process_smoke_and_resume("grpc");
}

#[test]
fn two_process_smoke_over_shared_memory_and_resume() {
    two_process_smoke_and_resume("shm");
}

/// The learner on LibTorch, the actor on flex: the weights cross backends as policy files, and
/// the run's resolved config names the device.
#[cfg(feature = "tch")]
#[test]
fn a_libtorch_learner_trains_a_flex_actor() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let learner = smoke_learner(&run, &["--device", "libtorch", "--transport", "grpc"]);
    let mut procs = Killed(vec![learner]);
    let addr = wait_addr(&run);
    let actor =
        legnav().args(["actor", "--learner", &addr, "--envs", "4", "--chunk-steps", "16"]).spawn().unwrap();
    procs.0.push(actor);
    let s = wait_status(&addr, 120, "updates and weights at the actor", |s| {
        u(s, "learner_updates") > 0 && u(&s["actors"][0], "weights_version") >= 1
    });
    assert_eq!(s["rejected_messages"], 0, "{s}");
    let config = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(config.contains("device = \"libtorch\""), "{config}");
}

/// A trajectory stream to the learner: where chunks go in, and the acks.
async fn open_stream(
    client: &mut pb::learner_client::LearnerClient<tonic::transport::Channel>,
    depth: usize,
) -> (tokio::sync::mpsc::Sender<pb::TrajectoryChunk>, tonic::Streaming<pb::ChunkAck>) {
    let (tx, rx) = tokio::sync::mpsc::channel(depth);
    let acks =
        client.push_trajectories(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
    (tx, acks)
}

/// Malformed, wrong-shape, NaN, oversize, wrong-version chunks and an unregistered actor are
/// rejected with a reason and counted; the learner keeps serving.
#[test]
fn bad_messages_are_rejected_and_counted() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let learner = smoke_learner(&run, &[]);
    let _procs = Killed(vec![learner]);
    let addr = wait_addr(&run);
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    rt.block_on(async {
        let mut orch = pb::orchestrator_client::OrchestratorClient::connect(addr.clone()).await.unwrap();
        let reg = orch
            .register(pb::RegisterRequest {
                protocol_version: legnav_proto::PROTOCOL_VERSION,
                name: "test".into(),
                requested_id: -1,
                token: String::new(),
            })
            .await
            .unwrap()
            .into_inner();
        let layout = Layout { observation_len: 662, global_len: 14, frame_len: 216 };
        let mut b = ChunkBuilder::new(layout, 2, 1, pb::FloatEncoding::F32);
        let obs = vec![0.5f32; 662];
        b.start(&obs);
        b.record(&[0.0, 0.0], &[0.1], &[false], &[false], &obs, &obs);
        let good = b.finish(reg.actor_id, 0, 0, 1, &[0]);
        let mut nan_rewards = good.rewards.to_vec();
        nan_rewards[..4].copy_from_slice(&f32::NAN.to_le_bytes());
        let bad = vec![
            pb::TrajectoryChunk { protocol_version: 7, ..good.clone() },
            pb::TrajectoryChunk { observation_len: 100, ..good.clone() },
            pb::TrajectoryChunk { rewards: nan_rewards.into(), ..good.clone() },
            pb::TrajectoryChunk { num_envs: 5000, steps: 5000, ..good.clone() },
            pb::TrajectoryChunk { actor_id: 999, ..good.clone() },
            good.clone(),
        ];
        let mut client = pb::learner_client::LearnerClient::connect(addr.clone()).await.unwrap();
        let (tx, mut acks) = open_stream(&mut client, 8).await;
        let mut accepted = Vec::new();
        for c in bad {
            tx.send(c).await.unwrap();
            let ack = acks.message().await.unwrap().unwrap();
            accepted.push((ack.accepted, ack.reason));
        }
        let flags: Vec<bool> = accepted.iter().map(|a| a.0).collect();
        assert_eq!(flags, vec![false, false, false, false, false, true], "{accepted:?}");
        assert!(accepted[0].1.contains("protocol version"), "{}", accepted[0].1);
        assert!(accepted[2].1.contains("non-finite"), "{}", accepted[2].1);
        assert!(accepted[4].1.contains("not registered"), "{}", accepted[4].1);
        // An undecodable message ends that stream, not the learner.
        let s = orch.get_status(pb::StatusRequest {}).await.unwrap().into_inner();
        for reason in ["version", "shape", "non_finite", "oversize", "unknown_actor"] {
            assert_eq!(s.rejected_by_reason.get(reason), Some(&1), "{reason}: {:?}", s.rejected_by_reason);
        }
        assert_eq!(s.transitions_inserted, 1);
        let hb = orch.send_heartbeat(pb::Heartbeat { actor_id: 4242, ..Default::default() }).await;
        assert_eq!(hb.unwrap_err().code(), tonic::Code::PermissionDenied);
        // A stream of nothing but bad chunks is closed after MAX_STRIKES; others are untouched.
        let (tx, mut acks) = open_stream(&mut client, 16).await;
        let bad = pb::TrajectoryChunk { protocol_version: 7, ..good.clone() };
        let mut replies = 0;
        let ended = loop {
            // Once the server has closed the stream the send may fail; the status still comes.
            let _ = tx.send(bad.clone()).await;
            match acks.message().await {
                Ok(Some(_)) => replies += 1,
                Ok(None) => break None,
                Err(status) => break Some(status),
            }
        };
        let status = ended.expect("the stream ended without an error");
        assert_eq!(status.code(), tonic::Code::ResourceExhausted, "{status:?}");
        assert_eq!(replies, legnav_learner::service::MAX_STRIKES, "acks before the cut");
        let (tx, mut acks) = open_stream(&mut client, 2).await;
        tx.send(pb::TrajectoryChunk { seq: 1, ..good.clone() }).await.unwrap();
        assert!(acks.message().await.unwrap().unwrap().accepted, "a fresh stream is served");
    });
}

/// `legnav train --preset smoke` in `dir/run`: the supervisor process, the run directory and
/// the learner's address.
fn supervised_smoke(dir: &Path) -> (Killed, std::path::PathBuf, String) {
    let run = dir.join("run");
    let train = legnav()
        .args(["train", "--preset", "smoke", "--run-dir", run.to_str().unwrap()])
        .env("LEGNAV_TOKEN", SUPERVISED_TOKEN)
        .spawn()
        .unwrap();
    let procs = Killed(vec![train]);
    let addr = wait_addr(&run);
    (procs, run, addr)
}

/// `legnav train`: an actor killed with SIGKILL is restarted by the supervisor, rejoins under
/// its id with recent weights, and the learner keeps training throughout.
#[test]
fn supervisor_restarts_a_killed_actor() {
    let dir = tempfile::tempdir().unwrap();
    let (mut procs, run, addr) = supervised_smoke(dir.path());
    let s = wait_status(&addr, 80, "training under way", |s| {
        u(s, "learner_updates") > 0 && u(s, "weights_version") >= 2
    });
    let inserted = u(&s, "env_steps");
    let supervisor = procs.0[0].id();
    let actors = children(supervisor, " actor ");
    assert_eq!(actors.len(), 1, "one actor child expected");
    let pid = actors[0];
    signal(pid, nix::sys::signal::Signal::SIGKILL);
    // A new actor process appears, registers as actor 0 again and streams again.
    let start = Instant::now();
    loop {
        let now = children(supervisor, " actor ");
        if !now.is_empty() && !now.contains(&pid) {
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(30), "the actor was not restarted");
        std::thread::sleep(Duration::from_millis(100));
    }
    let s = wait_status(&addr, 60, "the restarted actor streaming", |s| {
        u(s, "env_steps") > inserted + 128 && s["actors"].as_array().unwrap().len() == 1
    });
    let lag = u(&s["actors"][0], "policy_lag");
    assert!(lag <= 20, "the rejoined actor runs old weights (lag {lag})");
    // Nothing the learner accepted was lost: every inserted transition is in replay (the
    // smoke replay holds 20 000, far more than this run makes).
    assert_eq!(u(&s, "replay_size"), u(&s, "env_steps"), "accepted transitions went missing: {s}");
    // The supervisor's own /metrics counted the restart.
    let supervisor_metrics = wait_file(&run.join("supervisor-metrics.addr"), 10);
    let text = common::http_get(&supervisor_metrics, "/metrics").unwrap();
    assert!(text.contains("legnav_supervisor_restarts_total{process=\"actor\"} 1"), "{text}");
    assert!(text.contains("legnav_supervised_up{process=\"actor-0\"} 1"), "{text}");
    terminate(&mut procs.0[0]);
    assert!(run.join("checkpoint/state.postcard").exists(), "final checkpoint on SIGTERM");
}

/// `legnav train` restarts a SIGKILLed learner from its checkpoint (counters monotone, actors
/// restarted against its new port, training goes on); and when the supervisor itself is
/// SIGKILLed, its children notice and stop, the learner with a final checkpoint.
#[test]
fn supervisor_restarts_a_killed_learner_and_no_child_outlives_it() {
    let dir = tempfile::tempdir().unwrap();
    let (mut procs, run, addr) = supervised_smoke(dir.path());
    // Past the first checkpoint (every 100 updates in the smoke preset).
    wait_status(&addr, 120, "a checkpoint", |s| u(s, "learner_updates") > 110);
    assert!(run.join("checkpoint/state.postcard").exists());
    let supervisor = procs.0[0].id();
    let learners = children(supervisor, " learner ");
    assert_eq!(learners.len(), 1);
    signal(learners[0], nix::sys::signal::Signal::SIGKILL);
    let start = Instant::now();
    let new_addr = loop {
        let now = children(supervisor, " learner ");
        if let (Some(&pid), Ok(a)) = (now.first(), std::fs::read_to_string(run.join("learner.addr")))
            && pid != learners[0]
            && format!("http://{}", a.trim()) != addr
        {
            break format!("http://{}", a.trim());
        }
        assert!(start.elapsed() < Duration::from_secs(60), "the learner was not restarted");
        std::thread::sleep(Duration::from_millis(100));
    };
    let resumed = wait_status(&new_addr, 60, "the restarted learner", |s| u(s, "learner_updates") >= 100);
    let at = u(&resumed, "learner_updates");
    wait_status(&new_addr, 90, "training going on after the restart", |s| {
        u(s, "learner_updates") > at + 20
            && s["actors"].as_array().is_some_and(|a| a.iter().any(|x| x["alive"] == true))
    });

    let family: Vec<u32> =
        children(supervisor, " learner ").into_iter().chain(children(supervisor, " actor ")).collect();
    assert_eq!(family.len(), 2, "a learner and an actor");
    let updates = u(&status(&new_addr).unwrap(), "learner_updates");
    signal(supervisor, nix::sys::signal::Signal::SIGKILL);
    let _ = procs.0[0].wait();
    let start = Instant::now();
    let alive = |pid: u32| {
        std::fs::read_to_string(format!("/proc/{pid}/stat"))
            .is_ok_and(|s| s.rsplit(')').next().is_some_and(|rest| !rest.trim_start().starts_with('Z')))
    };
    while family.iter().any(|&p| alive(p)) {
        assert!(start.elapsed() < Duration::from_secs(30), "children outlived their supervisor: {family:?}");
        std::thread::sleep(Duration::from_millis(200));
    }
    // Its final checkpoint holds the weights of (nearly) its last update: they are published
    // every 4 updates, while the periodic checkpoints come every 100.
    let policy = std::fs::read(run.join("policy.safetensors")).unwrap();
    let header = legnav_policy::policy_file::read_policy_header(&policy, "policy").unwrap();
    assert!(
        header.updates + 4 >= updates,
        "last checkpoint at {} updates, the learner had {updates}",
        header.updates
    );
}

/// Strict lock-step (tolerance 0: the ack waits for the updates a chunk pays for), one actor
/// with chunks of one step and weights published after every update: the service makes the
/// single-process loop's updates. After the same env steps the learner's policy equals the
/// single-process trainer's bit for bit (every loss on the way was the same, or they would
/// have drifted apart). The preset sets every terminal reward over the profile's: the actor
/// is handed them when it registers, or the episodes that ended would have been rewarded
/// otherwise and the two learners would differ.
#[test]
fn lock_step_service_reproduces_the_single_process_learner() {
    use legnav_policy::acting::ActMode;
    use legnav_policy::offpolicy::OffPolicy;
    use legnav_policy::trainer::{OffPolicyTrainer, actor_seeds};
    use legnav_service::preset::TrainPreset;
    use legnav_sim::batch::BatchEnv;
    use legnav_sim::{SimConfig, SimModel, VecEnv};
    use rand::SeedableRng;

    let mut preset = TrainPreset::builtin("smoke").unwrap();
    preset.learner.learning_starts = 64;
    preset.service.tolerance_updates = 0.0;
    preset.service.publish_every_updates = 1;
    preset.service.chunk_steps = 1;
    preset.curriculum.enabled = false;
    preset.sim.terminal_rewards = legnav_sim::config::TerminalRewardOverrides {
        goal: Some(23.0),
        obstacle: Some(-31.0),
        wall: Some(-32.0),
        active: Some(-47.0),
        passive: Some(-9.0),
        timeout: Some(-11.0),
    };
    let (envs, steps) = (4usize, 48usize);
    let updates = ((envs * steps - 64) as f64 * preset.learner.updates_per_transition) as u64;

    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let config = dir.path().join("lockstep.toml");
    std::fs::write(&config, preset.to_toml()).unwrap();
    let learner = legnav()
        .args(["learner", "--config", config.to_str().unwrap(), "--run-dir", run.to_str().unwrap()])
        .args(["--listen", "127.0.0.1:0", "--transport", "shm"])
        .spawn()
        .unwrap();
    let mut procs = Killed(vec![learner]);
    let addr = wait_addr(&run);
    let mut actor = legnav()
        .args(["actor", "--learner", &addr, "--id", "0", "--envs", &envs.to_string(), "--chunk-steps", "1"])
        .args(["--max-steps", &(envs * steps).to_string(), "--transport", "shm"])
        .spawn()
        .unwrap();
    let start = Instant::now();
    while actor.try_wait().unwrap().is_none() {
        assert!(start.elapsed() < Duration::from_secs(120), "the actor did not finish its steps");
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(actor.wait().unwrap().success());
    let s = status(&addr).unwrap();
    assert_eq!(u(&s, "env_steps"), (envs * steps) as u64);
    assert_eq!(u(&s, "learner_updates"), updates, "strict lock-step took other updates: {s}");
    terminate(&mut procs.0[0]);
    let (_, service_policy) = legnav_policy::policy_file::load_policy(
        &std::fs::read(run.join("policy.safetensors")).unwrap(),
        "service",
    )
    .unwrap();

    // The same run in one process.
    let sim = preset.sim.sim_config().unwrap();
    assert_ne!(sim.reward.terminal, SimConfig::profile(&preset.sim.profile).unwrap().reward.terminal);
    let learner = OffPolicy::new(preset.learner.clone(), sim.observation_len(), 2, preset.seed).unwrap();
    let mut trainer = OffPolicyTrainer::like_service(learner, preset.seed, preset.run.replay_capacity);
    let model = SimModel::new(sim.clone()).unwrap();
    let mut settings = model.settings_for(&["random"], preset.sim.max_goal_distance).unwrap();
    settings.ghost_probability = preset.sim.ghost_probability;
    let mut venv = VecEnv::with_model(model, envs, actor_seeds(preset.seed, 0).0, settings).unwrap();
    trainer.begin(&mut venv).unwrap();
    for _ in 0..steps {
        trainer.step(&mut venv).unwrap();
    }
    assert_eq!(trainer.progress().updates, updates);
    assert!(trainer.progress().episodes > 0, "no episode ended: the terminal rewards were not tried");
    let obs = venv.observations().to_vec();
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(0);
    let single = trainer.learner.policy().act(&obs, envs, ActMode::Deterministic, &mut rng);
    let service = service_policy.act(&obs, envs, ActMode::Deterministic, &mut rng);
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&single), bits(&service), "single {single:?} service {service:?}");
}

/// With a run token: every call must present it. An actor with the right token trains, one
/// with a wrong token is refused and counted, `legnav status` needs it too, and the token
/// never appears in the logs.
#[test]
fn the_run_token_guards_every_call_and_is_never_logged() {
    let token = "tok-3f9a1c77e2";
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let token_file = dir.path().join("token");
    std::fs::write(&token_file, format!("{token}\n")).unwrap();
    let log = dir.path().join("learner.log");
    let learner = Command::new(env!("CARGO_BIN_EXE_legnav"))
        .args(["learner", "--preset", "smoke", "--run-dir", run.to_str().unwrap(), "--listen", "127.0.0.1:0"])
        .env("LEGNAV_TOKEN", token)
        .env("RUST_LOG", "debug")
        .stdout(std::fs::File::create(&log).unwrap())
        .stderr(std::fs::File::create(dir.path().join("learner.err")).unwrap())
        .spawn()
        .unwrap();
    let mut procs = Killed(vec![learner]);
    let addr = wait_addr(&run);
    // Wrong token: refused at once, the actor exits with the reason.
    let wrong = Command::new(env!("CARGO_BIN_EXE_legnav"))
        .args(["actor", "--learner", &addr, "--envs", "2", "--connect-timeout", "5"])
        .env("LEGNAV_TOKEN", "not-the-token")
        .output()
        .unwrap();
    assert!(!wrong.status.success());
    let err = String::from_utf8_lossy(&wrong.stderr);
    assert!(err.contains("token"), "{err}");
    // No token at all for `legnav status`: refused; from the file: served.
    let out = Command::new(env!("CARGO_BIN_EXE_legnav"))
        .args(["status", "--addr", &addr, "--json"])
        .env_remove("LEGNAV_TOKEN")
        .output()
        .unwrap();
    assert!(!out.status.success(), "status without the token was served");
    let status_with_token = || {
        let out = Command::new(env!("CARGO_BIN_EXE_legnav"))
            .args(["status", "--addr", &addr, "--json", "--token-file", token_file.to_str().unwrap()])
            .env_remove("LEGNAV_TOKEN")
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        serde_json::from_slice::<Value>(&out.stdout).unwrap()
    };
    let right = legnav()
        .args(["actor", "--learner", &addr, "--envs", "4", "--token-file", token_file.to_str().unwrap()])
        .env_remove("LEGNAV_TOKEN")
        .spawn()
        .unwrap();
    procs.0.push(right);
    let start = Instant::now();
    let s = loop {
        let s = status_with_token();
        if u(&s, "env_steps") > 0 {
            break s;
        }
        assert!(start.elapsed() < Duration::from_secs(60), "the actor with the token never trained: {s}");
        std::thread::sleep(Duration::from_millis(250));
    };
    assert!(u(&s["rejected_by_reason"], "auth") >= 2, "refusals not counted: {s}");
    terminate(&mut procs.0[0]);
    for f in ["learner.log", "learner.err"] {
        let text = std::fs::read_to_string(dir.path().join(f)).unwrap();
        assert!(!text.contains(token), "{f} shows the token");
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// The orchestrator as a process of its own (`legnav orchestrator`, as on a cluster):
/// learner, orchestrator and an actor; the status the orchestrator serves shows the learner's
/// counters and the actor; restarted, the orchestrator restores its curriculum from its state
/// file and the actor rejoins it by itself while the learner trains on.
#[test]
fn a_separate_orchestrator_runs_the_curriculum_and_survives_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let (lrun, orun) = (dir.path().join("learner"), dir.path().join("orchestrator"));
    let (l, o) = (format!("127.0.0.1:{}", free_port()), format!("127.0.0.1:{}", free_port()));
    let (lurl, ourl) = (format!("http://{l}"), format!("http://{o}"));
    let learner = legnav()
        .args(["learner", "--preset", "smoke", "--run-dir", lrun.to_str().unwrap(), "--listen", &l])
        .args(["--orchestrator", &ourl, "--transport", "grpc"])
        .spawn()
        .unwrap();
    let orchestrator_cmd = || {
        legnav()
            .args(["orchestrator", "--preset", "smoke", "--run-dir", orun.to_str().unwrap()])
            .args(["--listen", &o, "--learner", &lurl])
            .spawn()
            .unwrap()
    };
    let mut procs = Killed(vec![learner, orchestrator_cmd()]);
    let actor = legnav()
        .args(["actor", "--learner", &lurl, "--orchestrator", &ourl, "--envs", "4", "--transport", "grpc"])
        .spawn()
        .unwrap();
    procs.0.push(actor);
    let s = wait_status(&ourl, 90, "training through a separate orchestrator", |s| {
        u(s, "learner_updates") > 0
            && u(&s["actors"][0], "weights_version") >= 1
            && u(&s["recent_outcomes"], "episodes") > 0
    });
    assert_eq!(s["rejected_messages"], 0, "{s}");
    let (version, steps) = (u(&s["curriculum"], "version"), u(&s, "env_steps"));
    terminate(&mut procs.0[1]);
    let saved: Value =
        serde_json::from_str(&std::fs::read_to_string(orun.join("orchestrator-state.json")).unwrap())
            .unwrap();
    let saved_version = saved["version"].as_u64().unwrap();
    assert!(saved_version >= version, "saved {saved} after seeing version {version}");
    std::thread::sleep(Duration::from_millis(500));
    procs.0[1] = orchestrator_cmd();
    let s = wait_status(&ourl, 60, "the actor back with the restarted orchestrator", |s| {
        u(s, "env_steps") > steps && s["actors"][0]["alive"].as_bool() == Some(true)
    });
    assert!(u(&s["curriculum"], "version") >= saved_version, "curriculum went back: {s}");
}

/// A learner serving shared memory killed with SIGKILL leaves its iceoryx2 node behind; the
/// restarted learner removes it on start, opens the run's services again, and a new actor
/// trains through them. The test's processes run under their own iceoryx2 file prefix
/// (`LEGNAV_SHM_PREFIX`): under the shared default, a process of another test running at the
/// same time could clean up the killed nodes first and leave the restarted learner nothing to
/// remove.
#[test]
fn a_restarted_learner_removes_what_a_killed_one_left_in_shared_memory() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let run_s = run.to_str().unwrap();
    let prefix = format!("legnav_restart_test_{}_", std::process::id());
    let learner = |resume: bool, log: &str| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_legnav"));
        c.args(["learner", "--preset", "smoke", "--run-dir", run_s, "--listen", "127.0.0.1:0"])
            .args(["--transport", "shm", "--metrics-addr", "off"])
            .env("LEGNAV_SHM_PREFIX", &prefix)
            .env("RUST_LOG", "info")
            .env("NO_COLOR", "1")
            .stdout(std::fs::File::create(dir.path().join(format!("{log}.out"))).unwrap())
            .stderr(std::fs::File::create(dir.path().join(format!("{log}.err"))).unwrap());
        if resume {
            c.arg("--resume");
        }
        c.spawn().unwrap()
    };
    let actor = |addr: &str| {
        legnav()
            .args(["actor", "--learner", addr, "--envs", "4", "--transport", "shm", "--id", "0"])
            .args(["--connect-timeout", "20", "--metrics-addr", "off"])
            .env("LEGNAV_SHM_PREFIX", &prefix)
            .spawn()
            .unwrap()
    };
    let mut procs = Killed(vec![learner(false, "first")]);
    let addr = wait_addr(&run);
    procs.0.push(actor(&addr));
    wait_status(&addr, 80, "training over shared memory", |s| u(s, "learner_updates") > 0);
    for p in procs.0.iter_mut() {
        let _ = p.kill();
        let _ = p.wait();
    }
    let _ = std::fs::remove_file(run.join("learner.addr"));
    // `--resume` only where the killed learner got to write a checkpoint (it is an error
    // without one).
    procs.0 = vec![learner(run.join("checkpoint/state.postcard").exists(), "second")];
    let addr = wait_addr(&run);
    let before = u(&status(&addr).unwrap_or(Value::Null), "env_steps");
    procs.0.push(actor(&addr));
    wait_status(&addr, 60, "training again after the restart", |s| u(s, "env_steps") > before + 64);
    let log = std::fs::read_to_string(dir.path().join("second.out")).unwrap()
        + &std::fs::read_to_string(dir.path().join("second.err")).unwrap();
    assert!(log.contains("removed shared-memory resources of dead processes"), "no cleanup logged:\n{log}");
}

/// An actor under another iceoryx2 file prefix than its learner's cannot see the learner's
/// services; its error says which prefix it is under and that the learner must share it.
#[test]
fn an_actor_under_another_shared_memory_prefix_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let learner = smoke_learner_command(&run, &["--transport", "shm", "--metrics-addr", "off"])
        .env("LEGNAV_SHM_PREFIX", format!("legnav_learner_side_{}_", std::process::id()))
        .spawn()
        .unwrap();
    let mut procs = Killed(vec![learner]);
    let addr = wait_addr(&run);
    let actor_prefix = format!("legnav_actor_side_{}_", std::process::id());
    let log = dir.path().join("actor.err");
    procs.0.push(
        legnav()
            .args(["actor", "--learner", &addr, "--envs", "2", "--transport", "shm", "--id", "0"])
            .args(["--connect-timeout", "2", "--metrics-addr", "off"])
            .env("LEGNAV_SHM_PREFIX", &actor_prefix)
            .env("NO_COLOR", "1")
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .unwrap(),
    );
    let deadline = Instant::now() + Duration::from_secs(60);
    let wanted = format!("LEGNAV_SHM_PREFIX=\"{actor_prefix}\": the learner must have the same");
    loop {
        let text = std::fs::read_to_string(&log).unwrap_or_default();
        if text.contains(&wanted) {
            assert!(text.contains("no learner served"), "{text}");
            break;
        }
        assert!(Instant::now() < deadline, "no error naming the prefix in 60 s:\n{text}");
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// `openssl` runs, or the test skips (it is on every Debian machine this project uses).
fn openssl(dir: &Path, args: &[&str]) -> bool {
    Command::new("openssl")
        .args(args)
        .current_dir(dir)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// A CA, a certificate for 127.0.0.1 and one for an actor, made with the openssl CLI.
fn test_pki(dir: &Path) -> bool {
    const NEW_EC_KEY: [&str; 5] = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes"];
    std::fs::write(dir.join("san.ext"), "subjectAltName=IP:127.0.0.1,DNS:localhost\n").unwrap();
    fn request<'a>(extra: &[&'a str]) -> Vec<&'a str> {
        [&["req"][..], &NEW_EC_KEY, extra].concat()
    }
    openssl(
        dir,
        &request(&["-x509", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2", "-subj", "/CN=legnav CA"]),
    ) && ["server", "actor"].iter().all(|name| {
        let (key, csr, pem, subject) =
            (format!("{name}.key"), format!("{name}.csr"), format!("{name}.pem"), format!("/CN={name}"));
        let sign = ["x509", "-req", "-in", &csr, "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial"];
        openssl(dir, &request(&["-keyout", &key, "-out", &csr, "-subj", &subject]))
            && openssl(dir, &[&sign[..], &["-out", &pem, "-days", "2", "-extfile", "san.ext"]].concat())
    })
}

/// Mutual TLS: a learner with a certificate and the CA requires client certificates; an
/// actor with its own certificate trains over `https://`, one without is refused, and so is a
/// plain-text client.
#[test]
fn mutual_tls_admits_certified_actors_only() {
    let dir = tempfile::tempdir().unwrap();
    let pki = dir.path();
    if !test_pki(pki) {
        eprintln!("SKIPPED: openssl could not make test certificates");
        return;
    }
    let p = |f: &str| pki.join(f).to_str().unwrap().to_string();
    let run = dir.path().join("run");
    let (ca, cert, key) = (p("ca.pem"), p("server.pem"), p("server.key"));
    let learner = smoke_learner(
        &run,
        &["--transport", "grpc", "--tls-ca", &ca, "--tls-cert", &cert, "--tls-key", &key],
    );
    let mut procs = Killed(vec![learner]);
    let port = wait_file(&run.join("learner.addr"), 60).rsplit(':').next().unwrap().to_string();
    let url = format!("https://127.0.0.1:{port}");
    let tls_status = |cert: bool| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_legnav"));
        c.args(["status", "--addr", &url, "--json", "--tls-ca", &p("ca.pem")]);
        if cert {
            c.args(["--tls-cert", &p("actor.pem"), "--tls-key", &p("actor.key")]);
        }
        c.output().unwrap()
    };
    // Without a client certificate the handshake fails; plain text fails too.
    assert!(!tls_status(false).status.success(), "a client without a certificate got in");
    let plain = Command::new(env!("CARGO_BIN_EXE_legnav"))
        .args(["status", "--addr", &format!("http://127.0.0.1:{port}"), "--json"])
        .output()
        .unwrap();
    assert!(!plain.status.success(), "a plain-text client got in");
    let uncertified = legnav()
        .args(["actor", "--learner", &url, "--envs", "1", "--connect-timeout", "3", "--tls-ca", &p("ca.pem")])
        .status()
        .unwrap();
    assert!(!uncertified.success(), "an actor without a certificate got in");
    let actor = legnav()
        .args(["actor", "--learner", &url, "--envs", "4", "--transport", "grpc", "--tls-ca", &p("ca.pem")])
        .args(["--tls-cert", &p("actor.pem"), "--tls-key", &p("actor.key")])
        .spawn()
        .unwrap();
    procs.0.push(actor);
    let start = Instant::now();
    loop {
        let out = tls_status(true);
        if out.status.success() {
            let s: Value = serde_json::from_slice(&out.stdout).unwrap();
            if u(&s, "learner_updates") > 0 && u(&s["actors"][0], "weights_version") >= 1 {
                break;
            }
        }
        assert!(start.elapsed() < Duration::from_secs(90), "no training over mutual TLS");
        std::thread::sleep(Duration::from_millis(300));
    }
}

/// An actor asking for shared memory from a learner that serves gRPC only is told what to do.
#[test]
fn shared_memory_from_a_grpc_only_learner_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let learner = smoke_learner(&run, &["--transport", "grpc", "--metrics-addr", "off"]);
    let _procs = Killed(vec![learner]);
    let addr = wait_addr(&run);
    let out = Command::new(env!("CARGO_BIN_EXE_legnav"))
        .args(["actor", "--learner", &addr, "--envs", "1", "--transport", "shm", "--metrics-addr", "off"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no shared-memory data plane") && err.contains("--transport grpc"), "{err}");
}

/// `legnav actor --config PRESET` takes the preset's envs per actor and chunk steps (clusters
/// mount one preset into every role).
#[test]
fn an_actor_takes_its_batch_from_the_preset() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let learner = smoke_learner(&run, &["--transport", "grpc", "--metrics-addr", "off"]);
    let _procs = Killed(vec![learner]);
    let addr = wait_addr(&run);
    let mut preset = legnav_service::preset::TrainPreset::builtin("smoke").unwrap();
    (preset.service.envs_per_actor, preset.service.chunk_steps) = (3, 8);
    let config = dir.path().join("preset.toml");
    std::fs::write(&config, preset.to_toml()).unwrap();
    // 48 steps are exactly two chunks of 3 envs × 8 steps; the default 16 × 16 would overshoot.
    let status = legnav()
        .args(["actor", "--learner", &addr, "--config", config.to_str().unwrap(), "--max-steps", "48"])
        .args(["--transport", "grpc", "--metrics-addr", "off"])
        .status()
        .unwrap();
    assert!(status.success());
    let s = wait_status(&addr, 10, "the actor's steps", |s| u(s, "env_steps") > 0);
    assert_eq!(u(&s, "env_steps"), 48, "{s}");
}

/// A learner thread that panics (injected after 3 updates) ends its process with an error
/// instead of leaving a server that acknowledges nothing; the supervisor (tested with a killed
/// learner) then restarts it from its checkpoint.
#[test]
fn a_panicked_learner_thread_ends_the_process_with_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let learner = legnav()
        .args(["learner", "--preset", "smoke", "--run-dir", run.to_str().unwrap(), "--listen", "127.0.0.1:0"])
        .args(["--metrics-addr", "off"])
        .env(legnav_learner::PANIC_AT_UPDATE_ENV, "3")
        .stderr(std::fs::File::create(dir.path().join("learner.err")).unwrap())
        .spawn()
        .unwrap();
    let mut procs = Killed(vec![learner]);
    let addr = wait_addr(&run);
    let actor = legnav()
        .args(["actor", "--learner", &addr, "--envs", "4", "--chunk-steps", "16", "--id", "0"])
        .args(["--metrics-addr", "off", "--connect-timeout", "5"])
        .spawn()
        .unwrap();
    procs.0.push(actor);
    let start = Instant::now();
    let status = loop {
        if let Some(status) = procs.0[0].try_wait().unwrap() {
            break status;
        }
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "the learner outlived its panicked thread:\n{}",
            std::fs::read_to_string(dir.path().join("learner.err")).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(200));
    };
    let err = std::fs::read_to_string(dir.path().join("learner.err")).unwrap();
    assert!(!status.success(), "exit status {status}");
    assert!(err.contains("learner thread panicked"), "{err}");
    assert!(!run.join("learner.addr").exists(), "the address file outlived the learner");
}

/// SIGTERM to `legnav train` run with a token: the supervisor's shutdown call carries the token
/// (it was refused without, the learner was killed 30 s later and the final checkpoint lost,
/// with exit status 0), the learner confirms its final checkpoint and the run exits cleanly.
#[test]
fn sigterm_with_a_token_gets_a_final_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let token = dir.path().join("token");
    std::fs::write(&token, "tok-0123456789abcdef").unwrap();
    let log = dir.path().join("train.err");
    let train = legnav()
        .args(["train", "--preset", "smoke", "--run-dir", run.to_str().unwrap()])
        .args(["--token-file", token.to_str().unwrap()])
        .env("NO_COLOR", "1")
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    let mut procs = Killed(vec![train]);
    wait_addr(&run);
    std::thread::sleep(Duration::from_secs(3));
    terminate(&mut procs.0[0]);
    let status = procs.0[0].wait().unwrap();
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(status.success(), "exit {status}:\n{text}");
    assert!(text.contains("learner stopped") && text.contains("checkpoint=true"), "{text}");
    assert!(!text.contains("did not confirm"), "{text}");
    assert!(run.join("checkpoint/state.postcard").exists());
}

/// SIGTERM to the whole process group of `legnav train` (what `timeout`, Ctrl-C in a terminal
/// and job schedulers send): the learner, in a group of its own, hears it from the supervisor
/// only, so its final checkpoint is confirmed (it stopped by itself before, and the supervisor's
/// shutdown call went unanswered: "did not confirm its final checkpoint", exit status 1).
#[test]
fn a_signal_to_the_runs_process_group_gets_a_confirmed_checkpoint() {
    use std::os::unix::process::CommandExt;
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let log = dir.path().join("train.err");
    let train = legnav()
        .args(["train", "--preset", "smoke", "--run-dir", run.to_str().unwrap()])
        .env("NO_COLOR", "1")
        .stderr(std::fs::File::create(&log).unwrap())
        .process_group(0)
        .spawn()
        .unwrap();
    let mut procs = Killed(vec![train]);
    wait_addr(&run);
    std::thread::sleep(Duration::from_secs(3));
    let group = nix::unistd::Pid::from_raw(-(procs.0[0].id() as i32));
    nix::sys::signal::kill(group, nix::sys::signal::Signal::SIGTERM).unwrap();
    let status = wait_stopped(&mut procs.0[0]);
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(status.success(), "exit {status}:\n{text}");
    assert!(text.contains("learner stopped") && text.contains("checkpoint=true"), "{text}");
    assert!(!text.contains("did not confirm"), "{text}");
}

/// A default `legnav train` is authenticated: it makes a random token in RUN_DIR/token,
/// readable by its owner only, for its children; `legnav status` without it is refused, and
/// `legnav status --run-dir` finds both the address and the token there.
#[test]
fn a_default_train_run_makes_its_own_token() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let train = legnav()
        .args(["train", "--preset", "smoke", "--run-dir", run.to_str().unwrap()])
        .env_remove("LEGNAV_TOKEN")
        .spawn()
        .unwrap();
    let mut procs = Killed(vec![train]);
    let addr = wait_addr(&run);
    let token_file = run.join("token");
    let token = std::fs::read_to_string(&token_file).unwrap();
    assert!(token.len() == 64 && token.bytes().all(|b| b.is_ascii_hexdigit()), "{token:?}");
    let mode = std::fs::metadata(&token_file).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o600, "the token file is readable by others");
    let status = |args: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_legnav"))
            .args(["status", "--json"])
            .args(args)
            .env_remove("LEGNAV_TOKEN")
            .output()
            .unwrap()
    };
    let start = Instant::now();
    let served = loop {
        let out = status(&["--run-dir", run.to_str().unwrap()]);
        if out.status.success() {
            break serde_json::from_slice::<Value>(&out.stdout).unwrap();
        }
        assert!(start.elapsed() < Duration::from_secs(60), "{}", String::from_utf8_lossy(&out.stderr));
        std::thread::sleep(Duration::from_millis(200));
    };
    assert_eq!(served["run_id"], "run", "{served}");
    let refused = status(&["--addr", &addr]);
    assert!(!refused.status.success(), "status without the run's token was served");
    terminate(&mut procs.0[0]);
    assert!(procs.0[0].wait().unwrap().success());
    // The learner exited by itself (it removes its address file last), not killed by the
    // supervisor's deadline.
    assert!(!run.join("learner.addr").exists(), "the learner was killed instead of exiting");
}

/// A learner or an orchestrator told to listen beyond loopback with neither a token nor TLS
/// refuses to start, says what to give it, and creates nothing.
#[test]
fn serving_beyond_loopback_needs_a_token_or_tls() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let run_s = run.to_str().unwrap();
    for args in [
        vec!["learner", "--preset", "smoke", "--run-dir", run_s, "--listen", "0.0.0.0:0"],
        vec![
            "orchestrator",
            "--preset",
            "smoke",
            "--run-dir",
            run_s,
            "--listen",
            "0.0.0.0:0",
            "--learner",
            "http://127.0.0.1:9",
        ],
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_legnav"))
            .args(&args)
            .env_remove("LEGNAV_TOKEN")
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} started");
        assert!(err.contains("beyond loopback") && err.contains("--insecure"), "{err}");
        assert!(!run.exists(), "{args:?} created its run directory");
    }
}

/// A service run whose preset keeps policy snapshots: every learner checkpoint, the final one
/// at SIGTERM included, leaves the policy of exactly its updates in `snapshots/`, named by its
/// updates and env steps.
#[test]
fn a_service_run_keeps_a_policy_snapshot_at_each_checkpoint() {
    let mut preset = legnav_service::preset::TrainPreset::builtin("smoke").unwrap();
    preset.run.keep_policy_snapshots = true;
    preset.service.checkpoint_every_updates = 20;
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let config = dir.path().join("snapshots.toml");
    std::fs::write(&config, preset.to_toml()).unwrap();
    let train = legnav()
        .args(["train", "--config", config.to_str().unwrap(), "--run-dir", run.to_str().unwrap()])
        .env("LEGNAV_TOKEN", SUPERVISED_TOKEN)
        .spawn()
        .unwrap();
    let mut procs = Killed(vec![train]);
    let addr = wait_addr(&run);
    let s = wait_status(&addr, 120, "two checkpoints' worth of updates", |s| u(s, "learner_updates") >= 45);
    terminate(&mut procs.0[0]);
    assert!(wait_stopped(&mut procs.0[0]).success());
    let kept = legnav_policy::run_dir::RunDir::new(&run).list_snapshots().unwrap();
    let updates: Vec<u64> = kept.iter().map(|k| k.updates).collect();
    assert!(updates.len() >= 3 && updates[..2] == [20, 40], "kept at {updates:?}");
    let last = kept.last().unwrap();
    assert!(last.updates >= u(&s, "learner_updates"), "the final checkpoint kept no snapshot: {updates:?}");
    assert!(kept.windows(2).all(|w| w[0].env_steps <= w[1].env_steps), "{kept:?}");
    assert!(kept[0].env_steps > 0);
    for k in &kept {
        let header =
            legnav_policy::policy_file::read_policy_header(&std::fs::read(&k.path).unwrap(), "snapshot")
                .unwrap();
        assert_eq!(header.updates, k.updates, "{}", k.path.display());
    }
    // The last snapshot is the final checkpoint's policy, byte for byte.
    assert_eq!(
        std::fs::read(&last.path).unwrap(),
        std::fs::read(run.join("checkpoint/policy.safetensors")).unwrap()
    );
}

/// `legnav train --resume DIR --steps N` extends the run's budget: the override reaches the
/// learner through the run's config.toml (it stopped at once with "budget spent" before).
/// `--keep-policy-snapshots` on a fresh service run keeps them.
#[test]
fn a_resume_with_more_steps_trains_on_to_them() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let train = |args: &[&str]| {
        let status =
            legnav().args(["train"]).args(args).env("LEGNAV_TOKEN", SUPERVISED_TOKEN).status().unwrap();
        assert!(status.success(), "legnav train {args:?}: {status}");
    };
    let last_env_steps = || {
        let kept = legnav_policy::run_dir::RunDir::new(&run).list_snapshots().unwrap();
        kept.iter().map(|k| k.env_steps).max().unwrap_or(0)
    };
    // The snapshots' names tell where each budget ended.
    train(&[
        "--preset",
        "smoke",
        "--run-dir",
        run.to_str().unwrap(),
        "--steps",
        "1200",
        "--keep-policy-snapshots",
    ]);
    let first = last_env_steps();
    assert!((1200..2400).contains(&first), "the first budget ended at {first} env steps");
    // A curriculum setting changed in the run's config.toml applies from the resume on (the
    // checkpoint's copy of the settings used to win).
    // So does a learner setting read at every update (the learning rate), while one that
    // shapes the networks is refused with the run left as it was.
    let config = run.join("config.toml");
    let text = std::fs::read_to_string(&config).unwrap();
    assert!(text.contains("ignore_passive_collisions = false"), "{text}");
    assert!(
        text.contains("\nlearning_rate = 0.0003\n") && text.contains("\ncritic_hidden = [256, 128]\n"),
        "{text}"
    );
    let checkpoint = run.join("checkpoint").join("state.postcard");
    let saved_state = std::fs::read(&checkpoint).unwrap();
    std::fs::write(&config, text.replace("\ncritic_hidden = [256, 128]\n", "\ncritic_hidden = [64]\n"))
        .unwrap();
    let (status, refused) = train_logged(
        &["--resume", run.to_str().unwrap(), "--steps", "2400"],
        &dir.path().join("refused.err"),
    );
    assert!(!status.success(), "{refused}");
    assert!(refused.contains("learner.critic_hidden: [256,128] → [64]: this setting is fixed"), "{refused}");
    assert_eq!(std::fs::read(&checkpoint).unwrap(), saved_state, "a refused resume touched the checkpoint");
    // A ghost probability edited in `[sim]` (ghost mode throughout, not following the
    // curriculum) reaches the actors; the saved curriculum's value used to win.
    assert!(text.contains("\nghost_probability = 1.0\n"), "{text}");
    let text = text
        .replace("ignore_passive_collisions = false", "ignore_passive_collisions = true")
        .replace("\nlearning_rate = 0.0003\n", "\nlearning_rate = 0.0001\n")
        .replace("\nghost_probability = 1.0\n", "\nghost_probability = 0.5\n");
    std::fs::write(&config, text).unwrap();
    let (status, resumed) =
        train_logged(&["--resume", run.to_str().unwrap(), "--steps", "2400"], &dir.path().join("resume.err"));
    assert!(status.success(), "{resumed}");
    assert!(resumed.contains("the curriculum's settings changed since the checkpoint"), "{resumed}");
    assert!(resumed.contains("change=learning_rate: 0.0003 → 0.0001"), "{resumed}");
    assert!(
        resumed.contains("ghost_probability=0.5 was=1.0")
            && resumed.contains("the curriculum's fixed values taken from the run's config.toml"),
        "{resumed}"
    );
    let second = last_env_steps();
    assert!(second >= 2400, "the resumed run stopped at {second} env steps, before its new budget");
    let saved = legnav_service::preset::TrainPreset::of_run(&run).unwrap();
    assert_eq!(saved.service.total_env_steps, 2400, "config.toml does not hold the resume's budget");
    assert!(saved.run.keep_policy_snapshots);
    assert!(saved.curriculum.ignore_passive_collisions);
    assert_eq!(saved.learner.learning_rate, 1e-4);
    assert_eq!(saved.sim.ghost_probability, 0.5);
}

/// A preset's `[[schedule]]` with real processes: smoke with the learning rate lowered from
/// update 20 and the ghost probability halved from update 50 (of about 470 in 4 000 env
/// steps, a few seconds: the orchestrator looks once a second). The learner changes its learning rate at update 20 and the orchestrator the ghost
/// probability at its first tick past 50; the run's config.toml keeps the schedule; a resume past both entries
/// starts with both in force (the learner before its first update, the curriculum before its
/// first reset); the single-process loop follows the same schedule; and a bad entry is
/// refused by number before anything is written.
#[test]
fn a_scheduled_preset_changes_its_settings_at_their_counts_and_on_a_resume() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let smoke = include_str!("../../service/presets/smoke.toml");
    let schedule = "\n[[schedule]]\nfrom_updates = 20\nlearner = { learning_rate = 1e-4 }\n\n\
                    [[schedule]]\nfrom_updates = 50\nsim = { ghost_probability = 0.5 }\n";
    let preset = dir.path().join("scheduled.toml");
    std::fs::write(&preset, format!("{smoke}{schedule}")).unwrap();
    let preset = preset.to_str().unwrap();

    let (status, log) = train_logged(
        &["--config", preset, "--run-dir", run.to_str().unwrap(), "--steps", "4000"],
        &dir.path().join("first.err"),
    );
    assert!(status.success(), "{log}");
    let lr_line = log.lines().find(|l| l.contains("schedule: the learner's settings changed")).unwrap_or("");
    assert!(
        lr_line.contains("updates=20 from_updates=20") && lr_line.contains("learning_rate: 0.0003 → 0.0001"),
        "{log}"
    );
    let ghost_line =
        log.lines().find(|l| l.contains("schedule: the ghost probability changed")).unwrap_or("");
    assert!(ghost_line.contains("ghost_probability=0.5 was=1.0"), "{log}");
    let updates_then: u64 = ghost_line
        .split("updates=")
        .nth(1)
        .and_then(|rest| rest.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .unwrap_or(0);
    assert!(updates_then >= 50, "the ghost probability changed at update {updates_then}: {ghost_line}");
    let saved = legnav_service::preset::TrainPreset::of_run(&run).unwrap();
    assert_eq!(saved.schedule.len(), 2, "config.toml lost the schedule");
    assert_eq!(saved.learner.learning_rate, 3e-4, "config.toml keeps the preset's own [learner]");

    let (status, resumed) =
        train_logged(&["--resume", run.to_str().unwrap(), "--steps", "4400"], &dir.path().join("resume.err"));
    assert!(status.success(), "{resumed}");
    let learner_resumed = resumed.find("learner resumed").expect("no resume logged");
    let lr_again = resumed.find("schedule: the learner's settings changed").expect("lr not rescheduled");
    assert!(lr_again < learner_resumed, "the schedule applied after the resumed learner started:\n{resumed}");
    assert!(resumed.contains("from_updates=20"), "{resumed}");
    let ghost_again = resumed.find("schedule: the ghost probability changed").expect("ghost not rescheduled");
    let listening = resumed.find("learner listening").expect("the learner never listened");
    assert!(
        ghost_again < listening,
        "the ghost schedule applied only after the actors could reset:\n{resumed}"
    );

    let single = dir.path().join("single");
    let (status, log) = train_logged(
        &["--single-process", "--config", preset, "--run-dir", single.to_str().unwrap(), "--steps", "1200"],
        &dir.path().join("single.err"),
    );
    assert!(status.success(), "{log}");
    assert!(log.contains("learning_rate: 0.0003 → 0.0001") && log.contains("ghost_probability=0.5"), "{log}");

    let bad = dir.path().join("bad.toml");
    std::fs::write(
        &bad,
        format!("{smoke}\n[[schedule]]\nfrom_updates = 40\nlearner = {{ critic_hidden = [64] }}\n"),
    )
    .unwrap();
    let never = dir.path().join("never");
    let (status, log) = train_logged(
        &["--config", bad.to_str().unwrap(), "--run-dir", never.to_str().unwrap()],
        &dir.path().join("bad.err"),
    );
    assert!(!status.success());
    assert!(
        log.contains("schedule entry 1 (from_updates 40)") && log.contains("learner.critic_hidden"),
        "{log}"
    );
    assert!(!never.exists(), "a refused preset made its run directory");
}

/// `legnav train ARGS` under the supervised token, its uncoloured log in `log`: how it exited,
/// and the log.
fn train_logged(args: &[&str], log: &Path) -> (std::process::ExitStatus, String) {
    let status = legnav()
        .arg("train")
        .args(args)
        .env("LEGNAV_TOKEN", SUPERVISED_TOKEN)
        .env("NO_COLOR", "1")
        .stderr(std::fs::File::create(log).unwrap())
        .status()
        .unwrap();
    (status, std::fs::read_to_string(log).unwrap())
}

/// A policy snapshot that cannot be kept (here `snapshots` is a file, as a full disk would
/// refuse it) is logged and counted; the checkpoints are written and the run ends cleanly.
#[test]
fn a_snapshot_that_cannot_be_kept_does_not_fail_the_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    std::fs::create_dir_all(&run).unwrap();
    std::fs::write(run.join("snapshots"), "in the way").unwrap();
    let (status, text) = train_logged(
        &[
            "--preset",
            "smoke",
            "--run-dir",
            run.to_str().unwrap(),
            "--steps",
            "600",
            "--keep-policy-snapshots",
        ],
        &dir.path().join("train.err"),
    );
    assert!(status.success(), "exit {status}:\n{text}");
    assert!(text.contains("could not keep the policy snapshot"), "{text}");
    // The final checkpoint is still written after its snapshot failed, and the learner ends cleanly.
    let failed = text.rfind("could not keep the policy snapshot").unwrap();
    assert!(text[failed..].contains("checkpoint written"), "{text}");
    assert!(text.contains("the learner finished"), "{text}");
    assert!(run.join("checkpoint/state.postcard").exists());
}

/// A run warm-started from a shipped policy file (`--init-policy`) with its curriculum started
/// at 82 % (`curriculum.start_success`): the actors take all seven scenarios at 9 m from their
/// first episodes, and with the critics' warm-up longer than the run, the policy the run ends
/// with is the file's encoder and actor, bit for bit, after real updates of its critics. A
/// file of other networks is refused by name before a run directory is made.
#[test]
fn a_run_warm_started_from_a_policy_file_keeps_it_through_the_critics_warm_up() {
    let dir = tempfile::tempdir().unwrap();
    let shipped = common::shipped_calf_sac();
    let smoke = legnav_service::preset::TrainPreset::builtin("smoke").unwrap().to_toml();
    let config = common::on_the_shipped_profile(&smoke)
        .replace("[learner]\n", "[learner]\ncritic_warmup_updates = 100000\n")
        .replace("[curriculum]\n", "[curriculum]\nstart_success = 82.0\n");
    assert!(config.contains("start_success = 82.0"), "{config}");
    let preset = dir.path().join("warm.toml");
    std::fs::write(&preset, config).unwrap();
    let run = dir.path().join("run");
    let (status, text) = train_logged(
        &[
            "--config",
            preset.to_str().unwrap(),
            "--init-policy",
            shipped.to_str().unwrap(),
            "--run-dir",
            run.to_str().unwrap(),
            "--steps",
            "1200",
        ],
        &dir.path().join("warm.err"),
    );
    assert!(status.success(), "exit {status}:\n{text}");
    assert!(text.contains("warm start: the encoder and actor from a policy file"), "{text}");
    assert!(text.contains("the actors act with it from their first step"), "{text}");
    assert!(text.contains("goal_distance=9.0") && text.contains("scenarios=7"), "{text}");
    let saved = legnav_service::preset::TrainPreset::of_run(&run).unwrap();
    assert_eq!(saved.run.init_policy.as_deref(), Some(std::fs::canonicalize(&shipped).unwrap().as_path()));
    let (header, _) = legnav_policy::policy_file::load_policy_file(&run.join("policy.safetensors")).unwrap();
    assert!(header.updates > 50, "only {} updates of the critics", header.updates);
    assert!(
        common::policy_tensors(&run.join("policy.safetensors")) == common::policy_tensors(&shipped),
        "the warm-up moved the policy"
    );

    // The TAGD preset's networks are not the file's.
    let (status, text) = train_logged(
        &["--preset", "tagd-sac-quick", "--init-policy", shipped.to_str().unwrap(), "--run-dir"]
            .into_iter()
            .chain([dir.path().join("tagd").to_str().unwrap()])
            .collect::<Vec<_>>(),
        &dir.path().join("tagd.err"),
    );
    assert!(!status.success(), "{text}");
    assert!(text.contains("run.init_policy") && text.contains("its encoder is"), "{text}");
    assert!(!dir.path().join("tagd").exists(), "a refused warm start made its run directory");
    let (status, text) = train_logged(
        &["--preset", "smoke", "--init-policy", "/nonexistent/policy.safetensors"],
        &dir.path().join("missing.err"),
    );
    assert!(!status.success() && text.contains("--init-policy /nonexistent/policy.safetensors"), "{text}");
    // A KL term to a warm start's policy with no warm start.
    let smoke =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../service/presets/smoke.toml"))
            .expect("the smoke preset");
    let held = dir.path().join("held.toml");
    std::fs::write(&held, smoke.replace("[learner]\n", "[learner]\ninit_policy_kl_weight = 1.0\n")).unwrap();
    let held_run = dir.path().join("held");
    let (status, text) = train_logged(
        &["--config", held.to_str().unwrap(), "--run-dir", held_run.to_str().unwrap()],
        &dir.path().join("held.err"),
    );
    assert!(!status.success() && text.contains("learner.init_policy_kl_weight"), "{text}");
    assert!(!held_run.exists(), "a refused run made its run directory");
}
