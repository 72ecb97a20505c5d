//! `legnav render`: an episode (live, replayed from a `legnav step` trace, or re-run from an
//! evaluation's records with its controller) as a GIF, one PNG frame, or a PNG sequence.

use crate::profile::ConfigArgs;

use std::io::{BufRead, BufReader, BufWriter};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use legnav_control::ControllerSpec;
use legnav_eval::runner::{EpisodeRecord, Suite};
use legnav_render::{GifWriter, PedestrianView, Renderer, Snapshot, reward_terms};
use legnav_sim::geometry::{Circle, OrientedBox, Segment, Vec2};
use legnav_sim::lidar::RayCorruption;
use legnav_sim::reward::RewardParts;
use legnav_sim::{Env, SimConfig};
use serde_json::Value;

use super::step::{ActionMode, ActionSampler};
use crate::profile::ScenarioArgs;

pub struct RenderOptions {
    pub cfg: SimConfig,
    pub scenarios: ScenarioArgs,
    pub seed: u64,
    pub policy: ActionMode,
    pub steps: u64,
    pub max_goal_distance: f32,
    pub trace: Option<PathBuf>,
    pub eval: Option<EvalEpisode>,
    pub out: Option<PathBuf>,
    pub frames: Option<PathBuf>,
    pub width: u32,
    pub height: u32,
    pub bodies: bool,
}

/// One episode of a `legnav eval` output directory.
pub struct EvalEpisode {
    pub dir: PathBuf,
    /// The controller's label (default: the first of the evaluation).
    pub controller: Option<String>,
    pub cell: usize,
    pub episode: u64,
}

/// Where frames go.
enum Sink {
    Gif(GifWriter<BufWriter<std::fs::File>>),
    Png(PathBuf),
}

struct Output {
    sinks: Vec<Sink>,
    frames_dir: Option<PathBuf>,
    count: usize,
}

impl Output {
    fn new(opts: &RenderOptions) -> Result<Self> {
        let mut sinks = Vec::new();
        if let Some(out) = &opts.out {
            match out.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase).as_deref() {
                Some("gif") => {
                    let file =
                        std::fs::File::create(out).with_context(|| format!("creating {}", out.display()))?;
                    sinks.push(Sink::Gif(GifWriter::new(BufWriter::new(file), opts.width, opts.height)?));
                }
                Some("png") => sinks.push(Sink::Png(out.clone())),
                _ => bail!("--out {}: use a .gif (animation) or .png (one frame) file name", out.display()),
            }
        }
        if let Some(dir) = &opts.frames {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        if sinks.is_empty() && opts.frames.is_none() {
            bail!("nothing to write: give --out FILE.gif|FILE.png and/or --frames DIR");
        }
        Ok(Self { sinks, frames_dir: opts.frames.clone(), count: 0 })
    }

    fn add(&mut self, r: &Renderer, delay_cs: u16) -> Result<()> {
        for sink in &mut self.sinks {
            if let Sink::Gif(g) = sink {
                g.add(r.pixmap(), delay_cs)?;
            }
        }
        if let Some(dir) = &self.frames_dir {
            let path = dir.join(format!("frame_{:05}.png", self.count));
            std::fs::write(&path, r.png()?).with_context(|| format!("writing {}", path.display()))?;
        }
        self.count += 1;
        Ok(())
    }

    /// A `.png` output gets the last frame.
    fn finish(self, r: &Renderer) -> Result<usize> {
        for sink in &self.sinks {
            if let Sink::Png(path) = sink {
                std::fs::write(path, r.png()?).with_context(|| format!("writing {}", path.display()))?;
            }
        }
        Ok(self.count)
    }
}

pub fn render(opts: &RenderOptions) -> Result<()> {
    let start = Instant::now();
    let mut renderer = Renderer::new(opts.width, opts.height)?;
    let mut out = Output::new(opts)?;
    let delay = ((opts.cfg.dt * 100.0).round() as u16).max(2);
    match (&opts.trace, &opts.eval) {
        (Some(_), Some(_)) => bail!("give either --trace or --eval, not both"),
        (Some(trace), None) => replay(trace, opts, &mut renderer, &mut out, delay)?,
        (None, Some(pick)) => evaluated(pick, opts, &mut renderer, &mut out)?,
        (None, None) => live(opts, &mut renderer, &mut out, delay)?,
    }
    let frames = out.finish(&renderer)?;
    tracing::info!(frames, seconds = start.elapsed().as_secs_f64(), "rendered");
    Ok(())
}

fn live(opts: &RenderOptions, renderer: &mut Renderer, out: &mut Output, delay: u16) -> Result<()> {
    let (model, scenario) = opts.scenarios.model(opts.cfg.clone())?;
    let settings = model.settings_for(&[scenario.as_str()], opts.max_goal_distance)?;
    let mut env = Env::new(model.clone(), opts.seed, 0);
    let mut obs = vec![0.0; model.cfg.observation_len()];
    env.reset(&settings, &mut obs)?;
    let mut policy = ActionSampler::new(opts.policy, opts.seed, 0);
    let mut totals = RewardParts::default();
    let draw = |env: &Env, totals: &RewardParts, renderer: &mut Renderer, out: &mut Output| -> Result<()> {
        let mut snap = Snapshot::from_env(env, totals);
        snap.show_bodies = opts.bodies;
        renderer.draw(&snap);
        out.add(renderer, delay)
    };
    draw(&env, &totals, renderer, out)?;
    for _ in 0..opts.steps {
        let a = policy.sample(env.robot().v_max, model.cfg.robot.omega_max);
        let info = *env.step(a, &mut obs);
        totals.accumulate(&info.reward);
        draw(&env, &totals, renderer, out)?;
        if info.outcome.is_some() {
            env.reset(&settings, &mut obs)?;
            totals = RewardParts::default();
        }
    }
    Ok(())
}

/// Re-runs one evaluated episode with its controller, from the evaluation's resolved suite,
/// simulator config and controller description, and checks it against its JSONL record.
fn evaluated(
    pick: &EvalEpisode,
    opts: &RenderOptions,
    renderer: &mut Renderer,
    out: &mut Output,
) -> Result<()> {
    let read = |name: &str| -> Result<String> {
        let path = pick.dir.join(name);
        std::fs::read_to_string(&path)
            .with_context(|| format!("reading {} (an `legnav eval` --out directory?)", path.display()))
    };
    let resolved: Value = serde_json::from_str(&read("eval-config.json")?).context("eval-config.json")?;
    let suite: Suite =
        serde_json::from_value(resolved["suite"].clone()).context("eval-config.json: \"suite\"")?;
    let cfg = SimConfig::from_toml_str(&read("sim-config.toml")?).context("sim-config.toml")?;
    let controllers =
        resolved["controllers"].as_array().context("eval-config.json: no \"controllers\" list")?;
    let entry = match &pick.controller {
        Some(label) => {
            controllers.iter().find(|c| c["label"].as_str() == Some(label.as_str())).with_context(|| {
                let known: Vec<&str> = controllers.iter().filter_map(|c| c["label"].as_str()).collect();
                format!("no controller {label:?} in this evaluation (it has {known:?})")
            })?
        }
        None => controllers.first().context("the evaluation lists no controller")?,
    };
    let label = entry["label"].as_str().context("controller without a \"label\"")?;
    let spec = ControllerSpec::from_description(label, &entry["spec"])?;
    let delay = ((cfg.dt * 100.0).round() as u16).max(2);
    let mut totals = RewardParts::default();
    let mut first = true;
    let mut failure = None;
    let mut watch = |env: &Env| {
        if failure.is_some() {
            return;
        }
        if !first {
            totals.accumulate(&env.info().reward);
        }
        first = false;
        let mut snap = Snapshot::from_env(env, &totals);
        snap.show_bodies = opts.bodies;
        renderer.draw(&snap);
        failure = out.add(renderer, delay).err();
    };
    let (metrics, v_max) =
        legnav_eval::runner::replay(&suite, &cfg, &spec, pick.cell, pick.episode, &mut watch)?;
    if let Some(e) = failure {
        return Err(e);
    }
    let recorded = read("episodes.jsonl")?
        .lines()
        .filter_map(|l| serde_json::from_str::<EpisodeRecord>(l).ok())
        .find(|r| r.controller == label && r.cell == pick.cell && r.episode == pick.episode);
    match recorded {
        Some(r) if r.metrics == metrics && r.v_max == v_max => {
            tracing::info!(controller = label, outcome = ?metrics.outcome, steps = metrics.steps, "replayed; matches episodes.jsonl")
        }
        Some(r) => bail!(
            "the replay differs from episodes.jsonl ({:?} after {} steps recorded, {:?} after {} replayed): \
             the policy file, a scenario file or the code changed since the evaluation",
            r.metrics.outcome,
            r.metrics.steps,
            metrics.outcome,
            metrics.steps
        ),
        None => {
            tracing::warn!(controller = label, "episodes.jsonl has no record of this episode to compare with")
        }
    }
    Ok(())
}

/// The fields of a trace record the renderer needs, read without trusting the file.
fn num(v: &Value, key: &str) -> Result<f32> {
    v[key].as_f64().map(|x| x as f32).with_context(|| format!("missing number {key:?}"))
}

fn floats<const N: usize>(v: &Value, what: &str) -> Result<Vec<[f32; N]>> {
    let arr = v.as_array().with_context(|| format!("{what} is not a list"))?;
    arr.iter()
        .map(|item| {
            let a = item
                .as_array()
                .filter(|a| a.len() == N)
                .with_context(|| format!("{what}: each entry needs {N} numbers"))?;
            let mut out = [0.0; N];
            for (o, x) in out.iter_mut().zip(a) {
                *o = x.as_f64().with_context(|| format!("{what}: not a number"))? as f32;
            }
            Ok(out)
        })
        .collect()
}

struct Layout {
    room: (f32, f32),
    segments: Vec<Segment>,
    circles: Vec<Circle>,
    boxes: Vec<OrientedBox>,
    range: f32,
    dt: f32,
    robot_radius: f32,
    body_radius: f32,
    leg_radius: f32,
    shoe: (f32, f32),
}

/// `[a, b]` as two numbers.
fn pair(v: &Value, what: &str) -> Result<[f32; 2]> {
    match v.as_array().map(Vec::as_slice) {
        Some([a, b]) => Ok([
            a.as_f64().with_context(|| format!("{what}: not a number"))? as f32,
            b.as_f64().with_context(|| format!("{what}: not a number"))? as f32,
        ]),
        _ => bail!("{what} must be a pair of numbers"),
    }
}

fn layout(v: &Value) -> Result<Layout> {
    let shoe = pair(&v["shoe_size"], "shoe_size")?;
    Ok(Layout {
        room: (num(v, "width")?, num(v, "height")?),
        segments: floats::<4>(&v["walls"], "walls")?
            .iter()
            .map(|w| Segment::new(Vec2::new(w[0], w[1]), Vec2::new(w[2], w[3])))
            .collect(),
        circles: floats::<3>(&v["circles"], "circles")?
            .iter()
            .map(|c| Circle::new(Vec2::new(c[0], c[1]), c[2]))
            .collect(),
        boxes: floats::<5>(&v["boxes"], "boxes")?
            .iter()
            .map(|b| OrientedBox::new(Vec2::new(b[0], b[1]), Vec2::new(b[2], b[3]), b[4]))
            .collect(),
        range: num(v, "range")?,
        dt: num(v, "dt")?,
        robot_radius: num(v, "robot_radius")?,
        body_radius: num(v, "body_radius")?,
        leg_radius: num(v, "leg_radius")?,
        shoe: (shoe[0], shoe[1]),
    })
}

/// The frame of one trace record; `waypoints` is the chain still ahead (the goal first).
fn snapshot(
    rec: &Value,
    l: &Layout,
    waypoints: &[Vec2],
    totals: &[(String, f32)],
    bodies: bool,
) -> Result<Snapshot> {
    let robot = &rec["robot"];
    let goal = &rec["goal"];
    let waypoints = if waypoints.is_empty() {
        vec![Vec2::new(num(goal, "x")?, num(goal, "y")?)]
    } else {
        waypoints.to_vec()
    };
    let ranges: Vec<f32> = rec["ranges"]
        .as_array()
        .context("missing \"ranges\"")?
        .iter()
        .map(|x| x.as_f64().map(|v| v as f32).context("\"ranges\" must be numbers"))
        .collect::<Result<_>>()?;
    let mut marks = vec![RayCorruption::None; ranges.len()];
    for i in rec["salt_pepper_rays"].as_array().into_iter().flatten() {
        let i = i.as_u64().context("\"salt_pepper_rays\" must be ray indices")? as usize;
        if let Some(m) = marks.get_mut(i) {
            *m = if ranges[i] > 0.0 { RayCorruption::Max } else { RayCorruption::Zero };
        }
    }
    let mut pedestrians = Vec::new();
    for p in rec["peds"].as_array().context("missing \"peds\"")? {
        let feet = p["feet"].as_array().filter(|f| f.len() == 2).context("each pedestrian needs two feet")?;
        let foot = |k: usize| -> Result<(OrientedBox, Circle)> {
            let f = &feet[k];
            let shoe = pair(&f["shoe"], "shoe")?;
            Ok((
                OrientedBox::new(
                    Vec2::new(shoe[0], shoe[1]),
                    Vec2::new(0.5 * l.shoe.0, 0.5 * l.shoe.1),
                    num(f, "heading")?,
                ),
                Circle::new(Vec2::new(num(f, "x")?, num(f, "y")?), l.leg_radius),
            ))
        };
        let (s0, l0) = foot(0)?;
        let (s1, l1) = foot(1)?;
        pedestrians.push(PedestrianView {
            id: p["id"].as_u64().context("pedestrian \"id\"")? as u32,
            body: Circle::new(Vec2::new(num(p, "x")?, num(p, "y")?), l.body_radius),
            heading: num(p, "heading")?,
            shoes: [s0, s1],
            legs: [l0, l1],
        });
    }
    Ok(Snapshot {
        room: l.room,
        segments: l.segments.clone(),
        circles: l.circles.clone(),
        boxes: l.boxes.clone(),
        robot: Circle::new(Vec2::new(num(robot, "x")?, num(robot, "y")?), l.robot_radius),
        robot_theta: num(robot, "theta")?,
        v: num(robot, "v")?,
        omega: num(robot, "omega")?,
        v_max: num(robot, "v_max")?,
        waypoints,
        ranges,
        marks,
        range: l.range,
        pedestrians,
        show_bodies: bodies,
        scenario: rec["scenario"].as_str().unwrap_or("trace").to_string(),
        episode: rec["episode"].as_u64().unwrap_or(0),
        step: rec["episode_step"].as_u64().unwrap_or(0) as u32,
        dt: l.dt,
        goal_distance: num(rec, "goal_distance")?,
        closest_gap: rec["min_shoe_gap"].as_f64().map(|x| x as f32),
        ghost: rec["ghost"].as_bool().unwrap_or(false),
        reward_totals: totals.to_vec(),
        outcome: rec["outcome"].as_str().map(str::to_string),
    })
}

fn replay(
    trace: &Path,
    opts: &RenderOptions,
    renderer: &mut Renderer,
    out: &mut Output,
    delay: u16,
) -> Result<()> {
    let file = std::fs::File::open(trace).with_context(|| format!("opening trace {}", trace.display()))?;
    let mut layout_now: Option<Layout> = None;
    let mut totals: Vec<(String, f32)> = Vec::new();
    let mut waypoints: Vec<Vec2> = Vec::new();
    for (n, line) in BufReader::new(file).lines().enumerate() {
        let line = line.with_context(|| format!("reading {}", trace.display()))?;
        if line.trim().is_empty() {
            continue;
        }
        let ctx = || format!("{} line {}", trace.display(), n + 1);
        let rec: Value = serde_json::from_str(&line).with_context(ctx)?;
        if rec.get("layout").is_some() {
            layout_now = Some(layout(&rec["layout"]).with_context(ctx)?);
            waypoints = floats::<2>(&rec["layout"]["waypoints"], "waypoints")
                .with_context(ctx)?
                .iter()
                .map(|w| Vec2::new(w[0], w[1]))
                .collect();
            totals =
                reward_terms(&RewardParts::default()).iter().map(|(k, _)| (k.to_string(), 0.0)).collect();
            totals.push(("total".into(), 0.0));
        } else {
            for (name, sum) in totals.iter_mut() {
                *sum += rec["reward"][name.as_str()].as_f64().unwrap_or(0.0) as f32;
            }
            // Waypoints reached drop off the front of the chain.
            if rec["events"].as_array().is_some_and(|e| e.iter().any(|x| x == "waypoint"))
                && !waypoints.is_empty()
            {
                waypoints.remove(0);
            }
        }
        let l =
            layout_now.as_ref().with_context(|| format!("{}: the first record has no \"layout\"", ctx()))?;
        let snap = snapshot(&rec, l, &waypoints, &totals, opts.bodies).with_context(ctx)?;
        renderer.draw(&snap);
        out.add(renderer, delay)?;
    }
    Ok(())
}

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub config: ConfigArgs,
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// The robot's policy (trained checkpoints come with the learner).
    #[arg(long, value_enum, default_value = "random")]
    pub policy: crate::commands::step::ActionMode,
    #[arg(long, default_value_t = 200)]
    pub steps: u64,
    #[arg(long, default_value_t = 9.0)]
    pub max_goal_distance: f32,
    /// Replay this trace instead of simulating.
    #[arg(long, value_name = "FILE")]
    pub trace: Option<PathBuf>,
    /// Re-run an evaluated episode from this `legnav eval --out` directory, with its
    /// controller (pick it with --controller, --cell and --episode as in episodes.jsonl).
    #[arg(long, value_name = "DIR", conflicts_with = "trace")]
    pub eval: Option<PathBuf>,
    /// With --eval: the controller's label (default: the first evaluated).
    #[arg(long, requires = "eval")]
    pub controller: Option<String>,
    /// With --eval: the cell (`cell` in episodes.jsonl).
    #[arg(long, default_value_t = 0, requires = "eval")]
    pub cell: usize,
    /// With --eval: the episode within the cell (`episode` in episodes.jsonl).
    #[arg(long, default_value_t = 0, requires = "eval")]
    pub episode: u64,
    /// `.gif` for the animation, `.png` for the last frame.
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
    /// Also write every frame as DIR/frame_NNNNN.png.
    #[arg(long, value_name = "DIR")]
    pub frames: Option<PathBuf>,
    #[arg(long, default_value_t = 720)]
    pub width: u32,
    #[arg(long, default_value_t = 480)]
    pub height: u32,
    /// Hide the pedestrians' body rings and headings.
    #[arg(long)]
    pub no_bodies: bool,
}

pub fn run(args: Args) -> Result<()> {
    let Args {
        config,
        scenario,
        seed,
        policy,
        steps,
        max_goal_distance,
        trace,
        eval,
        controller,
        cell,
        episode,
        out,
        frames,
        width,
        height,
        no_bodies,
    } = args;
    render(&RenderOptions {
        cfg: config.load()?,
        scenarios: scenario,
        seed,
        policy,
        steps,
        max_goal_distance,
        trace,
        eval: eval.map(|dir| EvalEpisode { dir, controller, cell, episode }),
        out,
        frames,
        width,
        height,
        bodies: !no_bodies,
    })
}
