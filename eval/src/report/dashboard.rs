//! The evaluation dashboard (the paper's Fig. 9) and the v_max study (Fig. 10) as PNG.
//!
//! Drawn with plotters on its bitmap backend and the bundled font, so the pictures need no
//! system fonts and look the same everywhere.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Once;

use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::FontStyle;

use crate::EvalError;
use crate::metrics::{OutcomeClass, SPEED_BINS, SPEED_BINS_PER_M_S, Summary};
use crate::runner::EpisodeRecord;

const COLOURS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

pub(crate) fn colour(i: usize) -> RGBColor {
    COLOURS[i % COLOURS.len()]
}

pub(crate) fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The bundled font is valid TrueType; a failure here would show as missing text only.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, legnav_render::FONT);
    });
}

pub(crate) fn plot_err(path: &Path) -> impl Fn(String) -> EvalError + '_ {
    move |e| EvalError::Plot(path.display().to_string(), e)
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;
/// A titled panel reading one number from a summary, or one value from an episode.
type SummaryPanel = (&'static str, fn(&Summary) -> Option<f64>);
type EpisodePanel = (&'static str, fn(&EpisodeRecord) -> Option<f32>);

/// Methods in the order they first appear.
fn methods(records: &[EpisodeRecord]) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for r in records {
        if !out.contains(&r.controller) {
            out.push(r.controller.clone());
        }
    }
    out
}

/// Fig. 9: outcome rates and YS against v_max, distributions of SPL, TTG, MHD, AJ and SC,
/// success per scenario and the aggregate outcomes, one colour per method.
pub fn write_dashboard(records: &[EpisodeRecord], path: &Path) -> Result<(), EvalError> {
    register_font();
    let err = plot_err(path);
    let root = BitMapBackend::new(path, (1800, 1260)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let names = methods(records);
    let panels = root.split_evenly((3, 4));
    let by_vmax = super::grouped(records, |r| ordered(r.vmax_range[0]));
    let rate_panels: [SummaryPanel; 4] = [
        ("Success rate (%)", |s| s.sr.value),
        ("Active + obstacle collision rate (%)", |s| s.acr.value),
        ("Passive collision rate (%)", |s| s.pcr.value),
        ("Timeout rate (%)", |s| s.tr.value),
    ];
    for (panel, (title, get)) in panels.iter().zip(rate_panels) {
        line_vs_vmax(panel, title, &names, &by_vmax, get, 100.0).map_err(&err)?;
    }
    let distribution_panels: [EpisodePanel; 5] = [
        ("SPL (successful episodes)", |r| r.metrics.success.then_some(r.metrics.spl)),
        ("Time to goal (s, successful)", |r| r.metrics.success.then_some(r.metrics.time_s)),
        ("Min. human distance (m)", |r| r.metrics.min_human_gap),
        ("Angular jerk (rad/s³)", |r| r.metrics.angular_jerk),
        ("Space compliance (%)", |r| r.metrics.space_compliance.map(|x| 100.0 * x)),
    ];
    for (panel, (title, get)) in panels[4..9].iter().zip(distribution_panels) {
        boxes(panel, title, &names, records, get).map_err(&err)?;
    }
    line_vs_vmax(&panels[9], "Yielding score (%)", &names, &by_vmax, |s| s.ys.value, 100.0).map_err(&err)?;
    let by_scenario = super::grouped(records, |r| r.scenario.clone());
    success_per_scenario(&panels[10], &names, &by_scenario).map_err(&err)?;
    aggregate_outcomes(&panels[11], &names, records).map_err(&err)?;
    root.present().map_err(|e| err(e.to_string()))
}

/// v_max as a sortable key (grid values are exact, so the bit pattern orders them).
fn ordered(v: f32) -> u32 {
    v.to_bits()
}

fn line_vs_vmax(
    area: &Area<'_>,
    title: &str,
    names: &[String],
    by_vmax: &BTreeMap<String, BTreeMap<u32, Summary>>,
    get: fn(&Summary) -> Option<f64>,
    y_max: f64,
) -> Result<(), String> {
    let xs: Vec<f32> = by_vmax.values().flat_map(|m| m.keys()).map(|k| f32::from_bits(*k)).collect();
    let lo = xs.iter().copied().fold(f32::INFINITY, f32::min).min(0.2) as f64;
    let hi = xs.iter().copied().fold(0.0, f32::max).max(lo as f32 + 0.1) as f64;
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 16))
        .margin(8)
        .x_label_area_size(30)
        .y_label_area_size(40)
        .build_cartesian_2d(lo - 0.05..hi + 0.05, 0.0..y_max)
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .x_desc("v_max (m/s)")
        .x_labels(8)
        .y_labels(6)
        .label_style(("sans-serif", 12))
        .draw()
        .map_err(|e| e.to_string())?;
    for (i, name) in names.iter().enumerate() {
        let Some(series) = by_vmax.get(name) else { continue };
        let points: Vec<(f64, f64)> =
            series.iter().filter_map(|(k, s)| get(s).map(|y| (f32::from_bits(*k) as f64, y))).collect();
        let c = colour(i);
        chart
            .draw_series(LineSeries::new(points.clone(), c.stroke_width(2)))
            .map_err(|e| e.to_string())?
            .label(name.as_str())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], c.stroke_width(2)));
        chart
            .draw_series(points.iter().map(|&p| Circle::new(p, 3, c.filled())))
            .map_err(|e| e.to_string())?;
    }
    draw_legend(&mut chart)
}

pub(crate) type Chart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

pub(crate) fn draw_legend<'a, 'b: 'a>(chart: &mut Chart<'a, 'b>) -> Result<(), String> {
    draw_legend_at(chart, SeriesLabelPosition::MiddleRight)
}

/// The legend at `position`, for panels whose lines leave another corner free.
pub(crate) fn draw_legend_at<'a, 'b: 'a>(
    chart: &mut Chart<'a, 'b>,
    position: SeriesLabelPosition,
) -> Result<(), String> {
    chart
        .configure_series_labels()
        .position(position)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 11))
        .draw()
        .map_err(|e| e.to_string())
}

/// A chart whose x axis is one slot per label (methods, scenarios), slots at 0, 1, 2, ….
fn category_chart<'a, 'b>(
    area: &'a Area<'b>,
    title: &str,
    labels: &[String],
    y: std::ops::Range<f64>,
    label_px: u32,
) -> Result<Chart<'a, 'b>, String> {
    let n = labels.len().max(1);
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 16))
        .margin(8)
        .x_label_area_size(30)
        .y_label_area_size(48)
        .build_cartesian_2d(-0.5..n as f64 - 0.5, y)
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(n)
        .x_label_formatter(&|x| {
            let i = x.round();
            if (x - i).abs() < 1e-6 && i >= 0.0 {
                labels.get(i as usize).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        })
        .label_style(("sans-serif", label_px))
        .draw()
        .map_err(|e| e.to_string())?;
    Ok(chart)
}

/// Quartile boxes with whiskers at the 5th and 95th percentiles.
fn boxes(
    area: &Area<'_>,
    title: &str,
    names: &[String],
    records: &[EpisodeRecord],
    get: fn(&EpisodeRecord) -> Option<f32>,
) -> Result<(), String> {
    let data: Vec<Vec<f32>> = names
        .iter()
        .map(|n| {
            let mut v: Vec<f32> = records
                .iter()
                .filter(|r| &r.controller == n)
                .filter_map(get)
                .filter(|x| x.is_finite())
                .collect();
            v.sort_by(f32::total_cmp);
            v
        })
        .collect();
    let all = data.iter().flatten().copied();
    let (lo, hi) = all.fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), x| (a.min(x), b.max(x)));
    let (lo, hi) =
        if lo.is_finite() { (lo.min(0.0) as f64, (hi as f64).max(lo as f64 + 1e-3)) } else { (0.0, 1.0) };
    let pad = 0.05 * (hi - lo);
    let mut chart = category_chart(area, title, names, lo..hi + pad, 11)?;
    for (i, v) in data.iter().enumerate() {
        if v.is_empty() {
            continue;
        }
        let q = |p: f64| quantile(v, p) as f64;
        let (x, c) = (i as f64, colour(i));
        let w = 0.3;
        chart
            .draw_series([
                Rectangle::new([(x - w, q(0.25)), (x + w, q(0.75))], c.mix(0.35).filled()),
                Rectangle::new([(x - w, q(0.25)), (x + w, q(0.75))], c.stroke_width(1)),
            ])
            .map_err(|e| e.to_string())?;
        chart
            .draw_series([
                PathElement::new(vec![(x - w, q(0.5)), (x + w, q(0.5))], BLACK.stroke_width(2)),
                PathElement::new(vec![(x, q(0.05)), (x, q(0.25))], c.stroke_width(1)),
                PathElement::new(vec![(x, q(0.75)), (x, q(0.95))], c.stroke_width(1)),
                PathElement::new(vec![(x - w / 2.0, q(0.05)), (x + w / 2.0, q(0.05))], c.stroke_width(1)),
                PathElement::new(vec![(x - w / 2.0, q(0.95)), (x + w / 2.0, q(0.95))], c.stroke_width(1)),
            ])
            .map_err(|e| e.to_string())?;
    }
    Ok(())
}

/// Linear-interpolated quantile of sorted data.
pub fn quantile(sorted: &[f32], p: f64) -> f32 {
    if sorted.is_empty() {
        return f32::NAN;
    }
    let pos = p.clamp(0.0, 1.0) * (sorted.len() - 1) as f64;
    let (i, frac) = (pos.floor() as usize, pos - pos.floor());
    let next = sorted[(i + 1).min(sorted.len() - 1)];
    (sorted[i] as f64 + frac * (next as f64 - sorted[i] as f64)) as f32
}

fn success_per_scenario(
    area: &Area<'_>,
    names: &[String],
    by_scenario: &BTreeMap<String, BTreeMap<String, Summary>>,
) -> Result<(), String> {
    let scenarios: Vec<String> = by_scenario
        .values()
        .flat_map(|m| m.keys().cloned())
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    let short: Vec<String> = scenarios.iter().map(|s| s.chars().take(10).collect()).collect();
    let mut chart = category_chart(area, "Success rate per scenario (%)", &short, 0.0..100.0, 10)?;
    let m = names.len().max(1) as f64;
    let width = 0.8 / m;
    for (j, name) in names.iter().enumerate() {
        let c = colour(j);
        let bars = scenarios.iter().enumerate().filter_map(|(i, s)| {
            let sr = by_scenario.get(name)?.get(s)?.sr.value?;
            let x0 = i as f64 - 0.4 + j as f64 * width;
            Some(Rectangle::new([(x0, 0.0), (x0 + width * 0.9, sr)], c.filled()))
        });
        chart.draw_series(bars).map_err(|e| e.to_string())?;
    }
    Ok(())
}

/// Stacked outcome shares per method.
fn aggregate_outcomes(area: &Area<'_>, names: &[String], records: &[EpisodeRecord]) -> Result<(), String> {
    let mut chart = category_chart(area, "Aggregate outcomes (%)", names, 0.0..100.0, 11)?;
    let classes = [
        (OutcomeClass::Success, RGBColor(44, 160, 44), "success"),
        (OutcomeClass::ActiveCollision, RGBColor(214, 39, 40), "active"),
        (OutcomeClass::ObstacleCollision, RGBColor(140, 86, 75), "obstacle"),
        (OutcomeClass::PassiveCollision, RGBColor(255, 127, 14), "passive"),
        (OutcomeClass::Timeout, RGBColor(127, 127, 127), "timeout"),
    ];
    for (ci, (_, c, label)) in classes.iter().enumerate() {
        let mut rects = Vec::new();
        for (i, name) in names.iter().enumerate() {
            let mine: Vec<&EpisodeRecord> = records.iter().filter(|r| &r.controller == name).collect();
            let total = mine.len().max(1) as f64;
            let share = |k: &[(OutcomeClass, RGBColor, &str)]| {
                k.iter()
                    .map(|(cl, _, _)| mine.iter().filter(|r| same_bucket(r.metrics.outcome, *cl)).count())
                    .sum::<usize>() as f64
                    * 100.0
                    / total
            };
            let below = share(&classes[..ci]);
            let top = below + share(&classes[ci..=ci]);
            rects.push(Rectangle::new([(i as f64 - 0.35, below), (i as f64 + 0.35, top)], c.filled()));
        }
        let c = *c;
        chart
            .draw_series(rects)
            .map_err(|e| e.to_string())?
            .label(*label)
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 12, y + 5)], c.filled()));
    }
    draw_legend(&mut chart)
}

/// Runs cut short by the step budget count as timeouts in the picture.
fn same_bucket(outcome: OutcomeClass, class: OutcomeClass) -> bool {
    outcome == class || (class == OutcomeClass::Timeout && outcome == OutcomeClass::Unfinished)
}

/// Fig. 10 for one method: for every v_max of the grid, the distribution of commanded and
/// applied linear speed over all steps.
pub fn write_vmax_study(records: &[EpisodeRecord], method: &str, path: &Path) -> Result<(), EvalError> {
    register_font();
    let err = plot_err(path);
    let mut by_vmax: BTreeMap<u32, ([u64; SPEED_BINS], [u64; SPEED_BINS])> = BTreeMap::new();
    for r in records.iter().filter(|r| r.controller == method && r.vmax_range[0] == r.vmax_range[1]) {
        let e = by_vmax.entry(ordered(r.vmax_range[0])).or_insert(([0; SPEED_BINS], [0; SPEED_BINS]));
        for b in 0..SPEED_BINS {
            e.0[b] += r.metrics.speed_hist_commanded[b] as u64;
            e.1[b] += r.metrics.speed_hist_applied[b] as u64;
        }
    }
    if by_vmax.is_empty() {
        return Err(EvalError::Plot(
            path.display().to_string(),
            format!("no fixed-v_max episodes of `{method}` (run the dashboard suite)"),
        ));
    }
    let root = BitMapBackend::new(path, (300 * by_vmax.len() as u32, 320)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let panels = root.split_evenly((1, by_vmax.len()));
    for (panel, (v, (cmd, applied))) in panels.iter().zip(&by_vmax) {
        let v = f32::from_bits(*v);
        let norm = |h: &[u64; SPEED_BINS]| -> Vec<(f64, f64)> {
            let total = h.iter().sum::<u64>().max(1) as f64;
            h.iter()
                .enumerate()
                .map(|(b, c)| ((b as f64 + 0.5) / SPEED_BINS_PER_M_S as f64, *c as f64 / total))
                .collect()
        };
        let (c, a) = (norm(cmd), norm(applied));
        let top = c.iter().chain(&a).map(|p| p.1).fold(0.0, f64::max).max(0.05) * 1.1;
        let mut chart = ChartBuilder::on(panel)
            .caption(format!("{method}: v_max = {v:.2} m/s"), ("sans-serif", 14))
            .margin(8)
            .x_label_area_size(30)
            .y_label_area_size(40)
            .build_cartesian_2d(0.0..SPEED_BINS as f64 / SPEED_BINS_PER_M_S as f64, 0.0..top)
            .map_err(|e| err(e.to_string()))?;
        chart
            .configure_mesh()
            .x_desc("v (m/s)")
            .y_desc("share of steps")
            .label_style(("sans-serif", 11))
            .draw()
            .map_err(|e| err(e.to_string()))?;
        for (series, col, label) in [(c, colour(0), "commanded"), (a, colour(1), "applied")] {
            chart
                .draw_series(LineSeries::new(series, col.stroke_width(2)))
                .map_err(|e| err(e.to_string()))?
                .label(label)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], col.stroke_width(2)));
        }
        draw_legend(&mut chart).map_err(&err)?;
    }
    root.present().map_err(|e| err(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_by_hand() {
        let v = [1.0, 2.0, 3.0, 4.0];
        assert_eq!(quantile(&v, 0.0), 1.0);
        assert_eq!(quantile(&v, 0.5), 2.5);
        assert_eq!(quantile(&v, 1.0), 4.0);
        assert!((quantile(&v, 0.25) - 1.75).abs() < 1e-6);
        assert!(quantile(&[], 0.5).is_nan());
    }
}
