//! Outcomes by the episode's drawn v_max. The table suite draws v_max ~ U[0.2, 2.0] per
//! episode, so one SR mixes robots whose chains barely fit the step limit with robots that meet
//! pedestrians at 2 m/s; split into bands, the table shows which of the two a policy loses.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::Serialize;

use crate::metrics::{EpisodeMetrics, Estimate, SPEED_BINS_PER_M_S, Summary, mean_estimate, summarise};
use crate::runner::EpisodeRecord;

/// Equal bands each episode's v_max range is split into (0.3 m/s wide for the table suite).
pub const BANDS: usize = 6;

/// The episodes of one method whose v_max fell in [lo, hi) (the last band includes hi).
#[derive(Clone, Debug, Serialize)]
pub struct Band {
    pub lo: f32,
    pub hi: f32,
    pub summary: Summary,
    /// Percent of an episode's steps below the first speed bin's top (0.1 m/s), averaged over
    /// episodes: the time a robot spends stopped, waiting or turning on the spot.
    pub stopped: Estimate,
}

/// Bands by method. Records of a fixed v_max (a zero-width range: the dashboard's grid) have
/// no band and are left out; the dashboard plots those against v_max itself.
pub fn bands(records: &[EpisodeRecord]) -> BTreeMap<String, Vec<Band>> {
    // Keyed by the band's bounds as bits: v_max is never negative, so the bits order as the values.
    let mut groups: BTreeMap<&str, BTreeMap<(u32, u32), Vec<&EpisodeMetrics>>> = BTreeMap::new();
    for r in records {
        let Some((lo, hi)) = band_of(r.vmax_range, r.v_max) else { continue };
        groups
            .entry(&r.controller)
            .or_default()
            .entry((lo.to_bits(), hi.to_bits()))
            .or_default()
            .push(&r.metrics);
    }
    groups
        .into_iter()
        .map(|(method, by_band)| {
            let bands = by_band
                .into_iter()
                .map(|((lo, hi), eps)| Band {
                    lo: f32::from_bits(lo),
                    hi: f32::from_bits(hi),
                    summary: summarise(&eps),
                    stopped: mean_estimate(eps.iter().filter(|e| e.steps > 0).map(|e| stopped_share(e)))
                        .scaled(100.0),
                })
                .collect();
            (method.to_string(), bands)
        })
        .collect()
}

/// The bounds of the band of `range` that holds `v_max`, or `None` for a fixed v_max.
fn band_of(range: [f32; 2], v_max: f32) -> Option<(f32, f32)> {
    let [lo, hi] = range;
    let width = (hi - lo) / BANDS as f32;
    if width.is_nan() || width <= 0.0 || !v_max.is_finite() {
        return None;
    }
    let index = (((v_max - lo) / width).floor().max(0.0) as usize).min(BANDS - 1);
    Some((lo + index as f32 * width, lo + (index + 1) as f32 * width))
}

fn stopped_share(e: &EpisodeMetrics) -> f32 {
    e.speed_hist_applied[0] as f32 / e.steps as f32
}

/// One row per method and band; empty where no record has a band.
pub fn markdown(bands: &BTreeMap<String, Vec<Band>>) -> String {
    let mut md = String::new();
    if bands.values().all(Vec::is_empty) {
        return md;
    }
    let _ = writeln!(
        md,
        "\nOutcomes (%) by the episode's v_max ({BANDS} equal bands of its range). Stopped: the mean share \
         of an episode's steps below {:.1} m/s.\n",
        1.0 / SPEED_BINS_PER_M_S
    );
    let _ = writeln!(
        md,
        "| Method | v_max (m/s) | Episodes | SR | TR | PCR | ACR | Reachable in time | Stopped |"
    );
    let _ = writeln!(md, "|---|---|---:|---:|---:|---:|---:|---:|---:|");
    let pct = |e: &Estimate| e.value.map_or("–".into(), |v| format!("{v:.1}"));
    for (method, rows) in bands {
        for b in rows {
            let s = &b.summary;
            let _ = writeln!(
                md,
                "| {method} | {:.2}–{:.2} | {} | {} | {} | {} | {} | {} | {} |",
                b.lo,
                b.hi,
                s.episodes,
                pct(&s.sr),
                pct(&s.tr),
                pct(&s.pcr),
                pct(&s.acr),
                pct(&s.reachable),
                pct(&b.stopped)
            );
        }
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::{OutcomeClass, SPEED_BINS};

    fn record(
        controller: &str,
        range: [f32; 2],
        v_max: f32,
        outcome: OutcomeClass,
        stopped_steps: u32,
    ) -> EpisodeRecord {
        let mut hist = [0; SPEED_BINS];
        hist[0] = stopped_steps;
        hist[5] = 100 - stopped_steps;
        EpisodeRecord {
            controller: controller.into(),
            scenario: "long-corridor".into(),
            vmax_range: range,
            v_max,
            cell: 0,
            env_seed: 1,
            episode: 0,
            metrics: EpisodeMetrics {
                outcome,
                success: outcome == OutcomeClass::Success,
                steps: 100,
                time_s: 15.0,
                reference_length: 10.0,
                path_length: 11.0,
                spl: 0.9,
                min_human_gap: None,
                angular_jerk: None,
                space_compliance: None,
                yield_score: None,
                yield_steps: 0,
                command_jerk: None,
                gap_sum: 0.0,
                uncomfortable: false,
                mean_speed: Some(0.5),
                speed_hist_commanded: hist,
                speed_hist_applied: hist,
                reachable_in_time: outcome != OutcomeClass::Timeout,
                final_goal_distance: None,
            },
        }
    }

    #[test]
    fn episodes_fall_into_the_band_of_their_v_max() {
        let full = [0.2, 2.0];
        let records = [
            // 0.2–0.5: one success stopped half the time, one timeout never stopped.
            record("calf", full, 0.25, OutcomeClass::Success, 50),
            record("calf", full, 0.45, OutcomeClass::Timeout, 0),
            // The top of the range belongs to the last band, 1.7–2.0.
            record("calf", full, 2.0, OutcomeClass::PassiveCollision, 10),
            // A fixed v_max (the dashboard's grid) has no band.
            record("calf", [1.0, 1.0], 1.0, OutcomeClass::Success, 0),
            record("dwa", full, 1.0, OutcomeClass::ActiveCollision, 20),
        ];
        let bands = bands(&records);
        let calf = &bands["calf"];
        assert_eq!(calf.len(), 2);
        let slow = &calf[0];
        assert!((slow.lo - 0.2).abs() < 1e-6 && (slow.hi - 0.5).abs() < 1e-6, "{slow:?}");
        assert_eq!(slow.summary.episodes, 2);
        assert_eq!(slow.summary.sr.value, Some(50.0));
        assert_eq!(slow.summary.tr.value, Some(50.0));
        assert_eq!(slow.summary.reachable.value, Some(50.0));
        // (50 % + 0 %) / 2.
        assert!((slow.stopped.value.unwrap() - 25.0).abs() < 1e-4);
        let fast = &calf[1];
        assert!((fast.lo - 1.7).abs() < 1e-6 && (fast.hi - 2.0).abs() < 1e-6, "{fast:?}");
        assert_eq!(fast.summary.pcr.value, Some(100.0));
        assert!((fast.stopped.value.unwrap() - 10.0).abs() < 1e-4);
        // 1.0 opens the band 0.8–1.1.
        let dwa = &bands["dwa"];
        assert_eq!(dwa.len(), 1);
        assert!((dwa[0].lo - 0.8).abs() < 1e-6 && (dwa[0].hi - 1.1).abs() < 1e-6, "{:?}", dwa[0]);
        assert_eq!(dwa[0].summary.acr.value, Some(100.0));

        let md = markdown(&bands);
        assert!(md.contains("| calf | 0.20–0.50 | 2 | 50.0 | 50.0 | 0.0 | 0.0 | 50.0 | 25.0 |"), "{md}");
        assert!(md.contains("| dwa | 0.80–1.10 | 1 | 0.0 | 0.0 | 0.0 | 100.0 | 100.0 | 20.0 |"), "{md}");
    }

    #[test]
    fn fixed_v_max_records_give_no_table() {
        let records = [record("calf", [0.6, 0.6], 0.6, OutcomeClass::Success, 0)];
        let bands = bands(&records);
        assert!(bands.is_empty());
        assert_eq!(markdown(&bands), "");
        assert_eq!(band_of([0.2, 2.0], f32::NAN), None);
    }
}
