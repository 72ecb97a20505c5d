//! The paper's evaluation metrics (§7), per episode and aggregated.
//!
//! Definitions (the paper's §7 and the public code's evaluators, with the paper winning where they
//! disagree):
//! - **success**: the last goal is reached and nothing collided on that step;
//! - **ACR**: active human collisions plus obstacle and wall hits (the paper's ACR); the split is
//!   kept as two extra columns; **PCR**: passive human collisions; **TR**: timeouts;
//! - **SPL** = S·ℓ/max(L, ℓ) with ℓ the straight-line length of the goal chain and L the executed
//!   path length (sum of displacements), averaged over successful episodes as the paper's table
//!   does (the Anderson et al. all-episode mean is an extra column);
//! - **TTG**: steps·Δt of successful episodes;
//! - **MHD**: per episode the smallest gap between the robot disc and a shoe edge (body edge for
//!   disc pedestrians), averaged over episodes that have pedestrians;
//! - **AJ**: mean |ω_{t+1} − 2ω_t + ω_{t−1}|/Δt² over the executed angular velocities, starting
//!   from the robot at rest at reset;
//! - **SC**: the share of steps whose robot–shoe gap exceeds 0.5 m;
//! - **YS**: of the steps with a pedestrian in the frontal yield zone, the share with v ≤ v_stop
//!   (undefined for episodes without such steps, which the mean skips);
//! - extra: the public code's linear + angular jerk of the commands and its social score F_SC;
//! - **timeouts near a waypoint**: timeouts that ended within [`NEAR_GOAL_DISTANCE`] of the
//!   waypoint the robot was driving to. A policy that circles its goal (turning at ω_max too
//!   fast to enter the 0.3 m disc) or stops just short of it shows here, apart from one stuck
//!   far away behind an obstacle or a crowd;
//! - **reachable in time**: whether the chain can be driven within the episode limit at all:
//!   the shortest path through the goal discs (ℓ − r_goal·(2n − 1) for n waypoints: each disc
//!   can be entered r_goal early and, but for the last, left r_goal late) is at most
//!   v_max·Δt·limit. No controller can succeed in an episode that fails it, so the share of
//!   reachable episodes bounds every SR of a suite (at v_max 0.2 m/s, 500 steps of 0.15 s
//!   cover 15 m, less than the long, s- and u-turn corridors' chains).

use legnav_sim::geometry::Vec2;
use legnav_sim::{Events, Outcome, SimConfig};
use serde::{Deserialize, Serialize};

/// Bins of the speed histograms (Fig. 10): 0.1 m/s wide from 0 to 2 m/s, the last one open.
pub const SPEED_BINS: usize = 20;
pub const SPEED_BINS_PER_M_S: f32 = 10.0;

/// A timeout that ended this close to its current waypoint counts as one "near a waypoint",
/// metres: about three goal radii, so that a robot orbiting the 0.3 m disc at ω_max (seen at
/// 0.4–0.6 m) counts and one held up a room away does not.
pub const NEAR_GOAL_DISTANCE: f32 = 1.0;

/// Constants the metrics need from the simulator configuration.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MetricParams {
    pub dt: f32,
    pub v_stop: f32,
    /// SC counts steps with a gap above this (0.5 m).
    pub compliance_distance: f32,
    /// The social score's discomfort distance d_u (0.45 m).
    pub discomfort_distance: f32,
    /// A waypoint is reached within this distance of it.
    pub goal_radius: f32,
    /// The episode limit in steps.
    pub max_steps: u32,
}

impl MetricParams {
    pub fn from_config(cfg: &SimConfig) -> Self {
        Self {
            dt: cfg.dt,
            v_stop: cfg.reward.yield_term.v_stop,
            compliance_distance: 0.5,
            discomfort_distance: 0.45,
            goal_radius: cfg.goal_radius,
            max_steps: cfg.max_episode_steps,
        }
    }
}

/// One step as the metrics see it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepSample {
    /// The controller's command and what the robot applied after clipping.
    pub commanded: [f32; 2],
    pub applied: [f32; 2],
    pub position: Vec2,
    /// Robot disc to the nearest shoe (or body) edge; +∞ without pedestrians.
    pub gap: f32,
    pub yield_zone_occupied: bool,
}

/// An episode recorded step by step; [`EpisodeTrace::finish`] turns it into metrics.
#[derive(Clone, Debug, Default)]
pub struct EpisodeTrace {
    start: Vec2,
    reference_length: f32,
    waypoints: usize,
    v_max: f32,
    initial_gap: f32,
    steps: Vec<StepSample>,
}

impl EpisodeTrace {
    /// Starts a trace at the reset state: robot at `start` with top speed `v_max`, goal chain
    /// `waypoints`.
    pub fn begin(&mut self, start: Vec2, waypoints: &[Vec2], v_max: f32, initial_gap: f32) {
        self.start = start;
        self.waypoints = waypoints.len();
        self.v_max = v_max;
        self.initial_gap = initial_gap;
        self.steps.clear();
        let mut from = start;
        self.reference_length = 0.0;
        for &w in waypoints {
            self.reference_length += (w - from).norm();
            from = w;
        }
    }

    pub fn push(&mut self, s: StepSample) {
        self.steps.push(s);
    }

    pub fn len(&self) -> usize {
        self.steps.len()
    }
    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    /// Whether the chain can be driven within the episode limit at top speed (module docs).
    pub fn reachable_in_time(&self, p: &MetricParams) -> bool {
        let cut = p.goal_radius * (2 * self.waypoints).saturating_sub(1) as f32;
        let shortest = (self.reference_length - cut).max(0.0);
        shortest <= self.v_max * p.dt * p.max_steps as f32
    }

    /// The episode's metrics given how it ended: `events` of its last step, and `goal_distance`
    /// after it, from the robot centre to the waypoint it was driving to (on the step that
    /// reaches the last goal, to that goal; `None` for an episode without waypoints).
    pub fn finish(&self, events: &Events, goal_distance: Option<f32>, p: &MetricParams) -> EpisodeMetrics {
        let collided = events.active || events.passive || events.obstacle || events.wall;
        let outcome = if events.goal && !collided {
            OutcomeClass::Success
        } else if events.active {
            OutcomeClass::ActiveCollision
        } else if events.obstacle || events.wall {
            OutcomeClass::ObstacleCollision
        } else if events.passive {
            OutcomeClass::PassiveCollision
        } else if events.timeout {
            OutcomeClass::Timeout
        } else {
            OutcomeClass::Unfinished
        };
        let success = outcome == OutcomeClass::Success;
        let mut path_length = 0.0;
        let mut from = self.start;
        for s in &self.steps {
            path_length += (s.position - from).norm();
            from = s.position;
        }
        let l = self.reference_length;
        let spl = if success { l / path_length.max(l).max(1e-6) } else { 0.0 };

        let min_gap = self.steps.iter().map(|s| s.gap).fold(self.initial_gap, f32::min);
        let compliant = self.steps.iter().filter(|s| s.gap > p.compliance_distance).count();
        let occupied: Vec<&StepSample> = self.steps.iter().filter(|s| s.yield_zone_occupied).collect();
        let yielding = occupied.iter().filter(|s| s.applied[0] <= p.v_stop).count();

        let mut hist_cmd = [0u32; SPEED_BINS];
        let mut hist_applied = [0u32; SPEED_BINS];
        for s in &self.steps {
            hist_cmd[speed_bin(s.commanded[0])] += 1;
            hist_applied[speed_bin(s.applied[0])] += 1;
        }
        let gaps = self.steps.iter().map(|s| s.gap).filter(|g| g.is_finite());
        EpisodeMetrics {
            outcome,
            success,
            steps: self.steps.len() as u32,
            time_s: self.steps.len() as f32 * p.dt,
            reference_length: l,
            path_length,
            spl,
            min_human_gap: finite(min_gap),
            angular_jerk: angular_jerk(self.steps.iter().map(|s| s.applied[1]), p.dt),
            space_compliance: if self.steps.is_empty() {
                None
            } else {
                Some(compliant as f32 / self.steps.len() as f32)
            },
            yield_score: (!occupied.is_empty()).then(|| yielding as f32 / occupied.len() as f32),
            yield_steps: occupied.len() as u32,
            command_jerk: command_jerk(self.steps.iter().map(|s| s.applied), p.dt),
            gap_sum: gaps.clone().sum(),
            uncomfortable: gaps.clone().any(|g| g < p.discomfort_distance),
            mean_speed: mean(self.steps.iter().map(|s| s.applied[0])),
            speed_hist_commanded: hist_cmd,
            speed_hist_applied: hist_applied,
            reachable_in_time: self.reachable_in_time(p),
            final_goal_distance: goal_distance,
        }
    }
}

fn speed_bin(v: f32) -> usize {
    ((v.max(0.0) * SPEED_BINS_PER_M_S) as usize).min(SPEED_BINS - 1)
}

fn finite(x: f32) -> Option<f32> {
    x.is_finite().then_some(x)
}

fn mean(xs: impl Iterator<Item = f32>) -> Option<f32> {
    let (mut sum, mut n) = (0.0f64, 0usize);
    for x in xs {
        sum += x as f64;
        n += 1;
    }
    (n > 0).then(|| (sum / n as f64) as f32)
}

/// Mean |ω_{t+1} − 2ω_t + ω_{t−1}|/Δt² over the series ω_0 = 0 (at rest), ω_1, …, ω_T.
pub fn angular_jerk(omega: impl Iterator<Item = f32>, dt: f32) -> Option<f32> {
    let series: Vec<f32> = std::iter::once(0.0).chain(omega).collect();
    mean(series.windows(3).map(|w| (w[2] - 2.0 * w[1] + w[0]).abs() / (dt * dt)))
}

/// The public code's "AJ": per step |Δa_v|/Δt + |Δa_ω|/Δt with a = Δu/Δt, commands starting
/// from rest (so the first step counts the jump from 0), summed and divided by the length.
pub fn command_jerk(commands: impl Iterator<Item = [f32; 2]>, dt: f32) -> Option<f32> {
    let (mut prev_u, mut prev_a) = ([0.0f32; 2], [0.0f32; 2]);
    let (mut sum, mut n) = (0.0f64, 0usize);
    for u in commands {
        let a = [(u[0] - prev_u[0]) / dt, (u[1] - prev_u[1]) / dt];
        sum += (((a[0] - prev_a[0]) / dt).abs() + ((a[1] - prev_a[1]) / dt).abs()) as f64;
        n += 1;
        (prev_u, prev_a) = (u, a);
    }
    (n > 0).then(|| (sum / n as f64) as f32)
}

/// The table's outcome classes; exactly one per episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OutcomeClass {
    Success,
    ActiveCollision,
    ObstacleCollision,
    PassiveCollision,
    Timeout,
    /// Stopped before any terminal event (only when the runner's step budget is shorter than
    /// the episode limit).
    Unfinished,
}

impl OutcomeClass {
    pub const ALL: [OutcomeClass; 6] = [
        OutcomeClass::Success,
        OutcomeClass::ActiveCollision,
        OutcomeClass::ObstacleCollision,
        OutcomeClass::PassiveCollision,
        OutcomeClass::Timeout,
        OutcomeClass::Unfinished,
    ];
    pub fn from_sim(o: Outcome) -> Self {
        match o {
            Outcome::Goal => OutcomeClass::Success,
            Outcome::ActiveCollision => OutcomeClass::ActiveCollision,
            Outcome::Obstacle | Outcome::Wall => OutcomeClass::ObstacleCollision,
            Outcome::PassiveCollision => OutcomeClass::PassiveCollision,
            Outcome::Timeout => OutcomeClass::Timeout,
        }
    }
}

/// Metrics of one episode, as written to the per-episode JSONL.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeMetrics {
    pub outcome: OutcomeClass,
    pub success: bool,
    pub steps: u32,
    pub time_s: f32,
    /// ℓ: straight-line length of start → waypoints → goal.
    pub reference_length: f32,
    /// L: executed path length.
    pub path_length: f32,
    pub spl: f32,
    pub min_human_gap: Option<f32>,
    pub angular_jerk: Option<f32>,
    pub space_compliance: Option<f32>,
    pub yield_score: Option<f32>,
    pub yield_steps: u32,
    pub command_jerk: Option<f32>,
    /// Σ_t of the finite robot–shoe gaps, and whether any was below d_u (social score inputs).
    pub gap_sum: f32,
    pub uncomfortable: bool,
    pub mean_speed: Option<f32>,
    pub speed_hist_commanded: [u32; SPEED_BINS],
    pub speed_hist_applied: [u32; SPEED_BINS],
    /// Whether any controller could reach the goal before the limit (module docs); records
    /// written before this field was kept read as reachable.
    #[serde(default = "reachable_unless_known")]
    pub reachable_in_time: bool,
    /// Robot centre to the waypoint it was driving to at the last step (under the goal radius
    /// for a success); `None` in records written before this field was kept.
    #[serde(default)]
    pub final_goal_distance: Option<f32>,
}

fn reachable_unless_known() -> bool {
    true
}

/// A value with its 95 % confidence interval and the number of samples behind it.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    pub value: Option<f64>,
    pub ci95: Option<[f64; 2]>,
    pub n: usize,
}

const Z95: f64 = 1.959_963_985;

/// A proportion with its Wilson score interval (sound for rates near 0 or 1).
pub fn proportion(hits: usize, n: usize) -> Estimate {
    if n == 0 {
        return Estimate { value: None, ci95: None, n };
    }
    let (p, nf) = (hits as f64 / n as f64, n as f64);
    let z2 = Z95 * Z95;
    let centre = (p + z2 / (2.0 * nf)) / (1.0 + z2 / nf);
    let half = Z95 * (p * (1.0 - p) / nf + z2 / (4.0 * nf * nf)).sqrt() / (1.0 + z2 / nf);
    Estimate { value: Some(p), ci95: Some([(centre - half).max(0.0), (centre + half).min(1.0)]), n }
}

/// A sample mean with the normal-approximation interval mean ± 1.96·s/√n.
pub fn mean_estimate(xs: impl Iterator<Item = f32>) -> Estimate {
    let xs: Vec<f64> = xs.map(f64::from).filter(|x| x.is_finite()).collect();
    let n = xs.len();
    if n == 0 {
        return Estimate { value: None, ci95: None, n };
    }
    let m = xs.iter().sum::<f64>() / n as f64;
    let ci95 = (n > 1).then(|| {
        let var = xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1) as f64;
        let half = Z95 * (var / n as f64).sqrt();
        [m - half, m + half]
    });
    Estimate { value: Some(m), ci95, n }
}

impl Estimate {
    pub fn scaled(self, k: f64) -> Self {
        Self { value: self.value.map(|v| v * k), ci95: self.ci95.map(|[a, b]| [a * k, b * k]), ..self }
    }
}

/// The aggregate row of one policy over a set of episodes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub episodes: usize,
    /// Rates in percent.
    pub sr: Estimate,
    pub acr: Estimate,
    pub acr_human: Estimate,
    pub acr_obstacle: Estimate,
    pub pcr: Estimate,
    pub tr: Estimate,
    /// Percent of all episodes: timeouts within [`NEAR_GOAL_DISTANCE`] of their waypoint.
    pub tr_near_goal: Estimate,
    /// Over successful episodes (the paper's table).
    pub spl: Estimate,
    /// Over all episodes, failures counting 0 (Anderson et al. 2018).
    pub spl_all: Estimate,
    pub ttg_s: Estimate,
    pub mhd_m: Estimate,
    pub aj: Estimate,
    /// Percent.
    pub sc: Estimate,
    pub ys: Estimate,
    pub command_jerk: Estimate,
    /// Percent of the episodes reachable in time: no SR over the same episodes can exceed it.
    pub reachable: Estimate,
    /// The public code's F_SC (0–100), one number for the set.
    pub social_score: Option<f64>,
}

pub fn summarise(eps: &[&EpisodeMetrics]) -> Summary {
    let n = eps.len();
    let count = |f: &dyn Fn(&EpisodeMetrics) -> bool| eps.iter().filter(|e| f(e)).count();
    let rate = |f: &dyn Fn(&EpisodeMetrics) -> bool| proportion(count(f), n).scaled(100.0);
    let is = |c: OutcomeClass| move |e: &EpisodeMetrics| e.outcome == c;
    let successes = || eps.iter().filter(|e| e.success);
    Summary {
        episodes: n,
        sr: rate(&is(OutcomeClass::Success)),
        acr: rate(&|e| matches!(e.outcome, OutcomeClass::ActiveCollision | OutcomeClass::ObstacleCollision)),
        acr_human: rate(&is(OutcomeClass::ActiveCollision)),
        acr_obstacle: rate(&is(OutcomeClass::ObstacleCollision)),
        pcr: rate(&is(OutcomeClass::PassiveCollision)),
        tr: rate(&|e| matches!(e.outcome, OutcomeClass::Timeout | OutcomeClass::Unfinished)),
        tr_near_goal: rate(&|e| {
            e.outcome == OutcomeClass::Timeout
                && e.final_goal_distance.is_some_and(|d| d <= NEAR_GOAL_DISTANCE)
        }),
        spl: mean_estimate(successes().map(|e| e.spl)),
        spl_all: mean_estimate(eps.iter().map(|e| e.spl)),
        ttg_s: mean_estimate(successes().map(|e| e.time_s)),
        mhd_m: mean_estimate(eps.iter().filter_map(|e| e.min_human_gap)),
        aj: mean_estimate(eps.iter().filter_map(|e| e.angular_jerk)),
        sc: mean_estimate(eps.iter().filter_map(|e| e.space_compliance)).scaled(100.0),
        ys: mean_estimate(eps.iter().filter_map(|e| e.yield_score)).scaled(100.0),
        command_jerk: mean_estimate(eps.iter().filter_map(|e| e.command_jerk)),
        reachable: rate(&|e| e.reachable_in_time),
        social_score: social_score(eps, 0.45),
    }
}

/// The public code's NaviSTAR-style social score
/// F_SC = 100·[ν·F_time + (1 − ν)·F_scc + ν′·F_F] with ν = 0.35, ν′ = 0.25; undefined without
/// a successful episode.
pub fn social_score(eps: &[&EpisodeMetrics], discomfort_distance: f32) -> Option<f64> {
    const NU: f64 = 0.35;
    const NU_FAIL: f64 = 0.25;
    let n = eps.len();
    let succ: Vec<&&EpisodeMetrics> = eps.iter().filter(|e| e.success).collect();
    if n == 0 || succ.is_empty() {
        return None;
    }
    let t_min = eps.iter().map(|e| e.steps).min()? as f64;
    let t_max = succ.iter().map(|e| e.steps).max()? as f64;
    let span = (t_max - t_min).max(1.0);
    let f_time = 1.0 - succ.iter().map(|e| (e.steps as f64 - t_min) / span).sum::<f64>() / succ.len() as f64;
    let unc: Vec<&&EpisodeMetrics> = eps.iter().filter(|e| e.uncomfortable).collect();
    let sigmoid = |x: f64| 1.0 / (1.0 + (-x).exp());
    let discomfort = if unc.is_empty() {
        0.0
    } else {
        unc.iter()
            .map(|e| sigmoid(discomfort_distance as f64 / (e.gap_sum as f64).max(1e-9) - 1.0))
            .sum::<f64>()
            / unc.len() as f64
    };
    let f_scc = 1.0 - 0.5 * (discomfort + unc.len() as f64 / succ.len() as f64);
    let f_fail = -((n - succ.len()) as f64) / n as f64;
    Some(100.0 * (NU * f_time + (1.0 - NU) * f_scc + NU_FAIL * f_fail))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> MetricParams {
        MetricParams {
            dt: 0.5,
            v_stop: 0.1,
            compliance_distance: 0.5,
            discomfort_distance: 0.45,
            goal_radius: 0.3,
            max_steps: 10,
        }
    }

    fn sample(x: f32, y: f32, v: f32, w: f32, gap: f32, occupied: bool) -> StepSample {
        StepSample {
            commanded: [v, w],
            applied: [v, w],
            position: Vec2::new(x, y),
            gap,
            yield_zone_occupied: occupied,
        }
    }

    const GOAL: Events = Events {
        goal: true,
        waypoint: false,
        obstacle: false,
        wall: false,
        active: false,
        passive: false,
        timeout: false,
    };

    /// A 4-step episode from (0,0) to the goal (3,0) via a detour through (0,1) … built so each
    /// metric has a value worked out by hand.
    fn detour() -> EpisodeTrace {
        let mut t = EpisodeTrace::default();
        t.begin(Vec2::ZERO, &[Vec2::new(3.0, 0.0)], 1.0, 2.0);
        t.push(sample(0.0, 1.0, 0.05, 1.0, 0.3, true));
        t.push(sample(2.0, 1.0, 1.0, 0.0, 0.6, true));
        t.push(sample(3.0, 1.0, 1.0, -1.0, 0.7, false));
        t.push(sample(3.0, 0.0, 0.0, 0.0, f32::INFINITY, true));
        t
    }

    #[test]
    fn episode_metrics_by_hand() {
        let m = detour().finish(&GOAL, Some(0.0), &params());
        assert_eq!(m.outcome, OutcomeClass::Success);
        assert_eq!((m.steps, m.time_s), (4, 2.0));
        // L = 1 + 2 + 1 + 1 = 5, ℓ = 3: SPL = 3/5.
        assert_eq!((m.path_length, m.reference_length), (5.0, 3.0));
        assert!((m.spl - 0.6).abs() < 1e-6);
        assert_eq!(m.min_human_gap, Some(0.3));
        // Gaps > 0.5 m on steps 2, 3 and 4 (no pedestrian): 3 of 4.
        assert_eq!(m.space_compliance, Some(0.75));
        // Zone occupied on steps 1, 2, 4; v ≤ 0.1 on steps 1 and 4: 2/3.
        assert!((m.yield_score.unwrap() - 2.0 / 3.0).abs() < 1e-6);
        // ω series from rest: 0, 1, 0, −1, 0; |second differences| 2, 0, 2, mean 4/3, over
        // Δt² = 0.25: 16/3 rad/s³.
        assert!((m.angular_jerk.unwrap() - 16.0 / 3.0).abs() < 1e-5, "{:?}", m.angular_jerk);
        assert!(m.uncomfortable, "a 0.3 m gap is below d_u = 0.45 m");
        assert!((m.gap_sum - 1.6).abs() < 1e-6);
        assert_eq!(m.speed_hist_applied[0], 2, "0.05 and 0.0 m/s in the first bin");
        assert_eq!(m.speed_hist_applied[10], 2, "1.0 m/s opens bin 10");
    }

    #[test]
    fn command_jerk_by_hand() {
        // Δt 0.5, from rest. Step 1: a = (2, 0), j = |2|/0.5 + 0 = 4. Step 2: a = (0, 2),
        // j = |−2|/0.5 + |2|/0.5 = 8. (4 + 8)/2 = 6.
        let j = command_jerk([[1.0, 0.0], [1.0, 1.0]].into_iter(), 0.5).unwrap();
        assert!((j - 6.0).abs() < 1e-6, "{j}");
        assert_eq!(command_jerk(std::iter::empty(), 0.5), None);
    }

    #[test]
    fn outcome_classes_follow_the_paper() {
        let t = detour();
        let p = params();
        let with = |f: &dyn Fn(&mut Events)| {
            let mut e = Events::default();
            f(&mut e);
            t.finish(&e, Some(1.0), &p)
        };
        let both = with(&|e| {
            e.goal = true;
            e.passive = true
        });
        assert_eq!(
            both.outcome,
            OutcomeClass::PassiveCollision,
            "a collision on the goal step is no success"
        );
        assert_eq!(both.spl, 0.0);
        assert_eq!(with(&|e| e.wall = true).outcome, OutcomeClass::ObstacleCollision);
        assert_eq!(with(&|e| e.active = true).outcome, OutcomeClass::ActiveCollision);
        assert_eq!(with(&|e| e.timeout = true).outcome, OutcomeClass::Timeout);
    }

    /// Chain (0,0) → (3,0) → (3,4): ℓ = 7 m, two waypoints, r_goal 0.3 m, so the shortest path
    /// through the discs is 7 − 0.3·3 = 6.1 m; 10 steps of 0.5 s cover 6.0 m at 1.2 m/s (too
    /// short) and 6.5 m at 1.3 m/s. One waypoint 3 m away: 2.7 m, so 0.54 m/s reaches it and
    /// 0.53 m/s does not.
    #[test]
    fn reachable_in_time_by_hand() {
        let p = params();
        let reachable = |waypoints: &[Vec2], v_max: f32| {
            let mut t = EpisodeTrace::default();
            t.begin(Vec2::ZERO, waypoints, v_max, f32::INFINITY);
            let by_trace = t.reachable_in_time(&p);
            assert_eq!(
                t.finish(&Events { timeout: true, ..Events::default() }, Some(1.0), &p).reachable_in_time,
                by_trace
            );
            by_trace
        };
        let chain = [Vec2::new(3.0, 0.0), Vec2::new(3.0, 4.0)];
        assert!(!reachable(&chain, 1.2));
        assert!(reachable(&chain, 1.3));
        assert!(reachable(&chain[..1], 0.54));
        assert!(!reachable(&chain[..1], 0.53));
        assert!(reachable(&[], 0.2), "no chain, nothing to drive");
    }

    #[test]
    fn yield_score_undefined_without_occupied_steps() {
        let mut t = EpisodeTrace::default();
        t.begin(Vec2::ZERO, &[Vec2::new(1.0, 0.0)], 1.0, f32::INFINITY);
        t.push(sample(0.5, 0.0, 1.0, 0.0, f32::INFINITY, false));
        let m = t.finish(&Events { timeout: true, ..Events::default() }, Some(0.5), &params());
        assert_eq!((m.yield_score, m.min_human_gap), (None, None));
        assert_eq!(m.space_compliance, Some(1.0));
    }

    /// Three timeouts on the chain (0,0) → (3,0): one circling 0.5 m from the waypoint, one
    /// stopped exactly 1 m short, one 2 m short; a success and a collision near the goal.
    /// Only the first two are timeouts near a waypoint: 2 of 5 episodes, 40 %.
    #[test]
    fn timeouts_near_a_waypoint_by_hand() {
        let p = params();
        let timeout = Events { timeout: true, ..Events::default() };
        let ending_at = |x: f32, y: f32, events: &Events| {
            let mut t = EpisodeTrace::default();
            t.begin(Vec2::ZERO, &[Vec2::new(3.0, 0.0)], 1.0, f32::INFINITY);
            t.push(sample(1.0, 0.0, 1.0, 0.0, f32::INFINITY, false));
            t.push(sample(x, y, 0.5, 1.0, f32::INFINITY, false));
            t.finish(events, Some((Vec2::new(x, y) - Vec2::new(3.0, 0.0)).norm()), &p)
        };
        let circling = ending_at(3.0, 0.5, &timeout);
        assert_eq!(circling.final_goal_distance, Some(0.5));
        let short = ending_at(2.0, 0.0, &timeout);
        let far = ending_at(1.0, 0.0, &timeout);
        assert_eq!(far.final_goal_distance, Some(2.0));
        let success = detour().finish(&GOAL, Some(0.0), &p);
        assert_eq!(success.final_goal_distance, Some(0.0));
        let crash = ending_at(3.0, 0.5, &Events { active: true, ..Events::default() });
        let s = summarise(&[&circling, &short, &far, &success, &crash]);
        assert_eq!(s.tr.value, Some(60.0));
        assert_eq!(s.tr_near_goal.value, Some(40.0));
        assert_eq!(s.tr_near_goal.n, 5);
    }

    #[test]
    fn wilson_interval_by_hand() {
        // 8 of 10, z² = 3.8415: centre (0.8 + 0.19207)/1.38415 = 0.71675,
        // half 1.96·√(0.016 + 0.0096037)/1.38415 = 0.22658 → [0.4902, 0.9433].
        let e = proportion(8, 10);
        let [lo, hi] = e.ci95.unwrap();
        assert!((lo - 0.4902).abs() < 1e-3 && (hi - 0.9433).abs() < 1e-3, "{lo} {hi}");
        let zero = proportion(0, 20).ci95.unwrap();
        assert_eq!(zero[0], 0.0);
        assert!(zero[1] > 0.1 && zero[1] < 0.2, "Wilson upper bound for 0/20 is 0.161");
    }

    #[test]
    fn mean_interval_by_hand() {
        // 1, 2, 3: mean 2, s = 1, half = 1.96/√3 = 1.1316.
        let e = mean_estimate([1.0, 2.0, 3.0, f32::NAN].into_iter());
        assert_eq!((e.value, e.n), (Some(2.0), 3));
        let [lo, hi] = e.ci95.unwrap();
        assert!((lo - 0.86840).abs() < 1e-4 && (hi - 3.13160).abs() < 1e-4);
    }

    #[test]
    fn social_score_by_hand() {
        let p = params();
        let good = detour().finish(&GOAL, Some(0.0), &p);
        let mut slow = good.clone();
        slow.steps = 8;
        slow.uncomfortable = false;
        let mut fail = good.clone();
        fail.success = false;
        fail.outcome = OutcomeClass::Timeout;
        fail.uncomfortable = false;
        // t_min 4, t_max 8: F_time = 1 − (0 + 1)/2 = 0.5.
        // One uncomfortable episode, Σ gap 1.6: σ(0.45/1.6 − 1) = σ(−0.71875) = 0.32767;
        // K2/K1 = 1/2 → F_scc = 1 − ½(0.32767 + 0.5) = 0.58616. F_F = −1/3.
        // F_SC = 100·(0.35·0.5 + 0.65·0.58616 − 0.25/3) = 47.27.
        let s = social_score(&[&good, &slow, &fail], 0.45).unwrap();
        assert!((s - 47.267).abs() < 0.01, "{s}");
        assert_eq!(social_score(&[&fail], 0.45), None);
    }

    #[test]
    fn summary_rates_and_means() {
        let p = params();
        let good = detour().finish(&GOAL, Some(0.0), &p);
        let crash = detour().finish(&Events { active: true, ..Events::default() }, Some(0.0), &p);
        let s = summarise(&[&good, &good, &crash, &crash]);
        assert_eq!(s.sr.value, Some(50.0));
        assert_eq!(s.acr.value, Some(50.0));
        assert_eq!(s.acr_human.value, Some(50.0));
        assert_eq!(s.tr.value, Some(0.0));
        assert!((s.spl.value.unwrap() - 0.6).abs() < 1e-6, "over successes only");
        assert!((s.spl_all.value.unwrap() - 0.3).abs() < 1e-6, "failures count 0");
        assert_eq!(s.ttg_s.n, 2);
    }
}
