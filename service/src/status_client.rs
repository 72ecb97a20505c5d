//! The status client: a run's status from its orchestrator, and the JSON form `legnav status
//! --json` and the dashboard show.

use std::time::Duration;

use crate::{Doing, Result};
use legnav_proto::v1 as pb;

/// The gRPC address of a local run's orchestrator: a separate one's if it runs, else the
/// learner's (which embeds it), as the run directory names them while they run.
pub fn run_address(dir: &std::path::Path) -> Result<String> {
    let run = legnav_policy::run_dir::RunDir::new(dir);
    for file in [run.orchestrator_addr(), run.learner_addr()] {
        if let Ok(addr) = std::fs::read_to_string(&file) {
            return Ok(format!("http://{}", addr.trim()));
        }
    }
    Err(crate::ServiceError::Run(format!(
        "{} names no running learner or orchestrator (no {} nor {})",
        dir.display(),
        run.orchestrator_addr().display(),
        run.learner_addr().display()
    )))
}

/// The run status from the orchestrator at `addr`.
pub fn fetch_status(addr: &str, token: Option<&str>) -> Result<pb::RunStatus> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .doing(|| "starting a runtime".into())?;
    rt.block_on(async {
        let channel = legnav_transport::grpc::connect_channel(addr, Duration::from_secs(3))
            .await
            .doing(|| format!("connecting to {addr}"))?;
        let mut c = pb::orchestrator_client::OrchestratorClient::with_interceptor(
            channel,
            legnav_transport::auth::Credentials::new(token),
        );
        Ok(c.get_status(pb::StatusRequest {})
            .await
            .doing(|| format!("asking {addr} for the run status"))?
            .into_inner())
    })
}

pub fn status_json(s: &pb::RunStatus) -> serde_json::Value {
    let c = s.curriculum.clone().unwrap_or_default();
    let r = s.recent_outcomes.unwrap_or_default();
    serde_json::json!({
        "run_id": s.run_id,
        "env_steps": s.transitions_inserted,
        "learner_updates": s.learner_updates,
        "replay_size": s.replay_size,
        "weights_version": s.weights_version,
        "env_steps_per_s": s.env_steps_per_s,
        "grad_steps_per_s": s.grad_steps_per_s,
        "samples_per_insert": s.samples_per_insert,
        "learning_rate": s.learning_rate,
        "curriculum": {"version": c.version, "level": c.level, "unlocked": c.unlocked_scenarios,
            "max_goal_distance": c.max_goal_distance, "ghost_probability": c.ghost_probability,
            "rolling_success": c.rolling_success, "highest_success": c.highest_success},
        "recent_outcomes": {"episodes": r.episodes, "goal": r.goal, "obstacle": r.obstacle, "wall": r.wall,
            "active_collision": r.active_collision, "passive_collision": r.passive_collision, "timeout": r.timeout,
            "mean_return": r.mean_return},
        "actors": s.actors.iter().map(|a| serde_json::json!({"actor_id": a.actor_id, "name": a.name, "alive": a.alive,
            "env_steps": a.env_steps, "env_steps_per_s": a.env_steps_per_s, "weights_version": a.weights_version,
            "policy_lag": a.policy_lag})).collect::<Vec<_>>(),
        "rejected_messages": s.rejected_messages,
        "rejected_by_reason": s.rejected_by_reason,
    })
}
