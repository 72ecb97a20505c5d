//! When a training run reached its curriculum's levels, in env steps, gradient steps and wall
//! time, from the scalars the run logged (TensorBoard events carry each scalar's wall time).
//!
//! A run is stopped and resumed, and paused for benchmarks; its wall time then has gaps that
//! are not training. Active time leaves out every gap between two logged points longer than
//! [`STOPPED_AFTER`] median logging intervals (the service logs every 5 s, so gaps over 50 s;
//! the single-process trainers every N env steps). Elapsed time counts everything since the
//! first point. A resumed run goes on from its last checkpoint, so the steps logged after it
//! by the session that ended are logged a second time; both sessions' time counts, since both
//! were spent.

use std::fmt::Write as _;

/// Gaps longer than this many median logging intervals are a stopped or paused run.
pub const STOPPED_AFTER: f64 = 10.0;

/// One logged point of a run: env steps, wall time (s since the epoch), curriculum level
/// (absent where the run has no curriculum) and gradient steps (absent where not logged).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RunPoint {
    pub env_steps: u64,
    pub wall_time: f64,
    pub level: Option<f64>,
    pub updates: Option<u64>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Milestone {
    pub event: String,
    pub env_steps: u64,
    pub updates: Option<u64>,
    pub active_s: f64,
    pub elapsed_s: f64,
}

/// The milestones of a run and the gaps its active time left out.
#[derive(Clone, Debug, PartialEq)]
pub struct Milestones {
    pub rows: Vec<Milestone>,
    /// Gaps left out of the active time, their total and the limit they passed.
    pub stops: usize,
    pub stopped_s: f64,
    pub stop_gap_s: f64,
}

/// The first logged point, each curriculum level on the point it was first logged (named by
/// the scenario it unlocks, `unlocks[level]`, where given), and the last point. `points` may
/// come in any order; they are taken in wall-time order.
pub fn milestones(points: &[RunPoint], unlocks: &[&str]) -> Milestones {
    let mut points = points.to_vec();
    points.sort_by(|a, b| a.wall_time.total_cmp(&b.wall_time));
    let mut gaps: Vec<f64> = points.windows(2).map(|w| w[1].wall_time - w[0].wall_time).collect();
    gaps.sort_by(f64::total_cmp);
    let stop_gap_s = gaps.get(gaps.len() / 2).map_or(f64::INFINITY, |median| median * STOPPED_AFTER);
    let (mut rows, mut stops, mut stopped_s) = (Vec::new(), 0, 0.0);
    let Some(first) = points.first() else { return Milestones { rows, stops, stopped_s, stop_gap_s } };
    let row = |event: String, p: &RunPoint, active_s: f64| Milestone {
        event,
        env_steps: p.env_steps,
        updates: p.updates,
        active_s,
        elapsed_s: p.wall_time - first.wall_time,
    };
    rows.push(row("first logged".into(), first, 0.0));
    let mut reached = first.level.unwrap_or(0.0);
    let mut active_s = 0.0;
    for w in points.windows(2) {
        let gap = w[1].wall_time - w[0].wall_time;
        if gap > stop_gap_s {
            stops += 1;
            stopped_s += gap;
        } else {
            active_s += gap;
        }
        let Some(level) = w[1].level else { continue };
        // Levels are whole numbers; one log window may pass more than one.
        while level >= reached + 1.0 {
            reached += 1.0;
            let event = match unlocks.get(reached as usize) {
                Some(name) => format!("curriculum level {reached} ({name} unlocked)"),
                None => format!("curriculum level {reached}"),
            };
            rows.push(row(event, &w[1], active_s));
        }
    }
    if let Some(last) = points.last().filter(|_| points.len() > 1) {
        rows.push(row("last logged".into(), last, active_s));
    }
    Milestones { rows, stops, stopped_s, stop_gap_s }
}

/// "1 h 07 min", "3 min 20 s".
pub fn duration(s: f64) -> String {
    let s = s.max(0.0).round() as u64;
    match (s / 3600, s % 3600 / 60, s % 60) {
        (0, 0, sec) => format!("{sec} s"),
        (0, min, sec) => format!("{min} min {sec:02} s"),
        (h, min, _) => format!("{h} h {min:02} min"),
    }
}

pub fn markdown(m: &Milestones, caption: &str) -> String {
    let mut md = format!("{caption}\n\n");
    md.push_str("| milestone | env steps | gradient steps | active wall time | elapsed wall time |\n");
    md.push_str("|---|---:|---:|---:|---:|\n");
    for r in &m.rows {
        let updates = r.updates.map_or("–".into(), |u| u.to_string());
        let _ = writeln!(
            md,
            "| {} | {} | {updates} | {} | {} |",
            r.event,
            r.env_steps,
            duration(r.active_s),
            duration(r.elapsed_s)
        );
    }
    if m.stop_gap_s.is_finite() {
        let _ = writeln!(
            md,
            "\nActive wall time leaves out {} gap{} longer than {} between logged points (stops, \
             pauses): {} in all.",
            m.stops,
            if m.stops == 1 { "" } else { "s" },
            duration(m.stop_gap_s),
            duration(m.stopped_s)
        );
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(env_steps: u64, wall_time: f64, level: f64) -> RunPoint {
        RunPoint { env_steps, wall_time, level: Some(level), updates: Some(env_steps / 10) }
    }

    /// Points every 5 s, a stop of 1 000 s after the fourth, level 1 at 15 s and 2 and 3 in one
    /// window after the stop: median gap 5 s, so gaps over 50 s are stops.
    #[test]
    fn levels_and_active_time_by_hand() {
        let points = [
            at(0, 100.0, 0.0),
            at(10, 105.0, 0.0),
            at(20, 110.0, 0.0),
            at(30, 115.0, 1.0),
            at(40, 1115.0, 1.0),
            at(50, 1120.0, 3.0),
            at(60, 1125.0, 3.0),
        ];
        let mut shuffled = points;
        shuffled.swap(0, 5);
        let m = milestones(&shuffled, &["room", "lanes", "crossing"]);
        assert_eq!((m.stops, m.stopped_s, m.stop_gap_s), (1, 1000.0, 50.0));
        let got: Vec<(&str, u64, f64, f64)> =
            m.rows.iter().map(|r| (r.event.as_str(), r.env_steps, r.active_s, r.elapsed_s)).collect();
        assert_eq!(
            got,
            [
                ("first logged", 0, 0.0, 0.0),
                ("curriculum level 1 (lanes unlocked)", 30, 15.0, 15.0),
                ("curriculum level 2 (crossing unlocked)", 50, 20.0, 1020.0),
                ("curriculum level 3", 50, 20.0, 1020.0),
                ("last logged", 60, 25.0, 1025.0),
            ]
        );
        assert_eq!(m.rows[1].updates, Some(3));
        let md = markdown(&m, "run");
        assert!(md.contains("| curriculum level 3 | 50 | 5 | 20 s | 17 min 00 s |"), "{md}");
        assert!(
            md.contains("leaves out 1 gap longer than 50 s") && md.contains("16 min 40 s in all"),
            "{md}"
        );
    }

    #[test]
    fn a_run_without_a_curriculum_or_points() {
        let plain = [RunPoint { env_steps: 5, wall_time: 0.0, level: None, updates: None }];
        let m = milestones(&plain, &[]);
        assert_eq!(m.rows.len(), 1);
        assert!(markdown(&m, "run").contains("| first logged | 5 | – | 0 s | 0 s |"));
        assert!(milestones(&[], &[]).rows.is_empty());
    }

    #[test]
    fn durations_read_as_a_person_writes_them() {
        assert_eq!(duration(4020.0), "1 h 07 min");
        assert_eq!(duration(200.0), "3 min 20 s");
        assert_eq!(duration(9.6), "10 s");
    }
}
