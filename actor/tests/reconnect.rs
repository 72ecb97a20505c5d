//! An actor keeps going through a learner that goes away in the middle of any of its calls:
//! a trajectory stream that ends, a stream that cannot be opened, a failed registration, a
//! failed heartbeat, a failed episode report. Real gRPC on loopback; the faults come from
//! wrappers around the real learner and orchestrator services.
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

/// The learner: its first trajectory stream ends after two acks, the second cannot be opened.
struct FlakyLearner {
    inner: LearnerService,
    calls: Arc<Calls>,
}

#[tonic::async_trait]
impl Learner for FlakyLearner {
    type PushTrajectoriesStream = <LearnerService as Learner>::PushTrajectoriesStream;

    async fn push_trajectories(
        &self,
        request: Request<Streaming<pb::TrajectoryChunk>>,
    ) -> Result<Response<Self::PushTrajectoriesStream>, Status> {
        match nth(&self.calls.streams) {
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

/// The orchestrator: the first re-registration, the fourth episode report and the sixth
/// heartbeat fail as if the learner (which embeds it) were restarting.
struct FlakyOrchestrator {
    inner: OrchestratorService,
    calls: Arc<Calls>,
}

#[tonic::async_trait]
impl OrchestratorRpc for FlakyOrchestrator {
    async fn register(
        &self,
        request: Request<pb::RegisterRequest>,
    ) -> Result<Response<pb::RegisterReply>, Status> {
        if nth(&self.calls.registrations) == 2 {
            return Err(gone());
        }
        self.inner.register(request).await
    }
    async fn send_heartbeat(
        &self,
        request: Request<pb::Heartbeat>,
    ) -> Result<Response<pb::CurriculumState>, Status> {
        if nth(&self.calls.heartbeats) == 6 {
            return Err(gone());
        }
        self.inner.send_heartbeat(request).await
    }
    async fn report_episodes(
        &self,
        request: Request<pb::EpisodeBatch>,
    ) -> Result<Response<pb::CurriculumState>, Status> {
        if nth(&self.calls.reports) == 4 {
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

#[test]
fn an_actor_carries_on_through_failures_in_every_call() {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let layout = Layout { observation_len: 662, global_len: 14, frame_len: 216 };
    let stand_in = StandIn::new(Expect { layout, action_len: 2, max_transitions: 1 << 20, ranges: None });
    let actor_id = 3;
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
    rt.spawn(
        tonic::transport::Server::builder()
            .add_service(LearnerServer::new(FlakyLearner {
                inner: stand_in.service.clone(),
                calls: calls.clone(),
            }))
            .add_service(OrchestratorServer::new(FlakyOrchestrator {
                inner: orchestrator,
                calls: calls.clone(),
            }))
            .serve_with_incoming(legnav_transport::grpc::incoming(listener)),
    );

    let (envs, chunk_steps, chunks) = (2, 4, 8);
    let cfg = ActorConfig {
        learner: format!("http://{addr}"),
        orchestrator: None,
        name: "flaky".into(),
        requested_id: Some(actor_id),
        envs,
        chunk_steps,
        profile: "paper".into(),
        token: None,
        transport: TransportKind::Grpc,
        connect_timeout: Duration::from_secs(30),
        max_env_steps: (envs * chunk_steps * chunks) as u64,
    };
    let started = Instant::now();
    let steps = std::thread::spawn(move || run(&cfg)).join().unwrap();
    assert_eq!(steps.unwrap(), (envs * chunk_steps * chunks) as u64);
    assert!(started.elapsed() < Duration::from_secs(30), "the actor waited out its timeout");
    let count = |c: &AtomicU32| c.load(Ordering::SeqCst) as usize;
    // Chunk 3: stream 1 ends without its ack; the reconnection fails at registration once,
    // then stream 2 is refused; after another reconnection stream 3 takes it. Report 4 and
    // heartbeat 6 fail: each reconnection opens a fresh link (streams 4 and 5).
    assert_eq!(count(&calls.streams), 5);
    assert_eq!(count(&calls.registrations), 6, "1 + 3 for chunk 3 + 1 per failed report or heartbeat");
    assert_eq!(count(&calls.heartbeats), chunks + 1, "one heartbeat per chunk, one of them again");
    assert_eq!(count(&calls.reports), chunks + 1, "one report per chunk, one of them again");
    // Every chunk went in; the one whose ack the ended stream lost may have gone in twice.
    let inserted = stand_in.inserted.load(Ordering::SeqCst);
    let chunk = (envs * chunk_steps) as u64;
    assert!(
        inserted == chunks as u64 * chunk || inserted == (chunks as u64 + 1) * chunk,
        "inserted {inserted}"
    );
}
