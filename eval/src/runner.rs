//! Evaluation suites: which episodes run, and running them.
//!
//! A suite is a list of cells (one scenario with one v_max range) and a number of episodes per
//! cell. Episode k of cell c is `Env::new(model, derive_seed(seed, c), k)` reset once, so its
//! start (layout, pedestrians, goal chain, v_max) is the same for every controller, and any
//! episode can be replayed alone from (seed, cell, k). Episodes run in lock-step batches:
//! each environment steps until its first terminal event and then drops out (no auto-reset).

use std::time::Instant;

use legnav_sim::geometry::Vec2;
use legnav_sim::{Env, SimConfig, SimModel, derive_seed};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::EvalError;
use crate::metrics::{EpisodeMetrics, EpisodeTrace, MetricParams, StepSample};
use legnav_control::{Controller, ControllerSpec};

/// The paper's test scenarios (7–12).
pub const TEST_SCENARIOS: [&str; 6] = [
    "s-corridor",
    "converging-crowds",
    "sequential-rooms",
    "zig-zag-counterflow",
    "long-corridor",
    "u-turn-corridor",
];
/// The v_max grid of the dashboard (Fig. 9).
pub const VMAX_GRID: [f32; 7] = [0.2, 0.5, 0.75, 1.0, 1.33, 1.66, 2.0];
/// The table protocol's v_max range.
pub const TABLE_VMAX: [f32; 2] = [0.2, 2.0];

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SuiteKind {
    /// Test scenarios, v_max ~ U[0.2, 2.0]: the paper's Table 3.
    Table,
    /// Scenarios × the v_max grid: Fig. 9 and Fig. 10.
    Dashboard,
    /// The scenarios and v_max values given.
    Custom,
}

/// One scenario at one v_max range.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    pub scenario: String,
    pub vmax: [f32; 2],
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Suite {
    pub kind: SuiteKind,
    pub cells: Vec<Cell>,
    pub episodes_per_cell: usize,
    pub seed: u64,
    /// Only the first waypoint of multi-waypoint chains (the public code's table).
    pub first_waypoint_only: bool,
    /// Goal distance bound for scenarios that draw it (the public code evaluates at 9 m).
    pub max_goal_distance: f32,
    /// Environments stepped together.
    pub batch: usize,
    /// Scenario files registered beside the built-in scenarios.
    #[serde(default)]
    pub scenario_files: Vec<std::path::PathBuf>,
}

impl Suite {
    /// The named suite over `scenarios` (the test scenarios when empty) and, for custom suites,
    /// `vmax` (a grid of fixed values) or the table range.
    pub fn new(
        kind: SuiteKind,
        scenarios: &[String],
        vmax: &[f32],
        episodes_per_cell: usize,
        seed: u64,
    ) -> Result<Self, EvalError> {
        let scenarios: Vec<String> = if scenarios.is_empty() {
            TEST_SCENARIOS.iter().map(|s| s.to_string()).collect()
        } else {
            scenarios.to_vec()
        };
        let grid: Vec<[f32; 2]> = match kind {
            SuiteKind::Table => vec![TABLE_VMAX],
            SuiteKind::Dashboard => VMAX_GRID.iter().map(|&v| [v, v]).collect(),
            SuiteKind::Custom if vmax.is_empty() => vec![TABLE_VMAX],
            SuiteKind::Custom => vmax.iter().map(|&v| [v, v]).collect(),
        };
        if kind != SuiteKind::Custom && !vmax.is_empty() {
            return Err(EvalError::Spec(
                format!("{vmax:?}"),
                "fixed v_max values apply to the custom suite only (table and dashboard fix their own)"
                    .into(),
            ));
        }
        if let Some(v) = vmax.iter().find(|v| !(v.is_finite() && **v > 0.0)) {
            return Err(EvalError::Spec(format!("{v}"), "v_max values must be positive".into()));
        }
        if episodes_per_cell == 0 {
            return Err(EvalError::Spec("episodes".into(), "at least one episode per cell".into()));
        }
        let cells = scenarios
            .iter()
            .flat_map(|s| grid.iter().map(move |&vmax| Cell { scenario: s.clone(), vmax }))
            .collect();
        Ok(Self {
            kind,
            cells,
            episodes_per_cell,
            seed,
            first_waypoint_only: false,
            max_goal_distance: 9.0,
            batch: 64,
            scenario_files: Vec::new(),
        })
    }

    /// The simulator configuration of one cell: humans react (ghost off), v_max from the cell.
    pub fn cell_config(&self, base: &SimConfig, cell: &Cell) -> SimConfig {
        let mut cfg = base.clone();
        cfg.episode.vmax_override = Some(cell.vmax);
        cfg.episode.ghost_probability = 0.0;
        cfg.episode.first_waypoint_only = self.first_waypoint_only;
        cfg
    }

    pub fn total_episodes(&self) -> usize {
        self.cells.len() * self.episodes_per_cell
    }
}

/// One evaluated episode, as a line of `episodes.jsonl`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeRecord {
    pub controller: String,
    pub scenario: String,
    /// The cell's v_max range and the episode's draw from it.
    pub vmax_range: [f32; 2],
    pub v_max: f32,
    pub cell: usize,
    /// `Env::new(model, env_seed, episode)` with the cell's configuration replays it.
    pub env_seed: u64,
    pub episode: u64,
    #[serde(flatten)]
    pub metrics: EpisodeMetrics,
}

/// What a run of one controller over a suite produced.
#[derive(Clone, Debug)]
pub struct ControllerRun {
    pub label: String,
    pub family: &'static str,
    pub records: Vec<EpisodeRecord>,
    pub seconds: f64,
    pub env_steps: u64,
}

impl ControllerRun {
    pub fn episodes_per_s(&self) -> f64 {
        self.records.len() as f64 / self.seconds.max(1e-9)
    }
}

/// Runs every episode of `suite` with one controller. `progress(done, total)` is called after
/// each batch.
pub fn run(
    suite: &Suite,
    base: &SimConfig,
    spec: &ControllerSpec,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<ControllerRun, EvalError> {
    let start = Instant::now();
    let mut controller = spec.build(base)?;
    let files = read_scenario_files(&suite.scenario_files)?;
    let mut records = Vec::with_capacity(suite.total_episodes());
    let mut env_steps = 0;
    for (c, cell) in suite.cells.iter().enumerate() {
        let (model, settings) = cell_model(suite, base, cell, &files)?;
        let env_seed = derive_seed(suite.seed, c as u64);
        let ids: Vec<u64> = (0..suite.episodes_per_cell as u64).collect();
        for chunk in ids.chunks(suite.batch.max(1)) {
            let mut envs: Vec<Env> = chunk.iter().map(|&k| Env::new(model.clone(), env_seed, k)).collect();
            let out = run_batch(&mut envs, &settings, controller.as_mut(), chunk, env_seed, None)?;
            for (&k, (metrics, v_max)) in chunk.iter().zip(out) {
                env_steps += metrics.steps as u64;
                records.push(EpisodeRecord {
                    controller: spec.label.clone(),
                    scenario: cell.scenario.clone(),
                    vmax_range: cell.vmax,
                    v_max,
                    cell: c,
                    env_seed,
                    episode: k,
                    metrics,
                });
            }
            progress(records.len(), suite.total_episodes());
        }
    }
    Ok(ControllerRun {
        label: spec.label.clone(),
        family: spec.family(),
        records,
        seconds: start.elapsed().as_secs_f64(),
        env_steps,
    })
}

/// The simulator model and episode settings of one cell.
fn cell_model(
    suite: &Suite,
    base: &SimConfig,
    cell: &Cell,
    files: &[(String, String)],
) -> Result<(std::sync::Arc<SimModel>, legnav_sim::EpisodeSettings), EvalError> {
    let mut scenarios = legnav_sim::scenario_file::builtin_scenarios();
    for (origin, text) in files {
        let parsed = legnav_sim::scenario_file::FileScenario::from_toml(text, origin)
            .map_err(|e| EvalError::Spec(origin.clone(), e.to_string()))?;
        scenarios.push(Box::new(parsed));
    }
    let model = SimModel::with_scenarios(suite.cell_config(base, cell), scenarios)?;
    let mut settings = model.settings_for(&[cell.scenario.as_str()], suite.max_goal_distance)?;
    settings.ghost_probability = 0.0;
    Ok((model, settings))
}

/// Re-runs episode `episode` of cell `cell` exactly as [`run`] ran it: the same seeds and the
/// same batch of neighbours (a learned policy's batched arithmetic then matches bit for bit).
/// `watch` sees that episode's environment after its reset and after every step, the last one
/// included. Returns its metrics and v_max.
pub fn replay(
    suite: &Suite,
    base: &SimConfig,
    spec: &ControllerSpec,
    cell: usize,
    episode: u64,
    watch: &mut dyn FnMut(&Env),
) -> Result<(EpisodeMetrics, f32), EvalError> {
    let cell_spec = suite.cells.get(cell).ok_or_else(|| {
        EvalError::Spec(format!("cell {cell}"), format!("the suite has {} cells", suite.cells.len()))
    })?;
    if episode >= suite.episodes_per_cell as u64 {
        return Err(EvalError::Spec(
            format!("episode {episode}"),
            format!("the suite runs {} episodes per cell", suite.episodes_per_cell),
        ));
    }
    let files = read_scenario_files(&suite.scenario_files)?;
    let (model, settings) = cell_model(suite, base, cell_spec, &files)?;
    let env_seed = derive_seed(suite.seed, cell as u64);
    let batch = suite.batch.max(1) as u64;
    let first = episode / batch * batch;
    let chunk: Vec<u64> = (first..(first + batch).min(suite.episodes_per_cell as u64)).collect();
    let mut envs: Vec<Env> = chunk.iter().map(|&k| Env::new(model.clone(), env_seed, k)).collect();
    let mut controller = spec.build(base)?;
    let row = (episode - first) as usize;
    let mut out = run_batch(&mut envs, &settings, controller.as_mut(), &chunk, env_seed, Some((row, watch)))?;
    Ok(out.swap_remove(row))
}

/// (path, text) of every scenario file, each parsed once so a bad file fails before any episode.
fn read_scenario_files(paths: &[std::path::PathBuf]) -> Result<Vec<(String, String)>, EvalError> {
    paths
        .iter()
        .map(|p| {
            let origin = p.display().to_string();
            let text = std::fs::read_to_string(p).map_err(|e| EvalError::Io(origin.clone(), e))?;
            legnav_sim::scenario_file::FileScenario::from_toml(&text, &origin)
                .map_err(|e| EvalError::Spec(origin.clone(), e.to_string()))?;
            Ok((origin, text))
        })
        .collect()
}

/// Per-environment state of a running batch.
struct Slot {
    trace: EpisodeTrace,
    done: Option<EpisodeMetrics>,
}

/// A row of a batch to observe, and what observes it.
pub type Watch<'a> = (usize, &'a mut dyn FnMut(&Env));

/// Resets `envs`, steps them until each ends once, and returns (metrics, v_max) per env.
/// `watch = Some((row, f))` calls `f` with that environment after its reset and each of its
/// steps.
pub fn run_batch(
    envs: &mut [Env],
    settings: &legnav_sim::EpisodeSettings,
    controller: &mut dyn Controller,
    episodes: &[u64],
    seed: u64,
    mut watch: Option<Watch<'_>>,
) -> Result<Vec<(EpisodeMetrics, f32)>, EvalError> {
    let Some(first) = envs.first() else { return Ok(Vec::new()) };
    let model = first.model().clone();
    let params = MetricParams::from_config(&model.cfg);
    let len = model.cfg.observation_len();
    let n = envs.len();
    let mut obs = vec![0.0f32; n * len];
    let mut slots: Vec<Slot> = (0..n).map(|_| Slot { trace: EpisodeTrace::default(), done: None }).collect();
    for ((env, row), slot) in envs.iter_mut().zip(obs.chunks_mut(len)).zip(&mut slots) {
        env.reset(settings, row)?;
        let r = env.robot();
        slot.trace.begin(Vec2::new(r.x, r.y), env.remaining_waypoints(), r.v_max, env.info().min_shoe_gap);
    }
    if let Some((row, f)) = watch.as_mut()
        && let Some(env) = envs.get(*row)
    {
        f(env);
    }
    let v_max: Vec<f32> = envs.iter().map(|e| e.robot().v_max).collect();
    controller.begin(episodes, seed);
    let mut active = vec![true; n];
    let mut commands = vec![[0.0f32; 2]; n];
    while active.iter().any(|a| *a) {
        controller.act(&obs, &active, &mut commands);
        envs.par_iter_mut()
            .zip(obs.par_chunks_mut(len))
            .zip(slots.par_iter_mut())
            .zip(commands.par_iter())
            .filter(|(((_, _), slot), _)| slot.done.is_none())
            .for_each(|(((env, row), slot), cmd)| {
                let info = *env.step(*cmd, row);
                let r = env.robot();
                let position = Vec2::new(r.x, r.y);
                slot.trace.push(StepSample {
                    commanded: *cmd,
                    applied: [r.v, r.omega],
                    position,
                    gap: info.min_shoe_gap,
                    yield_zone_occupied: info.yield_zone_occupied,
                });
                if info.outcome.is_some() {
                    let goal_distance = env.remaining_waypoints().first().map(|&w| (w - position).norm());
                    slot.done = Some(slot.trace.finish(&info.events, goal_distance, &params));
                }
            });
        if let Some((row, f)) = watch.as_mut()
            && active.get(*row) == Some(&true)
        {
            f(&envs[*row]);
        }
        for (a, slot) in active.iter_mut().zip(&slots) {
            *a = slot.done.is_none();
        }
    }
    Ok(slots
        .into_iter()
        .zip(v_max)
        .map(|(s, v)| (s.done.expect("every episode ends by its step limit"), v))
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn suites_have_the_papers_cells() {
        let table = Suite::new(SuiteKind::Table, &[], &[], 4, 0).unwrap();
        assert_eq!(table.cells.len(), 6);
        assert!(table.cells.iter().all(|c| c.vmax == [0.2, 2.0]));
        let dash = Suite::new(SuiteKind::Dashboard, &["s-corridor".into()], &[], 2, 0).unwrap();
        let grid: Vec<f32> = dash.cells.iter().map(|c| c.vmax[0]).collect();
        assert_eq!(grid, VMAX_GRID);
        assert_eq!(dash.total_episodes(), 14);
        let cfg = dash.cell_config(&SimConfig::default(), &dash.cells[3]);
        assert_eq!((cfg.episode.vmax_override, cfg.episode.ghost_probability), (Some([1.0, 1.0]), 0.0));
    }

    #[test]
    fn bad_suites_are_refused() {
        let err = |k, v: &[f32], n| Suite::new(k, &[], v, n, 0).unwrap_err().to_string();
        assert!(err(SuiteKind::Table, &[1.0], 4).contains("custom suite only"));
        assert!(err(SuiteKind::Custom, &[-1.0], 4).contains("positive"));
        assert!(err(SuiteKind::Custom, &[], 0).contains("at least one episode"));
    }
}
