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

/// How long a client may take to send a request's headers (slow-header clients otherwise
/// hold a connection for ever).
const HEADER_READ_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(10);

/// Serves `app` over HTTP/1.1 on `listener` (at most [`MAX_CONNECTIONS`] open), closing a
/// connection whose request headers take longer than [`HEADER_READ_TIMEOUT`]. (axum's own
/// `serve` sets no timer, so hyper's header timeout never fires there.)
async fn serve_http(mut listener: legnav_transport::limits::Limited, app: axum::Router) {
    loop {
        let (stream, _) = listener.accept().await;
        let service = hyper_util::service::TowerToHyperService::new(app.clone());
        tokio::spawn(async move {
            let connection = hyper::server::conn::http1::Builder::new()
                .timer(hyper_util::rt::TokioTimer::new())
                .header_read_timeout(HEADER_READ_TIMEOUT)
                .serve_connection(hyper_util::rt::TokioIo::new(stream), service);
            if let Err(e) = connection.await {
                tracing::debug!(error = %e, "an HTTP connection ended with an error");
            }
        });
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
                serve_http(legnav_transport::limits::Limited::new(listener, MAX_CONNECTIONS, "http"), app)
                    .await;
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

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{Read, Write};

    fn get(addr: SocketAddr, request: &[u8]) -> (String, std::time::Duration) {
        let mut s = std::net::TcpStream::connect(addr).expect("connect");
        s.set_read_timeout(Some(3 * HEADER_READ_TIMEOUT)).expect("timeout");
        let started = std::time::Instant::now();
        s.write_all(request).expect("write");
        let mut reply = Vec::new();
        let _ = s.read_to_end(&mut reply);
        (String::from_utf8_lossy(&reply).into_owned(), started.elapsed())
    }

    /// A whole request is answered; one whose headers never end is closed after the header
    /// timeout instead of holding its connection.
    #[test]
    fn slow_headers_are_cut_off_and_whole_requests_served() {
        let addr =
            serve("127.0.0.1:0".parse().expect("addr"), None, std::sync::Arc::new(|| true)).expect("serve");
        let (reply, _) = get(addr, b"GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n");
        assert!(reply.starts_with("HTTP/1.1 200") && reply.ends_with("ok\n"), "{reply}");
        let (reply, waited) = get(addr, b"GET /healthz HTTP/1.1\r\nHost: x\r\n");
        assert!(!reply.contains("200 OK"), "{reply}");
        assert!(
            waited >= HEADER_READ_TIMEOUT.mul_f64(0.9) && waited < 2 * HEADER_READ_TIMEOUT,
            "closed after {waited:?}, the timeout is {HEADER_READ_TIMEOUT:?}"
        );
    }
}
