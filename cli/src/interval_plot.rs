//! `d2q plot --intervals`: the report's numbers with their 95% intervals as a figure, as rliable's
//! `plot_interval_estimates` draws them: a panel per env, a row per label, a dot at the estimate
//! and a bar across its stratified-bootstrap interval. Of the return: the IQM of the max average
//! return (the report's IQM column); with `--metric KEY`: the mean over runs of the metric at the
//! end or, with `--at training`, over training (the report's two tables). A cell of one run per stratum has no interval and is
//! drawn as a dot alone, as the report writes `[no interval: ...]`.

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::metric_report;
use crate::plot::{format_tick, padded, tick_decimals, Drawing, COLOURS, FONT};
use crate::report;
use crate::run_set::RunSet;
use crate::statistics::Interval;

/// One row of a panel: a label's estimate and its interval.
#[derive(Clone, Debug, PartialEq)]
pub struct IntervalRow {
    /// Row label, with its number of runs.
    pub label: String,
    /// Index into the colours (one per label, as in the learning curves).
    pub colour: usize,
    /// The point estimate.
    pub estimate: f64,
    /// `(low, high)`, or `None` where every stratum holds one run.
    pub interval: Option<(f64, f64)>,
}

/// One env's rows.
#[derive(Clone, Debug, PartialEq)]
pub struct IntervalPanel {
    /// Env name.
    pub title: String,
    /// Rows, top to bottom in the labels' order.
    pub rows: Vec<IntervalRow>,
}

/// A figure of intervals: panels and the label of their shared x axis.
#[derive(Clone, Debug, PartialEq)]
pub struct IntervalFigure {
    /// Panels, left to right.
    pub panels: Vec<IntervalPanel>,
    /// What the estimate is.
    pub x_label: String,
}

/// A panel per env and in it a row per label that `estimate` gives `(runs, interval)` for, in the
/// labels' order (colours by label index, as in the learning curves).
fn panels(set: &RunSet, estimate: impl Fn(&str, &str) -> Option<(usize, Interval)>) -> Vec<IntervalPanel> {
    let row = |colour: usize, label: &str, (runs, ci): (usize, Interval)| IntervalRow {
        label: format!("{label} (n={runs})"),
        colour,
        estimate: ci.estimate,
        interval: ci.is_defined().then_some((ci.low, ci.high)),
    };
    let rows = |env: &str| set.labels.iter().enumerate().filter_map(|(colour, label)| estimate(label, env).map(|e| row(colour, label, e))).collect();
    set.envs.iter().map(|env| IntervalPanel { title: env.clone(), rows: rows(env) }).collect()
}

/// The IQM of each cell's max average return over `window` evaluations with its interval, as
/// `d2q report` computes them (`reps` bootstrap resamples).
pub fn return_intervals(set: &RunSet, window: usize, reps: usize) -> IntervalFigure {
    let iqm = |label: &str, env: &str| set.cell(label, env).map(|cell| report::cell_stats(cell, window, reps, None)).map(|s| (s.seeds, s.iqm));
    IntervalFigure { panels: panels(set, iqm), x_label: format!("IQM of the max average return (window {window}), 95% CI") }
}

/// Which of a run's two values of a metric: as `d2q report --metric`'s two tables.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum Part {
    /// At the end: the mean of its last `--window` logged values.
    #[default]
    End,
    /// Its mean over all its logged values.
    Training,
}

/// The mean over each cell's runs of `key` at the end (the mean of its last `window` values) or
/// over training, with its interval, as `d2q report --metric` computes them; cells whose runs do
/// not log `key` are left out.
///
/// # Errors
/// When no run logs `key` (naming what they log), or a log cannot be read.
pub fn metric_intervals(set: &RunSet, key: &str, part: Part, window: usize, reps: usize) -> anyhow::Result<IntervalFigure> {
    let stats = metric_report::metric_stats(set, key, window, reps)?;
    let value = |label: &str, env: &str| {
        let s = stats.iter().find(|s| s.label == label && s.env == env)?;
        Some((s.runs, if part == Part::End { s.end.2 } else { s.training.2 }))
    };
    let what = match part {
        Part::End => format!("mean of the last {window} values"),
        Part::Training => "mean over training".to_owned(),
    };
    Ok(IntervalFigure { panels: panels(set, value), x_label: format!("{key}, {what}: mean over runs, 95% CI") })
}

impl Drawing for IntervalFigure {
    /// Panels side by side, each as tall as its rows need.
    fn size(&self) -> (u32, u32) {
        let rows = self.panels.iter().map(|p| p.rows.len()).max().unwrap_or(1).max(1) as u32;
        (560 * self.panels.len().max(1) as u32, 110 + 44 * rows)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
        root.fill(&WHITE)?;
        let areas = root.split_evenly((1, self.panels.len().max(1)));
        for (panel, area) in self.panels.iter().zip(&areas) {
            let ends = panel.rows.iter().flat_map(|r| [r.estimate].into_iter().chain(r.interval.map(|i| i.0)).chain(r.interval.map(|i| i.1)));
            let (low, high) = ends.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| (lo.min(x), hi.max(x)));
            let x_range = if low.is_finite() { padded(low, high) } else { 0.0..1.0 };
            let labels: Vec<&str> = panel.rows.iter().map(|r| r.label.as_str()).collect();
            let longest = labels.iter().map(|l| l.chars().count()).max().unwrap_or(0) as u32;
            let mut chart = ChartBuilder::on(area)
                .caption(&panel.title, (FONT, 20))
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size((8 * longest).clamp(60, 260))
                // `0..n` makes n + 1 segments, so n rows take `0..n - 1` (one row `0..1`, its top one empty).
                .build_cartesian_2d(x_range, (0..(panel.rows.len().max(2) - 1)).into_segmented())?;
            let decimals = tick_decimals(&chart.x_range());
            chart
                .configure_mesh()
                .x_desc(&self.x_label)
                .label_style((FONT, 13))
                .axis_desc_style((FONT, 13))
                .x_label_formatter(&|x| format_tick(*x, decimals))
                // Segment 0 is the bottom one: the first label is drawn on top.
                .y_label_formatter(&|y| match y {
                    SegmentValue::CenterOf(i) if *i < labels.len() => labels[labels.len() - 1 - i].to_owned(),
                    _ => String::new(),
                })
                .y_labels(panel.rows.len().max(1))
                .disable_y_mesh()
                .light_line_style(WHITE.mix(0.0))
                .draw()?;
            for (i, row) in panel.rows.iter().enumerate() {
                let colour = COLOURS[row.colour % COLOURS.len()];
                let y = SegmentValue::CenterOf(panel.rows.len() - 1 - i);
                if let Some((low, high)) = row.interval {
                    chart.draw_series(std::iter::once(PathElement::new(vec![(low, y.clone()), (high, y.clone())], colour.stroke_width(6))))?;
                }
                chart.draw_series(std::iter::once(Circle::new((row.estimate, y), 4, BLACK.filled())))?;
            }
        }
        Ok(())
    }
}
