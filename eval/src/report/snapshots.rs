//! A run's test-suite curve: every policy snapshot the run kept, evaluated on one suite, as a
//! table (Markdown, CSV) and a PNG of success and collision rates against env steps.
//!
//! Training curves (`legnav report`) show the training scenarios at the curriculum's level of
//! the moment; this curve is the test suite at fixed difficulty, the number the paper's table
//! reports. One snapshot's score moves by more than its interval between neighbouring
//! snapshots of a run, so a policy picked as the best of the curve is partly picked by the
//! seed: the curve shows how far, and a second seed tells a fair score of the one picked.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;

use super::dashboard::{Chart, colour, draw_legend_at, plot_err, register_font};
use crate::EvalError;
use crate::metrics::{EpisodeMetrics, Estimate, Summary, summarise};
use crate::runner::ControllerRun;

/// Which evaluated controller is which snapshot.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SnapshotPoint {
    /// The controller's label in the evaluation's records.
    pub label: String,
    pub updates: u64,
    pub env_steps: u64,
}

/// One snapshot's scores: the whole suite and each scenario.
#[derive(Clone, Debug, PartialEq)]
pub struct CurveRow {
    pub updates: u64,
    pub env_steps: u64,
    pub summary: Summary,
    pub per_scenario: BTreeMap<String, Summary>,
}

/// A line the curve is held against: the paper's row for the same kind of policy.
#[derive(Clone, Debug, PartialEq)]
pub struct Reference {
    pub name: String,
    pub sr: f64,
    pub acr: f64,
}

/// The paper's Table 3 row (SR, ACR) for a policy of this encoder (`calf`, `tagd`, `mlp`: the
/// policy header's model name) trained with this algorithm; `None` where the table has none.
/// The paper trained TAGD with DDPG; its row is the bar for TAGD with any algorithm.
pub fn paper_row(model: &str, algo: &str) -> Option<Reference> {
    let (name, sr, acr) = match (model, algo) {
        ("calf", "sac") => ("paper CALF-SAC", 88.3, 10.1),
        ("calf", "tqc") => ("paper CALF-TQC", 82.8, 14.6),
        ("calf", "ppo") => ("paper CALF-PPO", 95.1, 3.3),
        ("tagd", _) => ("paper TAGD", 88.2, 7.3),
        ("mlp", _) => ("paper VanillaE2E", 64.5, 32.5),
        _ => return None,
    };
    Some(Reference { name: name.into(), sr, acr })
}

/// The rows of `points` in env-step order, each from the evaluated run labelled as the point;
/// a point no run is labelled as is left out.
pub fn curve_rows(points: &[SnapshotPoint], runs: &[ControllerRun]) -> Vec<CurveRow> {
    let mut rows: Vec<CurveRow> = points
        .iter()
        .filter_map(|p| {
            let run = runs.iter().find(|r| r.label == p.label && !r.records.is_empty())?;
            let all: Vec<&EpisodeMetrics> = run.records.iter().map(|r| &r.metrics).collect();
            let per_scenario =
                super::grouped(&run.records, |r| r.scenario.clone()).remove(&run.label).unwrap_or_default();
            Some(CurveRow {
                updates: p.updates,
                env_steps: p.env_steps,
                summary: summarise(&all),
                per_scenario,
            })
        })
        .collect();
    rows.sort_by_key(|r| (r.env_steps, r.updates));
    rows
}

/// Every scenario that appears in any row, in name order.
fn scenarios(rows: &[CurveRow]) -> Vec<String> {
    let mut names: Vec<String> = rows.iter().flat_map(|r| r.per_scenario.keys().cloned()).collect();
    names.sort();
    names.dedup();
    names
}

fn pct(e: &Estimate) -> String {
    e.value.map_or("–".into(), |v| format!("{v:.1}"))
}

fn pct_interval(e: &Estimate) -> String {
    match (e.value, e.ci95) {
        (Some(v), Some([lo, hi])) => format!("{v:.1} ({lo:.1}–{hi:.1})"),
        _ => pct(e),
    }
}

/// Updates, env steps, SR / ACR with intervals, PCR, TR, then SR per scenario.
pub fn curve_markdown(rows: &[CurveRow], caption: &str) -> String {
    let names = scenarios(rows);
    let mut md =
        format!("{caption}\n\n| Updates | Env steps | SR (%) ↑ | ACR (%) ↓ | PCR (%) ↓ | TR (%) ↓ |");
    for n in &names {
        let _ = write!(md, " {n} |");
    }
    md.push_str("\n|---:|---:|---:|---:|---:|---:|");
    md.push_str(&"---:|".repeat(names.len()));
    md.push('\n');
    for r in rows {
        let s = &r.summary;
        let _ = write!(
            md,
            "| {} | {} | {} | {} | {} | {} |",
            r.updates,
            r.env_steps,
            pct_interval(&s.sr),
            pct_interval(&s.acr),
            pct(&s.pcr),
            pct(&s.tr)
        );
        for n in &names {
            let _ = write!(md, " {} |", r.per_scenario.get(n).map_or("–".into(), |s| pct(&s.sr)));
        }
        md.push('\n');
    }
    md
}

fn csv_number(v: Option<f64>) -> String {
    v.map_or(String::new(), |v| format!("{v:.4}"))
}

/// One line per snapshot; rates in percent, an empty field where a rate is undefined.
pub fn curve_csv(rows: &[CurveRow]) -> String {
    let names = scenarios(rows);
    let mut out = String::from("updates,env_steps,episodes,sr,sr_lo,sr_hi,acr,acr_lo,acr_hi,pcr,tr");
    for n in &names {
        let _ = write!(out, ",sr_{}", n.replace(|c: char| !c.is_ascii_alphanumeric(), "_"));
    }
    out.push('\n');
    for r in rows {
        let s = &r.summary;
        let lo_hi = |e: &Estimate| {
            let [lo, hi] = e.ci95.map_or([None, None], |[a, b]| [Some(a), Some(b)]);
            format!("{},{}", csv_number(lo), csv_number(hi))
        };
        let _ = write!(
            out,
            "{},{},{},{},{},{},{},{},{}",
            r.updates,
            r.env_steps,
            s.episodes,
            csv_number(s.sr.value),
            lo_hi(&s.sr),
            csv_number(s.acr.value),
            lo_hi(&s.acr),
            csv_number(s.pcr.value),
            csv_number(s.tr.value)
        );
        for n in &names {
            let _ = write!(out, ",{}", csv_number(r.per_scenario.get(n).and_then(|s| s.sr.value)));
        }
        out.push('\n');
    }
    out
}

/// A panel's title, the rate it draws, the reference's value of it and where its legend goes.
type RatePanel = (&'static str, fn(&Summary) -> Estimate, Option<f64>, SeriesLabelPosition);

/// Three panels against env steps: SR and ACR with their 95 % bands (and the reference's
/// values as grey lines), and SR per scenario.
pub fn write_curve_png(
    rows: &[CurveRow],
    reference: Option<&Reference>,
    title: &str,
    path: &Path,
) -> Result<(), EvalError> {
    register_font();
    let err = plot_err(path);
    if rows.is_empty() {
        return Err(EvalError::Plot(
            path.display().to_string(),
            "no snapshot was evaluated (nothing to plot)".into(),
        ));
    }
    let x_max = rows.iter().map(|r| r.env_steps as f64).fold(1.0, f64::max) * 1.02;
    let root = BitMapBackend::new(path, (1350, 420)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let (header, body) = root.split_vertically(28);
    header
        .draw_text(title, &("sans-serif", 16).into_text_style(&header), (8, 6))
        .map_err(|e| err(e.to_string()))?;
    let panels = body.split_evenly((1, 3));
    // Success rises from the lower left and collisions fall to the bottom: the legends go
    // where the lines of a training run seldom are.
    let rate_panels: [RatePanel; 2] = [
        ("Success rate (%)", |s| s.sr, reference.map(|r| r.sr), SeriesLabelPosition::UpperLeft),
        (
            "Active + obstacle collision rate (%)",
            |s| s.acr,
            reference.map(|r| r.acr),
            SeriesLabelPosition::UpperRight,
        ),
    ];
    for (area, (name, get, reference_value, legend)) in panels.iter().zip(rate_panels) {
        let mut chart = percent_chart(area, name, x_max).map_err(&err)?;
        let col = colour(0);
        let band: Vec<(f64, f64)> = rows
            .iter()
            .filter_map(|r| get(&r.summary).ci95.map(|[_, hi]| (r.env_steps as f64, hi)))
            .chain(
                rows.iter()
                    .rev()
                    .filter_map(|r| get(&r.summary).ci95.map(|[lo, _]| (r.env_steps as f64, lo))),
            )
            .collect();
        if band.len() >= 4 {
            chart
                .draw_series(std::iter::once(Polygon::new(band, col.mix(0.18).filled())))
                .map_err(|e| err(e.to_string()))?;
        }
        let line: Vec<(f64, f64)> =
            rows.iter().filter_map(|r| get(&r.summary).value.map(|v| (r.env_steps as f64, v))).collect();
        chart
            .draw_series(LineSeries::new(line.clone(), col.stroke_width(2)))
            .map_err(|e| err(e.to_string()))?
            .label("snapshots (95 % band)")
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], col.stroke_width(2)));
        chart
            .draw_series(line.iter().map(|&p| Circle::new(p, 3, col.filled())))
            .map_err(|e| err(e.to_string()))?;
        if let (Some(v), Some(r)) = (reference_value, reference) {
            let grey = RGBColor(110, 110, 110);
            chart
                .draw_series(LineSeries::new([(0.0, v), (x_max, v)], grey.stroke_width(1)))
                .map_err(|e| err(e.to_string()))?
                .label(format!("{} {v:.1}", r.name))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], grey.stroke_width(1)));
        }
        draw_legend_at(&mut chart, legend).map_err(&err)?;
    }
    let mut chart = percent_chart(&panels[2], "Success rate per scenario (%)", x_max).map_err(&err)?;
    for (k, name) in scenarios(rows).iter().enumerate() {
        let col = colour(k);
        let line: Vec<(f64, f64)> = rows
            .iter()
            .filter_map(|r| {
                r.per_scenario.get(name).and_then(|s| s.sr.value).map(|v| (r.env_steps as f64, v))
            })
            .collect();
        chart
            .draw_series(LineSeries::new(line, col.stroke_width(2)))
            .map_err(|e| err(e.to_string()))?
            .label(name.as_str())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], col.stroke_width(2)));
    }
    draw_legend_at(&mut chart, SeriesLabelPosition::UpperLeft).map_err(&err)?;
    root.present().map_err(|e| err(e.to_string()))
}

/// A titled panel of percentages (0–100) against env steps (0–`x_max`), its mesh drawn.
fn percent_chart<'a, 'b>(
    area: &'a DrawingArea<BitMapBackend<'b>, Shift>,
    title: &str,
    x_max: f64,
) -> Result<Chart<'a, 'b>, String> {
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 14))
        .margin(8)
        .x_label_area_size(32)
        .y_label_area_size(44)
        .build_cartesian_2d(0.0..x_max, 0.0..100.0)
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .x_desc("env steps")
        .x_labels(5)
        .x_label_formatter(&|x| super::curves::format_steps(*x))
        .label_style(("sans-serif", 11))
        .draw()
        .map_err(|e| e.to_string())?;
    Ok(chart)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::OutcomeClass;
    use crate::runner::EpisodeRecord;

    /// Records of `label`: `successes` of `n` episodes succeed, the rest collide with an
    /// obstacle, spread over two scenarios in turn.
    fn records(label: &str, successes: usize, n: usize) -> Vec<EpisodeRecord> {
        (0..n)
            .map(|i| {
                let success = i < successes;
                EpisodeRecord {
                    controller: label.into(),
                    scenario: if i % 2 == 0 { "a-corridor" } else { "b-crowd" }.into(),
                    vmax_range: [0.2, 2.0],
                    v_max: 1.0,
                    cell: 0,
                    env_seed: 1,
                    episode: i as u64,
                    metrics: EpisodeMetrics {
                        outcome: if success {
                            OutcomeClass::Success
                        } else {
                            OutcomeClass::ObstacleCollision
                        },
                        success,
                        steps: 100,
                        time_s: 15.0,
                        reference_length: 10.0,
                        path_length: 11.0,
                        spl: if success { 10.0 / 11.0 } else { 0.0 },
                        min_human_gap: Some(0.5),
                        angular_jerk: Some(1.0),
                        space_compliance: Some(1.0),
                        yield_score: None,
                        yield_steps: 0,
                        command_jerk: Some(1.0),
                        gap_sum: 50.0,
                        uncomfortable: false,
                        mean_speed: Some(0.7),
                        speed_hist_commanded: [0; crate::metrics::SPEED_BINS],
                        speed_hist_applied: [0; crate::metrics::SPEED_BINS],
                        reachable_in_time: true,
                        final_goal_distance: None,
                    },
                }
            })
            .collect()
    }

    /// `records` as the evaluated run of `label`.
    fn run(label: &str, successes: usize, n: usize) -> ControllerRun {
        ControllerRun {
            label: label.into(),
            family: "E2E RL",
            records: records(label, successes, n),
            seconds: 1.0,
            env_steps: 100 * n as u64,
        }
    }

    fn points() -> Vec<SnapshotPoint> {
        vec![
            SnapshotPoint { label: "run@2000".into(), updates: 2000, env_steps: 32_000 },
            SnapshotPoint { label: "run@1000".into(), updates: 1000, env_steps: 16_000 },
            SnapshotPoint { label: "run@3000".into(), updates: 3000, env_steps: 48_000 },
        ]
    }

    #[test]
    fn rows_follow_env_steps_and_count_each_snapshot_and_scenario() {
        let all = [run("run@1000", 1, 4), run("run@2000", 3, 4), run("MPPI", 4, 4)];
        let rows = curve_rows(&points(), &all);
        // run@3000 has no records and is left out; MPPI is no snapshot.
        assert_eq!(rows.iter().map(|r| r.updates).collect::<Vec<_>>(), vec![1000, 2000]);
        // run@1000: episode 0 (a-corridor) succeeds, 1–3 collide: SR 25 %, ACR 75 %.
        assert_eq!(rows[0].summary.sr.value, Some(25.0));
        assert_eq!(rows[0].summary.acr.value, Some(75.0));
        assert_eq!(rows[0].per_scenario["a-corridor"].sr.value, Some(50.0));
        assert_eq!(rows[0].per_scenario["b-crowd"].sr.value, Some(0.0));
        // run@2000: episodes 0–2 succeed: a-corridor 2 of 2, b-crowd 1 of 2.
        assert_eq!(rows[1].summary.sr.value, Some(75.0));
        assert_eq!(rows[1].per_scenario["a-corridor"].sr.value, Some(100.0));
        assert_eq!(rows[1].per_scenario["b-crowd"].sr.value, Some(50.0));

        let csv = curve_csv(&rows);
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(
            lines[0],
            "updates,env_steps,episodes,sr,sr_lo,sr_hi,acr,acr_lo,acr_hi,pcr,tr,sr_a_corridor,sr_b_crowd"
        );
        assert!(lines[1].starts_with("1000,16000,4,25.0000,"), "{}", lines[1]);
        assert!(lines[1].ends_with(",50.0000,0.0000"), "{}", lines[1]);
        assert_eq!(lines.len(), 3);

        let md = curve_markdown(&rows, "caption");
        assert!(md.starts_with("caption\n\n| Updates | Env steps |"), "{md}");
        assert!(md.contains("| 2000 | 32000 | 75.0 ("), "{md}");
        assert!(md.contains(" 100.0 | 50.0 |\n"), "{md}");
    }

    #[test]
    fn each_learned_policy_is_held_against_its_row_of_the_papers_table() {
        let row = |m, a| paper_row(m, a).map(|r| (r.name, r.sr, r.acr));
        assert_eq!(row("calf", "sac"), Some(("paper CALF-SAC".into(), 88.3, 10.1)));
        assert_eq!(row("calf", "tqc"), Some(("paper CALF-TQC".into(), 82.8, 14.6)));
        assert_eq!(row("calf", "ppo"), Some(("paper CALF-PPO".into(), 95.1, 3.3)));
        assert_eq!(row("tagd", "sac"), Some(("paper TAGD".into(), 88.2, 7.3)));
        assert_eq!(row("mlp", "sac"), Some(("paper VanillaE2E".into(), 64.5, 32.5)));
        assert_eq!(row("calf", "ddpg"), None);
    }

    #[test]
    fn the_curve_is_a_png_and_an_empty_one_is_refused() {
        let dir = tempfile::tempdir().expect("tempdir");
        let all = [run("run@1000", 1, 4), run("run@2000", 3, 4)];
        let rows = curve_rows(&points(), &all);
        let path = dir.path().join("snapshots.png");
        let reference = Reference { name: "paper".into(), sr: 88.3, acr: 10.1 };
        write_curve_png(&rows, Some(&reference), "run", &path).expect("drawn");
        assert_eq!(&std::fs::read(&path).expect("read")[1..4], b"PNG");
        let e = write_curve_png(&[], None, "empty", &dir.path().join("e.png")).expect_err("nothing to draw");
        assert!(e.to_string().contains("no snapshot"), "{e}");
    }
}
