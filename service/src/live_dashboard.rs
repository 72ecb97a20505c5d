//! The live training dashboard the learner process serves beside `/metrics`: one HTML page
//! (embedded, no CDN: its charts are drawn as SVG by its own script), the run's history as
//! JSON, the run status, and the newest frame of an episode driven by the current policy.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::Router;
use axum::http::{StatusCode, header};
use axum::response::IntoResponse;
use axum::routing::get;
use legnav_orchestrator::history::History;
use legnav_policy::acting::{ActMode, TokenCache};
use legnav_sim::reward::RewardParts;
use legnav_sim::{Env, SimConfig, SimModel};
use rand::SeedableRng;

use crate::lock;

const PAGE: &str = include_str!("live_dashboard.html");

/// How often the episode view looks for newer weights.
const RELOAD_EVERY: Duration = Duration::from_secs(5);

/// What the page shows, filled by the learner process.
pub struct DashboardState {
    pub history: Mutex<History>,
    pub status: Mutex<serde_json::Value>,
    pub frame: Mutex<Option<Vec<u8>>>,
}

impl DashboardState {
    pub fn new() -> Arc<Self> {
        Arc::new(Self {
            history: Mutex::new(History::new(3600)),
            status: Mutex::new(serde_json::Value::Null),
            frame: Mutex::new(None),
        })
    }
}

pub fn router(state: Arc<DashboardState>) -> Router {
    let (h, s, f) = (state.clone(), state.clone(), state);
    Router::new()
        .route("/", get(|| async { ([(header::CONTENT_TYPE, "text/html; charset=utf-8")], PAGE) }))
        .route(
            "/api/history",
            get(move || {
                let body = serde_json::to_string(&*lock(&h.history)).unwrap_or_else(|_| "{}".into());
                async move { ([(header::CONTENT_TYPE, "application/json")], body) }
            }),
        )
        .route(
            "/api/status",
            get(move || {
                let body = lock(&s.status).to_string();
                async move { ([(header::CONTENT_TYPE, "application/json")], body) }
            }),
        )
        .route(
            "/frame.png",
            get(move || {
                let frame = lock(&f.frame).clone();
                async move {
                    match frame {
                        Some(png) => ([(header::CONTENT_TYPE, "image/png")], png).into_response(),
                        None => (StatusCode::NOT_FOUND, "no frame yet").into_response(),
                    }
                }
            }),
        )
}

/// Where the viewer gets its policy and its episodes' settings.
pub struct ViewerSources {
    /// The newest policy file and its version.
    pub weights: Arc<dyn Fn() -> Option<(u64, Vec<u8>)> + Send + Sync>,
    /// Unlocked scenarios and the goal distance of the curriculum now.
    pub curriculum: Arc<dyn Fn() -> (Vec<String>, f32) + Send + Sync>,
}

/// Drives one environment with the newest weights in (roughly) real time on its own thread
/// and keeps the newest rendered frame; the episode restarts with the curriculum's current
/// scenarios when it ends. It never touches the training's environments or replay.
pub fn spawn_viewer(
    state: Arc<DashboardState>,
    sim: SimConfig,
    sources: ViewerSources,
) -> std::io::Result<()> {
    std::thread::Builder::new().name("dashboard-viewer".into()).spawn(move || {
        if let Err(e) = view(&state, sim, &sources) {
            tracing::warn!(error = %e, "the dashboard's episode view stopped");
        }
    })?;
    Ok(())
}

fn view(state: &DashboardState, sim: SimConfig, sources: &ViewerSources) -> crate::Result<()> {
    let model = SimModel::new(sim)?;
    let mut renderer = legnav_render::Renderer::new(640, 420)?;
    let mut obs = vec![0.0; model.cfg.observation_len()];
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(7);
    let mut policy = None;
    let mut version = 0;
    let mut cache = TokenCache::default();
    let period = Duration::from_secs_f32(model.cfg.dt.max(0.02));
    let mut last_load = Instant::now() - RELOAD_EVERY;
    for episode in 0u64.. {
        let (scenarios, distance) = (sources.curriculum)();
        let names: Vec<&str> = scenarios.iter().map(String::as_str).collect();
        let mut settings = model.settings_for(&names, distance)?;
        settings.ghost_probability = 0.0;
        let mut env = Env::new(model.clone(), 0x5eed, episode);
        env.reset(&settings, &mut obs)?;
        let mut totals = RewardParts::default();
        let mut start = true;
        for step in 0u32.. {
            // New weights every few seconds at most: loading a policy costs the learner's
            // process real time, and the picture does not need every version.
            if last_load.elapsed() >= RELOAD_EVERY {
                last_load = Instant::now();
                if let Some((v, bytes)) = (sources.weights)()
                    && v != version
                    && let Ok((_, p)) = legnav_policy::policy_file::load_policy(&bytes, "dashboard weights")
                {
                    policy = Some(p);
                    version = v;
                    start = true;
                }
            }
            let action = match &policy {
                Some(p) => {
                    let a = p.act_cached(&mut cache, &obs, &[start], ActMode::Deterministic, &mut rng);
                    [a[0], a[1]]
                }
                None => [0.0, 0.0],
            };
            start = false;
            let (v_max, omega_max) = (env.robot().v_max, model.cfg.robot.omega_max);
            let info =
                *env.step(legnav_sim::robot::command_from_normalised(action, v_max, omega_max), &mut obs);
            totals.accumulate(&info.reward);
            if step % 4 == 0 || info.outcome.is_some() {
                renderer.draw(&legnav_render::Snapshot::from_env(&env, &totals));
                *lock(&state.frame) = Some(renderer.png()?);
            }
            std::thread::sleep(period);
            if info.outcome.is_some() {
                break;
            }
        }
    }
    Ok(())
}
