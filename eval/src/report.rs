//! The paper's Table 3 as Markdown, CSV and JSON, with 95 % intervals.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::Serialize;

use crate::metrics::{EpisodeMetrics, Estimate, Summary, summarise};
use crate::runner::{ControllerRun, EpisodeRecord};

pub mod curves;
pub mod dashboard;
pub mod milestones;
pub mod snapshots;
pub mod vmax_bands;

/// One row of the table.
#[derive(Clone, Debug, Serialize)]
pub struct Row {
    pub method: String,
    pub family: String,
    pub summary: Summary,
}

/// How fast a controller was evaluated; kept out of the tables, which depend only on the seed.
#[derive(Clone, Debug, Serialize)]
pub struct Throughput {
    pub method: String,
    pub episodes: usize,
    pub seconds: f64,
    pub episodes_per_s: f64,
    pub env_steps_per_s: f64,
}

pub fn throughput(runs: &[ControllerRun]) -> Vec<Throughput> {
    runs.iter()
        .map(|r| Throughput {
            method: r.label.clone(),
            episodes: r.records.len(),
            seconds: r.seconds,
            episodes_per_s: r.episodes_per_s(),
            env_steps_per_s: r.env_steps as f64 / r.seconds.max(1e-9),
        })
        .collect()
}

pub fn rows(runs: &[ControllerRun]) -> Vec<Row> {
    runs.iter()
        .map(|run| {
            let eps: Vec<&EpisodeMetrics> = run.records.iter().map(|r| &r.metrics).collect();
            Row { method: run.label.clone(), family: run.family.to_string(), summary: summarise(&eps) }
        })
        .collect()
}

/// (header, getter, decimals) of every column after Method and Type.
type Column = (&'static str, fn(&Summary) -> Estimate, usize);

const PAPER_COLUMNS: [Column; 10] = [
    ("SR (%) ↑", |s| s.sr, 1),
    ("ACR (%) ↓", |s| s.acr, 1),
    ("PCR (%) ↓", |s| s.pcr, 1),
    ("TR (%) ↓", |s| s.tr, 1),
    ("SPL ↑", |s| s.spl, 2),
    ("TTG (s) ↓", |s| s.ttg_s, 1),
    ("MHD (m) ↑", |s| s.mhd_m, 2),
    ("AJ (rad/s³) ↓", |s| s.aj, 1),
    ("SC (%) ↑", |s| s.sc, 1),
    ("YS (%) ↑", |s| s.ys, 1),
];

const EXTRA_COLUMNS: [Column; 6] = [
    ("Act. human col. (%)", |s| s.acr_human, 1),
    ("Obst. col. (%)", |s| s.acr_obstacle, 1),
    ("SPL, all episodes", |s| s.spl_all, 2),
    ("Lin.+ang. jerk (code)", |s| s.command_jerk, 1),
    ("Reachable in time (%)", |s| s.reachable, 1),
    ("Timeouts near a waypoint (%)", |s| s.tr_near_goal, 1),
];

fn value(e: &Estimate, decimals: usize) -> String {
    e.value.map_or("–".into(), |v| format!("{v:.decimals$}"))
}

fn with_interval(e: &Estimate, decimals: usize) -> String {
    match (e.value, e.ci95) {
        (Some(v), Some([lo, hi])) => format!("{v:.decimals$} ({lo:.decimals$}–{hi:.decimals$})"),
        _ => value(e, decimals),
    }
}

/// Table 3 (value and 95 % interval per cell), the extra columns, and success per scenario.
pub fn markdown(
    rows: &[Row],
    per_scenario: &BTreeMap<String, BTreeMap<String, Summary>>,
    caption: &str,
) -> String {
    let mut md = String::new();
    let _ = writeln!(md, "{caption}\n");
    let head: Vec<&str> = PAPER_COLUMNS.iter().map(|c| c.0).collect();
    let _ = writeln!(md, "| Method | Type | {} |", head.join(" | "));
    let _ = writeln!(md, "|---|---|{}", "---:|".repeat(head.len()));
    for r in rows {
        let cells: Vec<String> =
            PAPER_COLUMNS.iter().map(|(_, get, d)| with_interval(&get(&r.summary), *d)).collect();
        let _ = writeln!(md, "| {} | {} | {} |", r.method, r.family, cells.join(" | "));
    }
    let _ = writeln!(
        md,
        "\nValues are means with 95 % intervals in brackets (Wilson for rates, normal for means)."
    );
    let _ = writeln!(
        md,
        "SPL and TTG average successful episodes; MHD episodes with pedestrians; YS episodes whose"
    );
    let _ =
        writeln!(md, "yield zone was ever occupied. Reachable in time: episodes whose chain can be driven");
    let _ = writeln!(md, "within the step limit at v_max along the shortest path through the goal discs; no");
    let _ = writeln!(
        md,
        "SR on the same episodes can exceed it. Timeouts near a waypoint: the robot ended within"
    );
    let _ = writeln!(
        md,
        "{} m of the waypoint it was driving to (circling it or stopped short of it).\n",
        crate::metrics::NEAR_GOAL_DISTANCE
    );
    let head: Vec<&str> = EXTRA_COLUMNS.iter().map(|c| c.0).collect();
    let _ = writeln!(md, "| Method | {} | Social score F_SC | Episodes |", head.join(" | "));
    let _ = writeln!(md, "|---|{}---:|---:|", "---:|".repeat(head.len()));
    for r in rows {
        let cells: Vec<String> =
            EXTRA_COLUMNS.iter().map(|(_, get, d)| with_interval(&get(&r.summary), *d)).collect();
        let score = r.summary.social_score.map_or("–".into(), |s| format!("{s:.1}"));
        let _ = writeln!(md, "| {} | {} | {score} | {} |", r.method, cells.join(" | "), r.summary.episodes);
    }
    let scenarios: Vec<&String> = per_scenario
        .values()
        .flat_map(|m| m.keys())
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    if !scenarios.is_empty() {
        let _ = writeln!(md, "\nSuccess rate (%) per scenario:\n");
        let names: Vec<&str> = scenarios.iter().map(|s| s.as_str()).collect();
        let _ = writeln!(md, "| Method | {} |", names.join(" | "));
        let _ = writeln!(md, "|---|{}", "---:|".repeat(names.len()));
        for r in rows {
            let cells: Vec<String> = scenarios
                .iter()
                .map(|s| {
                    per_scenario
                        .get(&r.method)
                        .and_then(|m| m.get(*s))
                        .map_or("–".into(), |x| value(&x.sr, 1))
                })
                .collect();
            let _ = writeln!(md, "| {} | {} |", r.method, cells.join(" | "));
        }
    }
    md
}

/// One line per method: every column's value and interval bounds.
pub fn csv(rows: &[Row]) -> String {
    let mut out = String::from("method,type,episodes");
    let columns = PAPER_COLUMNS.iter().chain(&EXTRA_COLUMNS);
    for (name, _, _) in columns.clone() {
        let key = csv_key(name);
        let _ = write!(out, ",{key},{key}_lo,{key}_hi");
    }
    out.push_str(",social_score\n");
    for r in rows {
        let _ = write!(out, "{},{},{}", csv_field(&r.method), csv_field(&r.family), r.summary.episodes);
        for (_, get, _) in columns.clone() {
            let e = get(&r.summary);
            let num = |x: Option<f64>| x.map_or(String::new(), |v| format!("{v:.6}"));
            let [lo, hi] = e.ci95.map_or([None, None], |[a, b]| [Some(a), Some(b)]);
            let _ = write!(out, ",{},{},{}", num(e.value), num(lo), num(hi));
        }
        let score = r.summary.social_score.map_or(String::new(), |s| format!("{s:.6}"));
        let _ = writeln!(out, ",{score}");
    }
    out
}

/// "SR (%) ↑" → "sr".
fn csv_key(header: &str) -> String {
    let base = header.split(" (").next().unwrap_or(header).trim_end_matches([' ', '↑', '↓']);
    base.to_lowercase()
        .replace(['.', ','], "")
        .split_whitespace()
        .collect::<Vec<_>>()
        .join("_")
        .replace("+", "_")
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) { format!("\"{}\"", s.replace('"', "\"\"")) } else { s.to_string() }
}

/// Summaries grouped by method, then by `key` of the record (scenario, v_max, …).
pub fn grouped<K: Ord + Clone>(
    records: &[EpisodeRecord],
    key: impl Fn(&EpisodeRecord) -> K,
) -> BTreeMap<String, BTreeMap<K, Summary>> {
    let mut groups: BTreeMap<String, BTreeMap<K, Vec<&EpisodeMetrics>>> = BTreeMap::new();
    for r in records {
        groups.entry(r.controller.clone()).or_default().entry(key(r)).or_default().push(&r.metrics);
    }
    groups
        .into_iter()
        .map(|(m, by)| (m, by.into_iter().map(|(k, eps)| (k, summarise(&eps))).collect()))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_keys_are_plain() {
        assert_eq!(csv_key("SR (%) ↑"), "sr");
        assert_eq!(csv_key("AJ (rad/s³) ↓"), "aj");
        assert_eq!(csv_key("SPL ↑"), "spl");
        assert_eq!(csv_key("Act. human col. (%)"), "act_human_col");
        assert_eq!(csv_key("SPL, all episodes"), "spl_all_episodes");
        assert_eq!(csv_key("Lin.+ang. jerk (code)"), "lin_ang_jerk");
        assert_eq!(csv_key("Reachable in time (%)"), "reachable_in_time");
        assert_eq!(csv_key("Timeouts near a waypoint (%)"), "timeouts_near_a_waypoint");
    }
}
