//! Learning curves of a training run, like the paper's Fig. 8: mean episode return, success
//! rate and outcome rates against env steps, plus the curriculum and the losses when the run
//! logged them. The input is scalar series by tag (what the trainers write to TensorBoard).

use std::collections::BTreeMap;
use std::path::Path;

use plotters::prelude::*;

use super::dashboard::{colour, draw_legend, plot_err, register_font};
use crate::EvalError;

/// (step, value) per tag.
pub type Series = BTreeMap<String, Vec<(u64, f64)>>;

/// One panel: its title, y label, and the tags it draws with their legend names.
struct Panel {
    title: &'static str,
    y: &'static str,
    lines: &'static [(&'static str, &'static str)],
}

const PANELS: [Panel; 5] = [
    Panel { title: "Episode reward", y: "mean return", lines: &[("episode/return_mean", "return")] },
    Panel { title: "Success rate", y: "share of episodes", lines: &[("episode/success_rate", "goal")] },
    Panel {
        title: "Outcome rates",
        y: "share of episodes",
        lines: &[
            ("episode/success_rate", "goal"),
            ("episode/outcome/active_collision", "active collision"),
            ("episode/outcome/passive_collision", "passive collision"),
            ("episode/outcome/obstacle", "obstacle"),
            ("episode/outcome/wall", "wall"),
            ("episode/outcome/timeout", "timeout"),
        ],
    },
    Panel {
        title: "Curriculum",
        y: "level / metres",
        lines: &[("curriculum/level", "level"), ("curriculum/goal_distance_max_m", "max goal distance")],
    },
    Panel { title: "Losses", y: "loss", lines: &[("loss/critic", "critic"), ("loss/actor", "actor")] },
];

/// Writes the learning-curve PNG; panels whose tags the run never logged are left out.
pub fn write_learning_curves(series: &Series, title: &str, path: &Path) -> Result<(), EvalError> {
    register_font();
    let err = plot_err(path);
    let present: Vec<&Panel> = PANELS
        .iter()
        .filter(|p| p.lines.iter().any(|(t, _)| series.get(*t).is_some_and(|s| !s.is_empty())))
        .collect();
    if present.is_empty() {
        return Err(EvalError::Plot(
            path.display().to_string(),
            "the run logged no episode scalars yet (nothing to plot)".into(),
        ));
    }
    let root = BitMapBackend::new(path, (420 * present.len() as u32, 360)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let (header, body) = root.split_vertically(28);
    header
        .draw_text(title, &("sans-serif", 16).into_text_style(&header), (8, 6))
        .map_err(|e| err(e.to_string()))?;
    for (area, panel) in body.split_evenly((1, present.len())).iter().zip(present) {
        let lines: Vec<(&str, &Vec<(u64, f64)>)> = panel
            .lines
            .iter()
            .filter_map(|(tag, name)| series.get(*tag).filter(|s| !s.is_empty()).map(|s| (*name, s)))
            .collect();
        let points = lines.iter().flat_map(|(_, s)| s.iter());
        let (mut x1, mut y0, mut y1) = (1.0f64, f64::INFINITY, f64::NEG_INFINITY);
        for &(x, y) in points {
            x1 = x1.max(x as f64);
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
        let pad = ((y1 - y0) * 0.08).max(1e-3);
        let mut chart = ChartBuilder::on(area)
            .caption(panel.title, ("sans-serif", 14))
            .margin(8)
            .x_label_area_size(32)
            .y_label_area_size(52)
            .build_cartesian_2d(0.0..x1, (y0 - pad)..(y1 + pad))
            .map_err(|e| err(e.to_string()))?;
        chart
            .configure_mesh()
            .x_desc("env steps")
            .y_desc(panel.y)
            .x_labels(5)
            .x_label_formatter(&|x| format_steps(*x))
            .label_style(("sans-serif", 11))
            .draw()
            .map_err(|e| err(e.to_string()))?;
        for (k, (name, s)) in lines.iter().enumerate() {
            let col = colour(k);
            chart
                .draw_series(LineSeries::new(s.iter().map(|&(x, y)| (x as f64, y)), col.stroke_width(2)))
                .map_err(|e| err(e.to_string()))?
                .label(*name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], col.stroke_width(2)));
        }
        if lines.len() > 1 {
            draw_legend(&mut chart).map_err(&err)?;
        }
    }
    root.present().map_err(|e| err(e.to_string()))
}

/// 1 500 → "1.5k", 2 000 000 → "2M".
pub(crate) fn format_steps(x: f64) -> String {
    match x {
        x if x >= 1e6 => format!("{}M", trim(x / 1e6)),
        x if x >= 1e3 => format!("{}k", trim(x / 1e3)),
        x => format!("{x:.0}"),
    }
}

fn trim(v: f64) -> String {
    let s = format!("{v:.1}");
    s.strip_suffix(".0").map(str::to_string).unwrap_or(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn step_labels() {
        assert_eq!(format_steps(1500.0), "1.5k");
        assert_eq!(format_steps(2_000_000.0), "2M");
        assert_eq!(format_steps(640.0), "640");
    }

    #[test]
    fn curves_png_and_an_empty_run_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut s = Series::new();
        s.insert("episode/success_rate".into(), (0..20).map(|i| (i * 1000, i as f64 / 20.0)).collect());
        s.insert("episode/return_mean".into(), (0..20).map(|i| (i * 1000, -50.0 + i as f64)).collect());
        let path = dir.path().join("curves.png");
        write_learning_curves(&s, "test run", &path).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        let e = write_learning_curves(&Series::new(), "empty", &dir.path().join("e.png")).unwrap_err();
        assert!(e.to_string().contains("no episode scalars"), "{e}");
    }
}
