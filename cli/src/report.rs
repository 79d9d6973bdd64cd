//! `d2q report`: the paper's Table 1 from run and sweep directories, as Markdown and CSV.
//!
//! Per label (algorithm or grid point) and env, over the seeds:
//! - **max average return** (the paper's metric): each run's highest mean of `--window` (10)
//!   consecutive evaluation returns (see [`statistics::max_average_return`]), and these maxima's
//!   mean ± std over seeds (population std, ddof 0);
//! - **final return**: the last evaluation's return, mean ± std;
//! - **IQM**: the interquartile mean of the max average returns with a 95% stratified-bootstrap
//!   percentile interval, as `rliable` computes them (see [`crate::statistics`]);
//! - **failures**, with `--fail-below`: the runs whose best single evaluation stayed under the
//!   env's threshold (a seed stuck at an action bound on InvertedDoublePendulum, say), which a
//!   mean hides when seeds split.
//!
//! The best mean (IQM) per env is bold, as in the paper.

use std::path::PathBuf;

use crate::output_file;
use crate::run_set::{Cell, RunSet, RunsArgs, Unfinished};
use crate::statistics::{self, Interval};

/// Arguments of `d2q report`.
#[derive(Debug, clap::Args)]
pub struct ReportArgs {
    /// The runs to read and the smoothing window.
    #[command(flatten)]
    pub runs: RunsArgs,
    /// Write FILE.md and FILE.csv (a .md or .csv extension is dropped) instead of printing Markdown.
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
    /// Print CSV instead of Markdown (when there is no --out).
    #[arg(long)]
    pub csv: bool,
    /// Bootstrap resamples of the IQM's confidence interval (rliable's default: 50000).
    #[arg(long, default_value_t = 50_000, value_name = "N")]
    pub bootstrap_reps: usize,
    /// Runs whose evaluation curve is not complete: refuse them, skip them, or use what they have.
    #[arg(long, value_enum, default_value_t = Unfinished::Error)]
    pub unfinished: Unfinished,
    /// Count a run as failed when its best evaluation return stays under RETURN: `1000` for every env, or `ENV=RETURN` for one (repeatable; an env's own threshold wins over the plain one).
    #[arg(long = "fail-below", value_name = "[ENV=]RETURN", value_parser = parse_threshold, allow_hyphen_values = true)]
    pub fail_below: Vec<Threshold>,
}

/// A `--fail-below` threshold: for one env, or for every env without one of its own.
#[derive(Clone, Debug, PartialEq)]
pub struct Threshold {
    /// The env it applies to; `None` for all.
    pub env: Option<String>,
    /// A run fails when its best evaluation return is below this.
    pub below: f64,
}

fn parse_threshold(text: &str) -> Result<Threshold, String> {
    let (env, value) = match text.rsplit_once('=') {
        Some((env, value)) if !env.is_empty() => (Some(env.to_owned()), value),
        _ => (None, text),
    };
    match value.trim().parse::<f64>() {
        Ok(below) if below.is_finite() => Ok(Threshold { env, below }),
        _ => Err(format!("expected a return like 1000 or ENV=RETURN like InvertedDoublePendulum-v5=1000, got `{text}`")),
    }
}

/// The threshold `--fail-below` sets for `env`, if any.
pub fn threshold_for(thresholds: &[Threshold], env: &str) -> Option<f64> {
    let own = thresholds.iter().rev().find(|t| t.env.as_deref() == Some(env));
    own.or_else(|| thresholds.iter().rev().find(|t| t.env.is_none())).map(|t| t.below)
}

/// A cell's numbers.
#[derive(Clone, Debug, PartialEq)]
pub struct CellStats {
    /// Row label.
    pub label: String,
    /// Env.
    pub env: String,
    /// Runs (seeds) in the cell.
    pub seeds: usize,
    /// Mean and std over seeds of the max average return.
    pub max_average: (f64, f64),
    /// Mean and std over seeds of the final return.
    pub final_return: (f64, f64),
    /// IQM of the max average returns with its 95% interval.
    pub iqm: Interval,
    /// With a `--fail-below` threshold for the env: it, and the runs whose best evaluation
    /// return stayed under it.
    pub failures: Option<(f64, usize)>,
}

/// Seed of the bootstrap, fixed so a report is reproducible.
const BOOTSTRAP_SEED: u64 = 0;

/// Computes a cell's numbers; `fail_below` is the env's `--fail-below` threshold.
pub fn cell_stats(cell: &Cell, window: usize, bootstrap_reps: usize, fail_below: Option<f64>) -> CellStats {
    let scores: Vec<f64> = cell.runs.iter().map(|r| statistics::max_average_return(&r.record.returns(), window)).collect();
    let finals: Vec<f64> = cell.runs.iter().map(|r| r.record.returns().last().copied().unwrap_or(f64::NAN)).collect();
    CellStats {
        label: cell.label.clone(),
        env: cell.env.clone(),
        seeds: scores.len(),
        max_average: (statistics::mean(&scores), statistics::std(&scores)),
        final_return: (statistics::mean(&finals), statistics::std(&finals)),
        iqm: statistics::stratified_bootstrap(&[scores], statistics::interquartile_mean, bootstrap_reps, 0.95, BOOTSTRAP_SEED),
        failures: fail_below.map(|below| {
            let best = |returns: Vec<f64>| returns.into_iter().fold(f64::NEG_INFINITY, f64::max);
            (below, cell.runs.iter().filter(|r| best(r.record.returns()) < below).count())
        }),
    }
}

/// Runs `d2q report`.
pub fn report(args: &ReportArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.bootstrap_reps >= 1, "--bootstrap-reps 0: the interval needs at least 1 resample (rliable: 50000)");
    let set = args.runs.load(args.unfinished)?;
    let stats: Vec<CellStats> =
        set.cells.iter().map(|c| cell_stats(c, args.runs.window, args.bootstrap_reps, threshold_for(&args.fail_below, &c.env))).collect();
    let markdown = markdown(&set, &stats, args.runs.window);
    let csv = csv(&stats);
    match &args.out {
        Some(out) => {
            let stem = match out.extension().and_then(|e| e.to_str()) {
                Some("md" | "csv") => out.with_extension(""),
                _ => out.clone(),
            };
            let (md_path, csv_path) = (stem.with_extension("md"), stem.with_extension("csv"));
            output_file::write_all_or_nothing(&[(md_path.clone(), markdown.into_bytes()), (csv_path.clone(), csv.into_bytes())])?;
            println!("wrote {} and {}", md_path.display(), csv_path.display());
        }
        None if args.csv => print!("{csv}"),
        None => print!("{markdown}"),
    }
    Ok(())
}

/// The best value per env (highest wins; returns are "higher is better" on every task).
fn best_per_env(stats: &[CellStats], value: impl Fn(&CellStats) -> f64) -> Vec<(String, f64)> {
    let mut best: Vec<(String, f64)> = Vec::new();
    for s in stats {
        match best.iter_mut().find(|(env, _)| *env == s.env) {
            Some((_, v)) => *v = v.max(value(s)),
            None => best.push((s.env.clone(), value(s))),
        }
    }
    best
}

/// One Markdown table: a row per label, a column per env, `format` for a cell, the highest
/// `value` per env in bold.
fn table(set: &RunSet, stats: &[CellStats], value: impl Fn(&CellStats) -> f64, format: impl Fn(&CellStats) -> String) -> String {
    let best = best_per_env(stats, &value);
    let mut out = format!("| | {} |\n|---|{}\n", set.envs.join(" | "), "---|".repeat(set.envs.len()));
    let most_seeds = stats.iter().map(|s| s.seeds).max().unwrap_or(0);
    for label in &set.labels {
        let cells: Vec<String> = set
            .envs
            .iter()
            .map(|env| match stats.iter().find(|s| s.label == *label && s.env == *env) {
                Some(s) => {
                    let text = format(s);
                    let text = if best.iter().any(|(e, v)| e == env && *v == value(s)) { format!("**{text}**") } else { text };
                    if s.seeds < most_seeds {
                        format!("{text} (n={})", s.seeds)
                    } else {
                        text
                    }
                }
                None => "–".to_owned(),
            })
            .collect();
        out += &format!("| {label} | {} |\n", cells.join(" | "));
    }
    out
}

/// The three tables with their captions.
pub fn markdown(set: &RunSet, stats: &[CellStats], window: usize) -> String {
    let seeds = stats.iter().map(|s| s.seeds).max().unwrap_or(0);
    let seeds = if seeds == 1 { "1 seed".to_owned() } else { format!("{seeds} seeds") };
    let mut out = format!(
        "## Max average return\n\nThe highest mean of {window} consecutive evaluation returns over training, \
         mean ± std over {seeds} (population std); the best per env in bold.\n\n"
    );
    out += &table(set, stats, |s| s.max_average.0, |s| format!("{:.2} ± {:.2}", s.max_average.0, s.max_average.1));
    out += "\n## Final return\n\nReturn of the last evaluation, mean ± std over seeds.\n\n";
    out += &table(set, stats, |s| s.final_return.0, |s| format!("{:.2} ± {:.2}", s.final_return.0, s.final_return.1));
    out += "\n## Interquartile mean\n\nIQM over seeds of the max average return, with its 95% stratified-bootstrap confidence interval (rliable).\n\n";
    out += &table(set, stats, |s| s.iqm.estimate, |s| format!("{:.2} [{:.2}, {:.2}]", s.iqm.estimate, s.iqm.low, s.iqm.high));
    if stats.iter().any(|s| s.failures.is_some()) {
        out += "\n## Failures\n\nRuns whose best evaluation return stayed under the threshold (`--fail-below`), of the cell's runs; the fewest per env in bold.\n\n";
        let failed = |s: &CellStats| s.failures.map_or(f64::NAN, |(_, n)| -(n as f64));
        out += &table(set, stats, failed, |s| s.failures.map_or("–".to_owned(), |(below, n)| format!("{n}/{} (< {below})", s.seeds)));
    }
    match set.skipped {
        0 => {}
        1 => out += "\n1 unfinished run was left out.\n",
        n => out += &format!("\n{n} unfinished runs were left out.\n"),
    }
    out
}

/// One row per cell, every number at full precision.
pub fn csv(stats: &[CellStats]) -> String {
    let best = best_per_env(stats, |s| s.max_average.0);
    let mut out = "label,env,seeds,max_average_mean,max_average_std,final_mean,final_std,iqm,iqm_low,iqm_high,best,fail_below,failures\n".to_owned();
    for s in stats {
        let is_best = best.iter().any(|(e, v)| *e == s.env && *v == s.max_average.0);
        let (below, failures) = s.failures.map_or((String::new(), String::new()), |(below, n)| (below.to_string(), n.to_string()));
        out += &format!(
            "{},{},{},{},{},{},{},{},{},{},{is_best},{below},{failures}\n",
            csv_field(&s.label),
            csv_field(&s.env),
            s.seeds,
            s.max_average.0,
            s.max_average.1,
            s.final_return.0,
            s.final_return.1,
            s.iqm.estimate,
            s.iqm.low,
            s.iqm.high
        );
    }
    out
}

/// Quotes a CSV field that holds a comma, a quote or a line break.
fn csv_field(text: &str) -> String {
    if text.contains([',', '"', '\n']) {
        format!("\"{}\"", text.replace('"', "\"\""))
    } else {
        text.to_owned()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cell(label: &str, env: &str, mean: f64) -> CellStats {
        let iqm = Interval { estimate: mean, low: mean - 1.0, high: mean + 1.0 };
        CellStats { label: label.into(), env: env.into(), seeds: 5, max_average: (mean, 1.0), final_return: (mean, 2.0), iqm, failures: None }
    }

    #[test]
    fn the_best_per_env_is_bold_ties_included_and_missing_cells_show_a_dash() {
        let set = RunSet { labels: vec!["d2q".into(), "td3".into()], envs: vec!["Hopper-v5".into(), "Reacher-v5".into()], cells: vec![], skipped: 0 };
        let stats = vec![cell("d2q", "Hopper-v5", 3364.34), cell("td3", "Hopper-v5", 3223.75), cell("td3", "Reacher-v5", -3.6)];
        let table = table(&set, &stats, |s| s.max_average.0, |s| format!("{:.2}", s.max_average.0));
        assert_eq!(table, "| | Hopper-v5 | Reacher-v5 |\n|---|---|---|\n| d2q | **3364.34** | – |\n| td3 | 3223.75 | **-3.60** |\n");
        let tie = vec![cell("d2q", "Hopper-v5", 1000.0), cell("td3", "Hopper-v5", 1000.0)];
        assert_eq!(table_count_bold(&set, &tie), 2);
    }

    fn table_count_bold(set: &RunSet, stats: &[CellStats]) -> usize {
        table(set, stats, |s| s.max_average.0, |s| format!("{}", s.max_average.0)).matches("**").count() / 2
    }

    #[test]
    fn csv_quotes_labels_with_commas() {
        assert_eq!(csv_field("lambda=2, beta=corr"), "\"lambda=2, beta=corr\"");
        assert_eq!(csv_field("d2q"), "d2q");
        let text = csv(&[cell("d2q", "Hopper-v5", 2.5)]);
        assert_eq!(text.lines().nth(1), Some("d2q,Hopper-v5,5,2.5,1,2.5,2,2.5,1.5,3.5,true,,"));
        let failed = CellStats { failures: Some((1000.0, 2)), ..cell("d2q", "Hopper-v5", 2.5) };
        assert!(csv(&[failed]).lines().nth(1).unwrap().ends_with(",true,1000,2"));
    }

    #[test]
    fn fail_below_thresholds_parse_and_an_envs_own_wins() {
        let parsed: Vec<Threshold> = ["1000", "Reacher-v5=-10", "gym:Hopper-v5=500"].iter().map(|t| parse_threshold(t).unwrap()).collect();
        assert_eq!(parsed[1], Threshold { env: Some("Reacher-v5".into()), below: -10.0 });
        assert_eq!(threshold_for(&parsed, "Reacher-v5"), Some(-10.0));
        assert_eq!(threshold_for(&parsed, "gym:Hopper-v5"), Some(500.0));
        assert_eq!(threshold_for(&parsed, "Ant-v5"), Some(1000.0));
        assert_eq!(threshold_for(&parsed[1..], "Ant-v5"), None);
        assert!(parse_threshold("Hopper-v5=lots").unwrap_err().contains("ENV=RETURN"));
        assert!(parse_threshold("nan").is_err());
    }
}
