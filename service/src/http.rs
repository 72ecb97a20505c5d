//! The `/metrics` endpoint every long-running process serves: the Prometheus text exposition
//! of what the library crates record through the `metrics` facade.
//!
//! The recorder is process-global; it is installed once, by the binary, and served over plain
//! HTTP on its own thread (its own small runtime), so a process needs no async context of its
//! own to expose metrics.

use std::net::SocketAddr;
use std::sync::OnceLock;

use crate::{Doing, Result, ServiceError};
use metrics_exporter_prometheus::{PrometheusBuilder, PrometheusHandle};

/// Buckets of `legnav_policy_lag_versions` (weights versions behind the newest).
const LAG_BUCKETS: [f64; 9] = [0.0, 1.0, 2.0, 3.0, 5.0, 10.0, 20.0, 50.0, 100.0];

static HANDLE: OnceLock<PrometheusHandle> = OnceLock::new();

fn handle() -> Result<&'static PrometheusHandle> {
    if let Some(h) = HANDLE.get() {
        return Ok(h);
    }
    let recorder = PrometheusBuilder::new()
        .set_buckets_for_metric(
            metrics_exporter_prometheus::Matcher::Full("legnav_policy_lag_versions".into()),
            &LAG_BUCKETS,
        )
        .map_err(|e| ServiceError::Metrics(format!("histogram buckets: {e}")))?
        // A gauge nobody sets any more (a forgotten actor's `legnav_actor_up`) leaves the
        // exposition; every live gauge is set at least once a second or on every update.
        .idle_timeout(metrics_util::MetricKindMask::GAUGE, Some(2 * legnav_orchestrator::PRUNE_AFTER))
        .install_recorder()
        .map_err(|e| ServiceError::Metrics(format!("installing the recorder: {e}")))?;
    Ok(HANDLE.get_or_init(|| recorder))
}

/// What `--metrics-addr` asks for: an address to bind (port 0: any free port), or `off`.
pub fn parse_addr(text: &str) -> Result<Option<SocketAddr>> {
    if text.eq_ignore_ascii_case("off") {
        return Ok(None);
    }
    text.parse()
        .map(Some)
        .map_err(|e| ServiceError::Run(format!("--metrics-addr {text:?}: expected IP:PORT or `off` ({e})")))
}

/// Connections the `/metrics` server holds open at once (Prometheus, probes, a few dashboards).
const MAX_CONNECTIONS: usize = 64;

/// The `/metrics` server's listener: at most [`MAX_CONNECTIONS`] open, the rest closed as they
/// come.
struct BoundedListener(legnav_transport::limits::Limited);

impl axum::serve::Listener for BoundedListener {
    type Io = legnav_transport::limits::LimitedStream;
    type Addr = SocketAddr;

    fn accept(&mut self) -> impl std::future::Future<Output = (Self::Io, Self::Addr)> + Send {
        self.0.accept()
    }

    fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.0.local_addr()
    }
}

/// Whether the process can do its work (Kubernetes' readiness probe): `/readyz` answers 200
/// when it returns true, 503 before.
pub type Readiness = std::sync::Arc<dyn Fn() -> bool + Send + Sync>;

/// Installs the recorder and serves `GET /metrics` on `addr`, with the routes of `extra`
/// (the learner's dashboard) beside it, plus `/healthz` (200 while the process serves at all:
/// the liveness probe) and `/readyz` (from `ready`); returns the bound address.
pub fn serve(addr: SocketAddr, extra: Option<axum::Router>, ready: Readiness) -> Result<SocketAddr> {
    let handle = handle()?.clone();
    let listener = std::net::TcpListener::bind(addr).doing(|| format!("binding /metrics to {addr}"))?;
    listener.set_nonblocking(true).doing(|| "the /metrics socket".into())?;
    let bound = listener.local_addr().doing(|| "the /metrics socket".into())?;
    std::thread::Builder::new()
        .name("metrics".into())
        .spawn(move || {
            let rt = match tokio::runtime::Builder::new_current_thread().enable_all().build() {
                Ok(rt) => rt,
                Err(e) => return tracing::error!(error = %e, "metrics endpoint: no runtime"),
            };
            rt.block_on(async move {
                let listener = match tokio::net::TcpListener::from_std(listener) {
                    Ok(l) => l,
                    Err(e) => return tracing::error!(error = %e, "metrics endpoint: listener"),
                };
                let app = axum::Router::new()
                    .route(
                        "/metrics",
                        axum::routing::get(move || {
                            let h = handle.clone();
                            async move {
                                h.run_upkeep();
                                (
                                    [(axum::http::header::CONTENT_TYPE, "text/plain; version=0.0.4")],
                                    h.render(),
                                )
                            }
                        }),
                    )
                    .route("/healthz", axum::routing::get(|| async { "ok\n" }))
                    .route(
                        "/readyz",
                        axum::routing::get(move || {
                            let ready = ready();
                            async move {
                                if ready {
                                    (axum::http::StatusCode::OK, "ready\n")
                                } else {
                                    (axum::http::StatusCode::SERVICE_UNAVAILABLE, "starting\n")
                                }
                            }
                        }),
                    );
                let app = match extra {
                    Some(routes) => app.merge(routes),
                    None => app,
                };
                let listener = BoundedListener(legnav_transport::limits::Limited::new(
                    listener,
                    MAX_CONNECTIONS,
                    "http",
                ));
                if let Err(e) = axum::serve(listener, app).await {
                    tracing::error!(error = %e, "metrics endpoint stopped");
                }
            });
        })
        .doing(|| "starting the /metrics thread".into())?;
    tracing::info!(url = %format!("http://{bound}/metrics"), "serving metrics");
    Ok(bound)
}

/// The run's TensorBoard event file in `RUN_DIR/tensorboard`, or None (with a warning) when it
/// cannot be created: training goes on without it.
pub fn open_tensorboard(run_dir: &std::path::Path) -> Option<legnav_learner::tensorboard::EventWriter> {
    let dir = legnav_policy::run_dir::RunDir::new(run_dir).tensorboard();
    legnav_learner::tensorboard::EventWriter::create(&dir)
        .map_err(|e| tracing::warn!(error = %e, dir = %dir.display(), "no TensorBoard event file"))
        .ok()
}

/// Writes `scalars` at `step`; after a write error the file is dropped (with a warning) rather
/// than retried on every interval.
pub fn write_scalars(
    tb: &mut Option<legnav_learner::tensorboard::EventWriter>,
    step: u64,
    scalars: &[(&str, f64)],
) {
    if let Some(w) = tb.as_mut()
        && let Err(e) = scalars.iter().try_for_each(|(tag, v)| w.scalar(tag, step, *v))
    {
        tracing::warn!(error = %e, "TensorBoard event file: giving up on it");
        *tb = None;
    }
}
