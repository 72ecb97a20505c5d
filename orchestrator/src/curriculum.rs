//! The public code's curriculum: rolling success r ← 0.9·r + 0.1·s over successive windows of
//! episodes, monotone on the highest r seen, and piecewise-linear anchors for the goal distance
//! (which rises at most 0.2 m per update, up to an optional limit), the ghost probability, the
//! exploration level and the highest unlocked scenario (truncated to an integer).
//!
//! The exploration level is the public code's PPO entropy-coefficient anchors (0.02 → 0.005)
//! mapped onto [0, 1]: 1 at the start, 0 at full success. Learners turn it into their own knob
//! (PPO's entropy bonus, SAC/TQC's entropy target).
//!
//! The window: the public code updates once per learner batch (~100 k transitions, hundreds
//! to a thousand episodes). The highest of a noisy rolling estimate ratchets above the true
//! success; simulated over 100 k episodes at a constant success p ∈ {0.2, 0.5, 0.8} it sat
//! +1.7 to +2.3 points above p with windows of 200, +0.9 to +1.1 with 500 and +0.4 to +0.6
//! with 1 000, while the estimate's lag behind a rising success is ~9 windows. 500 episodes
//! halves the ratchet of 200 and keeps the lag near the public code's (~5 k episodes).

use serde::{Deserialize, Serialize};

/// Rolling success in %, and the values at each anchor.
const SUCCESS_ANCHORS: [f64; 9] = [0.0, 20.0, 35.0, 50.0, 60.0, 70.0, 82.0, 90.0, 100.0];
const GOAL_DISTANCE: [f64; 9] = [1.5, 1.5, 2.5, 4.0, 6.0, 7.5, 9.0, 9.0, 9.0];
const GHOST: [f64; 9] = [0.0, 0.0, 0.0, 0.0, 0.05, 0.15, 0.4, 0.7, 1.0];
const MAX_SCENARIO: [f64; 9] = [0.0, 1.0, 2.0, 3.0, 5.0, 6.0, 6.0, 6.0, 6.0];
/// The public code's PPO entropy coefficients at the anchors; the exploration level is their
/// position between the last (0.005) and the first (0.02).
const ENTROPY_COEF: [f64; 9] = [0.02, 0.02, 0.018, 0.015, 0.012, 0.01, 0.008, 0.006, 0.005];

/// The exploration level in [0, 1] at rolling success `pct` (in %).
pub fn exploration_level(pct: f64) -> f64 {
    let (first, last) = (ENTROPY_COEF[0], ENTROPY_COEF[ENTROPY_COEF.len() - 1]);
    (interp(pct, &SUCCESS_ANCHORS, &ENTROPY_COEF) - last) / (first - last)
}

/// Episodes per curriculum update by default (the module's doc says why).
pub const DEFAULT_WINDOW_EPISODES: usize = 500;
/// Largest rise of the goal distance per curriculum update, metres (the public code's).
pub const DEFAULT_MAX_DISTANCE_STEP: f64 = 0.2;

/// The training scenarios in unlock order.
pub const TRAINING_SCENARIOS: [&str; 7] = [
    "random",
    "parallel-traffic",
    "perpendicular-traffic",
    "circular-traffic",
    "bottleneck",
    "intersection",
    "static-groups",
];

/// `np.interp`: linear between anchors, clamped at the ends.
pub fn interp(x: f64, xs: &[f64], ys: &[f64]) -> f64 {
    if x <= xs[0] {
        return ys[0];
    }
    for k in 1..xs.len() {
        if x <= xs[k] {
            let w = (x - xs[k - 1]) / (xs[k] - xs[k - 1]);
            return ys[k - 1] + w * (ys[k] - ys[k - 1]);
        }
    }
    ys[ys.len() - 1]
}

/// What a training preset's `[curriculum]` section sets (goal distance, scenario unlocking,
/// ghost mode, exploration); the run adds the rest of [`CurriculumConfig`] from its `[sim]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CurriculumSettings {
    pub enabled: bool,
    /// Episodes per curriculum update (see [`DEFAULT_WINDOW_EPISODES`]).
    pub window_episodes: usize,
    pub max_distance_step: f64,
    /// Whether the ghost probability follows the curriculum's anchors (0 → 1). Unset, the
    /// profile decides when the preset is loaded: `legnav-sim` does (the public code), `paper`
    /// keeps `sim.ghost_probability` (ghost mode throughout, as the paper trains).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ghost_follows_curriculum: Option<bool>,
    /// Leave the episodes that ended in a passive collision (a pedestrian walked into the
    /// robot, which had no chance to yield) out of the success rate that paces the curriculum.
    /// Off by default (the paper and the public code count them as failures). In ghost mode
    /// throughout they are 36–48 % of the training episodes of the `sac-2core` run, so the
    /// success rate stays under the anchors of the last two unlocks (60 %, 70 %), which the
    /// public code set for humans that avoid the robot until 50 % (its ghost curriculum).
    pub ignore_passive_collisions: bool,
    /// Start as if this rolling success (in %) had been reached: the goal distance, unlocked
    /// scenarios, ghost probability (where it follows) and exploration level of that success
    /// from the first episode. For a run warm-started from a trained policy (`run.init_policy`),
    /// which would otherwise spend millions of env steps climbing back from 1.5 m goals at
    /// 0.2 m per window. Unset: from the bottom, as the paper trains.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub start_success: Option<f64>,
    /// The farthest the curriculum takes the goal distance, metres; the anchors go on
    /// unlocking scenarios and lowering the exploration level above it. Unset: the anchors'
    /// 9 m, as the paper trains. For a recipe that holds the training distribution still
    /// once it is reached: the fourteenth run's test-suite score fell while its goals went
    /// from 6 m to 9 m, the fifteenth's, held at 6 m, did not (`models/README.md`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub goal_distance_limit: Option<f64>,
}

impl CurriculumSettings {
    pub fn validate(&self) -> Result<(), String> {
        if self.window_episodes == 0 {
            return Err("curriculum.window_episodes must be at least 1".into());
        }
        if !(self.max_distance_step > 0.0 && self.max_distance_step.is_finite()) {
            return Err(format!("curriculum.max_distance_step {} must be positive", self.max_distance_step));
        }
        if let Some(p) = self.start_success
            && !(0.0..=100.0).contains(&p)
        {
            return Err(format!("curriculum.start_success {p} is not a success rate in [0, 100] %"));
        }
        if let Some(limit) = self.goal_distance_limit
            && !(limit > 0.0 && limit.is_finite())
        {
            return Err(format!(
                "curriculum.goal_distance_limit {limit} must be a positive distance in metres"
            ));
        }
        Ok(())
    }
}

impl Default for CurriculumSettings {
    fn default() -> Self {
        Self {
            enabled: true,
            window_episodes: DEFAULT_WINDOW_EPISODES,
            max_distance_step: DEFAULT_MAX_DISTANCE_STEP,
            ghost_follows_curriculum: None,
            ignore_passive_collisions: false,
            start_success: None,
            goal_distance_limit: None,
        }
    }
}

/// The curriculum a run drives: its settings resolved, with the fixed values of a disabled
/// one. Flat, because it is saved in checkpoints and state files in this form.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CurriculumConfig {
    pub enabled: bool,
    /// Episodes folded into one update of the rolling success.
    pub window_episodes: usize,
    /// Largest rise of the goal distance per update, metres.
    pub max_distance_step: f64,
    /// Ghost probability follows the anchors (legnav-sim profile); otherwise it stays at
    /// `fixed_ghost_probability` (the paper trains in ghost mode throughout).
    pub ghost_follows_curriculum: bool,
    /// See [`CurriculumSettings::ignore_passive_collisions`]; absent from the checkpoints of
    /// runs that predate it, which counted them.
    #[serde(default)]
    pub ignore_passive_collisions: bool,
    pub fixed_ghost_probability: f64,
    /// Where the ghost probability does not follow the curriculum: the value in force from
    /// each gradient-step count on (a preset's `[[schedule]]` entries that set
    /// `sim.ghost_probability`, in rising order), replacing `fixed_ghost_probability` from
    /// there ([`Curriculum::follow_schedule`]). Absent from the checkpoints of runs that
    /// predate it.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub ghost_schedule: Vec<(u64, f64)>,
    /// See [`CurriculumSettings::start_success`] (a fraction here, as `rolling`); absent from
    /// the checkpoints of runs that predate it, which started from the bottom.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub start_success: Option<f64>,
    /// See [`CurriculumSettings::goal_distance_limit`]; absent from the checkpoints of runs
    /// that predate it, which went to the anchors' 9 m.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub goal_distance_limit: Option<f64>,
    /// Starting goal distance and scenarios when disabled.
    pub fixed_goal_distance: f64,
    pub fixed_scenarios: Vec<String>,
}

impl CurriculumConfig {
    /// The curriculum of `settings`, its ghost mode resolved, and the fixed ghost probability,
    /// goal distance and scenarios a disabled curriculum keeps.
    pub fn from_settings(
        settings: &CurriculumSettings,
        ghost_follows_curriculum: bool,
        fixed_ghost_probability: f64,
        fixed_goal_distance: f64,
        fixed_scenarios: Vec<String>,
    ) -> Self {
        Self {
            enabled: settings.enabled,
            window_episodes: settings.window_episodes,
            max_distance_step: settings.max_distance_step,
            ghost_follows_curriculum,
            ignore_passive_collisions: settings.ignore_passive_collisions,
            fixed_ghost_probability,
            ghost_schedule: Vec::new(),
            start_success: settings.start_success.map(|pct| pct / 100.0),
            goal_distance_limit: settings.goal_distance_limit,
            fixed_goal_distance,
            fixed_scenarios,
        }
    }

    /// The anchors' goal distance at rolling success `pct` (in %), held at the limit.
    fn goal_distance_at(&self, pct: f64) -> f64 {
        self.within_limit(interp(pct, &SUCCESS_ANCHORS, &GOAL_DISTANCE))
    }

    /// `distance`, or the goal-distance limit where that is lower.
    fn within_limit(&self, distance: f64) -> f64 {
        self.goal_distance_limit.map_or(distance, |limit| distance.min(limit))
    }
}

impl Default for CurriculumConfig {
    fn default() -> Self {
        Self::from_settings(&CurriculumSettings::default(), false, 1.0, 9.0, vec!["random".into()])
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Curriculum {
    pub cfg: CurriculumConfig,
    pub version: u64,
    pub rolling: f64,
    pub highest: f64,
    pub goal_distance: f64,
    pub max_scenario: usize,
    pub ghost_probability: f64,
    /// 1 at the start, 0 at full success (monotone with the highest success).
    #[serde(default = "full_exploration")]
    pub exploration: f64,
    window_goals: usize,
    window_episodes: usize,
    pub updates: u64,
}

fn full_exploration() -> f64 {
    1.0
}

impl Curriculum {
    pub fn new(cfg: CurriculumConfig) -> Self {
        let start = if cfg.enabled { cfg.start_success.unwrap_or(0.0) } else { 0.0 };
        let pct = 100.0 * start;
        let (goal_distance, ghost) = if cfg.enabled {
            (
                cfg.goal_distance_at(pct),
                if cfg.ghost_follows_curriculum {
                    interp(pct, &SUCCESS_ANCHORS, &GHOST)
                } else {
                    cfg.fixed_ghost_probability
                },
            )
        } else {
            (cfg.fixed_goal_distance, cfg.fixed_ghost_probability)
        };
        Self {
            version: 1,
            rolling: start,
            highest: start,
            goal_distance,
            max_scenario: interp(pct, &SUCCESS_ANCHORS, &MAX_SCENARIO) as usize,
            ghost_probability: ghost,
            exploration: if cfg.enabled { exploration_level(pct) } else { 1.0 },
            cfg,
            window_goals: 0,
            window_episodes: 0,
            updates: 0,
        }
    }

    /// Scenario names each reset draws from.
    pub fn unlocked(&self) -> Vec<String> {
        if self.cfg.enabled {
            TRAINING_SCENARIOS[..=self.max_scenario].iter().map(|s| s.to_string()).collect()
        } else {
            self.cfg.fixed_scenarios.clone()
        }
    }

    /// Counts one finished episode by how it ended (a passive collision is left out where the
    /// settings say so); returns true when the state changed (new version).
    pub fn record_episode(&mut self, goal: bool, passive_collision: bool) -> bool {
        if passive_collision && self.cfg.ignore_passive_collisions {
            return false;
        }
        self.record(goal)
    }

    /// Counts one finished episode; returns true when the state changed (new version).
    pub fn record(&mut self, success: bool) -> bool {
        self.window_episodes += 1;
        self.window_goals += usize::from(success);
        if self.window_episodes < self.cfg.window_episodes.max(1) {
            return false;
        }
        let batch = self.window_goals as f64 / self.window_episodes as f64;
        self.window_goals = 0;
        self.window_episodes = 0;
        self.update(batch)
    }

    /// One curriculum update with the success share `batch` ∈ [0, 1] of a window.
    pub fn update(&mut self, batch: f64) -> bool {
        self.updates += 1;
        self.rolling = 0.9 * self.rolling + 0.1 * batch;
        self.highest = self.highest.max(self.rolling);
        if !self.cfg.enabled {
            return false;
        }
        let pct = 100.0 * self.highest;
        let target = self.cfg.goal_distance_at(pct);
        let distance = if target > self.goal_distance {
            (self.goal_distance + self.cfg.max_distance_step).min(target)
        } else {
            self.goal_distance
        };
        let scenario = (interp(pct, &SUCCESS_ANCHORS, &MAX_SCENARIO) as usize).max(self.max_scenario);
        let ghost = if self.cfg.ghost_follows_curriculum {
            interp(pct, &SUCCESS_ANCHORS, &GHOST).max(self.ghost_probability)
        } else {
            self.ghost_probability
        };
        let exploration = exploration_level(pct).min(self.exploration);
        let changed = distance != self.goal_distance
            || scenario != self.max_scenario
            || ghost != self.ghost_probability
            || exploration != self.exploration;
        self.goal_distance = distance;
        self.max_scenario = scenario;
        self.ghost_probability = ghost;
        self.exploration = exploration;
        if changed {
            self.version += 1;
        }
        changed
    }

    /// Sets the ghost probability the schedule has in force after `updates` gradient steps
    /// (`fixed_ghost_probability` before its first entry), where it does not follow the
    /// curriculum; returns true when it changed (a new version, which the actors apply at
    /// their next resets). The run's once-a-second loop calls it with the learner's count,
    /// and a resumed learner before its first update.
    pub fn follow_schedule(&mut self, updates: u64) -> bool {
        if self.cfg.enabled && self.cfg.ghost_follows_curriculum {
            return false;
        }
        let ghost = self
            .cfg
            .ghost_schedule
            .iter()
            .rev()
            .find(|(from, _)| *from <= updates)
            .map_or(self.cfg.fixed_ghost_probability, |(_, p)| *p);
        if ghost == self.ghost_probability {
            return false;
        }
        tracing::info!(
            updates,
            ghost_probability = ghost,
            was = self.ghost_probability,
            "schedule: the ghost probability changed"
        );
        self.ghost_probability = ghost;
        self.version += 1;
        true
    }

    /// A saved curriculum (the JSON that checkpoints and the orchestrator's state file keep),
    /// checked: a state no curriculum can reach is refused with what is wrong, never used.
    pub fn restore(json: &str) -> Result<Self, String> {
        let c: Self = serde_json::from_str(json).map_err(|e| format!("not a curriculum state: {e}"))?;
        let unit = |name: &str, x: f64| {
            if (0.0..=1.0).contains(&x) { Ok(()) } else { Err(format!("{name} {x} is not in [0, 1]")) }
        };
        unit("rolling", c.rolling)?;
        unit("highest", c.highest)?;
        unit("ghost_probability", c.ghost_probability)?;
        unit("exploration", c.exploration)?;
        for (from, p) in &c.cfg.ghost_schedule {
            unit(&format!("the ghost probability scheduled from update {from}"), *p)?;
        }
        if c.max_scenario >= TRAINING_SCENARIOS.len() {
            return Err(format!(
                "max_scenario {} is beyond the {} training scenarios",
                c.max_scenario,
                TRAINING_SCENARIOS.len()
            ));
        }
        if !(c.goal_distance.is_finite() && c.goal_distance > 0.0) {
            return Err(format!("goal_distance {} is not a positive distance", c.goal_distance));
        }
        if c.cfg.window_episodes == 0
            || c.window_episodes > c.cfg.window_episodes
            || c.window_goals > c.window_episodes
        {
            return Err("the episode window's counts are inconsistent".into());
        }
        Ok(c)
    }

    /// A saved curriculum's state under the run's settings as they are now: a resumed run's
    /// `config.toml` is what it uses, so a changed window or unlocking rule there applies from
    /// the resume on (the state kept them before, and the change was silently lost). The
    /// episodes counted into the open window stay; a smaller window closes at its next episode.
    ///
    /// What the settings fix rather than the curriculum reaches is taken from them too: the
    /// ghost probability where it does not follow the curriculum (`sim.ghost_probability`),
    /// and a disabled curriculum's goal distance. A run switched to a following ghost
    /// probability starts from the anchors' value at its highest success, not from the fixed
    /// value it had (the monotone rule would otherwise keep that forever). A change counts as
    /// a new curriculum version, so the actors apply it at their next resets.
    pub fn resumed_under(json: &str, cfg: CurriculumConfig) -> Result<Self, String> {
        let mut c = Self::restore(json)?;
        if c.cfg != cfg {
            tracing::info!(saved = ?c.cfg, now = ?cfg, "the curriculum's settings changed since the checkpoint: the run's config.toml applies");
        }
        let was_following = c.cfg.enabled && c.cfg.ghost_follows_curriculum;
        let ghost = if !(cfg.enabled && cfg.ghost_follows_curriculum) {
            cfg.fixed_ghost_probability
        } else if was_following {
            c.ghost_probability
        } else {
            interp(100.0 * c.highest, &SUCCESS_ANCHORS, &GHOST)
        };
        // A limit set or lowered since the checkpoint holds the goals there from the resume on.
        let goal_distance =
            if cfg.enabled { cfg.within_limit(c.goal_distance) } else { cfg.fixed_goal_distance };
        if ghost != c.ghost_probability || goal_distance != c.goal_distance {
            tracing::info!(
                ghost_probability = ghost,
                was = c.ghost_probability,
                goal_distance,
                was_goal_distance = c.goal_distance,
                "the curriculum's fixed values taken from the run's config.toml"
            );
            c.ghost_probability = ghost;
            c.goal_distance = goal_distance;
            c.version += 1;
        }
        c.cfg = cfg;
        Ok(c)
    }

    pub fn to_proto(&self) -> legnav_proto::v1::CurriculumState {
        legnav_proto::v1::CurriculumState {
            version: self.version,
            level: self.max_scenario as u32,
            rolling_success: self.rolling,
            highest_success: self.highest,
            unlocked_scenarios: self.unlocked(),
            max_goal_distance: self.goal_distance as f32,
            ghost_probability: self.ghost_probability as f32,
            exploration_scale: self.exploration as f32,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolation_matches_numpy_by_hand() {
        // 55 % lies halfway between 50 (3) and 60 (5): 4, the bottleneck (§9's unlock table).
        assert_eq!(interp(55.0, &SUCCESS_ANCHORS, &MAX_SCENARIO), 4.0);
        assert_eq!(interp(27.5, &SUCCESS_ANCHORS, &GOAL_DISTANCE), 2.0);
        assert_eq!(interp(-1.0, &SUCCESS_ANCHORS, &GHOST), 0.0);
        assert_eq!(interp(100.0, &SUCCESS_ANCHORS, &GHOST), 1.0);
        assert!((interp(65.0, &SUCCESS_ANCHORS, &GHOST) - 0.1).abs() < 1e-12);
    }

    /// Windows of two episodes. Counting passive collisions, a goal and a passive collision
    /// are a batch of 0.5 (r = 0.05); left out, the passive collisions do not fill the window
    /// and the goal and the timeout that close it are a batch of 0.5 too, two goals 1.0.
    #[test]
    fn passive_collisions_are_left_out_of_the_pace_where_the_settings_say() {
        let counting = CurriculumConfig { window_episodes: 2, ..Default::default() };
        let mut c = Curriculum::new(counting.clone());
        assert!(!c.record_episode(true, false));
        c.record_episode(false, true);
        assert!((c.rolling - 0.05).abs() < 1e-12 && c.updates == 1, "{c:?}");
        let mut c = Curriculum::new(CurriculumConfig { ignore_passive_collisions: true, ..counting });
        for _ in 0..3 {
            assert!(!c.record_episode(false, true));
        }
        assert_eq!((c.updates, c.window_episodes), (0, 0), "passive collisions filled the window");
        c.record_episode(true, false);
        c.record_episode(false, false);
        assert!((c.rolling - 0.05).abs() < 1e-12 && c.updates == 1, "{c:?}");
        c.record_episode(true, false);
        c.record_episode(true, false);
        assert!((c.rolling - (0.9 * 0.05 + 0.1)).abs() < 1e-12, "{c:?}");
    }

    /// A resumed run keeps its curriculum's state (levels, rolling success, the open window)
    /// and takes its settings from the run's config as it is now.
    #[test]
    fn a_resumed_curriculum_keeps_its_state_under_the_settings_of_now() {
        let mut c = Curriculum::new(CurriculumConfig { window_episodes: 2, ..Default::default() });
        for _ in 0..40 {
            c.record(true);
        }
        c.record(false);
        let saved = serde_json::to_string(&c).unwrap();
        let now =
            CurriculumConfig { window_episodes: 500, ignore_passive_collisions: true, ..Default::default() };
        let resumed = Curriculum::resumed_under(&saved, now.clone()).unwrap();
        assert_eq!(resumed.cfg, now);
        assert_eq!(Curriculum { cfg: c.cfg.clone(), ..resumed.clone() }, c, "the state changed");
        assert!(resumed.max_scenario > 0 && resumed.window_episodes == 1);
        // A checkpoint written before the setting existed counted passive collisions.
        let mut old: serde_json::Value = serde_json::from_str(&saved).unwrap();
        old["cfg"].as_object_mut().unwrap().remove("ignore_passive_collisions");
        assert!(!Curriculum::restore(&old.to_string()).unwrap().cfg.ignore_passive_collisions);
    }

    /// The fixed values of a resumed run's settings apply: a ghost probability edited in
    /// `[sim]` (ghost mode throughout, the paper's), a switch to the curriculum's ghost rule
    /// (the anchors at the highest success: 0.7 + 0.3·(95 − 90)/10 = 0.85 at 95 %), and a
    /// disabled curriculum's goal distance; each is a new version, and an unchanged config
    /// keeps the saved state as it was.
    #[test]
    fn a_curriculum_can_start_at_a_success_already_reached() {
        let settings = CurriculumSettings { start_success: Some(82.0), ..Default::default() };
        let following = CurriculumConfig::from_settings(&settings, true, 1.0, 9.0, vec!["random".into()]);
        assert_eq!(following.start_success, Some(0.82));
        let mut c = Curriculum::new(following);
        // At 82 %: the goal anchor's 9 m, scenario 6 (all seven), ghost 0.4, and the entropy
        // coefficient 0.008 of the anchors' 0.02 → 0.005, so (0.008 − 0.005) / 0.015 = 0.2.
        assert_eq!((c.rolling, c.highest, c.goal_distance, c.max_scenario), (0.82, 0.82, 9.0, 6));
        assert!((c.ghost_probability - 0.4).abs() < 1e-12, "{}", c.ghost_probability);
        assert!((c.exploration - 0.2).abs() < 1e-12, "{}", c.exploration);
        assert_eq!(c.unlocked().len(), TRAINING_SCENARIOS.len());
        // A worse window lowers the rolling success, never what was unlocked.
        assert!(!c.update(0.5));
        assert!((c.rolling - (0.9 * 0.82 + 0.05)).abs() < 1e-12);
        assert_eq!((c.highest, c.goal_distance, c.max_scenario), (0.82, 9.0, 6));

        // 55 %: halfway between the anchors at 50 % (4 m, scenario 3) and 60 % (6 m, scenario 5).
        let settings = CurriculumSettings { start_success: Some(55.0), ..Default::default() };
        let fixed = CurriculumConfig::from_settings(&settings, false, 0.5, 9.0, vec!["random".into()]);
        let c = Curriculum::new(fixed);
        assert!((c.goal_distance - 5.0).abs() < 1e-12, "{}", c.goal_distance);
        assert_eq!((c.max_scenario, c.ghost_probability), (4, 0.5));
        // Unset, or with the curriculum disabled, it starts from the bottom as before.
        let c = Curriculum::new(CurriculumConfig::default());
        assert_eq!((c.rolling, c.goal_distance, c.max_scenario, c.exploration), (0.0, 1.5, 0, 1.0));
        let off = CurriculumSettings { enabled: false, start_success: Some(82.0), ..Default::default() };
        let c = Curriculum::new(CurriculumConfig::from_settings(&off, false, 0.5, 7.0, vec!["a".into()]));
        assert_eq!((c.rolling, c.goal_distance, c.exploration), (0.0, 7.0, 1.0));
        // Out of range is a named error.
        let bad = CurriculumSettings { start_success: Some(120.0), ..Default::default() };
        assert!(bad.validate().unwrap_err().contains("curriculum.start_success 120"));
        assert!(CurriculumSettings { window_episodes: 0, ..Default::default() }.validate().is_err());
    }

    /// A goal-distance limit of 5 m: from 55 % (the anchors' 5 m) the goals stay at 5 m while
    /// the success climbs to 95 % (anchors 9 m), scenarios still unlock (6 at 95 %) and the
    /// exploration level still falls; a start above the limit starts at it; a resumed run
    /// given a limit below its goals (9 m) drops to it, as a new version; a limit of 0 or NaN
    /// is refused by name.
    #[test]
    fn the_goal_distance_stops_at_its_limit() {
        let limited = CurriculumSettings { goal_distance_limit: Some(5.0), ..Default::default() };
        let cfg = CurriculumConfig::from_settings(&limited, false, 1.0, 9.0, vec!["random".into()]);
        let mut c = Curriculum::new(CurriculumConfig { max_distance_step: 10.0, ..cfg.clone() });
        c.rolling = 0.55;
        c.highest = 0.55;
        c.update(0.55);
        assert!((c.goal_distance - 5.0).abs() < 1e-12, "{}", c.goal_distance);
        c.rolling = 0.95;
        c.update(0.95);
        assert_eq!((c.goal_distance, c.max_scenario), (5.0, 6));
        assert!(c.exploration < exploration_level(55.0));

        let start = CurriculumSettings { start_success: Some(82.0), ..limited.clone() };
        let c = Curriculum::new(CurriculumConfig::from_settings(&start, false, 1.0, 9.0, vec!["a".into()]));
        assert_eq!((c.goal_distance, c.max_scenario), (5.0, 6));

        let unlimited = CurriculumConfig { goal_distance_limit: None, ..cfg.clone() };
        let far = Curriculum::new(CurriculumConfig { start_success: Some(0.9), ..unlimited.clone() });
        assert_eq!(far.goal_distance, 9.0);
        let saved = serde_json::to_string(&far).unwrap();
        let resumed =
            Curriculum::resumed_under(&saved, CurriculumConfig { start_success: Some(0.9), ..cfg }).unwrap();
        assert_eq!((resumed.goal_distance, resumed.version), (5.0, far.version + 1));
        // A checkpoint written before the setting existed has no limit.
        let mut old: serde_json::Value = serde_json::from_str(&saved).unwrap();
        assert!(old["cfg"].get("goal_distance_limit").is_none());
        old["cfg"].as_object_mut().unwrap().remove("goal_distance_limit");
        assert_eq!(Curriculum::restore(&old.to_string()).unwrap().cfg.goal_distance_limit, None);

        for bad in [0.0, f64::NAN] {
            let settings = CurriculumSettings { goal_distance_limit: Some(bad), ..Default::default() };
            assert!(settings.validate().unwrap_err().contains("curriculum.goal_distance_limit"), "{bad}");
        }
    }

    #[test]
    fn a_resume_takes_the_fixed_values_of_its_settings() {
        let fixed = CurriculumConfig { fixed_ghost_probability: 1.0, ..Default::default() };
        let mut c = Curriculum::new(fixed.clone());
        c.rolling = 0.95;
        c.highest = 0.95;
        let saved = serde_json::to_string(&c).unwrap();
        let same = Curriculum::resumed_under(&saved, fixed.clone()).unwrap();
        assert_eq!(same, c);

        let half = CurriculumConfig { fixed_ghost_probability: 0.5, ..fixed.clone() };
        let resumed = Curriculum::resumed_under(&saved, half).unwrap();
        assert_eq!((resumed.ghost_probability, resumed.version), (0.5, c.version + 1));
        assert_eq!(resumed.goal_distance, c.goal_distance);
        assert_eq!(resumed.to_proto().ghost_probability, 0.5);

        let follows = CurriculumConfig { ghost_follows_curriculum: true, ..fixed.clone() };
        let resumed = Curriculum::resumed_under(&saved, follows.clone()).unwrap();
        assert!((resumed.ghost_probability - 0.85).abs() < 1e-12, "{}", resumed.ghost_probability);
        // Once following, the state's own (monotone) value is kept.
        let mut later = resumed.clone();
        later.ghost_probability = 0.9;
        let again = Curriculum::resumed_under(&serde_json::to_string(&later).unwrap(), follows).unwrap();
        assert_eq!(again, later);

        let disabled = CurriculumConfig { enabled: false, fixed_goal_distance: 3.0, ..fixed };
        let resumed = Curriculum::resumed_under(&saved, disabled).unwrap();
        assert_eq!((resumed.goal_distance, resumed.ghost_probability), (3.0, 1.0));
        assert_eq!(resumed.version, c.version + 1);
    }

    /// The ghost schedule [0.5 from 0 (fixed), 1.0 from 100, 0.2 from 300]: each value holds
    /// from its count, each change is one new version, a count between entries changes
    /// nothing, and a resumed state under the schedule takes the value in force once told the
    /// count. A curriculum whose ghost probability follows its anchors ignores the schedule.
    #[test]
    fn the_ghost_schedule_applies_from_each_entry() {
        let cfg = CurriculumConfig {
            fixed_ghost_probability: 0.5,
            ghost_schedule: vec![(100, 1.0), (300, 0.2)],
            ..Default::default()
        };
        let mut c = Curriculum::new(cfg.clone());
        assert_eq!((c.ghost_probability, c.version), (0.5, 1));
        assert!(!c.follow_schedule(99));
        assert!(c.follow_schedule(100));
        assert_eq!((c.ghost_probability, c.version), (1.0, 2));
        assert!(!c.follow_schedule(299));
        assert!(c.follow_schedule(1_000));
        assert_eq!((c.ghost_probability, c.version), (0.2, 3));
        assert_eq!(c.to_proto().ghost_probability, 0.2);

        let saved = serde_json::to_string(&c).unwrap();
        let mut resumed = Curriculum::resumed_under(&saved, cfg.clone()).unwrap();
        assert_eq!(resumed.ghost_probability, 0.5, "the fixed value until the count is known");
        assert!(resumed.follow_schedule(150));
        assert_eq!(resumed.ghost_probability, 1.0);

        let following = CurriculumConfig { ghost_follows_curriculum: true, ..cfg };
        let mut c = Curriculum::new(following);
        assert!(!c.follow_schedule(1_000));
        assert_eq!(c.ghost_probability, 0.0);
    }

    #[test]
    fn rolling_success_distance_rate_and_monotone_unlocks() {
        let mut c = Curriculum::new(CurriculumConfig { window_episodes: 2, ..Default::default() });
        // Two successes: batch 1.0, r = 0.1 (10 %): distance target 1.5, nothing changes.
        assert!(!c.record(true));
        assert!(!c.record(true));
        assert!((c.rolling - 0.1).abs() < 1e-12);
        assert_eq!((c.goal_distance, c.max_scenario, c.version), (1.5, 0, 1));
        // Keep succeeding: r → 0.19, 0.271 (27.1 %: distance target 1.5 + 7.1/15 ≈ 1.973,
        // scenario 1 unlocked).
        c.update(1.0);
        c.update(1.0);
        assert!((c.rolling - 0.271).abs() < 1e-12);
        assert!((c.goal_distance - 1.7).abs() < 1e-12, "the distance rises by at most 0.2 m");
        assert_eq!(c.max_scenario, 1);
        assert_eq!(c.unlocked(), vec!["random", "parallel-traffic"]);
        let v = c.version;
        // A run of failures lowers r but never withdraws a level (monotone on the highest).
        for _ in 0..10 {
            c.update(0.0);
        }
        assert!(c.rolling < 0.1);
        assert_eq!(c.max_scenario, 1);
        assert!(c.goal_distance >= 1.7);
        assert!(c.version >= v);
    }

    /// The exploration level is the public code's entropy coefficient between 0.005 and 0.02:
    /// 1 up to 20 % success, (0.015 − 0.005)/0.015 = 2/3 at 50 %, 0 at 100 %; it never rises
    /// again when the success falls.
    #[test]
    fn exploration_level_by_hand_and_monotone() {
        assert_eq!(exploration_level(0.0), 1.0);
        assert_eq!(exploration_level(20.0), 1.0);
        assert!((exploration_level(50.0) - 2.0 / 3.0).abs() < 1e-12);
        assert!((exploration_level(55.0) - (0.0135 - 0.005) / 0.015).abs() < 1e-12);
        assert_eq!(exploration_level(100.0), 0.0);
        let mut c = Curriculum::new(CurriculumConfig::default());
        assert_eq!(c.to_proto().exploration_scale, 1.0);
        for _ in 0..30 {
            c.update(0.8);
        }
        let low = c.exploration;
        assert!(low < 0.5, "{low}");
        assert_eq!(c.to_proto().exploration_scale, low as f32);
        for _ in 0..30 {
            c.update(0.0);
        }
        assert_eq!(c.exploration, low);
    }

    /// Why the default window is 500 episodes: at a constant true success of 50 % over 100 k
    /// episodes, the highest rolling estimate ends ~1 point above it with 500 (it was ~2 with
    /// 200). Averaged over 20 seeded runs to keep the check stable.
    #[test]
    fn the_default_window_keeps_the_ratchet_near_a_point() {
        use rand::{RngExt, SeedableRng};
        let overshoot = |window: usize| {
            let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(5);
            let mut total = 0.0;
            for _ in 0..20 {
                let mut c =
                    Curriculum::new(CurriculumConfig { window_episodes: window, ..Default::default() });
                for _ in 0..100_000 {
                    c.record(rng.random::<f64>() < 0.5);
                }
                total += c.highest - 0.5;
            }
            100.0 * total / 20.0
        };
        let (w200, w500) = (overshoot(200), overshoot(DEFAULT_WINDOW_EPISODES));
        assert!(w500 < 1.6 && w500 < 0.7 * w200, "ratchet: {w500:.2} points with 500, {w200:.2} with 200");
    }

    /// A saved state round-trips; one that no curriculum reaches, or that does not parse, is
    /// an error that says what is wrong (a `max_scenario` beyond the list panicked before).
    #[test]
    fn saved_states_are_checked() {
        let mut c = Curriculum::new(CurriculumConfig::default());
        c.update(0.6);
        assert_eq!(Curriculum::restore(&serde_json::to_string(&c).unwrap()).unwrap(), c);
        let broken = |edit: &dyn Fn(&mut Curriculum)| {
            let mut bad = c.clone();
            edit(&mut bad);
            Curriculum::restore(&serde_json::to_string(&bad).unwrap()).unwrap_err()
        };
        assert!(broken(&|b| b.max_scenario = 99).contains("max_scenario 99"));
        assert!(broken(&|b| b.ghost_probability = 7.0).contains("ghost_probability"));
        assert!(broken(&|b| b.goal_distance = -1.0).contains("goal_distance"));
        assert!(broken(&|b| b.rolling = 2.0).contains("rolling 2"));
        assert!(Curriculum::restore("").unwrap_err().contains("not a curriculum state"));
        assert!(Curriculum::restore("{\"version\": 3}").unwrap_err().contains("not a curriculum state"));
    }

    #[test]
    fn disabled_curriculum_keeps_its_fixed_settings() {
        let cfg = CurriculumConfig { enabled: false, fixed_goal_distance: 3.0, ..Default::default() };
        let mut c = Curriculum::new(cfg);
        for _ in 0..50 {
            c.update(1.0);
        }
        assert_eq!((c.goal_distance, c.version), (3.0, 1));
        assert_eq!(c.unlocked(), vec!["random"]);
        assert!(c.rolling > 0.9);
    }
}
