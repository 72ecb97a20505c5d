//! The once-a-second loop of a run: budget, signals, the supervisor's presence, and (where the
//! orchestrator lives) its gauges, the dashboard's history, progress logs and TensorBoard scalars.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use legnav_learner::Shared;
use legnav_orchestrator::{LearnerSnapshot, Orchestrator};
use legnav_proto::v1 as pb;
use tracing::info;

use crate::lock;
use crate::status_client::status_json;

pub(crate) type StatsSource = Arc<dyn Fn() -> pb::LearnerStats + Send + Sync>;

/// What the once-a-second loop of a run needs.
pub(crate) struct Ticks {
    /// The orchestrator, when this process holds it: then the loop also exports its gauges,
    /// appends to the dashboard's history and writes TensorBoard scalars every 5 s.
    pub(crate) orchestrator: Option<Arc<Mutex<Orchestrator>>>,
    pub(crate) stats: StatsSource,
    pub(crate) dashboard: Arc<crate::live_dashboard::DashboardState>,
    pub(crate) run_dir: PathBuf,
    /// Env-step budget (0: none).
    pub(crate) budget: u64,
    pub(crate) supervisor: Option<u32>,
    /// Where a separate orchestrator saves its state every 5 s.
    pub(crate) state_file: Option<PathBuf>,
    /// The learner's counters when the learner and the orchestrator share this process: the
    /// curriculum's exploration level goes there once a second.
    pub(crate) learner: Option<Arc<Mutex<Shared>>>,
}

/// Runs until a signal, the budget or the supervisor's departure; says which.
pub(crate) async fn run_ticks(t: Ticks) -> &'static str {
    let started = Instant::now();
    let mut tb = t.orchestrator.as_ref().map(|_| crate::http::open_tensorboard(&t.run_dir));
    let mut last = (Instant::now(), 0u64);
    let mut tick = tokio::time::interval(Duration::from_secs(1));
    let mut ticks = 0u64;
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
    loop {
        tokio::select! {
            _ = tokio::signal::ctrl_c() => return "interrupt",
            Some(()) = async { match term.as_mut() { Some(t) => t.recv().await, None => std::future::pending().await } } => return "terminate",
            _ = tick.tick() => {}
        }
        let stats = (t.stats)();
        ticks += 1;
        if t.budget > 0 && stats.inserted >= t.budget {
            return "budget spent";
        }
        if t.supervisor.is_some_and(|p| std::os::unix::process::parent_id() != p) {
            return "the supervisor is gone";
        }
        let Some(orchestrator) = &t.orchestrator else { continue };
        let l = LearnerSnapshot::from_stats(&stats);
        let losses = legnav_policy::offpolicy::Losses {
            critic: stats.critic_loss,
            actor: stats.actor_loss,
            alpha_loss: stats.alpha_loss,
            alpha: stats.alpha,
            entropy: stats.entropy,
            init_policy_kl: stats.init_policy_kl,
            skipped: None,
        };
        let status = {
            let mut o = lock(orchestrator);
            o.curriculum.follow_schedule(l.updates);
            o.prune();
            o.export_metrics();
            o.status(&l)
        };
        record_history(&t.dashboard, &status, &l, &losses, started);
        if let (Some(shared), Some(c)) = (&t.learner, &status.curriculum) {
            lock(shared).exploration = Some(c.exploration_scale);
        }
        if !ticks.is_multiple_of(5) {
            continue;
        }
        if let Some(path) = &t.state_file {
            let state = lock(orchestrator).curriculum_json();
            if let Err(e) = legnav_policy::durable::write_atomically(path, state.as_bytes()) {
                tracing::error!(error = %e, path = %path.display(), "could not save the orchestrator state");
            }
        }
        let c = status.curriculum.clone().unwrap_or_default();
        let r = status.recent_outcomes.unwrap_or_default();
        let rate = (l.inserted.saturating_sub(last.1)) as f64 / last.0.elapsed().as_secs_f64();
        last = (Instant::now(), l.inserted);
        info!(
            env_steps = l.inserted,
            env_steps_per_s = format!("{rate:.0}"),
            updates = l.updates,
            grad_steps_per_s = format!("{:.2}", l.grad_steps_per_s),
            success = format!("{:.3}", r.goal),
            episodes = r.episodes,
            level = c.level,
            goal_distance = c.max_goal_distance,
            weights_version = l.weights_version,
            actors = status.actors.iter().filter(|a| a.alive).count(),
            "progress"
        );
        let scalars = [
            ("episode/return_mean", r.mean_return),
            ("episode/success_rate", r.goal),
            ("episode/outcome/obstacle", r.obstacle),
            ("episode/outcome/wall", r.wall),
            ("episode/outcome/active_collision", r.active_collision),
            ("episode/outcome/passive_collision", r.passive_collision),
            ("episode/outcome/timeout", r.timeout),
            ("curriculum/level", f64::from(c.level)),
            ("curriculum/rolling_success", c.rolling_success),
            ("curriculum/goal_distance_max_m", f64::from(c.max_goal_distance)),
            ("curriculum/exploration", f64::from(c.exploration_scale)),
            ("curriculum/ghost_probability", f64::from(c.ghost_probability)),
            ("loss/critic", f64::from(losses.critic)),
            ("loss/actor", f64::from(losses.actor)),
            ("loss/alpha", f64::from(losses.alpha_loss)),
            ("train/alpha", f64::from(losses.alpha)),
            ("train/entropy", f64::from(losses.entropy)),
            ("train/init_policy_kl", f64::from(losses.init_policy_kl)),
            ("train/learning_rate", stats.learning_rate),
            ("throughput/env_steps_per_s", rate),
            ("throughput/grad_steps_per_s", l.grad_steps_per_s),
            // Exact in the f32 of a TensorBoard scalar up to 2^24 updates.
            ("train/gradient_steps", l.updates as f64),
        ];
        if let Some(tb) = tb.as_mut() {
            crate::http::write_scalars(tb, l.inserted, &scalars);
        }
    }
}

/// One second of the run for the dashboard: a history sample and the status it shows.
pub(crate) fn record_history(
    dashboard: &crate::live_dashboard::DashboardState,
    status: &pb::RunStatus,
    l: &LearnerSnapshot,
    losses: &legnav_policy::offpolicy::Losses,
    started: Instant,
) {
    let c = status.curriculum.clone().unwrap_or_default();
    let r = status.recent_outcomes.unwrap_or_default();
    let t = started.elapsed().as_secs_f64();
    let mut history = dashboard.history.lock().unwrap_or_else(|p| p.into_inner());
    let rate = match history.samples.last() {
        Some(prev) if t > prev.t => l.inserted.saturating_sub(prev.env_steps) as f64 / (t - prev.t),
        _ => 0.0,
    };
    history.push(
        legnav_orchestrator::history::Sample {
            t,
            env_steps: l.inserted,
            updates: l.updates,
            env_steps_per_s: rate,
            grad_steps_per_s: l.grad_steps_per_s,
            episodes: r.episodes,
            outcomes: [r.goal, r.obstacle, r.wall, r.active_collision, r.passive_collision, r.timeout],
            mean_return: r.mean_return,
            rolling_success: c.rolling_success,
            level: c.level,
            goal_distance: f64::from(c.max_goal_distance),
            critic_loss: f64::from(losses.critic),
            actor_loss: f64::from(losses.actor),
            alpha: f64::from(losses.alpha),
            weights_version: l.weights_version,
        },
        &c.unlocked_scenarios,
    );
    drop(history);
    *dashboard.status.lock().unwrap_or_else(|p| p.into_inner()) = status_json(status);
}
