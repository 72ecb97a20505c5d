//! An actor keeps going through a learner that goes away in the middle of any of its calls:
//! a trajectory stream that ends, a stream that cannot be opened, a failed registration, a
//! failed heartbeat, a failed episode report. Real gRPC on loopback; the faults come from
//! wrappers around the real learner and orchestrator services. A learner that comes back
//! handing out other terminal rewards is the one failure the actor does not carry on through.
#![allow(clippy::unwrap_used)]

use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use legnav_actor::{ActorConfig, run};
use legnav_learner::service::{LearnerService, StandIn};
use legnav_orchestrator::{Curriculum, CurriculumConfig, LearnerSnapshot, Orchestrator, OrchestratorService};
use legnav_proto::chunk::{Expect, Layout};
use legnav_proto::v1 as pb;
use legnav_proto::v1::learner_server::{Learner, LearnerServer};
use legnav_proto::v1::orchestrator_server::{Orchestrator as OrchestratorRpc, OrchestratorServer};
use legnav_transport::TransportKind;
use tokio_stream::StreamExt;
use tonic::{Request, Response, Status, Streaming};

/// How many times each call has been made, so each wrapper fails the ones it is told to.
#[derive(Default)]
struct Calls {
    streams: AtomicU32,
    registrations: AtomicU32,
    heartbeats: AtomicU32,
    reports: AtomicU32,
}

fn nth(counter: &AtomicU32) -> u32 {
    counter.fetch_add(1, Ordering::SeqCst) + 1
}

fn gone() -> Status {
    Status::unavailable("the learner is restarting (injected)")
}

/// The learner: where `flaky`, its first trajectory stream ends after two acks and the second
/// cannot be opened.
struct FlakyLearner {
    inner: LearnerService,
    calls: Arc<Calls>,
    flaky: bool,
}

#[tonic::async_trait]
impl Learner for FlakyLearner {
    type PushTrajectoriesStream = <LearnerService as Learner>::PushTrajectoriesStream;

    async fn push_trajectories(
        &self,
        request: Request<Streaming<pb::TrajectoryChunk>>,
    ) -> Result<Response<Self::PushTrajectoriesStream>, Status> {
        match nth(&self.calls.streams) {
            _ if !self.flaky => self.inner.push_trajectories(request).await,
            1 => {
                let acks = self.inner.push_trajectories(request).await?.into_inner();
                Ok(Response::new(Box::pin(acks.take(2))))
            }
            2 => Err(gone()),
            _ => self.inner.push_trajectories(request).await,
        }
    }
    async fn get_weights(
        &self,
        request: Request<pb::WeightsRequest>,
    ) -> Result<Response<pb::Weights>, Status> {
        self.inner.get_weights(request).await
    }
    async fn get_stats(
        &self,
        request: Request<pb::LearnerStatsRequest>,
    ) -> Result<Response<pb::LearnerStats>, Status> {
        self.inner.get_stats(request).await
    }
    async fn shutdown(
        &self,
        request: Request<pb::ShutdownRequest>,
    ) -> Result<Response<pb::ShutdownReply>, Status> {
        self.inner.shutdown(request).await
    }
}

/// Which calls the orchestrator fails (the n-th, counting from 1) as if the learner (which
/// embeds it) were restarting, and the terminal rewards it hands out from the second
/// registration on (a learner restarted under an edited preset).
#[derive(Default)]
struct Faults {
    registration: Option<u32>,
    heartbeat: Option<u32>,
    report: Option<u32>,
    later_rewards: Option<pb::TerminalRewards>,
}

struct FlakyOrchestrator {
    inner: OrchestratorService,
    calls: Arc<Calls>,
    faults: Faults,
}

#[tonic::async_trait]
impl OrchestratorRpc for FlakyOrchestrator {
    async fn register(
        &self,
        request: Request<pb::RegisterRequest>,
    ) -> Result<Response<pb::RegisterReply>, Status> {
        let n = nth(&self.calls.registrations);
        if Some(n) == self.faults.registration {
            return Err(gone());
        }
        let mut reply = self.inner.register(request).await?.into_inner();
        if n > 1 && self.faults.later_rewards.is_some() {
            reply.terminal_rewards = self.faults.later_rewards;
        }
        Ok(Response::new(reply))
    }
    async fn send_heartbeat(
        &self,
        request: Request<pb::Heartbeat>,
    ) -> Result<Response<pb::CurriculumState>, Status> {
        if Some(nth(&self.calls.heartbeats)) == self.faults.heartbeat {
            return Err(gone());
        }
        self.inner.send_heartbeat(request).await
    }
    async fn report_episodes(
        &self,
        request: Request<pb::EpisodeBatch>,
    ) -> Result<Response<pb::CurriculumState>, Status> {
        if Some(nth(&self.calls.reports)) == self.faults.report {
            return Err(gone());
        }
        self.inner.report_episodes(request).await
    }
    async fn get_status(
        &self,
        request: Request<pb::StatusRequest>,
    ) -> Result<Response<pb::RunStatus>, Status> {
        self.inner.get_status(request).await
    }
}

const ENVS: usize = 2;
const CHUNK_STEPS: usize = 4;
const CHUNKS: usize = 8;

/// A learner stand-in (its streams failing as `FlakyLearner` does where `flaky_streams`) and
/// an orchestrator failing as `faults` says, on loopback; returns the runtime serving them,
/// the stand-in, the call counts and the config of actor `actor_id` against them.
fn serve(
    actor_id: u32,
    flaky_streams: bool,
    faults: Faults,
) -> (tokio::runtime::Runtime, StandIn, Arc<Calls>, ActorConfig) {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let layout = Layout { observation_len: 662, global_len: 14, frame_len: 216 };
    let stand_in = StandIn::new(Expect { layout, action_len: 2, max_transitions: 1 << 20, ranges: None });
    stand_in.register(actor_id);
    let calls = Arc::new(Calls::default());
    let orchestrator = OrchestratorService {
        state: Arc::new(Mutex::new(Orchestrator::new(
            "run".into(),
            7,
            None,
            Curriculum::new(CurriculumConfig::default()),
        ))),
        learner: Arc::new(LearnerSnapshot::default),
    };
    let listener = rt.block_on(tokio::net::TcpListener::bind("127.0.0.1:0")).unwrap();
    let addr = listener.local_addr().unwrap();
    let learner = LearnerServer::new(FlakyLearner {
        inner: stand_in.service.clone(),
        calls: calls.clone(),
        flaky: flaky_streams,
    });
    let orchestrator =
        OrchestratorServer::new(FlakyOrchestrator { inner: orchestrator, calls: calls.clone(), faults });
    rt.spawn(
        tonic::transport::Server::builder()
            .add_service(learner)
            .add_service(orchestrator)
            .serve_with_incoming(legnav_transport::grpc::incoming(listener)),
    );
    let cfg = ActorConfig {
        learner: format!("http://{addr}"),
        orchestrator: None,
        name: "flaky".into(),
        requested_id: Some(actor_id),
        envs: ENVS,
        chunk_steps: CHUNK_STEPS,
        profile: "paper".into(),
        token: None,
        transport: TransportKind::Grpc,
        connect_timeout: Duration::from_secs(30),
        max_env_steps: (ENVS * CHUNK_STEPS * CHUNKS) as u64,
    };
    (rt, stand_in, calls, cfg)
}

#[test]
fn an_actor_carries_on_through_failures_in_every_call() {
    // The first re-registration, the fourth episode report and the sixth heartbeat fail.
    let faults = Faults { registration: Some(2), heartbeat: Some(6), report: Some(4), later_rewards: None };
    let (_rt, stand_in, calls, cfg) = serve(3, true, faults);
    let started = Instant::now();
    let steps = std::thread::spawn(move || run(&cfg)).join().unwrap();
    assert_eq!(steps.unwrap(), (ENVS * CHUNK_STEPS * CHUNKS) as u64);
    assert!(started.elapsed() < Duration::from_secs(30), "the actor waited out its timeout");
    let count = |c: &AtomicU32| c.load(Ordering::SeqCst) as usize;
    // Chunk 3: stream 1 ends without its ack; the reconnection fails at registration once,
    // then stream 2 is refused; after another reconnection stream 3 takes it. Report 4 and
    // heartbeat 6 fail: each reconnection opens a fresh link (streams 4 and 5).
    assert_eq!(count(&calls.streams), 5);
    assert_eq!(count(&calls.registrations), 6, "1 + 3 for chunk 3 + 1 per failed report or heartbeat");
    assert_eq!(count(&calls.heartbeats), CHUNKS + 1, "one heartbeat per chunk, one of them again");
    assert_eq!(count(&calls.reports), CHUNKS + 1, "one report per chunk, one of them again");
    // Every chunk went in; the one whose ack the ended stream lost may have gone in twice.
    let inserted = stand_in.inserted.load(Ordering::SeqCst);
    let chunk = (ENVS * CHUNK_STEPS) as u64;
    assert!(
        inserted == CHUNKS as u64 * chunk || inserted == (CHUNKS as u64 + 1) * chunk,
        "inserted {inserted}"
    );
}

/// An actor whose learner comes back handing out other terminal rewards stops with an error
/// that names them, at once, instead of feeding the run transitions rewarded the old way.
#[test]
fn an_actor_stops_when_the_run_comes_back_with_other_rewards() {
    let edited = pb::TerminalRewards { passive: Some(-15.0), ..Default::default() };
    let faults = Faults { heartbeat: Some(2), later_rewards: Some(edited), ..Default::default() };
    let (_rt, _stand_in, calls, cfg) = serve(5, false, faults);
    let started = Instant::now();
    let result = std::thread::spawn(move || run(&cfg)).join().unwrap();
    let error = result.expect_err("the actor went on under the old rewards").to_string();
    assert!(error.contains("terminal rewards changed") && error.contains("passive: -15.0"), "{error}");
    assert!(started.elapsed() < Duration::from_secs(30), "the actor waited out its timeout");
    assert_eq!(calls.registrations.load(Ordering::SeqCst), 2, "refused at the first re-registration");
}
