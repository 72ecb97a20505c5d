//! LegNav's service roles as a library, as `legnav-actor` is the actor's: the learner process
//! (with the orchestrator embedded, or a separate orchestrator process), the once-a-second run
//! loop, the local supervisor behind `legnav train`, the status client, and the HTTP server every
//! long-running process serves (`/metrics`, `/healthz`, `/readyz`, and the live dashboard where
//! the orchestrator lives). The `legnav` binary parses arguments into the options of these
//! roles and prints what they return.

pub mod grpc_server;
pub mod http;
pub mod learner_role;
pub mod live_dashboard;
pub mod orchestrator_role;
pub mod preset;
pub mod run_loop;
pub mod schedule;
pub mod status_client;
pub mod supervisor;

/// A poisoned lock still holds the last consistent state: the roles keep serving with it.
pub(crate) fn lock<T>(m: &std::sync::Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// Why a role could not start or go on, with what it was doing.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// An operating-system call (files, sockets, threads, processes, runtimes).
    #[error("{what}: {source}")]
    Io { what: String, source: std::io::Error },
    #[error(transparent)]
    Sim(#[from] legnav_sim::SimError),
    #[error(transparent)]
    Preset(#[from] preset::PresetError),
    #[error(transparent)]
    Device(#[from] legnav_policy::device::DeviceError),
    /// A checkpoint, a policy file or a durable write.
    #[error("{what}: {source}")]
    Checkpoint { what: String, source: Box<legnav_policy::policy_file::CheckpointError> },
    #[error("{what}: {source}")]
    Transport { what: String, source: Box<legnav_transport::TransportError> },
    #[error("{what}: {source}")]
    Grpc { what: String, source: Box<tonic::transport::Error> },
    #[error("{what}: {source}")]
    Call { what: String, source: Box<tonic::Status> },
    #[error("the dashboard's renderer: {0}")]
    Render(#[from] legnav_render::RenderError),
    #[error("metrics: {0}")]
    Metrics(String),
    /// A run directory, a saved state or a peer the role cannot go on with.
    #[error("{0}")]
    Run(String),
}

pub type Result<T, E = ServiceError> = std::result::Result<T, E>;

/// Names what an operation was doing when it failed.
pub(crate) trait Doing<T> {
    fn doing(self, what: impl FnOnce() -> String) -> Result<T>;
}

impl<T> Doing<T> for std::io::Result<T> {
    fn doing(self, what: impl FnOnce() -> String) -> Result<T> {
        self.map_err(|source| ServiceError::Io { what: what(), source })
    }
}

impl<T> Doing<T> for Result<T, legnav_policy::policy_file::CheckpointError> {
    fn doing(self, what: impl FnOnce() -> String) -> Result<T> {
        self.map_err(|source| ServiceError::Checkpoint { what: what(), source: Box::new(source) })
    }
}

impl<T> Doing<T> for Result<T, legnav_transport::TransportError> {
    fn doing(self, what: impl FnOnce() -> String) -> Result<T> {
        self.map_err(|source| ServiceError::Transport { what: what(), source: Box::new(source) })
    }
}

impl<T> Doing<T> for Result<T, tonic::transport::Error> {
    fn doing(self, what: impl FnOnce() -> String) -> Result<T> {
        self.map_err(|source| ServiceError::Grpc { what: what(), source: Box::new(source) })
    }
}

impl<T> Doing<T> for Result<T, tonic::Status> {
    fn doing(self, what: impl FnOnce() -> String) -> Result<T> {
        self.map_err(|source| ServiceError::Call { what: what(), source: Box::new(source) })
    }
}

/// Writes `bytes` to `path` atomically, naming the file on failure.
pub(crate) fn write_file(path: &std::path::Path, bytes: &[u8]) -> Result<()> {
    legnav_policy::durable::write_atomically(path, bytes).doing(|| format!("writing {}", path.display()))
}

/// Whether the run directory holds a learner checkpoint, after a swap a crash interrupted is
/// put back in order (each step logged).
pub fn checkpoint_present(run_dir: &std::path::Path) -> Result<bool> {
    let dir = legnav_learner::checkpoint_dir(run_dir);
    legnav_policy::checkpoint::checkpoint_present(&dir).doing(|| format!("checking {}", dir.display()))
}
