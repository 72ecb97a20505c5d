//! `legnav status`: a running training's status from its orchestrator, as text or JSON.

use std::path::PathBuf;

use anyhow::Result;

#[derive(clap::Args)]
pub struct Args {
    /// The orchestrator's (or the learner's, which embeds it) gRPC address [default:
    /// http://127.0.0.1:50051, or the address a `--run-dir` names].
    #[arg(long)]
    pub addr: Option<String>,
    /// A local run directory (`legnav train --run-dir`): its running orchestrator's address
    /// and its token, unless `--addr` or `--token-file` / $LEGNAV_TOKEN say otherwise.
    #[arg(long, value_name = "DIR")]
    pub run_dir: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
    /// File holding the run's token (else $LEGNAV_TOKEN, else the run directory's).
    #[arg(long, value_name = "FILE")]
    pub token_file: Option<PathBuf>,
    #[command(flatten)]
    pub tls: crate::args::TlsArgs,
}

pub fn run(args: Args) -> Result<()> {
    let Args { addr, run_dir, json, token_file, tls } = args;
    tls.apply()?;
    let mut token = legnav_transport::auth::load_token(token_file.as_deref())?;
    let addr = match (addr, &run_dir) {
        (Some(addr), _) => addr,
        (None, Some(dir)) => legnav_service::status_client::run_address(dir)?,
        (None, None) => "http://127.0.0.1:50051".into(),
    };
    if let (None, Some(dir)) = (&token, &run_dir) {
        token = legnav_service::supervisor::saved_run_token(&legnav_policy::run_dir::RunDir::new(dir))?;
    }
    print_status(&addr, json, token.as_deref())
}

fn print_status(addr: &str, json: bool, token: Option<&str>) -> Result<()> {
    let s = legnav_service::status_client::fetch_status(addr, token)?;
    if json {
        println!("{}", serde_json::to_string(&legnav_service::status_client::status_json(&s))?);
        return Ok(());
    }
    let c = s.curriculum.clone().unwrap_or_default();
    let r = s.recent_outcomes.unwrap_or_default();
    println!(
        "run {}  env steps {}  updates {}  weights v{}",
        s.run_id, s.transitions_inserted, s.learner_updates, s.weights_version
    );
    println!(
        "env steps/s {:.0}  gradient steps/s {:.2}  samples/insert {:.2}  replay {}  learning rate {}",
        s.env_steps_per_s, s.grad_steps_per_s, s.samples_per_insert, s.replay_size, s.learning_rate
    );
    println!(
        "curriculum v{}: level {} {:?}, goal ≤ {:.1} m, ghost {:.2}, rolling success {:.3} (highest {:.3})",
        c.version,
        c.level,
        c.unlocked_scenarios,
        c.max_goal_distance,
        c.ghost_probability,
        c.rolling_success,
        c.highest_success
    );
    println!(
        "last {} episodes: goal {:.3} obstacle {:.3} wall {:.3} active {:.3} passive {:.3} timeout {:.3}",
        r.episodes, r.goal, r.obstacle, r.wall, r.active_collision, r.passive_collision, r.timeout
    );
    for a in &s.actors {
        println!(
            "actor {:>3} {:<20} {} {:>6.1}s ago  env steps {:>8}  weights v{} (lag {})  {:.0}/s",
            a.actor_id,
            a.name,
            if a.alive { "alive" } else { "DEAD " },
            a.seconds_since_heartbeat,
            a.env_steps,
            a.weights_version,
            a.policy_lag,
            a.env_steps_per_s
        );
    }
    if s.rejected_messages > 0 {
        println!("rejected messages: {} {:?}", s.rejected_messages, s.rejected_by_reason);
    }
    Ok(())
}
