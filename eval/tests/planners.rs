//! The issue's checks on the classical planners and the references, through the real runner.
#![allow(clippy::unwrap_used)]

use std::io::Write;
use std::path::PathBuf;

use legnav_control::ControllerSpec;
use legnav_eval::metrics::{OutcomeClass, summarise};
use legnav_eval::runner::{self, Suite, SuiteKind};
use legnav_sim::SimConfig;

fn scenario_file(dir: &tempfile::TempDir, name: &str, body: &str) -> PathBuf {
    let path = dir.path().join(format!("{name}.toml"));
    let mut f = std::fs::File::create(&path).unwrap();
    writeln!(f, "name = \"{name}\"\nkind = \"test\"\nsummary = \"{name}\"\nroom = [12.0, 12.0]\nvmax = [0.2, 2.0]\n{body}")
        .unwrap();
    path
}

const EMPTY_ROOM: &str = r#"
[robot]
position = ["U(1.5, 10.5)", "U(1.5, 10.5)"]
heading = "U(-pi, pi)"

[[waypoints]]
let = ["d = U(3, 8)", "a = U(-pi, pi)"]
position = ["rx + d * cos(a)", "ry + d * sin(a)"]
bounds = [1.0, 1.0, 11.0, 11.0]
"#;

/// A 0.6 m disc half-way along the straight line from the start to the goal.
const OBSTACLE_ON_THE_LINE: &str = r#"
[[circles]]
center = [6.0, 6.0]
radius = 0.6

[robot]
position = [2.0, "U(5.9, 6.1)"]
heading = "U(-0.2, 0.2)"

[[waypoints]]
position = [10.0, 6.0]
"#;

fn suite(dir: &tempfile::TempDir, name: &str, body: &str, episodes: usize, vmax: &[f32]) -> Suite {
    let mut s = Suite::new(SuiteKind::Custom, &[name.to_string()], vmax, episodes, 11).unwrap();
    s.scenario_files.push(scenario_file(dir, name, body));
    s
}

fn rate(run: &runner::ControllerRun, class: OutcomeClass) -> f64 {
    run.records.iter().filter(|r| r.metrics.outcome == class).count() as f64 / run.records.len() as f64
}

#[test]
fn planners_reach_the_goal_in_an_empty_room() {
    let dir = tempfile::tempdir().unwrap();
    let s = suite(&dir, "empty-room", EMPTY_ROOM, 40, &[]);
    let cfg = SimConfig::default();
    for name in ["dwa", "mppi"] {
        let run = runner::run(&s, &cfg, &ControllerSpec::parse(name).unwrap(), &|_, _| {}).unwrap();
        let sr = rate(&run, OutcomeClass::Success);
        assert!(sr >= 0.95, "{name}: success {sr} in an empty room");
    }
    let zero = runner::run(&s, &cfg, &ControllerSpec::parse("zero").unwrap(), &|_, _| {}).unwrap();
    assert_eq!(rate(&zero, OutcomeClass::Timeout), 1.0, "standing still always times out");
}

#[test]
fn planners_avoid_a_static_obstacle_that_straight_hits() {
    let dir = tempfile::tempdir().unwrap();
    let s = suite(&dir, "obstacle-line", OBSTACLE_ON_THE_LINE, 12, &[0.5, 1.0, 1.5]);
    let cfg = SimConfig::default();
    let straight = runner::run(&s, &cfg, &ControllerSpec::parse("straight").unwrap(), &|_, _| {}).unwrap();
    assert!(
        rate(&straight, OutcomeClass::ObstacleCollision) >= 0.9,
        "the obstacle blocks the straight line: straight hit it in {:.2}",
        rate(&straight, OutcomeClass::ObstacleCollision)
    );
    for name in ["dwa", "mppi"] {
        let run = runner::run(&s, &cfg, &ControllerSpec::parse(name).unwrap(), &|_, _| {}).unwrap();
        assert_eq!(rate(&run, OutcomeClass::ObstacleCollision), 0.0, "{name} hit the obstacle");
        // Getting past it, not only not touching it: a planner frozen in front of it times out.
        assert!(
            rate(&run, OutcomeClass::Success) >= 0.9,
            "{name}: success {}",
            rate(&run, OutcomeClass::Success)
        );
    }
}

#[test]
fn straight_collides_in_a_crowded_corridor_and_the_metrics_see_it() {
    let s = Suite::new(SuiteKind::Custom, &["long-corridor".into()], &[1.0], 16, 5).unwrap();
    let cfg = SimConfig::default();
    let run = runner::run(&s, &cfg, &ControllerSpec::parse("straight").unwrap(), &|_, _| {}).unwrap();
    let eps: Vec<_> = run.records.iter().map(|r| &r.metrics).collect();
    let summary = summarise(&eps);
    let collisions = summary.acr.value.unwrap() + summary.pcr.value.unwrap();
    // People turn toward the net force (§3.2), so many step aside from a robot driving straight
    // at them: 38 % of these 16 episodes collide (over half did while they steered toward
    // their goal only). A controller that saw them would collide in none.
    assert!(collisions >= 25.0, "straight into an oncoming stream collided in only {collisions:.0} %");
    for e in eps
        .iter()
        .filter(|e| matches!(e.outcome, OutcomeClass::ActiveCollision | OutcomeClass::PassiveCollision))
    {
        let gap = e.min_human_gap.unwrap_or(f32::INFINITY);
        assert!(gap < 0.05, "a collision means a near-zero minimum human distance, not {gap}");
    }
}

#[test]
fn the_same_seed_gives_the_same_records() {
    let s = Suite::new(SuiteKind::Custom, &["converging-crowds".into()], &[0.8], 6, 3).unwrap();
    let cfg = SimConfig::default();
    let spec = ControllerSpec::parse("mppi").unwrap();
    let a = runner::run(&s, &cfg, &spec, &|_, _| {}).unwrap();
    let mut s2 = s.clone();
    s2.batch = 4;
    let b = runner::run(&s2, &cfg, &spec, &|_, _| {}).unwrap();
    assert_eq!(a.records, b.records, "records do not depend on the batch split");
    let mut s3 = s.clone();
    s3.seed = 4;
    let c = runner::run(&s3, &cfg, &spec, &|_, _| {}).unwrap();
    assert_ne!(a.records, c.records, "another seed gives other episodes");
}
