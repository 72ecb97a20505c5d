//! LegNav's service roles as a library, as `legnav-actor` is the actor's: the learner process
//! (with the orchestrator embedded, or a separate orchestrator process), the once-a-second run
//! loop, the local supervisor behind `legnav train`, the status client, and the HTTP server every
//! long-running process serves (`/metrics`, `/healthz`, `/readyz`, and the live dashboard where
//! the orchestrator lives). The `legnav` binary parses arguments into the options of these
//! roles and prints what they return.

pub mod grpc;
pub mod http;
pub mod learner_role;
pub mod live_dashboard;
pub mod orchestrator_role;
pub mod presets;
pub mod run_loop;
pub mod status;
pub mod supervisor;

/// A poisoned lock still holds the last consistent state: the roles keep serving with it.
pub(crate) fn lock<T>(m: &std::sync::Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// Whether the run directory holds a learner checkpoint, after a swap a crash interrupted is
/// put back in order (each step logged).
pub fn checkpoint_present(run_dir: &std::path::Path) -> anyhow::Result<bool> {
    use anyhow::Context;
    let dir = legnav_learner::checkpoint_dir(run_dir);
    legnav_policy::checkpoint::checkpoint_present(&dir).with_context(|| format!("checking {}", dir.display()))
}
