//! `d2q report --metric KEY`: a table of any logged metric (the estimation bias, the critics'
//! error correlation, D2Q's `corr` or `beta`, a loss) instead of the return tables.
//!
//! Per run, two numbers of the metric's series ([`metric_series`]): its value **at the end**, the
//! mean of its last `--window` logged values, and its **mean over training**, of all of them. Per
//! label and env, over the runs: mean ± std (population) and the 95% stratified-bootstrap interval
//! of the mean (with `--by`, resampled within each pooled grid point, as the return tables' IQM
//! is). With `--baseline`, each row's difference of the end value from the baseline's with a
//! permutation test, labels exchanged within strata, Holm-adjusted over the table. With
//! `--seeds`, every run's two numbers too ([`run_metrics`]).

use crate::metric_series;
use crate::report::csv_number;
use crate::run_set::{Cell, RunSet};
use crate::statistics::{self, Interval, PermutationTest, Stratum};

/// Seed of the bootstrap and of the Monte Carlo permutation tests, fixed so a report is
/// reproducible.
const SEED: u64 = 0;

/// One run's two numbers, its stratum and its seed.
struct RunValues {
    stratum: String,
    seed: u64,
    end: f64,
    training: f64,
}

/// One cell's numbers of the metric.
#[derive(Clone, Debug, PartialEq)]
pub struct MetricStats {
    /// Row label.
    pub label: String,
    /// Env.
    pub env: String,
    /// Runs of the cell that log the metric.
    pub runs: usize,
    /// Mean and std over runs of the value at the end, and the interval of its mean.
    pub end: (f64, f64, Interval),
    /// The same of the mean over training.
    pub training: (f64, f64, Interval),
}

/// A row's end value against the baseline's on one env.
#[derive(Clone, Debug, PartialEq)]
pub struct MetricComparison {
    /// Row label.
    pub label: String,
    /// Env.
    pub env: String,
    /// The difference of mean end values and its permutation test.
    pub test: PermutationTest,
    /// `test.p_value`, Holm-adjusted over every comparison of the table.
    pub p_holm: f64,
}

fn run_values(cell: &Cell, key: &str, window: usize) -> anyhow::Result<Vec<RunValues>> {
    let mut values = Vec::new();
    for run in &cell.runs {
        let Some(points) = metric_series::read(&run.record.dir, key)? else { continue };
        if points.is_empty() {
            continue;
        }
        let series: Vec<f64> = points.iter().map(|&(_, v)| v).collect();
        let (end, training) = metric_series::end_and_training_mean(&series, window);
        values.push(RunValues { stratum: run.stratum(), seed: run.record.config.seed, end, training });
    }
    Ok(values)
}

fn by_stratum(runs: &[RunValues], value: impl Fn(&RunValues) -> f64) -> Vec<(String, Vec<f64>)> {
    let mut strata: Vec<(String, Vec<f64>)> = Vec::new();
    for run in runs {
        match strata.iter_mut().find(|(s, _)| *s == run.stratum) {
            Some((_, values)) => values.push(value(run)),
            None => strata.push((run.stratum.clone(), vec![value(run)])),
        }
    }
    strata
}

fn summary(runs: &[RunValues], value: impl Fn(&RunValues) -> f64 + Copy, reps: usize) -> (f64, f64, Interval) {
    let strata: Vec<Vec<f64>> = by_stratum(runs, value).into_iter().map(|(_, v)| v).collect();
    let all = strata.concat();
    (statistics::mean(&all), statistics::std(&all), statistics::bootstrap_interval(&strata, statistics::mean, reps, 0.95, SEED))
}

/// Every cell's numbers of `key`; cells whose runs do not log it are left out.
///
/// # Errors
/// When no run logs `key` (naming what they log), or a log cannot be read.
pub fn metric_stats(set: &RunSet, key: &str, window: usize, reps: usize) -> anyhow::Result<Vec<MetricStats>> {
    metric_series::ensure_logged(&set.cells, key)?;
    let mut stats = Vec::new();
    for cell in &set.cells {
        let runs = run_values(cell, key, window)?;
        if runs.is_empty() {
            continue;
        }
        stats.push(MetricStats {
            label: cell.label.clone(),
            env: cell.env.clone(),
            runs: runs.len(),
            end: summary(&runs, |r| r.end, reps),
            training: summary(&runs, |r| r.training, reps),
        });
    }
    Ok(stats)
}

/// Every row's end value against the `baseline` row's, env by env, where both log the metric and
/// share a stratum.
pub fn metric_comparisons(set: &RunSet, key: &str, baseline: &str, window: usize) -> anyhow::Result<Vec<MetricComparison>> {
    anyhow::ensure!(
        set.labels.iter().any(|l| l == baseline),
        "--baseline {baseline}: no row has that label; the rows are: {}",
        set.labels.iter().map(|l| format!("`{l}`")).collect::<Vec<_>>().join(", ")
    );
    let mut comparisons = Vec::new();
    for cell in set.cells.iter().filter(|c| c.label != baseline) {
        let Some(base) = set.cell(baseline, &cell.env) else { continue };
        let (ours, theirs) = (by_stratum(&run_values(cell, key, window)?, |r| r.end), by_stratum(&run_values(base, key, window)?, |r| r.end));
        let strata: Vec<Stratum> =
            ours.iter().filter_map(|(name, a)| theirs.iter().find(|(n, _)| n == name).map(|(_, b)| Stratum { a: a.clone(), b: b.clone() })).collect();
        if strata.is_empty() {
            continue;
        }
        comparisons.push(MetricComparison {
            label: cell.label.clone(),
            env: cell.env.clone(),
            test: statistics::permutation_test(&strata, SEED),
            p_holm: f64::NAN,
        });
    }
    let adjusted = statistics::holm_adjusted(&comparisons.iter().map(|c| c.test.p_value).collect::<Vec<_>>());
    for (comparison, p_holm) in comparisons.iter_mut().zip(adjusted) {
        comparison.p_holm = p_holm;
    }
    Ok(comparisons)
}

/// `value` with four significant digits (a correlation of 0.006 and a bias of -64 both read).
pub fn significant(value: f64) -> String {
    if !value.is_finite() || value == 0.0 {
        return format!("{value}");
    }
    let decimals = (3 - value.abs().log10().floor() as i64).clamp(0, 8) as usize;
    format!("{value:.decimals$}")
}

/// One run's numbers of a metric, for `--seeds`.
#[derive(Clone, Debug, PartialEq)]
pub struct RunMetric {
    /// Row label of its cell.
    pub label: String,
    /// Env.
    pub env: String,
    /// The stratum it belongs to with `--by` (the pooled grid settings; empty without).
    pub stratum: String,
    /// Its seed.
    pub seed: u64,
    /// Its value at the end (mean of its last `--window` values).
    pub end: f64,
    /// Its mean over training.
    pub training: f64,
}

/// Every run's numbers of `key`, cell by cell and in each cell's order; runs that do not log it
/// are left out.
///
/// # Errors
/// When a log cannot be read.
pub fn run_metrics(set: &RunSet, key: &str, window: usize) -> anyhow::Result<Vec<RunMetric>> {
    let mut out = Vec::new();
    for cell in &set.cells {
        for run in run_values(cell, key, window)? {
            out.push(RunMetric {
                label: cell.label.clone(),
                env: cell.env.clone(),
                stratum: run.stratum,
                seed: run.seed,
                end: run.end,
                training: run.training,
            });
        }
    }
    Ok(out)
}

/// The `--seeds` table: a row per label, seed and stratum, a column per env, each run's value at
/// the end and its mean over training.
pub fn run_metrics_markdown(set: &RunSet, key: &str, runs: &[RunMetric], window: usize) -> String {
    let mut out = format!(
        "\n## `{key}` per run\n\nEach run's `{key}` at the end (the mean of its last {window} logged values) / its mean over training.\n\n| | {} |\n|---|{}\n",
        set.envs.join(" | "),
        "---|".repeat(set.envs.len())
    );
    let mut rows: Vec<(&str, &str, u64)> = Vec::new();
    for label in &set.labels {
        for run in runs.iter().filter(|r| r.label == *label) {
            if !rows.contains(&(label.as_str(), run.stratum.as_str(), run.seed)) {
                rows.push((label, &run.stratum, run.seed));
            }
        }
    }
    for (label, stratum, seed) in rows {
        let cells: Vec<String> = set
            .envs
            .iter()
            .map(|env| match runs.iter().find(|r| r.label == label && r.stratum == stratum && r.seed == seed && r.env == *env) {
                Some(r) => format!("{} / {}", significant(r.end), significant(r.training)),
                None => "–".to_owned(),
            })
            .collect();
        let name = if stratum.is_empty() { format!("{label} seed {seed}") } else { format!("{label} ({stratum}) seed {seed}") };
        out += &format!("| {name} | {} |\n", cells.join(" | "));
    }
    out
}

/// The header of the `--seeds` CSV ([`run_metrics_csv_rows`]).
pub const RUN_METRICS_CSV_HEADER: &str = "metric,label,env,stratum,seed,end,training\n";

/// One CSV row per run of metric `key`, at full precision.
pub fn run_metrics_csv_rows(key: &str, runs: &[RunMetric]) -> String {
    let field = crate::report::csv_field;
    runs.iter().map(|r| format!("{},{},{},{},{},{},{}\n", field(key), field(&r.label), field(&r.env), field(&r.stratum), r.seed, r.end, r.training)).collect()
}

/// The metric's Markdown: a table of the end values and one of the means over training, and with
/// comparisons the table against the baseline.
pub fn metric_markdown(set: &RunSet, key: &str, stats: &[MetricStats], window: usize, versus: Option<(&str, &[MetricComparison])>) -> String {
    let table = |part: fn(&MetricStats) -> &(f64, f64, Interval)| {
        let mut out = format!("| | {} |\n|---|{}\n", set.envs.join(" | "), "---|".repeat(set.envs.len()));
        for label in &set.labels {
            let cells: Vec<String> = set
                .envs
                .iter()
                .map(|env| match stats.iter().find(|s| s.label == *label && s.env == *env) {
                    Some(s) => {
                        let (mean, std, ci) = part(s);
                        format!("{} ± {} {} (n={})", significant(*mean), significant(*std), ci.bracket(s.runs, significant), s.runs)
                    }
                    None => "–".to_owned(),
                })
                .collect();
            out += &format!("| {label} | {} |\n", cells.join(" | "));
        }
        out
    };
    let mut out = format!(
        "## `{key}` at the end\n\nEach run's mean of its last {window} logged values of `{key}`; mean ± std over the runs [95% bootstrap interval of the mean] (n runs). A dash: no run there logs `{key}`.\n\n"
    );
    out += &table(|s| &s.end);
    out += &format!(
        "\n## `{key}` over training\n\nEach run's mean of all its logged values of `{key}`; mean ± std over the runs [95% bootstrap interval of the mean].\n\n"
    );
    out += &table(|s| &s.training);
    if let Some((baseline, comparisons)) = versus {
        let several = comparisons.len() > 1;
        out += &format!(
            "\n## `{key}` at the end against {baseline}\n\nEach row's mean end value minus `{baseline}`'s, over the strata (with `--by`) both have; p: two-sided permutation test, labels exchanged only within a stratum{}.\n\n",
            if several { format!("; Holm: adjusted over the {} comparisons", comparisons.len()) } else { String::new() }
        );
        out += &format!("| | {} |\n|---|{}\n", set.envs.join(" | "), "---|".repeat(set.envs.len()));
        for label in set.labels.iter().filter(|l| *l != baseline) {
            let cells: Vec<String> = set
                .envs
                .iter()
                .map(|env| match comparisons.iter().find(|c| c.label == *label && c.env == *env) {
                    Some(c) => format!(
                        "{}{} (p{}{:.3}{})",
                        if c.test.difference >= 0.0 { "+" } else { "" },
                        significant(c.test.difference),
                        if c.test.exact { "=" } else { "≈" },
                        c.test.p_value,
                        if several { format!(", Holm {:.3}", c.p_holm) } else { String::new() }
                    ),
                    None => "–".to_owned(),
                })
                .collect();
            out += &format!("| {label} | {} |\n", cells.join(" | "));
        }
    }
    out
}

/// The header of the metrics' CSV ([`metric_csv_rows`]), with the comparison columns when the
/// report has a baseline.
pub fn metric_csv_header(with_baseline: bool) -> String {
    let mut out = "metric,label,env,runs,end_mean,end_std,end_low,end_high,training_mean,training_std,training_low,training_high".to_owned();
    out += if with_baseline { ",baseline,difference,p_value,p_exact,p_holm\n" } else { "\n" };
    out
}

/// One CSV row per cell of metric `key` at full precision; with comparisons, the baseline,
/// difference, p, whether p is exact, and Holm's p.
pub fn metric_csv_rows(key: &str, stats: &[MetricStats], versus: Option<(&str, &[MetricComparison])>) -> String {
    let mut out = String::new();
    for s in stats {
        let (e, t) = (&s.end, &s.training);
        out += &format!(
            "{},{},{},{},{},{},{},{},{},{},{},{}",
            crate::report::csv_field(key),
            crate::report::csv_field(&s.label),
            crate::report::csv_field(&s.env),
            s.runs,
            e.0,
            e.1,
            csv_number(e.2.low),
            csv_number(e.2.high),
            t.0,
            t.1,
            csv_number(t.2.low),
            csv_number(t.2.high)
        );
        if let Some((baseline, comparisons)) = versus {
            out += &match comparisons.iter().find(|c| c.label == s.label && c.env == s.env) {
                Some(c) => format!(",{},{},{},{},{}", crate::report::csv_field(baseline), c.test.difference, c.test.p_value, c.test.exact, c.p_holm),
                None => format!(",{},,,,", crate::report::csv_field(baseline)),
            };
        }
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::significant;

    #[test]
    fn values_keep_four_significant_digits() {
        assert_eq!(significant(0.006234), "0.006234");
        assert_eq!(significant(-64.2637), "-64.26");
        assert_eq!(significant(12345.6), "12346");
        assert_eq!(significant(0.0), "0");
    }
}
