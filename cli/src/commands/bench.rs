//! `legnav bench …`: the benchmarks, each measured in its `bench_*.rs` and printed here.

use anyhow::Result;
use legnav_transport::TransportKind;

use crate::profile::{ConfigArgs, ScenarioArgs};

use super::bench_rl::{RlAlgo, RlBench, RlBenchAlgo, RlEnv, run_rl};
use super::bench_sim::{SimBench, run_sim};
use super::{bench_learner, bench_train, bench_transport};

#[derive(clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub what: BenchCommand,
}

#[derive(clap::Subcommand)]
pub enum BenchCommand {
    /// The data plane alone: chunk throughput and round trips, weight broadcast delays, for
    /// iceoryx2 shared memory and gRPC on loopback.
    Transport {
        #[arg(long, value_delimiter = ',', default_value = "shm,grpc")]
        transport: Vec<TransportKind>,
        /// Comma-separated numbers of actor threads pushing chunks.
        #[arg(long, value_delimiter = ',', default_value = "1,4")]
        clients: Vec<usize>,
        /// Comma-separated numbers of weight subscribers.
        #[arg(long, value_delimiter = ',', default_value = "1,4")]
        subscribers: Vec<usize>,
        /// Envs per chunk.
        #[arg(long, default_value_t = 64)]
        envs: usize,
        /// Steps per chunk.
        #[arg(long, default_value_t = 16)]
        steps: usize,
        /// Size of the weight blob in bytes.
        #[arg(long, default_value_t = 1_500_000)]
        weights_bytes: usize,
        /// Seconds per chunk measurement (the weights run publishes every 20 ms as long).
        #[arg(long, default_value_t = 3.0)]
        seconds: f64,
        #[arg(long)]
        json: bool,
    },
    /// Gradient steps/s of the learner and acting passes/s, on LegNav observations.
    Learner {
        #[arg(long, value_enum, default_value = "calf")]
        model: bench_learner::ModelKind,
        /// Comma-separated algorithms.
        #[arg(long, value_enum, value_delimiter = ',', default_value = "sac")]
        algo: Vec<RlAlgo>,
        /// Comma-separated training batch sizes.
        #[arg(long, value_delimiter = ',', default_value = "256")]
        batch: Vec<usize>,
        /// Comma-separated acting batch sizes (timed with and without the token cache).
        #[arg(long, value_delimiter = ',', default_value = "1,256")]
        act_batch: Vec<usize>,
        /// Time the gradient steps only, without the acting windows.
        #[arg(long, conflicts_with = "act_batch")]
        no_acting: bool,
        /// Seconds timed per measurement window.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
        /// Timed windows per measurement; the reported rate is their median (all are in `rounds`).
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
        rounds: u32,
        /// The learner's device: `flex`, or with the `tch` / `cuda` features `libtorch`, `cuda:N`.
        #[arg(long, default_value = "flex")]
        device: legnav_policy::device::ComputeDevice,
        #[command(flatten)]
        config: ConfigArgs,
        #[arg(long)]
        json: bool,
    },
    /// Train a learner from scratch on a small problem and evaluate it.
    Rl {
        #[arg(long, value_enum, default_value = "pendulum")]
        env: RlEnv,
        #[arg(long, value_enum, default_value = "sac")]
        algo: RlBenchAlgo,
        /// Env steps of training (PPO rounds up to whole rollouts).
        #[arg(long, default_value_t = 20_000)]
        steps: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Deterministic evaluation episodes after training.
        #[arg(long, default_value_t = 30)]
        episodes: usize,
        /// TQC's critics (25 atoms each, 2 dropped per critic): 5 as in the TQC paper and the
        /// public code, 2 as sb3-contrib's default and the RL Zoo's published Pendulum figure.
        #[arg(long, default_value_t = 5)]
        critics: usize,
        #[arg(long)]
        json: bool,
    },
    /// End-to-end env-steps/s of `legnav train` (learner + N actor processes) against the
    /// single-process loop with the same preset, env count and samples-per-insert ratio.
    Train {
        #[arg(long, default_value = "smoke")]
        preset: String,
        /// Comma-separated actor counts (each compared with a single process of as many envs).
        #[arg(long, value_delimiter = ',', default_value = "1,2")]
        actors: Vec<usize>,
        /// Comma-separated data planes to time the service with.
        #[arg(long, value_delimiter = ',', default_value = "shm,grpc")]
        transport: Vec<TransportKind>,
        /// Seconds timed per run, after its warm-up.
        #[arg(long, default_value_t = 30.0)]
        seconds: f64,
        #[arg(long)]
        json: bool,
    },
    /// Env-steps/s of the batched simulator with random actions.
    Sim {
        #[command(flatten)]
        config: ConfigArgs,
        /// Comma-separated batch sizes.
        #[arg(long, value_delimiter = ',', default_value = "1,64,1024,4096")]
        envs: Vec<usize>,
        #[command(flatten)]
        scenario: ScenarioArgs,
        /// Seconds timed per batch size.
        #[arg(long, default_value_t = 3.0)]
        seconds: f64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
    },
}

pub fn run(args: Args) -> Result<()> {
    match args.what {
        BenchCommand::Rl { env, algo, steps, seed, episodes, critics, json } => {
            print(&run_rl(env, algo, steps, seed, episodes, critics)?, json, rl_lines)
        }
        BenchCommand::Learner {
            model,
            algo,
            batch,
            act_batch,
            no_acting,
            seconds,
            rounds,
            device,
            config,
            json,
        } => {
            let report = bench_learner::bench(
                model,
                &algo,
                &batch,
                if no_acting { &[] } else { &act_batch },
                bench_learner::Windows { seconds, rounds: rounds as usize },
                device,
                &config.load()?,
            )?;
            print(&report, json, learner_lines)
        }
        BenchCommand::Transport {
            transport,
            clients,
            subscribers,
            envs,
            steps,
            weights_bytes,
            seconds,
            json,
        } => {
            let options = bench_transport::TransportBenchOptions {
                transports: transport,
                clients,
                subscribers,
                envs,
                steps,
                weights_bytes,
                seconds,
            };
            print(&bench_transport::run(&options)?, json, transport_lines)
        }
        BenchCommand::Train { preset, actors, transport, seconds, json } => {
            let preset = legnav_service::preset::TrainPreset::load(Some(&preset), None)?;
            print(&bench_train::run(preset, &actors, &transport, seconds)?, json, train_lines)
        }
        BenchCommand::Sim { config, envs, scenario, seconds, seed, json } => {
            print(&run_sim(&config.load()?, &scenario, &envs, seconds, seed)?, json, sim_lines)
        }
    }
}

/// A report as one JSON object, or as the lines `text` prints.
fn print<R: serde::Serialize>(report: &R, json: bool, text: fn(&R)) -> Result<()> {
    if json {
        println!("{}", serde_json::to_string(report)?);
    } else {
        text(report);
    }
    Ok(())
}

fn rl_lines(r: &RlBench) {
    let critics = r.critics.map_or_else(String::new, |n| format!(" ({n} critics)"));
    println!(
        "{}{critics} {} steps {} seed {}: mean return {:.1} ± {:.1} over {} episodes, {:.0} env-steps/s",
        r.algo, r.env, r.steps, r.seed, r.mean_return, r.std_return, r.episodes, r.env_steps_per_s
    );
}

fn learner_lines(r: &bench_learner::LearnerBench) {
    println!("backend {} threads {}", r.backend, r.threads);
    for x in &r.results {
        match x {
            bench_learner::LearnerResult::Update { algo, model, batch, grad_steps_per_s, phases, .. } => {
                println!("{model} {algo} batch {batch:>4}: {grad_steps_per_s:>8.2} gradient steps/s");
                let parts: Vec<String> = phases
                    .parts()
                    .iter()
                    .map(|(name, share)| format!("{name} {:.1} %", 100.0 * share))
                    .collect();
                println!("    {}", parts.join(", "));
            }
            bench_learner::LearnerResult::Act { act_batch, token_cache, obs_per_s, .. } => println!(
                "act batch {act_batch:>4} token cache {token_cache:<5}: {obs_per_s:>10.0} observations/s"
            ),
        }
    }
}

fn transport_lines(r: &bench_transport::TransportBench) {
    use bench_transport::TransportResult as R;
    for x in &r.results {
        match x {
            R::Chunks { transport, clients, chunk_bytes, chunks_per_s, mb_per_s, p50_ms, p99_ms, .. } => {
                println!(
                    "{transport:>4} chunks  {clients} clients  {:.2} MB each: {chunks_per_s:>8.1} chunks/s {mb_per_s:>8.1} MB/s  round trip p50 {p50_ms:.2} ms p99 {p99_ms:.2} ms",
                    *chunk_bytes as f64 / 1e6
                );
            }
            R::Weights { transport, subscribers, blob_bytes, versions, p50_ms, p99_ms, .. } => {
                println!(
                    "{transport:>4} weights {subscribers} subscribers {:.2} MB × {versions}: delay p50 {p50_ms:.2} ms p99 {p99_ms:.2} ms",
                    *blob_bytes as f64 / 1e6
                );
            }
        }
    }
}

fn train_lines(r: &bench_train::TrainBench) {
    println!("preset {} threads {}", r.preset, r.threads);
    for x in &r.results {
        println!(
            "{:>14} {:>4} actors {} envs {:>3}: {:>7.0} env-steps/s {:>6.2} gradient steps/s{}",
            x.mode,
            x.transport.unwrap_or(""),
            x.actors,
            x.envs,
            x.env_steps_per_s,
            x.grad_steps_per_s,
            x.overhead.map_or(String::new(), |o| format!("  overhead {:+.1} %", 100.0 * o))
        );
    }
}

fn sim_lines(report: &SimBench) {
    println!("profile {} scenario {}", report.profile, report.scenario);
    println!("{:>8} {:>8} {:>16}", "envs", "threads", "env-steps/s");
    for r in &report.results {
        println!("{:>8} {:>8} {:>16.0}", r.envs, r.threads, r.env_steps_per_s);
    }
}
