//! What drives the robot: the `Controller` trait and its implementations (learned policies
//! from policy files, DWA, MPPI, `zero`, `straight`), for evaluation and for the robot driver
//! alike. A small crate of its own so that a robot links no plotting or rendering.
//!
//! Every controller sees one observation row per environment (what the learned policy sees)
//! and returns physical commands `[v, ω]`. The classical planners decode the newest LiDAR frame,
//! the goal and the robot's own velocity from it ([`legnav_sim::observation::decode`]); they never
//! read the simulator's state.

mod dwa;
mod mppi;

use std::path::{Path, PathBuf};

use legnav_policy::acting::{ActMode, Policy, TokenCache};
use legnav_policy::policy_file::{PolicyHeader, load_policy_file};
use legnav_policy::run_dir::RunDir;
use legnav_sim::SimConfig;
use legnav_sim::geometry::Vec2;
use legnav_sim::observation::{ObservationView, decode, ray_angle};
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use rayon::prelude::*;

pub use dwa::{Dwa, DwaConfig};
pub use mppi::{Mppi, MppiConfig};

/// Why a controller could not be built, with what it concerns.
#[derive(Debug, thiserror::Error)]
pub enum ControlError {
    #[error("policy {path}: {source}")]
    Policy { path: String, source: Box<legnav_policy::policy_file::CheckpointError> },
    #[error("policy {0}: {1}")]
    Incompatible(String, String),
    #[error("controller spec {0:?}: {1}")]
    Spec(String, String),
}

/// A controller for a batch of environments.
pub trait Controller: Send {
    /// Prepares for a batch of fresh episodes, row i being episode `episodes[i]`; a
    /// controller's own randomness comes from `(seed, episodes[i])`, so an episode replays the
    /// same whatever batch it ran in.
    fn begin(&mut self, episodes: &[u64], seed: u64);
    /// Writes commands for the rows with `active[i]` of `obs` (`active.len()` rows of
    /// `obs.len() / active.len()` values); other rows of `out` are left as they are.
    fn act(&mut self, obs: &[f32], active: &[bool], out: &mut [[f32; 2]]);
}

/// Which controller, as written on the command line: `zero`, `straight`, `dwa[:FILE.toml]`,
/// `mppi[:FILE.toml]` or the path of a policy file; `LABEL=SPEC` names its table row.
#[derive(Clone, Debug, PartialEq)]
pub struct ControllerSpec {
    pub label: String,
    pub kind: ControllerKind,
}

#[derive(Clone, Debug, PartialEq)]
pub enum ControllerKind {
    Zero,
    Straight,
    Dwa(DwaConfig),
    Mppi(MppiConfig),
    Learned(PathBuf),
}

impl ControllerSpec {
    pub fn parse(text: &str) -> Result<Self, ControlError> {
        let bad = |why: String| ControlError::Spec(text.to_string(), why);
        let (label, body) = match text.split_once('=') {
            Some((l, b)) if !l.is_empty() && !l.contains(['/', ':']) => (Some(l.to_string()), b),
            _ => (None, text),
        };
        let (name, file) = match body.split_once(':') {
            Some((n, f)) if matches!(n, "dwa" | "mppi") => (n, Some(f)),
            _ => (body, None),
        };
        fn load<T: serde::de::DeserializeOwned + Default>(
            file: Option<&str>,
            bad: &dyn Fn(String) -> ControlError,
        ) -> Result<T, ControlError> {
            let Some(file) = file else { return Ok(T::default()) };
            let text = std::fs::read_to_string(file).map_err(|e| bad(format!("reading {file}: {e}")))?;
            toml::from_str(&text).map_err(|e| bad(format!("{file}: {e}")))
        }
        let kind = match name {
            "zero" => ControllerKind::Zero,
            "straight" => ControllerKind::Straight,
            "dwa" => ControllerKind::Dwa(load(file, &bad)?),
            "mppi" => ControllerKind::Mppi(load(file, &bad)?),
            path if Path::new(path).is_file() => ControllerKind::Learned(PathBuf::from(path)),
            // A training run directory: its latest policy file.
            path if RunDir::new(path).policy().is_file() => {
                ControllerKind::Learned(RunDir::new(path).policy())
            }
            other => {
                return Err(bad(format!(
                    "not a controller name (zero, straight, dwa, mppi), an existing policy file nor a \
                     training run directory holding {}: {other}",
                    RunDir::POLICY_FILE
                )));
            }
        };
        let label = label.unwrap_or_else(|| match &kind {
            ControllerKind::Zero => "zero".into(),
            ControllerKind::Straight => "straight".into(),
            ControllerKind::Dwa(_) => "DWA".into(),
            ControllerKind::Mppi(_) => "MPPI".into(),
            ControllerKind::Learned(p) => p.display().to_string(),
        });
        Ok(Self { label, kind })
    }

    /// "Model-Based", "E2E RL" or "Reference", the table's type column.
    pub fn family(&self) -> &'static str {
        match self.kind {
            ControllerKind::Dwa(_) | ControllerKind::Mppi(_) => "Model-Based",
            ControllerKind::Learned(_) => "E2E RL",
            ControllerKind::Zero | ControllerKind::Straight => "Reference",
        }
    }

    /// Builds the controller for observations of `cfg`.
    pub fn build(&self, cfg: &SimConfig) -> Result<Box<dyn Controller>, ControlError> {
        Ok(match &self.kind {
            ControllerKind::Zero => {
                Box::new(Reference { cfg: cfg.clone(), straight: false, rows: Vec::new() })
            }
            ControllerKind::Straight => {
                Box::new(Reference { cfg: cfg.clone(), straight: true, rows: Vec::new() })
            }
            ControllerKind::Dwa(c) => Box::new(Dwa::new(c.clone(), cfg)),
            ControllerKind::Mppi(c) => Box::new(Mppi::new(c.clone(), cfg)),
            ControllerKind::Learned(path) => Box::new(Learned::load(path, cfg)?),
        })
    }

    /// The configuration as JSON, for the resolved evaluation config.
    pub fn describe(&self) -> serde_json::Value {
        match &self.kind {
            ControllerKind::Zero => serde_json::json!({"kind": "zero"}),
            ControllerKind::Straight => {
                serde_json::json!({"kind": "straight", "turn_gain": STRAIGHT_TURN_GAIN})
            }
            ControllerKind::Dwa(c) => serde_json::json!({"kind": "dwa", "config": c}),
            ControllerKind::Mppi(c) => serde_json::json!({"kind": "mppi", "config": c}),
            ControllerKind::Learned(p) => serde_json::json!({"kind": "policy", "path": p}),
        }
    }
}

impl ControllerSpec {
    /// The inverse of [`ControllerSpec::describe`]: a controller as an evaluation's resolved
    /// config recorded it (a policy path is read as written there, relative to the working
    /// directory of the evaluation).
    pub fn from_description(label: &str, value: &serde_json::Value) -> Result<Self, ControlError> {
        let bad = |why: String| ControlError::Spec(label.to_string(), why);
        fn config<T: serde::de::DeserializeOwned>(
            value: &serde_json::Value,
            bad: &dyn Fn(String) -> ControlError,
        ) -> Result<T, ControlError> {
            serde_json::from_value(value["config"].clone()).map_err(|e| bad(format!("planner config: {e}")))
        }
        let kind = match value["kind"].as_str() {
            Some("zero") => ControllerKind::Zero,
            Some("straight") => ControllerKind::Straight,
            Some("dwa") => ControllerKind::Dwa(config(value, &bad)?),
            Some("mppi") => ControllerKind::Mppi(config(value, &bad)?),
            Some("policy") => {
                let path = value["path"].as_str().ok_or_else(|| bad("policy without a \"path\"".into()))?;
                if !Path::new(path).is_file() {
                    return Err(bad(format!(
                        "policy file {path} not found (paths are relative to where the evaluation ran)"
                    )));
                }
                ControllerKind::Learned(PathBuf::from(path))
            }
            other => return Err(bad(format!("unknown controller kind {other:?}"))),
        };
        Ok(Self { label: label.to_string(), kind })
    }
}

/// ω = gain·bearing for the `straight` reference.
const STRAIGHT_TURN_GAIN: f32 = 2.0;

/// `zero` stands still; `straight` turns towards the goal and drives at v_max.
struct Reference {
    cfg: SimConfig,
    straight: bool,
    /// No per-episode state; one slot per row for [`plan_rows`].
    rows: Vec<()>,
}

impl Controller for Reference {
    fn begin(&mut self, episodes: &[u64], _: u64) {
        self.rows = vec![(); episodes.len()];
    }
    fn act(&mut self, obs: &[f32], active: &[bool], out: &mut [[f32; 2]]) {
        let (straight, w) = (self.straight, self.cfg.robot.omega_max);
        plan_rows(&self.cfg, obs, active, &mut self.rows, out, |_, view, _| {
            if straight {
                [view.v_max, (STRAIGHT_TURN_GAIN * view.goal.angle()).clamp(-w, w)]
            } else {
                [0.0, 0.0]
            }
        });
    }
}

/// The obstacle points of one scan in the robot frame, without pepper zeros and max-range rays.
pub(crate) fn scan_points(cfg: &SimConfig, ranges: &[f32], reach: f32, out: &mut Vec<Vec2>) {
    out.clear();
    let (r, d_max) = (cfg.robot.radius, cfg.lidar.range);
    for (i, &d) in ranges.iter().enumerate() {
        // A zeroed ray decodes to the robot radius: that is pepper noise, not an obstacle.
        if d <= r + 0.02 || d >= d_max - 0.01 || d > reach {
            continue;
        }
        out.push(Vec2::from_angle(ray_angle(i, ranges.len())) * d);
    }
}

/// Runs `plan` for every active row in parallel, each row with its own state.
pub(crate) fn plan_rows<S: Send>(
    cfg: &SimConfig,
    obs: &[f32],
    active: &[bool],
    states: &mut [S],
    out: &mut [[f32; 2]],
    plan: impl Fn(&mut S, &ObservationView, &[f32]) -> [f32; 2] + Sync,
) {
    let len = obs.len() / active.len().max(1);
    states.par_iter_mut().zip(out.par_iter_mut()).enumerate().filter(|(i, _)| active[*i]).for_each_init(
        || vec![0.0f32; cfg.lidar.rays],
        |ranges, (i, (state, cmd))| {
            let view = decode(cfg, &obs[i * len..(i + 1) * len], ranges);
            *cmd = plan(state, &view, ranges);
        },
    );
}

/// A per-episode generator seeded from `(seed, episode)`, apart from the simulator's streams.
pub(crate) fn episode_rng(seed: u64, episode: u64) -> Pcg64Mcg {
    Pcg64Mcg::seed_from_u64(legnav_sim::derive_seed(seed, (1 << 41) + episode))
}

/// Turn in place towards the goal: what a planner does when every candidate collides.
pub(crate) fn rotate_towards_goal(view: &ObservationView, omega_max: f32) -> [f32; 2] {
    let b = view.goal.angle();
    [0.0, (2.0 * b).clamp(-omega_max, omega_max)]
}

/// A learned policy from a policy file, acting deterministically (tanh of the mean) with the
/// per-frame token cache; finished rows are dropped from the batch as episodes end.
pub struct Learned {
    pub header: PolicyHeader,
    policy: Policy,
    cache: TokenCache,
    /// Env index of each row of the policy batch (the active envs of the previous call).
    rows: Vec<usize>,
    first: Vec<bool>,
    omega_max: f32,
    /// Where v_max sits in a row (the kin vector's third entry) and how it is normalised.
    vmax_index: usize,
    vmax_offset: f32,
    vmax_span: f32,
}

impl Learned {
    pub fn load(path: &Path, cfg: &SimConfig) -> Result<Self, ControlError> {
        let shown = path.display().to_string();
        let (header, policy) = load_policy_file(path)
            .map_err(|e| ControlError::Policy { path: shown.clone(), source: Box::new(e) })?;
        check_compatible(&header, cfg).map_err(|why| ControlError::Incompatible(shown, why))?;
        Ok(Self {
            header,
            policy,
            cache: TokenCache::default(),
            rows: Vec::new(),
            first: Vec::new(),
            omega_max: cfg.robot.omega_max,
            vmax_index: legnav_sim::config::GOAL_VALUES_PER_FRAME * cfg.observation.frames + 2,
            vmax_offset: cfg.observation.vmax_offset,
            vmax_span: cfg.observation.vmax_span,
        })
    }
}

/// A policy can drive the evaluation's simulator if it reads the same observation.
pub fn check_compatible(header: &PolicyHeader, cfg: &SimConfig) -> Result<(), String> {
    if header.observation_len != cfg.observation_len() {
        return Err(format!(
            "it reads {} observation values, the evaluation's simulator writes {}",
            header.observation_len,
            cfg.observation_len()
        ));
    }
    if header.action_len != 2 {
        return Err(format!("it has {} action outputs, the robot takes 2", header.action_len));
    }
    if let Some(profile) = &header.profile
        && let Ok(trained) = SimConfig::profile(profile)
        && trained.observation != cfg.observation
    {
        return Err(format!(
            "it was trained on the `{profile}` observation ({:?}), the evaluation's is {:?}; pass \
             --profile {profile}",
            trained.observation, cfg.observation
        ));
    }
    if let legnav_policy::encoder::EncoderSpec::Tagd(t) = &header.model
        && t.scale != legnav_sim::observation::ObservationScale::of(cfg)
    {
        return Err(format!(
            "its TAGD encoder decodes observations as {:?}, the evaluation's simulator writes {:?}",
            t.scale,
            legnav_sim::observation::ObservationScale::of(cfg)
        ));
    }
    if !legnav_policy::policy_file::SQUASHINGS.contains(&header.action_squashing.as_str()) {
        return Err(format!("unknown action squashing `{}`", header.action_squashing));
    }
    Ok(())
}

impl Controller for Learned {
    fn begin(&mut self, episodes: &[u64], _: u64) {
        self.cache = TokenCache::default();
        self.rows.clear();
        self.first = vec![true; episodes.len()];
    }

    fn act(&mut self, obs: &[f32], active: &[bool], out: &mut [[f32; 2]]) {
        let len = self.policy.observation_len();
        let now: Vec<usize> = (0..active.len()).filter(|&i| active[i]).collect();
        if now.is_empty() {
            return;
        }
        if self.rows != now {
            // Rows only ever leave the batch, so keep the cached tokens of those that stay.
            let keep: Vec<bool> = self.rows.iter().map(|i| active[*i]).collect();
            self.cache.retain_rows(&keep);
        }
        let mut batch = Vec::with_capacity(now.len() * len);
        let mut starts = Vec::with_capacity(now.len());
        for &i in &now {
            batch.extend_from_slice(&obs[i * len..(i + 1) * len]);
            starts.push(std::mem::replace(&mut self.first[i], false));
        }
        // Deterministic actions never draw from it; the argument is only the sampler's source.
        let mut unused = Pcg64Mcg::seed_from_u64(0);
        let a = self.policy.act_cached(&mut self.cache, &batch, &starts, ActMode::Deterministic, &mut unused);
        for (k, &i) in now.iter().enumerate() {
            let v_max = obs[i * len + self.vmax_index] * self.vmax_span + self.vmax_offset;
            out[i] =
                legnav_sim::robot::command_from_normalised([a[2 * k], a[2 * k + 1]], v_max, self.omega_max);
        }
        self.rows = now;
    }
}
