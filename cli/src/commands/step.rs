//! `legnav step`: run one environment and write a JSON-lines trace of every step.

use crate::profile::{ConfigArgs, ScenarioArgs};

use std::io::{BufWriter, Write};
use std::path::PathBuf;

use anyhow::{Context, Result};
use legnav_sim::config::MAX_PEDESTRIANS;
use legnav_sim::gait::{LEFT, RIGHT};
use legnav_sim::{Env, SimConfig, derive_seed};
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;
use serde_json::{Value, json};

/// How the command picks actions.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ActionMode {
    /// v ~ U[0, v_max], ω ~ U[−ω_max, ω_max], independently per step.
    Random,
    /// Stand still.
    Zero,
}

/// Stream index of the action RNG, kept apart from the environment streams.
pub const ACTION_STREAM: u64 = 1 << 40;

/// Draws independent (v, ω) commands; one generator per environment.
pub struct ActionSampler {
    rng: Pcg64Mcg,
    mode: ActionMode,
}

impl ActionSampler {
    pub fn new(mode: ActionMode, seed: u64, env: u64) -> Self {
        Self { rng: Pcg64Mcg::seed_from_u64(derive_seed(seed, ACTION_STREAM + env)), mode }
    }
    pub fn sample(&mut self, v_max: f32, omega_max: f32) -> [f32; 2] {
        match self.mode {
            ActionMode::Zero => [0.0, 0.0],
            ActionMode::Random => {
                [v_max * self.rng.random::<f32>(), omega_max * (2.0 * self.rng.random::<f32>() - 1.0)]
            }
        }
    }
}

pub struct StepOptions {
    pub cfg: SimConfig,
    pub scenarios: crate::profile::ScenarioArgs,
    pub seed: u64,
    pub steps: u64,
    pub actions: ActionMode,
    pub max_goal_distance: f32,
    pub trace: PathBuf,
}

/// The state of `env` as one trace record.
pub fn record(env: &Env, t: u64, episode_start: bool) -> Value {
    let cfg = env.config();
    let model = env.model();
    let crowd = env.crowd();
    let r = env.robot();
    let peds: Vec<Value> = (0..crowd.n)
        .map(|i| {
            let vel = crowd.world_velocity(i);
            let feet: Vec<Value> = [LEFT, RIGHT]
                .iter()
                .map(|&f| {
                    let heel = crowd.gait.heel(i, f, &model.gait);
                    let shoe = env.shoe(i, f);
                    json!({"x": heel.x, "y": heel.y, "heading": crowd.gait.heading[f][i],
                           "stance": crowd.gait.in_stance(i, f), "shoe": [shoe.c.x, shoe.c.y]})
                })
                .collect();
            json!({"id": crowd.id[i], "x": crowd.x[i], "y": crowd.y[i], "heading": crowd.theta[i],
                   "speed": vel.norm(), "phase": crowd.gait.phase[i], "paused": crowd.pause[i] > 0,
                   "feet": feet})
        })
        .collect();
    let info = env.info();
    let goal = env.goal();
    let mut rec = json!({
        "t": t,
        "episode": env.episode(),
        "episode_step": env.step_count(),
        "scenario": env.scenario_name(),
        "ghost": env.is_ghost(),
        "robot": {"x": r.x, "y": r.y, "theta": r.theta, "v": r.v, "omega": r.omega, "v_max": r.v_max},
        "goal": {"x": goal.x, "y": goal.y},
        "peds": peds,
        "reward": info.reward,
        "events": info.events.names().collect::<Vec<_>>(),
        "outcome": info.outcome.map(|o| o.name()),
        "goal_distance": info.goal_distance,
        "min_shoe_gap": finite_or_null(info.min_shoe_gap),
        "closest_body": finite_or_null(info.closest_body),
        "yield_zone_occupied": info.yield_zone_occupied,
        "salt_pepper_rays": env.ray_marks().iter().enumerate()
            .filter(|(_, m)| **m != legnav_sim::lidar::RayCorruption::None).map(|(i, _)| i).collect::<Vec<_>>(),
        "ranges": env.ranges(),
    });
    if episode_start {
        let s = env.spec();
        rec["layout"] = json!({
            "width": s.width, "height": s.height,
            "walls": s.segments.iter().map(|w| [w.a.x, w.a.y, w.b.x, w.b.y]).collect::<Vec<_>>(),
            "circles": s.circles.iter().map(|c| [c.c.x, c.c.y, c.r]).collect::<Vec<_>>(),
            "boxes": s.boxes.iter().map(|b| [b.c.x, b.c.y, b.half.x, b.half.y, b.angle]).collect::<Vec<_>>(),
            "waypoints": env.remaining_waypoints().iter().map(|w| [w.x, w.y]).collect::<Vec<_>>(),
            "rays": cfg.lidar.rays, "range": cfg.lidar.range,
            "pedestrian_slots": MAX_PEDESTRIANS,
            "dt": cfg.dt, "robot_radius": cfg.robot.radius, "body_radius": cfg.pedestrians.body_radius,
            "leg_radius": cfg.pedestrians.leg_radius,
            "shoe_size": [cfg.pedestrians.shoe_length, cfg.pedestrians.shoe_width],
        });
    }
    rec
}

fn finite_or_null(x: f32) -> Value {
    if x.is_finite() { json!(x) } else { Value::Null }
}

/// Runs the episode(s) and writes `steps + 1` records: the reset state (t = 0), then one per
/// step. An ended episode is followed by a reset, whose record carries `"layout"` again.
pub fn write_trace(opts: &StepOptions) -> Result<()> {
    let (model, scenario) = opts.scenarios.model(opts.cfg.clone())?;
    let settings = model.settings_for(&[scenario.as_str()], opts.max_goal_distance)?;
    let mut env = Env::new(model.clone(), opts.seed, 0);
    let mut obs = vec![0.0; opts.cfg.observation_len()];
    env.reset(&settings, &mut obs)?;
    let file =
        std::fs::File::create(&opts.trace).with_context(|| format!("creating {}", opts.trace.display()))?;
    let mut out = BufWriter::new(file);
    let mut actions = ActionSampler::new(opts.actions, opts.seed, 0);
    write_line(&mut out, &record(&env, 0, true))?;
    let mut episodes = 0u64;
    for t in 1..=opts.steps {
        let a = actions.sample(env.robot().v_max, opts.cfg.robot.omega_max);
        let ended = env.step(a, &mut obs).outcome.is_some();
        write_line(&mut out, &record(&env, t, false))?;
        if ended {
            episodes += 1;
            env.reset(&settings, &mut obs)?;
            write_line(&mut out, &record(&env, t, true))?;
        }
    }
    out.flush()?;
    let config_path = crate::profile::write_resolved_config(&opts.cfg, &opts.trace)?;
    tracing::info!(steps = opts.steps, episodes_ended = episodes, trace = %opts.trace.display(),
        config = %config_path.display(), "trace written");
    Ok(())
}

fn write_line(out: &mut impl Write, v: &Value) -> Result<()> {
    serde_json::to_writer(&mut *out, v)?;
    out.write_all(b"\n")?;
    Ok(())
}

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub config: ConfigArgs,
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value_t = 200)]
    pub steps: u64,
    #[arg(long, value_enum, default_value = "random")]
    pub actions: ActionMode,
    /// Upper end of the goal distance for scenarios that use the curriculum distance.
    #[arg(long, default_value_t = 9.0)]
    pub max_goal_distance: f32,
    #[arg(long, value_name = "FILE", default_value = "trace.jsonl")]
    pub trace: PathBuf,
}

pub fn run(args: Args) -> Result<()> {
    let Args { config, scenario, seed, steps, actions, max_goal_distance, trace } = args;
    write_trace(&StepOptions {
        cfg: config.load()?,
        scenarios: scenario,
        seed,
        steps,
        actions,
        max_goal_distance,
        trace,
    })
}
