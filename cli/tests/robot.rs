//! `legnav robot drive` against `legnav robot sim` over real DDS, each run inside a fresh
//! loopback-only network namespace (DDS discovery multicasts on every interface, so it must
//! never run on the machine's own network).
//!
//! Needs `unshare --net` (root); skips with a message otherwise, fails instead when
//! `LEGNAV_REQUIRE_NETNS` is set.

mod common;

use std::path::Path;
use std::process::Command;

use legnav_control::ControllerSpec;
use legnav_policy::calf::CalfConfig;
use legnav_policy::offpolicy::{OffPolicy, OffPolicyConfig};
use legnav_sim::robot::clip_action;
use legnav_sim::{Env, SimConfig, SimModel};

const LEGNAV: &str = env!("CARGO_BIN_EXE_legnav");

fn can_isolate() -> bool {
    let ok = Command::new("unshare").args(["--net", "true"]).status().is_ok_and(|s| s.success());
    if !ok {
        assert!(
            std::env::var_os("LEGNAV_REQUIRE_NETNS").is_none(),
            "network namespaces are required (LEGNAV_REQUIRE_NETNS) but `unshare --net` fails"
        );
        eprintln!(
            "SKIPPED: `unshare --net` needs root (CAP_SYS_ADMIN): DDS tests must not touch the real network"
        );
    }
    ok
}

/// Runs `script` with sh inside a new network namespace whose only interface is loopback
/// (multicast routed to it), in `dir`; returns its combined output, failing on a bad exit.
fn in_loopback_namespace(dir: &Path, script: &str) -> String {
    let full = format!(
        "set -e\nip link set lo up\nip link set lo multicast on\nip route add 224.0.0.0/4 dev lo\n\
         ! ip -o link | grep -v ': lo:' | grep -q . || {{ echo 'not loopback-only'; exit 3; }}\n{script}"
    );
    let out = Command::new("timeout")
        .args(["180", "unshare", "--net", "sh", "-c", &full])
        .current_dir(dir)
        .env("LEGNAV", LEGNAV)
        .env_remove("ROS_DOMAIN_ID")
        .output()
        .expect("running unshare");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    let logs: String = ["sim.err", "drive.err"]
        .iter()
        .filter_map(|f| {
            std::fs::read_to_string(dir.join(f)).ok().map(|t| format!("--- {f}:\n{}", tail(&t, 25)))
        })
        .collect();
    assert!(out.status.success(), "namespace script failed ({}):\n{text}\n{logs}", out.status);
    text
}

fn tail(text: &str, lines: usize) -> String {
    let all: Vec<&str> = text.lines().collect();
    all[all.len().saturating_sub(lines)..].join("\n")
}

fn json_lines(path: &Path) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    text.lines().map(|l| serde_json::from_str(l).expect("a JSON line")).collect()
}

fn pair(v: &serde_json::Value) -> [f32; 2] {
    [v[0].as_f64().expect("number") as f32, v[1].as_f64().expect("number") as f32]
}

/// The episode as `legnav eval` would run it in process: every command, and the outcome.
fn reference(
    profile: &str,
    controller: &str,
    scenario: &str,
    seed: u64,
    v_max: f32,
) -> (Vec<[f32; 2]>, String) {
    let mut cfg = SimConfig::profile(profile).expect("profile");
    cfg.episode.vmax_override = Some([v_max, v_max]);
    let model = SimModel::new(cfg.clone()).expect("model");
    let settings = model.settings_for(&[scenario], 9.0).expect("settings");
    let mut env = Env::new(model, seed, 0);
    let mut obs = vec![0.0; cfg.observation_len()];
    env.reset(&settings, &mut obs).expect("reset");
    let mut c = ControllerSpec::parse(controller).expect("spec").build(&cfg).expect("controller");
    c.begin(&[1], 0);
    let mut commands = Vec::new();
    loop {
        let mut out = [[0.0f32; 2]];
        c.act(&obs, &[true], &mut out);
        let (v, w) = clip_action(out[0][0], out[0][1], v_max, cfg.robot.omega_max);
        commands.push([v, w]);
        if let Some(o) = env.step([v, w], &mut obs).outcome {
            return (commands, o.name().to_string());
        }
    }
}

/// One lock-step episode over ROS 2 with the LiDAR mounted yawed as on a TurtleBot 4: the
/// simulated robot must receive exactly the commands of the in-process episode. Returns the
/// episode's outcome.
fn lockstep_matches_in_process(
    dir: &Path,
    profile: &str,
    controller: &str,
    scenario: &str,
    seed: u64,
) -> String {
    let script = format!(
        "$LEGNAV robot sim --profile {profile} --scenario {scenario} --seed {seed} --vmax 0.9 --lockstep \
           --lidar-yaw 1.5707964 --waypoints-out w.json --record sim.jsonl > sim.out 2> sim.err &\n\
         SIM=$!\n\
         while [ ! -f w.json ]; do sleep 0.05; done\n\
         $LEGNAV robot drive --profile {profile} --policy {controller} --tick scan --stamped --lidar-yaw 1.5707964 \
           --waypoints w.json --vmax 0.9 --exit-on-arrival --record drive.jsonl > drive.out 2> drive.err &\n\
         DRIVE=$!\n\
         wait $SIM\n\
         sleep 1.5\n\
         kill -INT $DRIVE 2>/dev/null || true\n\
         wait $DRIVE\n"
    );
    in_loopback_namespace(dir, &script);
    let (want, outcome) = reference(profile, controller, scenario, seed, 0.9);
    let steps = json_lines(&dir.join("sim.jsonl"));
    let got: Vec<[f32; 2]> = steps.iter().map(|s| pair(&s["command"])).collect();
    assert_eq!(got.len(), want.len(), "{profile} {controller} {scenario}: steps over ROS 2 vs in process");
    for (k, (g, w)) in got.iter().zip(&want).enumerate() {
        assert_eq!(g, w, "{profile} {controller} {scenario}: command of step {k}");
    }
    assert_eq!(steps.last().expect("a step")["outcome"], serde_json::json!(outcome));
    let ticks = json_lines(&dir.join("drive.jsonl"));
    let driving: Vec<_> = ticks.iter().filter(|t| t["status"] != "stale").collect();
    assert!(driving.len() >= want.len(), "{} driver steps for {} simulated", driving.len(), want.len());
    if outcome != "goal" {
        // The robot went quiet after its collision: acting on scans, the driver still stops it.
        let last = ticks.last().expect("driver steps");
        assert_eq!(last["status"], "stale", "{last}");
        assert_eq!(pair(&last["command"]), [0.0, 0.0]);
    }
    // The driver's summary (its last stdout line) counts the same episode.
    let summary: serde_json::Value =
        serde_json::from_str(std::fs::read_to_string(dir.join("drive.out")).expect("drive.out").trim())
            .expect("summary");
    assert_eq!(summary["arrivals"], serde_json::json!(u64::from(outcome == "goal")), "{summary}");
    for resolved in ["drive.jsonl.config.toml", "drive.jsonl.robot.toml", "sim.jsonl.config.toml"] {
        assert!(dir.join(resolved).is_file(), "{resolved} missing");
    }
    outcome
}

#[test]
fn a_policy_drives_the_simulated_robot_exactly_as_in_process() {
    if !can_isolate() {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    // A planner that reaches its goal through a waypoint (so the driver exits on arrival).
    let planner = dir.path().join("planner");
    std::fs::create_dir(&planner).expect("mkdir");
    lockstep_matches_in_process(&planner, "legnav-sim", "mppi", "sequential-rooms", 4);
    // An (untrained) CALF policy file: the learned path with its token cache.
    let learned = dir.path().join("learned");
    std::fs::create_dir(&learned).expect("mkdir");
    let cfg = SimConfig::profile("paper").expect("profile");
    let frames = cfg.observation.frames;
    let calf = CalfConfig::paper(cfg.lidar.rays, frames, 3 * frames + 5);
    let learner =
        OffPolicy::new(OffPolicyConfig::calf_sac(calf), cfg.observation_len(), 2, 5).expect("learner");
    let policy = learned.join("calf.safetensors");
    std::fs::write(&policy, learner.policy_bytes(0, Some("paper")).expect("bytes")).expect("write");
    lockstep_matches_in_process(&learned, "paper", policy.to_str().expect("utf-8"), "random", 7);
    // The shipped CALF-SAC policy drives the robot to its goal over ROS 2, with the commands of
    // the same episode in process, under the profile its file names (`paper-goal-4m`). Random
    // at v_max 0.9, humans reacting: of seeds 1–24 it reached the goal in 4–7, 9–12, 16–18,
    // 20, 22 and 23 here (in the others a pedestrian walks into it); two of three middling
    // ones (seeds 10, 17 and 20: 26, 42 and 66 steps) must reach the goal, so that a machine
    // whose floating point turns one marginal episode the other way does not fail it.
    let shipped_file = common::shipped_calf_sac();
    let file = shipped_file.to_str().expect("utf-8");
    let profile = common::shipped_calf_sac_profile();
    let reached = [10, 17, 20]
        .into_iter()
        .filter(|&seed| {
            let shipped = dir.path().join(format!("shipped-{seed}"));
            std::fs::create_dir(&shipped).expect("mkdir");
            lockstep_matches_in_process(&shipped, &profile, file, "random", seed) == "goal"
        })
        .count();
    assert!(reached >= 2, "the shipped policy reached {reached} of 3 goals over ROS 2");
}

/// Real time, plain Twist: the driver steers the simulated robot at the policy's period; when
/// the robot stops publishing, the driver stops it (zero commands, `stale` steps).
#[test]
fn a_real_time_driver_stops_when_the_robot_goes_quiet() {
    if !can_isolate() {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let script = "$LEGNAV robot sim --scenario random --seed 2 --vmax 0.6 --waypoints-out w.json --record sim.jsonl \
                    > sim.out 2> sim.err &\n\
                  SIM=$!\n\
                  while [ ! -f w.json ]; do sleep 0.05; done\n\
                  $LEGNAV robot drive --policy dwa --waypoints w.json --vmax 0.6 --record drive.jsonl > drive.out 2> drive.err &\n\
                  DRIVE=$!\n\
                  sleep 6\n\
                  kill -INT $SIM 2>/dev/null || true\n\
                  wait $SIM || true\n\
                  sleep 2\n\
                  kill -INT $DRIVE\n\
                  wait $DRIVE\n";
    in_loopback_namespace(dir.path(), script);
    let steps = json_lines(&dir.path().join("sim.jsonl"));
    assert!(steps.len() >= 10, "only {} simulated steps in 6 s", steps.len());
    let ticks = json_lines(&dir.path().join("drive.jsonl"));
    // Every command the robot applied is one the driver sent (or the watchdog's stop).
    let sent: Vec<[f32; 2]> = ticks.iter().map(|t| pair(&t["command"])).collect();
    let applied: Vec<[f32; 2]> =
        steps.iter().map(|s| pair(&s["command"])).filter(|c| *c != [0.0, 0.0]).collect();
    assert!(applied.len() >= 5, "only {} of {} simulated steps moved", applied.len(), steps.len());
    for c in &applied {
        assert!(sent.contains(c), "the robot applied {c:?}, which the driver never sent");
    }
    let last = ticks.last().expect("driver steps");
    assert_eq!(last["status"], "stale", "the driver kept driving without data: {last}");
    assert_eq!(pair(&last["command"]), [0.0, 0.0]);
    let period = SimConfig::profile("paper").expect("profile").dt as f64;
    let stale: Vec<f64> =
        ticks.iter().filter(|t| t["status"] == "stale").map(|t| t["t"].as_f64().expect("t")).collect();
    // Two seconds without data at the policy's period, the first 0.5 s still driving.
    assert!(stale.len() >= 5, "{} stale steps", stale.len());
    let gaps: Vec<f64> = stale.windows(2).map(|w| w[1] - w[0]).collect();
    let median = {
        let mut g = gaps.clone();
        g.sort_by(f64::total_cmp);
        g[g.len() / 2]
    };
    assert!((median - period).abs() < 0.5 * period, "steps {median} s apart, the period is {period} s");
}

/// A Python with the `cyclonedds` package ($LEGNAV_PYTHON, else python3), or a skip message;
/// `LEGNAV_REQUIRE_CYCLONEDDS` makes its absence a failure.
fn cyclone_python() -> Option<String> {
    let python = std::env::var("LEGNAV_PYTHON").unwrap_or_else(|_| "python3".into());
    let ok =
        Command::new(&python).args(["-c", "import cyclonedds.domain"]).status().is_ok_and(|s| s.success());
    if !ok {
        assert!(
            std::env::var_os("LEGNAV_REQUIRE_CYCLONEDDS").is_none(),
            "LEGNAV_REQUIRE_CYCLONEDDS is set but {python} cannot import cyclonedds"
        );
        eprintln!("SKIPPED: {python} has no `cyclonedds` (PyPI); set LEGNAV_PYTHON to one that has");
        return None;
    }
    Some(python)
}

/// The other DDS: a robot made of Eclipse Cyclone DDS (the DDS of rmw_cyclonedds_cpp) with
/// ROS 2's topic and type names, a 360-ray LiDAR yawed +π/2 and its own clock, in a round room
/// of radius 6 m. The driver must read its scans and odometry, and the robot its commands.
/// While it drives, the robot sends goals at x = 10³⁰⁰ m (finite as f64, infinite as the
/// driver's f32) on `/goal_pose`: refused and counted, and the commands go on to the goal.
#[test]
fn a_cyclone_dds_robot_is_driven_to_its_goal() {
    if !can_isolate() {
        return;
    }
    let Some(python) = cyclone_python() else { return };
    let dir = tempfile::tempdir().expect("tempdir");
    let robot = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/cyclone_robot.py");
    let script = format!(
        "{python} {robot} --seconds 60 > robot.out 2> robot.err &\n\
         ROBOT=$!\n\
         $LEGNAV robot drive --policy straight --goal 2,0 --vmax 0.5 --lidar-yaw 1.5707964 --exit-on-arrival \
           --record drive.jsonl > drive.out 2> drive.err\n\
         wait $ROBOT\n"
    );
    in_loopback_namespace(dir.path(), &script);
    let read = |f: &str| std::fs::read_to_string(dir.path().join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
    let summary: serde_json::Value = serde_json::from_str(read("drive.out").trim()).expect("driver summary");
    assert_eq!(summary["arrivals"], 1, "{summary}");
    assert_eq!(summary["scans_rejected"], 0, "{summary}");
    let robot: serde_json::Value = serde_json::from_str(read("robot.out").trim()).expect("robot report");
    assert_eq!(robot["bad_goals"], 3, "{robot}");
    let refused = summary["goals_rejected"].as_u64().expect("goals_rejected");
    assert!((1..=3).contains(&refused), "{refused} of 3 overflowing goals refused: {summary}");
    // `straight` drives at v_max towards a goal dead ahead; the robot stopped at the goal radius.
    assert_eq!(robot["first_command"], serde_json::json!([0.5, 0.0]), "{robot}");
    assert_eq!(robot["max_v"], 0.5, "{robot}");
    let [x, y] = [robot["pose"][0].as_f64().expect("x"), robot["pose"][1].as_f64().expect("y")];
    assert!((1.6..2.1).contains(&x) && y.abs() < 0.05, "the robot stopped at ({x}, {y})");
    // The scans arrived whole and turned the right way: the nearest wall is straight ahead, at
    // 6 m less the distance driven (the scan may be up to one scan period older than the pose).
    let ticks = json_lines(&dir.path().join("drive.jsonl"));
    let mut checked = 0;
    for t in ticks.iter().filter(|t| t["status"] == "driving") {
        let px = t["pose"][0].as_f64().expect("x") as f32;
        if px < 0.2 {
            continue;
        }
        let [d, bearing] = pair(&t["nearest_return"]);
        assert!((d - (6.0 - px)).abs() < 0.1, "nearest return {d} m at x = {px}");
        assert!(
            bearing.abs() < 0.03,
            "nearest return at bearing {bearing} rad: the LiDAR's yaw was not applied"
        );
        checked += 1;
    }
    assert!(checked >= 5, "only {checked} steps checked");
}
