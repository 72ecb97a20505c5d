//! The control plane of a run: the curriculum, the actor registry with heartbeats, and the run
//! status. In local and smoke mode it is served from the learner's process; the gRPC service
//! is the same either way.

pub mod curriculum;
pub mod history;

use legnav_proto::rate::{Bucket, PeerBuckets};
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use legnav_proto::v1 as pb;
use legnav_proto::v1::orchestrator_server::Orchestrator as OrchestratorRpc;
use tonic::{Request, Response, Status};

pub use curriculum::{Curriculum, CurriculumConfig};

/// How long an actor may stay silent before it counts as dead.
pub const LIVENESS_TIMEOUT: Duration = Duration::from_secs(10);

/// How long a dead actor stays in the registry, the run status and `legnav_actor_up` before
/// it is forgotten (`Orchestrator::prune`); one that comes back later is refused as unknown
/// and registers again under its id. The exporter drops a gauge left unset for twice as long,
/// so the forgotten actor's series leaves `/metrics` too.
pub const PRUNE_AFTER: Duration = Duration::from_secs(300);

/// Every reason the orchestrator rejects a message for.
pub const REJECTION_REASONS: [&str; 6] =
    ["auth", "version", "unknown_actor", "bad_episode", "rate_limited", "bad_name"];

/// The longest actor name the registry keeps, in bytes (names label metrics and the dashboard).
pub const MAX_ACTOR_NAME: usize = 64;

/// Why `name` cannot name an actor: longer than [`MAX_ACTOR_NAME`] bytes or holding a control
/// character. The registry and `legnav actor --name` both check with this.
pub fn actor_name_problem(name: &str) -> Option<String> {
    (name.len() > MAX_ACTOR_NAME || name.chars().any(char::is_control)).then(|| {
        format!(
            "an actor name has at most {MAX_ACTOR_NAME} bytes and no control characters (got {} bytes)",
            name.len()
        )
    })
}

/// Describes the orchestrator's metrics and sets its rejection counters to zero.
pub fn describe_metrics() {
    metrics::describe_gauge!("legnav_curriculum_level", "highest unlocked training scenario (0-6)");
    metrics::describe_gauge!("legnav_curriculum_version", "curriculum changes so far + 1");
    metrics::describe_gauge!("legnav_curriculum_rolling_success", "the curriculum's smoothed success rate");
    metrics::describe_gauge!("legnav_scenario_unlocked", "1 when resets may draw the scenario");
    metrics::describe_gauge!("legnav_goal_distance_max_m", "upper end of the goal distance");
    metrics::describe_gauge!("legnav_ghost_probability", "share of episodes with humans ignoring the robot");
    metrics::describe_counter!("legnav_episodes_total", "finished episodes by outcome and scenario");
    metrics::describe_gauge!("legnav_actor_up", "1 while the actor's heartbeats arrive");
    for reason in REJECTION_REASONS {
        metrics::counter!("legnav_rejected_messages_total", "reason" => reason, "process" => "orchestrator")
            .absolute(0);
    }
}

/// What the learner contributes to the run status.
#[derive(Clone, Debug, Default)]
pub struct LearnerSnapshot {
    pub updates: u64,
    pub inserted: u64,
    pub replay_size: u64,
    pub weights_version: u64,
    pub grad_steps_per_s: f64,
    pub samples_per_insert: f64,
    pub rejected: u64,
    pub rejected_by_reason: BTreeMap<String, u64>,
    /// The learning rate in force (a `[[schedule]]` entry changes it part-way).
    pub learning_rate: f64,
}

impl LearnerSnapshot {
    /// The snapshot a learner's `GetStats` reply describes.
    pub fn from_stats(s: &pb::LearnerStats) -> Self {
        Self {
            updates: s.updates,
            inserted: s.inserted,
            replay_size: s.replay_size,
            weights_version: s.weights_version,
            grad_steps_per_s: s.grad_steps_per_s,
            samples_per_insert: s.samples_per_insert,
            rejected: s.rejected_by_reason.values().sum(),
            rejected_by_reason: s.rejected_by_reason.clone().into_iter().collect(),
            learning_rate: s.learning_rate,
        }
    }
}

struct ActorEntry {
    name: String,
    last_seen: Instant,
    env_steps: u64,
    weights_version: u64,
    env_steps_per_s: f64,
    /// This actor's control-plane calls ([`CALL_BURST`], then [`CALLS_PER_SECOND`]).
    calls: Bucket,
}

/// An actor's control-plane calls (heartbeats, episode reports): a burst of this many, then
/// this many per second. An honest actor makes two per chunk, a few to a few hundred per
/// second even with one-step chunks; a runaway loop is refused without slowing anyone else.
pub const CALL_BURST: f64 = 1000.0;
pub const CALLS_PER_SECOND: f64 = 500.0;

/// Registrations from one peer address: a burst of this many (a host starting or restarting
/// all its actors at once), then this many per second. Beyond, `RESOURCE_EXHAUSTED`, which an
/// actor retries after its backoff.
pub const REGISTER_BURST: f64 = 64.0;
pub const REGISTERS_PER_SECOND: f64 = 4.0;

/// The last `limit` finished episodes (a sliding window, so rates move smoothly).
#[derive(Clone, Debug, Default)]
struct OutcomeWindow {
    counts: [u64; 6],
    return_sum: f64,
    window: std::collections::VecDeque<(usize, f32)>,
}

impl OutcomeWindow {
    fn push(&mut self, outcome: usize, episode_return: f32, limit: u64) {
        while self.window.len() as u64 >= limit.max(1) {
            if let Some((o, r)) = self.window.pop_front() {
                self.counts[o] -= 1;
                self.return_sum -= f64::from(r);
            }
        }
        self.window.push_back((outcome, episode_return));
        self.counts[outcome] += 1;
        self.return_sum += f64::from(episode_return);
    }

    fn episodes(&self) -> u64 {
        self.window.len() as u64
    }
}

/// Registry, curriculum and counters, behind one lock.
pub struct Orchestrator {
    run_id: String,
    run_seed: u64,
    token: Option<String>,
    pub curriculum: Curriculum,
    actors: BTreeMap<u32, ActorEntry>,
    next_actor_id: u32,
    recent: OutcomeWindow,
    recent_limit: u64,
    rejected: BTreeMap<String, u64>,
    /// The learner's shared-memory data plane (prefix and key), handed to registering actors.
    pub shm: Option<legnav_proto::ShmAccess>,
    /// The run's terminal rewards over the simulator profile's, handed to registering actors
    /// (none: the profile's own).
    pub terminal_rewards: Option<pb::TerminalRewards>,
    /// Registration allowance per peer address.
    registrations: PeerBuckets,
}

impl Orchestrator {
    pub fn new(run_id: String, run_seed: u64, token: Option<String>, curriculum: Curriculum) -> Self {
        Self {
            run_id,
            run_seed,
            token,
            curriculum,
            actors: BTreeMap::new(),
            next_actor_id: 0,
            recent: OutcomeWindow::default(),
            recent_limit: 500,
            rejected: BTreeMap::new(),
            shm: None,
            terminal_rewards: None,
            registrations: PeerBuckets::new(REGISTER_BURST, REGISTERS_PER_SECOND),
        }
    }

    /// Counts a refused message (also one refused before it reached the orchestrator, such as
    /// a call without the run token).
    pub fn reject(&mut self, reason: &str) {
        *self.rejected.entry(reason.to_string()).or_default() += 1;
        metrics::counter!(
            "legnav_rejected_messages_total",
            "reason" => reason.to_string(),
            "process" => "orchestrator"
        )
        .increment(1);
    }

    /// Whether `peer` may register now ([`REGISTER_BURST`], then [`REGISTERS_PER_SECOND`]);
    /// a refusal is counted as `rate_limited`.
    pub fn admit_registration(&mut self, peer: std::net::IpAddr) -> Result<(), Status> {
        if self.registrations.admit(peer) {
            return Ok(());
        }
        self.reject("rate_limited");
        tracing::warn!(%peer, "registrations faster than {REGISTERS_PER_SECOND}/s from one address; refused");
        Err(Status::resource_exhausted(format!("{peer}: too many registrations")))
    }

    /// Forgets the actors silent for [`PRUNE_AFTER`]; returns their ids.
    pub fn prune(&mut self) -> Vec<u32> {
        let now = Instant::now();
        let gone: Vec<u32> =
            self.actors.iter().filter(|(_, a)| now - a.last_seen >= PRUNE_AFTER).map(|(id, _)| *id).collect();
        for id in &gone {
            if let Some(a) = self.actors.remove(id) {
                tracing::info!(actor = id, name = %a.name, "forgot an actor silent for {PRUNE_AFTER:?}");
            }
        }
        gone
    }

    /// Sets the curriculum and actor gauges of the `/metrics` endpoint to the current state.
    pub fn export_metrics(&self) {
        let c = &self.curriculum;
        metrics::gauge!("legnav_curriculum_level").set(c.max_scenario as f64);
        metrics::gauge!("legnav_curriculum_version").set(c.version as f64);
        metrics::gauge!("legnav_curriculum_rolling_success").set(c.rolling);
        metrics::gauge!("legnav_goal_distance_max_m").set(c.goal_distance);
        metrics::gauge!("legnav_ghost_probability").set(c.ghost_probability);
        let unlocked = c.unlocked();
        let mut names: Vec<String> = curriculum::TRAINING_SCENARIOS.iter().map(|s| s.to_string()).collect();
        names.extend(unlocked.iter().filter(|u| !names.contains(u)).cloned().collect::<Vec<_>>());
        for name in names {
            let value = if unlocked.contains(&name) { 1.0 } else { 0.0 };
            metrics::gauge!("legnav_scenario_unlocked", "scenario" => name).set(value);
        }
        let now = Instant::now();
        for (id, a) in &self.actors {
            let up = if now - a.last_seen < LIVENESS_TIMEOUT { 1.0 } else { 0.0 };
            metrics::gauge!("legnav_actor_up", "actor" => id.to_string()).set(up);
        }
    }

    fn check_token(&mut self, token: &str) -> Result<(), Status> {
        match &self.token {
            Some(t) if !legnav_proto::same_secret(t.as_bytes(), token.as_bytes()) => {
                self.reject("auth");
                tracing::warn!("rejected a registration with a wrong token");
                Err(Status::unauthenticated("wrong or missing run token"))
            }
            _ => Ok(()),
        }
    }

    /// Registers an actor (a restarted one may ask for its old id back).
    pub fn register(&mut self, req: &pb::RegisterRequest) -> Result<pb::RegisterReply, Status> {
        if req.protocol_version != legnav_proto::PROTOCOL_VERSION {
            self.reject("version");
            return Err(Status::failed_precondition(format!(
                "protocol version {} (this orchestrator speaks {})",
                req.protocol_version,
                legnav_proto::PROTOCOL_VERSION
            )));
        }
        self.check_token(&req.token)?;
        if let Some(problem) = actor_name_problem(&req.name) {
            self.reject("bad_name");
            return Err(Status::invalid_argument(problem));
        }
        let id = if req.requested_id >= 0 && req.requested_id <= i64::from(u32::MAX) {
            req.requested_id as u32
        } else {
            while self.actors.contains_key(&self.next_actor_id) {
                self.next_actor_id += 1;
            }
            self.next_actor_id
        };
        self.next_actor_id = self.next_actor_id.max(id + 1);
        let entry = ActorEntry {
            name: req.name.clone(),
            last_seen: Instant::now(),
            env_steps: 0,
            weights_version: 0,
            env_steps_per_s: 0.0,
            calls: Bucket::full(CALL_BURST),
        };
        let previous = self.actors.insert(id, entry);
        tracing::info!(actor = id, name = %req.name, rejoined = previous.is_some(), "actor registered");
        Ok(pb::RegisterReply {
            actor_id: id,
            run_seed: self.run_seed,
            curriculum: Some(self.curriculum.to_proto()),
            shm_prefix: self.shm.as_ref().map(|s| s.prefix.clone()).unwrap_or_default(),
            shm_key: self.shm.as_ref().map(|s| s.key.clone()).unwrap_or_default().into(),
            terminal_rewards: self.terminal_rewards,
        })
    }

    fn known(&mut self, actor_id: u32) -> Result<&mut ActorEntry, Status> {
        let Some(a) = self.actors.get_mut(&actor_id) else {
            self.reject("unknown_actor");
            tracing::warn!(actor = actor_id, "message from an actor that never registered");
            return Err(Status::permission_denied(format!("actor {actor_id} is not registered")));
        };
        if !a.calls.take(CALL_BURST, CALLS_PER_SECOND) {
            self.reject("rate_limited");
            tracing::warn!(actor = actor_id, "an actor calls faster than {CALLS_PER_SECOND}/s; refused");
            return Err(Status::resource_exhausted(format!("actor {actor_id}: too many calls")));
        }
        self.actors.get_mut(&actor_id).ok_or_else(|| Status::internal("registry"))
    }

    pub fn heartbeat(&mut self, hb: &pb::Heartbeat) -> Result<pb::CurriculumState, Status> {
        let a = self.known(hb.actor_id)?;
        a.last_seen = Instant::now();
        a.env_steps = hb.env_steps;
        a.weights_version = hb.weights_version;
        a.env_steps_per_s = hb.env_steps_per_s;
        Ok(self.curriculum.to_proto())
    }

    pub fn report(&mut self, batch: &pb::EpisodeBatch) -> Result<pb::CurriculumState, Status> {
        if batch.protocol_version != legnav_proto::PROTOCOL_VERSION {
            self.reject("version");
            return Err(Status::failed_precondition("protocol version"));
        }
        self.known(batch.actor_id)?.last_seen = Instant::now();
        // The scenario labels a metric series: only names the curriculum knows, so that a
        // client cannot mint series without end.
        let unlocked = self.curriculum.unlocked();
        let known_scenario =
            |name: &str| curriculum::TRAINING_SCENARIOS.contains(&name) || unlocked.iter().any(|u| u == name);
        for e in &batch.episodes {
            let outcome = pb::Outcome::try_from(e.outcome).unwrap_or(pb::Outcome::Unspecified);
            if outcome == pb::Outcome::Unspecified
                || !e.episode_return.is_finite()
                || !known_scenario(&e.scenario)
            {
                self.reject("bad_episode");
                continue;
            }
            self.recent.push(outcome as usize - 1, e.episode_return, self.recent_limit);
            metrics::counter!(
                "legnav_episodes_total",
                "outcome" => outcome.as_str_name().trim_start_matches("OUTCOME_").to_ascii_lowercase(),
                "scenario" => e.scenario.clone()
            )
            .increment(1);
            let passive = outcome == pb::Outcome::PassiveCollision;
            if self.curriculum.record_episode(outcome == pb::Outcome::Goal, passive) {
                let c = &self.curriculum;
                tracing::info!(
                    version = c.version,
                    rolling = c.rolling,
                    goal_distance = c.goal_distance,
                    scenarios = c.max_scenario + 1,
                    "curriculum advanced"
                );
            }
        }
        self.export_metrics();
        Ok(self.curriculum.to_proto())
    }

    pub fn status(&self, learner: &LearnerSnapshot) -> pb::RunStatus {
        let now = Instant::now();
        let rate = |k: usize| {
            if self.recent.episodes() == 0 {
                0.0
            } else {
                self.recent.counts[k] as f64 / self.recent.episodes() as f64
            }
        };
        let mut rejected = learner.rejected_by_reason.clone();
        for (k, v) in &self.rejected {
            *rejected.entry(k.clone()).or_default() += v;
        }
        pb::RunStatus {
            run_id: self.run_id.clone(),
            learner_updates: learner.updates,
            transitions_inserted: learner.inserted,
            replay_size: learner.replay_size,
            weights_version: learner.weights_version,
            env_steps_per_s: self
                .actors
                .values()
                .filter(|a| now - a.last_seen < LIVENESS_TIMEOUT)
                .map(|a| a.env_steps_per_s)
                .sum(),
            grad_steps_per_s: learner.grad_steps_per_s,
            curriculum: Some(self.curriculum.to_proto()),
            recent_outcomes: Some(pb::OutcomeRates {
                episodes: self.recent.episodes(),
                goal: rate(0),
                obstacle: rate(1),
                wall: rate(2),
                active_collision: rate(3),
                passive_collision: rate(4),
                timeout: rate(5),
                mean_return: if self.recent.episodes() == 0 {
                    0.0
                } else {
                    self.recent.return_sum / self.recent.episodes() as f64
                },
            }),
            actors: self
                .actors
                .iter()
                .map(|(&id, a)| pb::ActorStatus {
                    actor_id: id,
                    name: a.name.clone(),
                    alive: now - a.last_seen < LIVENESS_TIMEOUT,
                    seconds_since_heartbeat: (now - a.last_seen).as_secs_f64(),
                    env_steps: a.env_steps,
                    weights_version: a.weights_version,
                    policy_lag: learner.weights_version.saturating_sub(a.weights_version),
                    env_steps_per_s: a.env_steps_per_s,
                })
                .collect(),
            rejected_messages: rejected.values().sum(),
            rejected_by_reason: rejected.into_iter().collect(),
            samples_per_insert: learner.samples_per_insert,
            env_steps: self.actors.values().map(|a| a.env_steps).sum(),
            learning_rate: learner.learning_rate,
        }
    }

    pub fn is_registered(&self, actor_id: u32) -> bool {
        self.actors.contains_key(&actor_id)
    }

    /// Serialisable curriculum for the learner's checkpoint.
    pub fn curriculum_json(&self) -> String {
        serde_json::to_string(&self.curriculum).unwrap_or_default()
    }
}

/// The gRPC face of an [`Orchestrator`].
#[derive(Clone)]
pub struct OrchestratorService {
    pub state: Arc<Mutex<Orchestrator>>,
    pub learner: Arc<dyn Fn() -> LearnerSnapshot + Send + Sync>,
}

fn lock(state: &Mutex<Orchestrator>) -> Result<std::sync::MutexGuard<'_, Orchestrator>, Status> {
    state.lock().map_err(|_| Status::internal("orchestrator state poisoned"))
}

#[tonic::async_trait]
impl OrchestratorRpc for OrchestratorService {
    async fn register(
        &self,
        req: Request<pb::RegisterRequest>,
    ) -> Result<Response<pb::RegisterReply>, Status> {
        let mut state = lock(&self.state)?;
        if let Some(peer) = req.remote_addr() {
            state.admit_registration(peer.ip())?;
        }
        state.register(req.get_ref()).map(Response::new)
    }
    async fn send_heartbeat(
        &self,
        req: Request<pb::Heartbeat>,
    ) -> Result<Response<pb::CurriculumState>, Status> {
        lock(&self.state)?.heartbeat(req.get_ref()).map(Response::new)
    }
    async fn report_episodes(
        &self,
        req: Request<pb::EpisodeBatch>,
    ) -> Result<Response<pb::CurriculumState>, Status> {
        lock(&self.state)?.report(req.get_ref()).map(Response::new)
    }
    async fn get_status(&self, _req: Request<pb::StatusRequest>) -> Result<Response<pb::RunStatus>, Status> {
        let snapshot = (self.learner)();
        Ok(Response::new(lock(&self.state)?.status(&snapshot)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn orch(token: Option<&str>) -> Orchestrator {
        Orchestrator::new(
            "run".into(),
            7,
            token.map(str::to_string),
            Curriculum::new(CurriculumConfig::default()),
        )
    }

    fn register(o: &mut Orchestrator, token: &str, id: i64) -> Result<pb::RegisterReply, Status> {
        o.register(&pb::RegisterRequest {
            protocol_version: legnav_proto::PROTOCOL_VERSION,
            name: "a".into(),
            requested_id: id,
            token: token.into(),
        })
    }

    #[test]
    fn registry_ids_tokens_and_unknown_actors() {
        let mut o = orch(Some("s3cret"));
        assert_eq!(register(&mut o, "s3cret", -1).unwrap().actor_id, 0);
        assert_eq!(register(&mut o, "s3cret", -1).unwrap().actor_id, 1);
        assert_eq!(register(&mut o, "s3cret", 0).unwrap().actor_id, 0, "a restarted actor keeps its id");
        assert_eq!(register(&mut o, "wrong", -1).unwrap_err().code(), tonic::Code::Unauthenticated);
        let hb = pb::Heartbeat { actor_id: 9, ..Default::default() };
        assert_eq!(o.heartbeat(&hb).unwrap_err().code(), tonic::Code::PermissionDenied);
        let s = o.status(&LearnerSnapshot::default());
        assert_eq!(s.rejected_by_reason.get("auth"), Some(&1));
        assert_eq!(s.rejected_by_reason.get("unknown_actor"), Some(&1));
        assert_eq!(s.actors.len(), 2);
    }

    /// Registering actors are handed the run's terminal rewards; an actor of protocol version 1,
    /// which would not read them, is refused.
    #[test]
    fn registration_hands_out_the_terminal_rewards() {
        let mut o = orch(None);
        assert_eq!(register(&mut o, "", -1).unwrap().terminal_rewards, None);
        let rewards = pb::TerminalRewards { passive: Some(-9.0), ..Default::default() };
        o.terminal_rewards = Some(rewards);
        assert_eq!(register(&mut o, "", -1).unwrap().terminal_rewards, Some(rewards));
        let old = o.register(&pb::RegisterRequest {
            protocol_version: 1,
            name: "old".into(),
            requested_id: -1,
            token: String::new(),
        });
        assert_eq!(old.unwrap_err().code(), tonic::Code::FailedPrecondition);
    }

    /// One address registers a burst of `REGISTER_BURST` times, then is refused (counted as
    /// `rate_limited`) while another address is not; the allowance comes back with time.
    #[test]
    fn registrations_are_rate_limited_per_address() {
        let mut o = orch(None);
        let (a, b): (std::net::IpAddr, std::net::IpAddr) =
            ("10.0.0.1".parse().unwrap(), "10.0.0.2".parse().unwrap());
        for _ in 0..REGISTER_BURST as usize {
            assert!(o.admit_registration(a).is_ok());
        }
        assert_eq!(o.admit_registration(a).unwrap_err().code(), tonic::Code::ResourceExhausted);
        assert!(o.admit_registration(b).is_ok(), "another address is not limited");
        if let Some(bucket) = o.registrations.bucket_mut(a) {
            bucket.rewind(Duration::from_secs_f64(1.0 / REGISTERS_PER_SECOND));
        }
        assert!(o.admit_registration(a).is_ok(), "the allowance came back");
        let s = o.status(&LearnerSnapshot::default());
        assert_eq!(s.rejected_by_reason.get("rate_limited"), Some(&1));
    }

    /// An actor silent for `PRUNE_AFTER` leaves the registry (and so the status and the gauges
    /// set from it); when it comes back it is unknown and registers again under its id.
    #[test]
    fn dead_actors_are_forgotten_and_may_register_again() {
        let mut o = orch(None);
        let (a, b) = (register(&mut o, "", -1).unwrap().actor_id, register(&mut o, "", -1).unwrap().actor_id);
        assert!(o.prune().is_empty(), "nobody is silent yet");
        if let Some(entry) = o.actors.get_mut(&a) {
            entry.last_seen -= PRUNE_AFTER;
        }
        assert_eq!(o.prune(), [a]);
        let ids: Vec<u32> = o.status(&LearnerSnapshot::default()).actors.iter().map(|x| x.actor_id).collect();
        assert_eq!(ids, [b]);
        let hb = pb::Heartbeat { actor_id: a, ..Default::default() };
        assert_eq!(o.heartbeat(&hb).unwrap_err().code(), tonic::Code::PermissionDenied);
        assert_eq!(register(&mut o, "", i64::from(a)).unwrap().actor_id, a);
        assert!(o.heartbeat(&hb).is_ok());
    }

    #[test]
    fn actor_names_are_bounded() {
        let mut o = orch(None);
        let named = |o: &mut Orchestrator, name: String| {
            o.register(&pb::RegisterRequest {
                protocol_version: legnav_proto::PROTOCOL_VERSION,
                name,
                requested_id: -1,
                token: String::new(),
            })
        };
        assert!(named(&mut o, "x".repeat(MAX_ACTOR_NAME)).is_ok());
        let e = named(&mut o, "x".repeat(MAX_ACTOR_NAME + 1)).unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().contains("at most 64 bytes"), "{}", e.message());
        assert!(named(&mut o, "a\nb".into()).is_err());
        let s = o.status(&LearnerSnapshot::default());
        assert_eq!((s.rejected_by_reason.get("bad_name"), s.actors.len()), (Some(&2), 1));
    }

    #[test]
    fn a_runaway_actor_is_refused_and_the_others_are_not() {
        let mut o = orch(None);
        let (fast, calm) =
            (register(&mut o, "", -1).unwrap().actor_id, register(&mut o, "", -1).unwrap().actor_id);
        let hb = |id| pb::Heartbeat { actor_id: id, ..Default::default() };
        // The burst is spent in well under a second; the calls beyond it are refused.
        let refused = (0..(CALL_BURST as usize + 200)).filter(|_| o.heartbeat(&hb(fast)).is_err()).count();
        assert!(refused >= 100, "only {refused} of a runaway burst refused");
        assert_eq!(o.heartbeat(&hb(fast)).unwrap_err().code(), tonic::Code::ResourceExhausted);
        assert!(o.heartbeat(&hb(calm)).is_ok(), "the calm actor paid for the runaway one");
        let s = o.status(&LearnerSnapshot::default());
        assert_eq!(s.rejected_by_reason.get("rate_limited"), Some(&(refused as u64 + 1)));
    }

    #[test]
    fn episode_reports_drive_the_curriculum_and_rates() {
        let mut o = orch(None);
        register(&mut o, "", -1).unwrap();
        o.curriculum.cfg.window_episodes = 10;
        let episodes = (0..10)
            .map(|k| pb::EpisodeReport {
                outcome: if k < 7 { pb::Outcome::Goal as i32 } else { pb::Outcome::Timeout as i32 },
                episode_return: 1.0,
                scenario: "random".into(),
                ..Default::default()
            })
            .collect();
        let c = o
            .report(&pb::EpisodeBatch {
                protocol_version: legnav_proto::PROTOCOL_VERSION,
                actor_id: 0,
                episodes,
            })
            .unwrap();
        assert!((c.rolling_success - 0.07).abs() < 1e-12);
        let s = o.status(&LearnerSnapshot { weights_version: 5, ..Default::default() });
        let r = s.recent_outcomes.unwrap();
        assert_eq!(r.episodes, 10);
        assert!((r.goal - 0.7).abs() < 1e-12 && (r.timeout - 0.3).abs() < 1e-12);
        assert!((r.mean_return - 1.0).abs() < 1e-12);
        assert_eq!(s.actors[0].policy_lag, 5);
        // The window slides: with room for 10, five timeouts of return −1 push out the five
        // oldest goals: 2 goals + 8 timeouts, mean return (2·1 + 3·1 + 5·(−1))/10 = 0.
        o.recent_limit = 10;
        let timeouts = (0..5)
            .map(|_| pb::EpisodeReport {
                outcome: pb::Outcome::Timeout as i32,
                episode_return: -1.0,
                scenario: "random".into(),
                ..Default::default()
            })
            .collect();
        o.report(&pb::EpisodeBatch {
            protocol_version: legnav_proto::PROTOCOL_VERSION,
            actor_id: 0,
            episodes: timeouts,
        })
        .unwrap();
        // A scenario no curriculum knows is refused (it would label a new metric series).
        let unknown = vec![pb::EpisodeReport {
            outcome: pb::Outcome::Goal as i32,
            episode_return: 1.0,
            scenario: "x<script>".repeat(40),
            ..Default::default()
        }];
        o.report(&pb::EpisodeBatch {
            protocol_version: legnav_proto::PROTOCOL_VERSION,
            actor_id: 0,
            episodes: unknown,
        })
        .unwrap();
        let s = o.status(&LearnerSnapshot::default());
        assert_eq!(s.rejected_by_reason.get("bad_episode"), Some(&1));
        assert_eq!(s.recent_outcomes.unwrap().episodes, 10, "the refused episode was counted");
        let r = o.status(&LearnerSnapshot::default()).recent_outcomes.unwrap();
        assert_eq!(r.episodes, 10);
        assert!((r.goal - 0.2).abs() < 1e-12 && (r.timeout - 0.8).abs() < 1e-12, "{r:?}");
        assert!(r.mean_return.abs() < 1e-12, "{}", r.mean_return);
    }
}
