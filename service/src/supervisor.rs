//! `legnav train`: the local supervisor of a learner and N actors as child processes of the
//! `legnav` binary (`legnav learner …`, `legnav actor …`: those command lines are its contract
//! with the binary).

use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::preset::TrainPreset;
use crate::{Doing, Result, ServiceError, write_file};
use legnav_policy::run_dir::RunDir;
use legnav_proto::v1 as pb;
use legnav_transport::TransportKind;
use tracing::info;

use crate::checkpoint_present;

pub struct TrainServiceOptions {
    pub preset: TrainPreset,
    pub run_dir: PathBuf,
    pub resume: bool,
    pub token: Option<String>,
    pub metrics_addr: Option<std::net::SocketAddr>,
    pub transport: TransportKind,
}

fn exe() -> Result<PathBuf> {
    std::env::current_exe().doing(|| "locating the legnav binary".into())
}

/// A child role's command in a process group of its own. A signal meant for the whole run (Ctrl-C
/// in a terminal, `timeout`, a scheduler killing the job's group) then reaches the supervisor
/// alone, which stops the learner with a confirmed final checkpoint and then the actors; had it
/// reached the learner as well, the learner would stop by itself and leave the supervisor's
/// shutdown call without an answer. A child whose supervisor is gone stops by itself
/// (`--supervisor-pid`), so its own group orphans nothing.
fn child_command() -> Result<Command> {
    let mut cmd = Command::new(exe()?);
    cmd.process_group(0);
    Ok(cmd)
}

fn spawn_learner(o: &TrainServiceOptions, resume: bool) -> Result<Child> {
    let _ = std::fs::remove_file(RunDir::new(&o.run_dir).learner_addr());
    let mut cmd = child_command()?;
    cmd.arg("learner")
        .arg("--config")
        .arg(RunDir::new(&o.run_dir).config())
        .arg("--run-dir")
        .arg(&o.run_dir)
        .arg("--listen")
        .arg("127.0.0.1:0")
        .arg("--metrics-addr")
        .arg(o.metrics_addr.map_or_else(|| "off".to_string(), |a| a.to_string()))
        .arg("--supervisor-pid")
        .arg(std::process::id().to_string())
        .args(["--transport", o.transport.name()]);
    if resume {
        cmd.arg("--resume");
    }
    if let Some(t) = &o.token {
        // Secrets go through the environment: a command line is readable by every user.
        cmd.env("LEGNAV_TOKEN", t);
    }
    cmd.stdin(Stdio::null()).spawn().doing(|| "starting the learner process".into())
}

fn wait_for_addr(run_dir: &Path, learner: &mut Child) -> Result<String> {
    let start = Instant::now();
    loop {
        if let Ok(a) = std::fs::read_to_string(RunDir::new(run_dir).learner_addr()) {
            return Ok(format!("http://{}", a.trim()));
        }
        if let Some(status) = learner.try_wait().doing(|| "watching the learner".into())? {
            return Err(ServiceError::Run(format!("the learner exited during start-up ({status})")));
        }
        if start.elapsed() > Duration::from_secs(120) {
            return Err(ServiceError::Run("the learner did not start listening within 120 s".into()));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn spawn_actor(o: &TrainServiceOptions, addr: &str, id: usize) -> Result<Child> {
    let s = &o.preset.service;
    let mut cmd = child_command()?;
    cmd.args(["actor", "--learner", addr, "--id", &id.to_string(), "--name", &format!("actor-{id}")])
        .args(["--envs", &s.envs_per_actor.to_string(), "--chunk-steps", &s.chunk_steps.to_string()])
        .args(["--profile", &o.preset.sim.profile])
        .args(["--metrics-addr", &actor_metrics_addr(o.metrics_addr, id)])
        .args(["--supervisor-pid", &std::process::id().to_string()])
        .args(["--transport", o.transport.name()]);
    if let Some(t) = &o.token {
        cmd.env("LEGNAV_TOKEN", t);
    }
    cmd.stdin(Stdio::null()).spawn().doing(|| format!("starting actor {id}"))
}

/// Actor i's `/metrics`: beside the learner's fixed port P at P + 1 + i, any free port when
/// the learner's is 0, none when it has none.
fn actor_metrics_addr(learner: Option<std::net::SocketAddr>, id: usize) -> String {
    match learner {
        None => "off".into(),
        Some(a) if a.port() == 0 => a.to_string(),
        Some(mut a) => {
            a.set_port(a.port().saturating_add(1 + id as u16));
            a.to_string()
        }
    }
}

struct Supervised {
    child: Option<Child>,
    restarts: u32,
    next_start: Instant,
}

/// Bytes of randomness in a run token (hex-encoded: 64 characters).
const TOKEN_BYTES: usize = 32;

/// The token saved in a run directory, if it has one (what `legnav status --run-dir` presents).
pub fn saved_run_token(run: &RunDir) -> Result<Option<String>> {
    let path = run.token();
    if !path.exists() {
        return Ok(None);
    }
    legnav_transport::auth::load_token(Some(&path)).map_err(|e| ServiceError::Run(e.to_string()))
}

/// The run's token: the one saved in the run directory (a resumed run), else a new random one
/// written there, readable by its owner only (0600), so that `legnav status --run-dir` and the
/// owner's own tools find it and nobody else can.
pub fn run_token(run: &RunDir) -> Result<String> {
    if let Some(token) = saved_run_token(run)? {
        return Ok(token);
    }
    let path = run.token();
    let random: [u8; TOKEN_BYTES] =
        legnav_proto::random_secret().doing(|| "drawing a run token from /dev/urandom".into())?;
    let token: String = random.iter().map(|b| format!("{b:02x}")).collect();
    // Written beside, readable by the owner only from the start, then renamed into place: a
    // crash leaves either no token or the whole one.
    let partial = run.root().join(format!(".token.partial-{}", std::process::id()));
    {
        use std::io::Write;
        use std::os::unix::fs::OpenOptionsExt;
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .mode(0o600)
            .open(&partial)
            .doing(|| format!("creating {}", partial.display()))?;
        f.write_all(token.as_bytes())
            .and_then(|()| f.sync_all())
            .doing(|| format!("writing {}", partial.display()))?;
    }
    std::fs::rename(&partial, &path).doing(|| format!("renaming {} into place", partial.display()))?;
    info!(file = %path.display(), "a new run token (pass --token-file or $LEGNAV_TOKEN to choose one)");
    Ok(token)
}

/// `legnav train`: the learner (orchestrator embedded) and N actors as child processes.
/// Crashed actors restart with exponential backoff and rejoin with their id; a crashed
/// learner restarts from its checkpoint and the actors reconnect by themselves. Ctrl-C or
/// SIGTERM asks the learner for a final checkpoint, then stops everything.
pub fn run_train(mut o: TrainServiceOptions) -> Result<()> {
    if !o.resume && (o.preset.run.init_policy.is_some() || o.preset.learner.init_policy_kl_weight.is_some()) {
        // A policy file that cannot start this run (or a KL term to one the run lacks) is
        // refused here, before anything is made, rather than by each learner the supervisor
        // would start.
        o.preset.check_learner().map_err(ServiceError::Run)?;
    }
    std::fs::create_dir_all(&o.run_dir).doing(|| format!("creating {}", o.run_dir.display()))?;
    let has_checkpoint = checkpoint_present(&o.run_dir)?;
    if has_checkpoint && !o.resume {
        return Err(ServiceError::Run(format!(
            "{} already holds a run; continue it with --resume {0}",
            o.run_dir.display()
        )));
    }
    if o.resume && !has_checkpoint {
        return Err(ServiceError::Run(format!(
            "{} holds no checkpoint to resume: the run stopped before its first one; start it \
             again without --resume",
            o.run_dir.display()
        )));
    }
    // The learner reads its settings from the run's config.toml, so the file must hold what
    // this run uses: a resume's overrides (`--steps`, `--seed`, `--device`, ...) go into it,
    // as the single-process trainer's do (they were lost on the way to the learner before).
    let config = RunDir::new(&o.run_dir).config();
    let resolved = o.preset.to_toml();
    if o.resume && std::fs::read_to_string(&config).is_ok_and(|saved| saved != resolved) {
        tracing::info!(config = %config.display(), "the resume's overrides go into the run's config");
    }
    write_file(&config, resolved.as_bytes())?;
    // A run is authenticated by default: without a token given, it makes its own.
    if o.token.is_none() {
        o.token = Some(run_token(&RunDir::new(&o.run_dir))?);
    }
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .doing(|| "starting the runtime".into())?;
    {
        // The handlers are installed here, before any child starts: a task of this
        // current-thread runtime runs only inside `block_on`, and a SIGTERM arriving before
        // the main loop's first one would otherwise end the supervisor unconfirmed.
        use tokio::signal::unix::{SignalKind, signal};
        let (mut term, mut interrupt) = {
            let _runtime = rt.enter();
            (signal(SignalKind::terminate()).ok(), signal(SignalKind::interrupt()).ok())
        };
        let stop = stop.clone();
        rt.spawn(async move {
            async fn next(s: Option<&mut tokio::signal::unix::Signal>) -> Option<()> {
                match s {
                    Some(s) => s.recv().await,
                    None => std::future::pending().await,
                }
            }
            tokio::select! {
                Some(()) = next(interrupt.as_mut()) => {}
                Some(()) = next(term.as_mut()) => {}
            }
            stop.store(true, std::sync::atomic::Ordering::SeqCst);
        });
    }
    // The supervisor's own /metrics (restarts, liveness of its children), on a free port.
    let _ = std::fs::remove_file(RunDir::new(&o.run_dir).supervisor_metrics_addr());
    if let Some(mut a) = o.metrics_addr {
        a.set_port(0);
        let bound = crate::http::serve(a, None, Arc::new(|| true))?;
        write_file(&RunDir::new(&o.run_dir).supervisor_metrics_addr(), bound.to_string().as_bytes())?;
        metrics::describe_counter!("legnav_supervisor_restarts_total", "child processes restarted, by role");
        metrics::describe_gauge!("legnav_supervised_up", "1 while the child process runs");
        for role in ["learner", "actor"] {
            metrics::counter!("legnav_supervisor_restarts_total", "process" => role).absolute(0);
        }
    }
    let mut learner = spawn_learner(&o, o.resume)?;
    let mut addr = wait_for_addr(&o.run_dir, &mut learner)?;
    let served = std::fs::read_to_string(RunDir::new(&o.run_dir).metrics_addr()).ok();
    let metrics =
        served.as_ref().map_or_else(|| "off".to_string(), |a| format!("http://{}/metrics", a.trim()));
    let dashboard = served.as_ref().map_or_else(|| "off".to_string(), |a| format!("http://{}/", a.trim()));
    info!(%addr, %dashboard, %metrics, actors = o.preset.service.actors, "service up");
    let mut actors: Vec<Supervised> = (0..o.preset.service.actors)
        .map(|id| {
            Ok(Supervised {
                child: Some(spawn_actor(&o, &addr, id)?),
                restarts: 0,
                next_start: Instant::now(),
            })
        })
        .collect::<Result<_>>()?;
    let outcome = loop {
        rt.block_on(async { tokio::time::sleep(Duration::from_millis(200)).await });
        if stop.load(std::sync::atomic::Ordering::SeqCst) {
            info!("stopping: asking the learner for a final checkpoint");
            let reply = rt.block_on(async {
                let channel = legnav_transport::grpc::connect_channel(&addr, Duration::from_secs(5))
                    .await
                    .doing(|| format!("connecting to the learner at {addr}"))?;
                // The call carries the run's token like every other (it was refused without).
                let mut c = legnav_transport::grpc::learner_client(channel, o.token.as_deref());
                Ok::<_, ServiceError>(
                    c.shutdown(pb::ShutdownRequest { token: o.token.clone().unwrap_or_default() })
                        .await
                        .doing(|| "asking the learner to stop".into())?
                        .into_inner(),
                )
            });
            match reply {
                Ok(r) => {
                    info!(checkpoint = r.checkpoint_written, "learner stopped");
                    break Ok(());
                }
                Err(e) => {
                    tracing::error!(error = %e, "the learner did not confirm its final checkpoint");
                    break Err(ServiceError::Run(format!(
                        "stopping: the learner did not confirm its final checkpoint ({e}); the run \
                         resumes from its last periodic one"
                    )));
                }
            }
        }
        if let Some(status) = learner.try_wait().doing(|| "watching a child process".into())? {
            if status.success() {
                info!("the learner finished");
                break Ok(());
            }
            tracing::warn!(%status, "the learner died; restarting it from its checkpoint");
            metrics::counter!("legnav_supervisor_restarts_total", "process" => "learner").increment(1);
            // A learner that died before its first checkpoint starts afresh.
            learner = spawn_learner(&o, checkpoint_present(&o.run_dir)?)?;
            addr = wait_for_addr(&o.run_dir, &mut learner)?;
            // Actors reconnect on their own, but to the new port: restart them against it.
            for a in &mut actors {
                if let Some(mut c) = a.child.take() {
                    let _ = c.kill();
                    let _ = c.wait();
                }
                a.next_start = Instant::now();
            }
        }
        metrics::gauge!("legnav_supervised_up", "process" => "learner").set(1.0);
        for (id, a) in actors.iter_mut().enumerate() {
            let up = if a.child.is_some() { 1.0 } else { 0.0 };
            metrics::gauge!("legnav_supervised_up", "process" => format!("actor-{id}")).set(up);
            if let Some(c) = &mut a.child
                && let Some(status) = c.try_wait().doing(|| "watching a child process".into())?
            {
                a.restarts += 1;
                let backoff = Duration::from_millis(500) * 2u32.saturating_pow(a.restarts.min(5));
                tracing::warn!(actor = id, %status, restarts = a.restarts, ?backoff, "actor exited; restarting");
                metrics::counter!("legnav_supervisor_restarts_total", "process" => "actor").increment(1);
                a.child = None;
                a.next_start = Instant::now() + backoff;
            }
            if a.child.is_none() && Instant::now() >= a.next_start {
                a.child = Some(spawn_actor(&o, &addr, id)?);
            }
        }
    };
    // The runtime goes first: its tasks include the connection of the shutdown call, which
    // only this runtime's `block_on` would close, and the learner's server waits for its
    // connections to end before the learner exits (it did, for the whole 30 s below).
    drop(rt);
    for a in &mut actors {
        if let Some(mut c) = a.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
    let deadline = Instant::now() + Duration::from_secs(30);
    while learner.try_wait().doing(|| "watching a child process".into())?.is_none()
        && Instant::now() < deadline
    {
        std::thread::sleep(Duration::from_millis(100));
    }
    if learner.try_wait().doing(|| "watching a child process".into())?.is_none() {
        tracing::warn!("the learner did not exit within 30 s of stopping: killing it");
        let _ = learner.kill();
    }
    outcome
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    #[test]
    fn a_run_makes_one_private_token_and_keeps_it() {
        let dir = tempfile::tempdir().expect("temp dir");
        let run = RunDir::new(dir.path());
        let first = run_token(&run).expect("a new token");
        assert!(first.len() == 2 * TOKEN_BYTES && first.bytes().all(|b| b.is_ascii_hexdigit()), "{first}");
        let mode = std::fs::metadata(run.token()).expect("token file").permissions().mode() & 0o777;
        assert_eq!(mode, 0o600);
        assert_eq!(run_token(&run).expect("the saved token"), first, "a resumed run keeps its token");
        let other = tempfile::tempdir().expect("temp dir");
        assert_ne!(run_token(&RunDir::new(other.path())).expect("another"), first, "tokens are drawn");
        // Nothing but the token is left beside it.
        let names: Vec<_> =
            std::fs::read_dir(dir.path()).expect("dir").flatten().map(|e| e.file_name()).collect();
        assert_eq!(names, ["token"]);
        std::fs::write(run.token(), "two words").expect("write");
        assert!(run_token(&run).is_err(), "a damaged token file is an error, not a new token");
    }
}
