//! The learner: the only trainable copy of the model. gRPC handlers validate incoming chunks
//! and hand them to one learner thread, which inserts them into replay, takes the gradient
//! steps the samples-per-insert limiter allows, publishes weights every K updates with a
//! monotone version, and checkpoints every M updates and on shutdown.
//!
//! The limiter works in gradient steps: with ρ = `updates_per_transition` and I the
//! transitions inserted after the warm-up, the learner owes `ρ·I − U` updates. It updates
//! while it owes at least `1 − tolerance`, and a chunk is only accepted while it owes less
//! than `1 + tolerance`: an actor whose chunk waits for its ack is being slowed down. With
//! tolerance 0 actors and learner move in strict lock-step: the ack of a chunk then also
//! waits for the updates it pays for, so one actor with chunks of one step and weights
//! published after every update reproduces the single-process loop update for update.
//!
//! Weights are first published when the warm-up ends (actors act uniformly before; a
//! warm-started learner publishes at once), then every K updates.

pub mod limiter;
pub mod service;
pub mod tensorboard;

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use legnav_policy::offpolicy::OffPolicy;
use legnav_policy::policy_file::CheckpointError;
use legnav_policy::replay::{Batch, ReplayBuffer};
use legnav_proto::chunk::DecodedChunk;
use legnav_proto::v1 as pb;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};

pub use limiter::RateLimiter;

#[derive(Clone, Debug)]
pub struct LearnerSettings {
    pub run_dir: PathBuf,
    pub profile: String,
    pub tolerance_updates: f64,
    pub publish_every_updates: u64,
    pub checkpoint_every_updates: u64,
    /// Keep each checkpoint's policy in the run's `snapshots/`.
    pub keep_policy_snapshots: bool,
    pub max_policy_lag: u64,
    pub replay_capacity: usize,
    pub seed: u64,
    pub token: Option<legnav_proto::Secret>,
    /// The learner's settings from given gradient-step counts on (a preset's `[[schedule]]`,
    /// each entry the whole configuration in force from its count, in rising order); empty:
    /// the preset's `[learner]` throughout.
    pub schedule: Vec<(u64, legnav_policy::offpolicy::OffPolicyConfig)>,
}

/// Counters shared by the learner thread and the gRPC handlers.
#[derive(Debug, Default)]
pub struct Shared {
    pub limiter: RateLimiter,
    pub weights: Option<Arc<pb::Weights>>,
    pub weights_version: u64,
    pub replay_size: u64,
    pub rejected: BTreeMap<String, u64>,
    pub grad_steps_per_s: f64,
    pub last_losses: legnav_policy::offpolicy::Losses,
    pub stopped: bool,
    /// Mini-batch size (for samples per insert).
    pub batch_size: usize,
    /// The iceoryx2 data plane (prefix and key) when the learner serves shared memory.
    pub shm: Option<legnav_proto::ShmAccess>,
    /// The curriculum's exploration level, when the orchestrator shares this process: the
    /// learner thread hands it to the learner after each update (it moves SAC/TQC's entropy
    /// target). A separate orchestrator does not reach it; the level then stays at 1.
    pub exploration: Option<f32>,
    /// The learning rate the learner steps with now (a schedule may move it).
    pub learning_rate: f64,
}

impl Shared {
    /// The counters as the `GetStats` reply carries them.
    pub fn stats(&self) -> pb::LearnerStats {
        let l = &self.last_losses;
        pb::LearnerStats {
            updates: self.limiter.updates,
            inserted: self.limiter.inserted,
            replay_size: self.replay_size,
            weights_version: self.weights_version,
            grad_steps_per_s: self.grad_steps_per_s,
            samples_per_insert: self.limiter.samples_per_insert(self.batch_size),
            rejected_by_reason: self.rejected.clone().into_iter().collect(),
            critic_loss: l.critic,
            actor_loss: l.actor,
            alpha_loss: l.alpha_loss,
            alpha: l.alpha,
            entropy: l.entropy,
            init_policy_kl: l.init_policy_kl,
            learning_rate: self.learning_rate,
            shm_prefix: self.shm.as_ref().map(|s| s.prefix.clone()).unwrap_or_default(),
            shm_key: self.shm.as_ref().map(|s| s.key.clone()).unwrap_or_default().into(),
        }
    }
}

impl Shared {
    pub fn reject(&mut self, reason: &str) {
        *self.rejected.entry(reason.to_string()).or_default() += 1;
        metrics::counter!("legnav_rejected_messages_total", "reason" => reason.to_string(), "process" => "learner")
            .increment(1);
    }
}

pub enum Command {
    Chunk(Box<DecodedChunk>, tokio::sync::oneshot::Sender<()>),
    Shutdown(tokio::sync::oneshot::Sender<Result<(), String>>),
}

/// What a learner checkpoint carries besides the networks.
#[derive(Serialize, Deserialize)]
pub struct LearnerState {
    pub buffer: ReplayBuffer,
    pub rng: Pcg64Mcg,
    pub limiter: RateLimiter,
    pub weights_version: u64,
    /// The orchestrator's state (opaque JSON), so a restarted run keeps its curriculum.
    pub run_state: String,
}

/// Where a run keeps its learner checkpoint.
pub fn checkpoint_dir(run_dir: &std::path::Path) -> PathBuf {
    legnav_policy::run_dir::RunDir::new(run_dir).checkpoint()
}

pub struct LearnerCore {
    pub learner: OffPolicy,
    pub state: LearnerState,
    settings: LearnerSettings,
    shared: Arc<Mutex<Shared>>,
    run_state: Arc<dyn Fn() -> String + Send + Sync>,
    batch: Batch,
    /// Fault injection ([`PANIC_AT_UPDATE_ENV`]): panic once this many updates are done.
    panic_at_update: Option<u64>,
}

/// The environment variable that makes the learner thread panic once it has done that many
/// updates: the test that a panicked learner thread ends its process sets it.
pub const PANIC_AT_UPDATE_ENV: &str = "LEGNAV_PANIC_LEARNER_AT_UPDATE";

fn panic_at_update() -> Option<u64> {
    std::env::var(PANIC_AT_UPDATE_ENV).ok().and_then(|v| v.parse().ok())
}

fn locked<T>(shared: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // A panic elsewhere while holding the lock leaves plain counters behind; keep going.
    shared.lock().unwrap_or_else(|p| p.into_inner())
}

impl LearnerCore {
    pub fn new(
        learner: OffPolicy,
        settings: LearnerSettings,
        shared: Arc<Mutex<Shared>>,
        run_state: Arc<dyn Fn() -> String + Send + Sync>,
    ) -> Self {
        let cfg = learner.config().clone();
        let buffer =
            cfg.replay_buffer(learner.observation_len(), learner.action_len(), settings.replay_capacity);
        let limiter = RateLimiter::new(
            cfg.updates_per_transition,
            settings.tolerance_updates,
            cfg.learning_starts as u64,
        );
        let state = LearnerState {
            buffer,
            rng: Pcg64Mcg::seed_from_u64(settings.seed),
            limiter,
            weights_version: 0,
            run_state: String::new(),
        };
        locked(&shared).limiter = state.limiter.clone();
        Self::assemble(learner, state, settings, shared, run_state)
    }

    fn assemble(
        learner: OffPolicy,
        state: LearnerState,
        settings: LearnerSettings,
        shared: Arc<Mutex<Shared>>,
        run_state: Arc<dyn Fn() -> String + Send + Sync>,
    ) -> Self {
        let panic_at_update = panic_at_update();
        let core =
            Self { learner, state, settings, shared, run_state, batch: Batch::default(), panic_at_update };
        core.share_settings();
        core
    }

    /// Continues from `run_dir/checkpoint` under the run's learner settings of now (`config`,
    /// from its `config.toml`: [`OffPolicy::load_trainer_under`]); returns the orchestrator
    /// state it saved.
    /// The networks go to `device` (a run may resume on another backend than it started on).
    pub fn resume(
        settings: LearnerSettings,
        config: &legnav_policy::offpolicy::OffPolicyConfig,
        device: legnav_policy::device::Device,
        shared: Arc<Mutex<Shared>>,
        run_state: Arc<dyn Fn() -> String + Send + Sync>,
    ) -> Result<(Self, String), CheckpointError> {
        let (learner, mut state): (OffPolicy, LearnerState) =
            OffPolicy::load_trainer_under(&checkpoint_dir(&settings.run_dir), device, config)?;
        // The limiter's slack is a setting, not state.
        state.limiter.tolerance = settings.tolerance_updates;
        let saved = std::mem::take(&mut state.run_state);
        let mut core = Self::assemble(learner, state, settings, shared, run_state);
        // A run resumed past a schedule entry runs with that entry's settings from its first
        // update, not with `[learner]`'s.
        core.follow_schedule();
        core.publish();
        {
            let mut s = locked(&core.shared);
            s.limiter = core.state.limiter.clone();
            s.replay_size = core.state.buffer.len() as u64;
        }
        tracing::info!(
            updates = core.learner.updates(),
            weights_version = core.state.weights_version,
            "learner resumed"
        );
        Ok((core, saved))
    }

    /// Publishes the weights now rather than when the warm-up ends: a learner warm-started
    /// from a policy file has its actors act with that policy from their first step instead
    /// of uniformly (its updates still wait for the warm-up).
    pub fn publish_initial_weights(&mut self) {
        if self.state.weights_version == 0 {
            self.publish();
        }
    }

    fn insert(&mut self, chunk: &DecodedChunk) {
        let stream_base = u64::from(chunk.actor_id) << 32;
        chunk.for_each(|t| {
            self.state.buffer.push(
                stream_base | u64::from(t.env_id),
                t.obs,
                t.action,
                t.reward,
                t.next_obs,
                t.terminated,
            );
        });
        self.state.limiter.inserted(chunk.transitions() as u64);
        if self.state.weights_version == 0 && self.state.limiter.inserted >= self.state.limiter.warmup {
            // The warm-up is over: actors switch from uniform actions to the (untrained)
            // policy at the step where the single-process loop does.
            self.publish();
        }
        metrics::counter!("legnav_env_steps_total").increment(chunk.transitions() as u64);
        metrics::gauge!("legnav_replay_size").set(self.state.buffer.len() as f64);
        let mut s = locked(&self.shared);
        s.limiter = self.state.limiter.clone();
        s.replay_size = self.state.buffer.len() as u64;
    }

    fn publish(&mut self) {
        if !self.learner.parameters_finite() {
            metrics::counter!("legnav_nonfinite_networks_total", "at" => "publish").increment(1);
            tracing::error!("a network holds a non-finite parameter: the weights are not published");
            return;
        }
        if self.state.weights_version == 0 || self.learner.updates() > 0 {
            self.state.weights_version += 1;
        }
        let version = self.state.weights_version;
        match self.learner.policy_bytes(version, Some(&self.settings.profile)) {
            Ok(bytes) => {
                let cfg = self.learner.config();
                let weights = pb::Weights {
                    version,
                    algo: cfg.critic.algo_name().into(),
                    model: cfg.encoder.name().into(),
                    crc32: crc32fast::hash(&bytes),
                    policy: bytes.into(),
                };
                metrics::gauge!("legnav_weights_version").set(version as f64);
                let mut s = locked(&self.shared);
                s.weights = Some(Arc::new(weights));
                s.weights_version = version;
            }
            Err(e) => tracing::error!(error = %e, "could not serialise the weights"),
        }
    }

    pub fn checkpoint(&mut self) -> Result<(), CheckpointError> {
        self.state.run_state = (self.run_state)();
        let dir = checkpoint_dir(&self.settings.run_dir);
        let saved = self.learner.save_trainer(
            &dir,
            &self.state,
            self.state.weights_version,
            Some(&self.settings.profile),
        );
        if let Err(CheckpointError::NonFiniteNetworks) = &saved {
            // The last good checkpoint stays: overwriting it would lose the run.
            metrics::counter!("legnav_nonfinite_networks_total", "at" => "checkpoint").increment(1);
        }
        saved?;
        if let Some(w) = &locked(&self.shared).weights {
            legnav_policy::durable::write_atomically(
                &legnav_policy::run_dir::RunDir::new(&self.settings.run_dir).policy(),
                &w.policy,
            )?;
        }
        if self.settings.keep_policy_snapshots {
            // A snapshot is a copy for later study: failing to keep one (a full disk) is logged,
            // and the checkpoint, written and in place, still counts as written.
            if let Err(e) = self.keep_snapshot(&dir) {
                metrics::counter!("legnav_snapshot_failures_total").increment(1);
                tracing::error!(error = %e, "could not keep the policy snapshot; the checkpoint is written");
            }
        }
        tracing::info!(updates = self.learner.updates(), dir = %dir.display(), "checkpoint written");
        Ok(())
    }

    /// Keeps the policy file of the checkpoint in `dir` (the networks just saved, not the last
    /// weights published, which may be a few updates older) in the run's `snapshots/`.
    fn keep_snapshot(&self, dir: &std::path::Path) -> Result<PathBuf, CheckpointError> {
        let policy = dir.join(legnav_policy::run_dir::RunDir::POLICY_FILE);
        let bytes =
            std::fs::read(&policy).map_err(|source| CheckpointError::Io { path: policy.clone(), source })?;
        let run = legnav_policy::run_dir::RunDir::new(&self.settings.run_dir);
        run.keep_snapshot(self.learner.updates(), self.state.limiter.inserted, &bytes)
    }

    /// Retunes the learner to the schedule's entry in force at its update count (see
    /// [`OffPolicy::follow_schedule`], which logs the changes). A new learner has none in force
    /// (entries start after update 0). The preset checked every entry when it was loaded, so a
    /// refusal here is a bug; it is logged and the learner keeps the settings it has.
    fn follow_schedule(&mut self) {
        match self.learner.follow_schedule(&self.settings.schedule) {
            Ok(None) => {}
            Ok(Some(_)) => self.share_settings(),
            Err(e) => tracing::error!(error = %e, "schedule: the entry in force could not be applied"),
        }
    }

    /// The settings a schedule may move, for `GetStats`, `/metrics` and TensorBoard.
    fn share_settings(&self) {
        let cfg = self.learner.config();
        let mut s = locked(&self.shared);
        s.batch_size = cfg.batch_size;
        s.learning_rate = cfg.learning_rate;
        metrics::gauge!("legnav_learning_rate").set(cfg.learning_rate);
    }

    fn update(&mut self) {
        if self.panic_at_update.is_some_and(|u| self.learner.updates() >= u) {
            panic!("{PANIC_AT_UPDATE_ENV} reached: the learner thread panics as asked");
        }
        if let Some(std) = self.learner.sample_batch(&self.state.buffer, &mut self.state.rng, &mut self.batch)
        {
            metrics::gauge!("legnav_reward_std").set(std);
        }
        let losses = self.learner.update(&self.batch);
        // A skipped update still spends its place in the samples-per-insert budget: a batch
        // that keeps producing non-finite losses must not make the learner spin.
        self.state.limiter.updated();
        if let Some(step) = losses.skipped {
            metrics::counter!("legnav_skipped_updates_total", "step" => step.label()).increment(1);
            tracing::warn!(
                step = step.label(),
                critic = losses.critic,
                actor = losses.actor,
                skipped = self.learner.skipped_updates(),
                "non-finite loss or gradient: update skipped"
            );
            locked(&self.shared).limiter = self.state.limiter.clone();
            return;
        }
        record_losses(&losses);
        self.follow_schedule();
        let u = self.learner.updates();
        if u == 1 || u.is_multiple_of(self.settings.publish_every_updates) {
            self.publish();
        }
        if u.is_multiple_of(self.settings.checkpoint_every_updates)
            && let Err(e) = self.checkpoint()
        {
            tracing::error!(error = %e, "checkpoint failed; training continues");
        }
        if u.is_multiple_of(100) {
            tracing::info!(
                updates = u,
                critic = losses.critic,
                actor = losses.actor,
                alpha = losses.alpha,
                "learner"
            );
        }
        let mut s = locked(&self.shared);
        s.limiter = self.state.limiter.clone();
        s.last_losses = losses;
        if let Some(level) = s.exploration {
            self.learner.set_exploration(level);
        }
    }

    /// The learner thread's loop: runs until a shutdown command (or every sender is gone).
    pub fn run(mut self, commands: Receiver<Command>) {
        let mut window = (Instant::now(), self.learner.updates());
        loop {
            let command = if self.state.limiter.may_update() && !self.state.buffer.is_empty() {
                match commands.try_recv() {
                    Ok(c) => Some(c),
                    Err(std::sync::mpsc::TryRecvError::Empty) => None,
                    Err(std::sync::mpsc::TryRecvError::Disconnected) => break,
                }
            } else {
                match commands.recv_timeout(Duration::from_millis(20)) {
                    Ok(c) => Some(c),
                    Err(RecvTimeoutError::Timeout) => None,
                    Err(RecvTimeoutError::Disconnected) => break,
                }
            };
            match command {
                Some(Command::Chunk(chunk, ack)) => {
                    self.insert(&chunk);
                    if self.state.limiter.tolerance == 0.0 {
                        // Strict lock-step: the ack also waits for the updates this chunk
                        // pays for, so the actor's next chunk is acted with the weights they
                        // made, as in the single-process loop.
                        while self.state.limiter.may_update() {
                            self.update();
                        }
                    }
                    let _ = ack.send(());
                }
                Some(Command::Shutdown(reply)) => {
                    let result = self.checkpoint().map_err(|e| e.to_string());
                    locked(&self.shared).stopped = true;
                    let _ = reply.send(result);
                    return;
                }
                None if self.state.limiter.may_update() && !self.state.buffer.is_empty() => self.update(),
                None => {}
            }
            if window.0.elapsed() > Duration::from_secs(2) {
                let rate = (self.learner.updates() - window.1) as f64 / window.0.elapsed().as_secs_f64();
                locked(&self.shared).grad_steps_per_s = rate;
                window = (Instant::now(), self.learner.updates());
            }
        }
        if let Err(e) = self.checkpoint() {
            tracing::error!(error = %e, "final checkpoint failed");
        }
        locked(&self.shared).stopped = true;
    }
}

/// Every reason the learner rejects a message for (the `reason` label of
/// `legnav_rejected_messages_total`).
pub const REJECTION_REASONS: [&str; 12] = [
    "version",
    "shape",
    "non_finite",
    "out_of_range",
    "flag",
    "oversize",
    "inconsistent",
    "malformed",
    "stale",
    "unknown_actor",
    "auth",
    "disconnected",
];

/// Describes the learner's metrics and sets its rejection counters to zero, so that a healthy
/// run still exports them (Prometheus cannot rate a series that does not exist).
pub fn describe_metrics() {
    metrics::describe_counter!("legnav_env_steps_total", "transitions inserted into replay");
    metrics::describe_counter!("legnav_grad_steps_total", "gradient steps taken by the learner");
    metrics::describe_gauge!("legnav_weights_version", "version of the newest published weights");
    metrics::describe_gauge!("legnav_replay_size", "transitions held by the replay buffer");
    metrics::describe_gauge!("legnav_learning_rate", "learning rate of the critics and the encoder now");
    metrics::describe_gauge!("legnav_loss", "losses of the latest gradient step");
    metrics::describe_gauge!("legnav_entropy_coefficient", "SAC/TQC entropy coefficient alpha");
    metrics::describe_gauge!(
        "legnav_reward_std",
        "standard deviation of the replay's rewards, which sampled rewards are divided by (learner.normalise_rewards)"
    );
    metrics::describe_histogram!(
        "legnav_policy_lag_versions",
        "weights versions between a chunk's policy and the newest, per chunk"
    );
    metrics::describe_counter!("legnav_rejected_messages_total", "messages refused, by reason and process");
    metrics::describe_counter!(
        "legnav_skipped_updates_total",
        "updates stopped by a non-finite loss or gradient, by the step (critic, actor)"
    );
    metrics::describe_counter!(
        "legnav_nonfinite_networks_total",
        "publications and checkpoints refused because a network held a non-finite parameter"
    );
    metrics::describe_counter!(
        "legnav_snapshot_failures_total",
        "checkpoints whose policy snapshot could not be kept (the checkpoint itself was written)"
    );
    for step in ["critic", "actor"] {
        metrics::counter!("legnav_skipped_updates_total", "step" => step).absolute(0);
    }
    for reason in REJECTION_REASONS {
        metrics::counter!("legnav_rejected_messages_total", "reason" => reason, "process" => "learner")
            .absolute(0);
    }
}

/// One gradient step's numbers, for the `/metrics` endpoint.
fn record_losses(l: &legnav_policy::offpolicy::Losses) {
    metrics::counter!("legnav_grad_steps_total").increment(1);
    metrics::gauge!("legnav_loss", "loss" => "critic").set(f64::from(l.critic));
    metrics::gauge!("legnav_loss", "loss" => "actor").set(f64::from(l.actor));
    metrics::gauge!("legnav_loss", "loss" => "alpha").set(f64::from(l.alpha_loss));
    metrics::gauge!("legnav_entropy_coefficient").set(f64::from(l.alpha));
    metrics::gauge!("legnav_policy_entropy").set(f64::from(l.entropy));
    metrics::gauge!("legnav_init_policy_kl").set(f64::from(l.init_policy_kl));
}

/// Starts the learner thread; returns the command channel.
pub fn spawn(core: LearnerCore) -> std::io::Result<(SyncSender<Command>, std::thread::JoinHandle<()>)> {
    let (tx, rx) = std::sync::mpsc::sync_channel(4);
    let handle = std::thread::Builder::new().name("learner".into()).spawn(move || core.run(rx))?;
    Ok((tx, handle))
}
