//! `legnav eval`: policies and planners over an evaluation suite, into the paper's table and
//! dashboard.

use crate::profile::ConfigArgs;

use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use legnav_control::{ControllerKind, ControllerSpec};
use legnav_eval::report::snapshots::{self, Reference, SnapshotPoint};
use legnav_eval::report::{self, dashboard};
use legnav_eval::runner::{self, ControllerRun, Suite, SuiteKind};
use legnav_policy::policy_file::read_policy_header;
use legnav_policy::run_dir::RunDir;
use legnav_sim::SimConfig;
use serde_json::json;

pub struct EvalOptions {
    pub cfg: SimConfig,
    pub policies: Vec<String>,
    pub suite: SuiteKind,
    pub scenarios: Vec<String>,
    pub vmax: Vec<f32>,
    pub episodes: usize,
    pub seed: u64,
    pub first_waypoint: bool,
    pub scenario_files: Vec<PathBuf>,
    pub batch: usize,
    /// A run directory whose kept policy snapshots are evaluated too, into a curve.
    pub snapshots: Option<PathBuf>,
    pub out: PathBuf,
}

/// What `legnav eval` wrote.
pub struct EvalOutput {
    pub runs: Vec<ControllerRun>,
    pub files: Vec<PathBuf>,
}

pub fn evaluate(opts: &EvalOptions) -> Result<EvalOutput> {
    if opts.policies.is_empty() && opts.snapshots.is_none() {
        bail!(
            "give at least one --policy (zero, straight, dwa, mppi, or a policy file) or --snapshots RUN_DIR"
        );
    }
    let mut specs = opts.policies.iter().map(|p| ControllerSpec::parse(p)).collect::<Result<Vec<_>, _>>()?;
    let kept = opts.snapshots.as_deref().map(|dir| snapshot_specs(dir, &mut specs)).transpose()?;
    let mut labels = std::collections::HashSet::new();
    if let Some(dup) = specs.iter().find(|s| !labels.insert(s.label.clone())) {
        bail!("two policies are labelled {:?}; name them with LABEL=SPEC", dup.label);
    }
    // Build every controller once before running anything, so a bad policy file fails at once.
    for s in &specs {
        s.build(&opts.cfg).with_context(|| format!("policy {:?}", s.label))?;
    }
    let mut suite = Suite::new(opts.suite, &opts.scenarios, &opts.vmax, opts.episodes, opts.seed)?;
    suite.first_waypoint_only = opts.first_waypoint;
    suite.scenario_files = opts.scenario_files.clone();
    suite.batch = opts.batch.max(1);
    std::fs::create_dir_all(&opts.out).with_context(|| format!("creating {}", opts.out.display()))?;
    write_resolved(&opts.out, &suite, &opts.cfg, &specs)?;

    let total = suite.total_episodes() * specs.len();
    let bar = crate::progress::bar(total as u64, "episodes");
    let mut runs = Vec::new();
    for (k, spec) in specs.iter().enumerate() {
        bar.set_message(spec.label.clone());
        let done_before = k * suite.total_episodes();
        let run =
            runner::run(&suite, &opts.cfg, spec, &|done, _| bar.set_position((done_before + done) as u64))
                .with_context(|| format!("evaluating {:?}", spec.label))?;
        tracing::info!(
            policy = %run.label,
            episodes = run.records.len(),
            seconds = run.seconds,
            episodes_per_s = run.episodes_per_s(),
            "evaluated"
        );
        runs.push(run);
    }
    bar.finish_and_clear();
    let mut files = write_outputs(&opts.out, &suite, &runs)?;
    if let Some(kept) = &kept {
        files.extend(write_curve(&opts.out, &suite, kept, &runs)?);
    }
    Ok(EvalOutput { runs, files })
}

/// A run's snapshots as evaluated controllers, and the paper's row for their kind of policy.
struct KeptSnapshots {
    run_dir: PathBuf,
    points: Vec<SnapshotPoint>,
    reference: Option<Reference>,
}

/// Adds a controller per snapshot the run at `dir` kept, labelled `RUN@UPDATES`.
fn snapshot_specs(dir: &Path, specs: &mut Vec<ControllerSpec>) -> Result<KeptSnapshots> {
    let run = RunDir::new(dir);
    let kept = run.list_snapshots().with_context(|| format!("listing {}", run.snapshots().display()))?;
    let Some(newest) = kept.last() else {
        bail!(
            "{} holds no policy snapshots: a run keeps them when its preset sets `keep_policy_snapshots = true` \
             under [run], or `legnav train` is given --keep-policy-snapshots",
            run.snapshots().display()
        );
    };
    let bytes = std::fs::read(&newest.path).with_context(|| format!("reading {}", newest.path.display()))?;
    let header = read_policy_header(&bytes, &newest.path.display().to_string())?;
    let reference = snapshots::paper_row(header.model.name(), &header.algo);
    let id = run.run_id();
    let points = kept
        .into_iter()
        .map(|s| {
            let label = format!("{id}@{}", s.updates);
            specs.push(ControllerSpec { label: label.clone(), kind: ControllerKind::Learned(s.path) });
            SnapshotPoint { label, updates: s.updates, env_steps: s.env_steps }
        })
        .collect();
    Ok(KeptSnapshots { run_dir: dir.to_path_buf(), points, reference })
}

/// `snapshots.md`, `.csv` and `.png`: the snapshots' scores against env steps.
fn write_curve(
    out: &Path,
    suite: &Suite,
    kept: &KeptSnapshots,
    runs: &[ControllerRun],
) -> Result<Vec<PathBuf>> {
    let rows = snapshots::curve_rows(&kept.points, runs);
    let protocol = if suite.first_waypoint_only { "first waypoint only" } else { "full waypoint chains" };
    let caption = format!(
        "Policy snapshots of {}: {} episodes per cell, seed {}, {protocol}.",
        kept.run_dir.display(),
        suite.episodes_per_cell,
        suite.seed
    );
    // The paper's row (Table 3) for the run's kind of policy is the bar for the table suite.
    let reference = if suite.kind == SuiteKind::Table { kept.reference.as_ref() } else { None };
    let mut files = Vec::new();
    for (name, text) in [
        ("snapshots.md", snapshots::curve_markdown(&rows, &caption)),
        ("snapshots.csv", snapshots::curve_csv(&rows)),
    ] {
        let path = out.join(name);
        write(&path, text.as_bytes())?;
        files.push(path);
    }
    let path = out.join("snapshots.png");
    snapshots::write_curve_png(&rows, reference, &caption, &path)?;
    files.push(path);
    Ok(files)
}

/// The suite, the simulator configuration and every controller's parameters.
fn write_resolved(out: &Path, suite: &Suite, cfg: &SimConfig, specs: &[ControllerSpec]) -> Result<()> {
    let resolved = json!({
        "suite": suite,
        "controllers": specs.iter().map(|s| json!({"label": s.label, "type": s.family(), "spec": s.describe()})).collect::<Vec<_>>(),
        "legnav_version": env!("CARGO_PKG_VERSION"),
    });
    write(&out.join("eval-config.json"), &serde_json::to_vec_pretty(&resolved)?)?;
    write(&out.join("sim-config.toml"), cfg.to_toml_string().as_bytes())
}

fn write(path: &Path, bytes: &[u8]) -> Result<()> {
    std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
}

fn write_outputs(out: &Path, suite: &Suite, runs: &[ControllerRun]) -> Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    let path = out.join("episodes.jsonl");
    let mut w =
        BufWriter::new(std::fs::File::create(&path).with_context(|| format!("creating {}", path.display()))?);
    for rec in runs.iter().flat_map(|r| &r.records) {
        serde_json::to_writer(&mut w, rec)?;
        w.write_all(b"\n")?;
    }
    w.flush().with_context(|| format!("writing {}", path.display()))?;
    files.push(path);

    let records: Vec<_> = runs.iter().flat_map(|r| r.records.iter().cloned()).collect();
    let rows = report::rows(runs);
    let per_scenario = report::grouped(&records, |r| r.scenario.clone());
    let caption = match suite.kind {
        SuiteKind::Table => format!(
            "Test scenarios, v_max ~ U[0.2, 2.0] m/s, humans reacting, {} episodes per scenario, seed {}{}.",
            suite.episodes_per_cell,
            suite.seed,
            if suite.first_waypoint_only { ", first waypoint only" } else { ", full waypoint chains" }
        ),
        _ => format!(
            "{} cells ({} episodes each), humans reacting, seed {}.",
            suite.cells.len(),
            suite.episodes_per_cell,
            suite.seed
        ),
    };
    let by_vmax_band = report::vmax_bands::bands(&records);
    let table =
        report::markdown(&rows, &per_scenario, &caption) + &report::vmax_bands::markdown(&by_vmax_band);
    for (name, text) in [
        ("table.md", table),
        ("table.csv", report::csv(&rows)),
        (
            "table.json",
            serde_json::to_string_pretty(&json!({
                "caption": caption,
                "rows": rows,
                "per_scenario": per_scenario,
                "by_vmax_band": by_vmax_band,
            }))?,
        ),
        ("throughput.json", serde_json::to_string_pretty(&report::throughput(runs))?),
    ] {
        let path = out.join(name);
        write(&path, text.as_bytes())?;
        files.push(path);
    }
    if suite.kind == SuiteKind::Dashboard {
        let path = out.join("dashboard.png");
        dashboard::write_dashboard(&records, &path)?;
        files.push(path);
        for run in runs {
            let path = out.join(format!("vmax-study-{}.png", file_safe(&run.label)));
            dashboard::write_vmax_study(&records, &run.label, &path)?;
            files.push(path);
        }
    }
    Ok(files)
}

fn file_safe(label: &str) -> String {
    label.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' }).collect()
}

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum SuiteArg {
    Table,
    Dashboard,
    Custom,
}

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// `zero`, `straight`, `dwa[:FILE.toml]`, `mppi[:FILE.toml]`, a policy file or a run directory; `LABEL=SPEC`
    /// names the row. Give it once per method.
    #[arg(long = "policy", required_unless_present = "snapshots")]
    pub policies: Vec<String>,
    /// A training run directory: evaluate every policy snapshot it kept (`RUN_DIR/snapshots/`,
    /// see `keep_policy_snapshots`) beside the `--policy` rows, and write the run's test-suite
    /// curve (`snapshots.md`, `.csv`, `.png`: SR and ACR against env steps).
    #[arg(long, value_name = "RUN_DIR")]
    pub snapshots: Option<PathBuf>,
    #[arg(long, value_enum, default_value = "table")]
    pub suite: SuiteArg,
    /// Episodes per cell (per scenario for the table, per scenario and v_max for the dashboard).
    #[arg(long, default_value_t = 32)]
    pub episodes: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Scenarios (default: the six test scenarios).
    #[arg(long, value_delimiter = ',')]
    pub scenarios: Vec<String>,
    /// Fixed v_max values for `--suite custom` (default: U[0.2, 2.0] per episode).
    #[arg(long, value_delimiter = ',')]
    pub vmax: Vec<f32>,
    /// Evaluate only the first waypoint of multi-waypoint scenarios (the public code's table).
    #[arg(long)]
    pub first_waypoint: bool,
    /// Extra scenario files (TOML) to evaluate on.
    #[arg(long, value_name = "FILE")]
    pub scenario_file: Vec<PathBuf>,
    /// Environments stepped together.
    #[arg(long, default_value_t = 64)]
    pub batch: usize,
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
}

pub fn run(args: Args) -> Result<()> {
    let Args {
        config,
        policies,
        suite,
        episodes,
        seed,
        scenarios,
        vmax,
        first_waypoint,
        scenario_file,
        batch,
        snapshots,
        out,
    } = args;
    let suite = match suite {
        SuiteArg::Table => legnav_eval::SuiteKind::Table,
        SuiteArg::Dashboard => legnav_eval::SuiteKind::Dashboard,
        SuiteArg::Custom => legnav_eval::SuiteKind::Custom,
    };
    let result = evaluate(&EvalOptions {
        cfg: config.load()?,
        policies,
        suite,
        scenarios,
        vmax,
        episodes,
        seed,
        first_waypoint,
        scenario_files: scenario_file,
        batch,
        snapshots,
        out,
    })?;
    for f in &result.files {
        println!("{}", f.display());
    }
    Ok(())
}
