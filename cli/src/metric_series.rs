//! Any logged metric of a run as a series over steps, for `d2q plot --metric` and
//! `d2q report --metric`: an `eval.csv` column (`return_std`, `bias_mean`, `error_corr`, ...), a
//! key of `metrics.jsonl`'s rows (train rows: `corr`, `beta`, `q1_mean`, `critic_loss`, ...;
//! eval rows carry the `eval.csv` columns too), or a `resources.csv` column (`rss_mib`,
//! `run_dir_mib`, `steps_per_sec`, `checkpoint_write_s`: what the run cost the machine).
//!
//! `eval.csv` is read first because result folders commit it while `metrics.jsonl` may be left
//! out; a run with neither file's key simply has no series (an older run without the bias
//! columns, TD3 without `beta`), and only a key no run logs is an error.

use std::fs;
use std::path::Path;

use d2q_framework::run::resource_usage::RESOURCES_FILE;

use crate::run_set::Cell;
use crate::statistics;

/// The `(step, value)` points of `key` in the run directory `dir`, in step order; `None` when
/// the run does not log it. Empty fields (a bias that could not be measured) and non-finite
/// values are skipped.
///
/// # Errors
/// A file that exists but cannot be read, or a `metrics.jsonl` line that is not JSON.
pub fn read(dir: &Path, key: &str) -> anyhow::Result<Option<Vec<(u64, f64)>>> {
    if let Some(points) = from_csv(&dir.join("eval.csv"), key)? {
        return Ok(Some(points));
    }
    if let Some(points) = from_csv(&dir.join(RESOURCES_FILE), key)? {
        return Ok(Some(points));
    }
    let Some(rows) = metrics_rows(dir)? else { return Ok(None) };
    let mut found = false;
    let mut points = Vec::new();
    for row in &rows {
        let Some(value) = row.get(key) else { continue };
        found = true;
        if let (Some(step), Some(value)) = (row.get("step").and_then(|s| s.as_u64()), value.as_f64().filter(|v| v.is_finite())) {
            points.push((step, value));
        }
    }
    Ok(found.then_some(points))
}

/// Every metric `dir` logs: `eval.csv`'s and `resources.csv`'s columns after `step`, then
/// `metrics.jsonl`'s other keys (without `kind` and `step`), each once.
pub fn logged_keys(dir: &Path) -> anyhow::Result<Vec<String>> {
    let mut keys: Vec<String> = Vec::new();
    let mut add = |key: &str| {
        if !keys.iter().any(|k| k == key) && key != "step" && key != "kind" {
            keys.push(key.to_owned());
        }
    };
    for file in ["eval.csv", RESOURCES_FILE] {
        if let Some(header) = read_optional(&dir.join(file))?.as_deref().and_then(|text| text.lines().next().map(str::to_owned)) {
            header.split(',').for_each(|k| add(k.trim()));
        }
    }
    for row in metrics_rows(dir)?.unwrap_or_default() {
        row.keys().for_each(|k| add(k));
    }
    Ok(keys)
}

/// The steps a cell's runs all logged a key at, and each run's values at those steps.
pub type CellSeries = (Vec<u64>, Vec<Vec<f64>>);

/// Runs' series ([`run_series`]) on the steps all of them logged at, in order: the steps and
/// one `Vec` of values per run.
pub fn on_common_steps(series: &[Vec<(u64, f64)>]) -> CellSeries {
    let Some((first, rest)) = series.split_first() else { return (Vec::new(), Vec::new()) };
    let mut steps: Vec<u64> = first.iter().map(|&(s, _)| s).collect();
    for points in rest {
        steps.retain(|s| points.iter().any(|(p, _)| p == s));
    }
    let values =
        series.iter().map(|points| steps.iter().map(|s| points.iter().find(|(p, _)| p == s).map(|&(_, v)| v).expect("a common step")).collect()).collect();
    (steps, values)
}

/// Every `(step, value)` of `key` of each run of the cell that logs it, in the cell's run order.
pub fn run_series(cell: &Cell, key: &str) -> anyhow::Result<Vec<Vec<(u64, f64)>>> {
    let mut series = Vec::new();
    for run in &cell.runs {
        if let Some(points) = read(&run.record.dir, key)? {
            series.push(points);
        }
    }
    Ok(series)
}

/// Checks that some run of `cells` logs `key`.
///
/// # Errors
/// One line naming the key and listing every key the runs log.
pub fn ensure_logged(cells: &[Cell], key: &str) -> anyhow::Result<()> {
    let mut known: Vec<String> = Vec::new();
    for run in cells.iter().flat_map(|c| &c.runs) {
        if read(&run.record.dir, key)?.is_some() {
            return Ok(());
        }
        for logged in logged_keys(&run.record.dir)? {
            if !known.contains(&logged) {
                known.push(logged);
            }
        }
    }
    anyhow::bail!("--metric {key}: no run logs `{key}`; the runs log: {}", if known.is_empty() { "nothing".to_owned() } else { known.join(", ") })
}

/// A run's summary numbers of one metric series: the mean of its last `window` values ("at the
/// end") and of all of them ("over training").
pub fn end_and_training_mean(values: &[f64], window: usize) -> (f64, f64) {
    let tail = &values[values.len().saturating_sub(window.max(1))..];
    (statistics::mean(tail), statistics::mean(values))
}

/// `key`'s column of a CSV file with a `step` first column, one point per step: where a step
/// repeats (the rows of a resumed process in `resources.csv`), its last row.
fn from_csv(path: &Path, key: &str) -> anyhow::Result<Option<Vec<(u64, f64)>>> {
    let Some(text) = read_optional(path)? else { return Ok(None) };
    let mut lines = text.lines();
    let header = lines.next().unwrap_or_default();
    let Some(column) = header.split(',').position(|k| k.trim() == key) else { return Ok(None) };
    let mut points: Vec<(u64, f64)> = Vec::new();
    for line in lines {
        let fields: Vec<&str> = line.split(',').collect();
        let Some(step) = fields.first().and_then(|s| s.trim().parse::<u64>().ok()) else { continue };
        points.retain(|&(s, _)| s != step);
        if let Some(value) = fields.get(column).and_then(|v| v.trim().parse::<f64>().ok()).filter(|v| v.is_finite()) {
            points.push((step, value));
        }
    }
    points.sort_by_key(|&(step, _)| step);
    Ok(Some(points))
}

fn metrics_rows(dir: &Path) -> anyhow::Result<Option<Vec<serde_json::Map<String, serde_json::Value>>>> {
    let path = dir.join("metrics.jsonl");
    let Some(text) = read_optional(&path)? else { return Ok(None) };
    let rows = text
        .lines()
        .enumerate()
        .filter(|(_, line)| !line.trim().is_empty())
        // A line a killed run left half-written is its last: skip it rather than refuse the run.
        .filter_map(|(i, line)| match serde_json::from_str(line) {
            Ok(row) => Some(Ok(row)),
            Err(_) if i + 1 == text.lines().count() => None,
            Err(e) => Some(Err(anyhow::anyhow!("{}: line {} is not a JSON object ({e})", path.display(), i + 1))),
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    Ok(Some(rows))
}

fn read_optional(path: &Path) -> anyhow::Result<Option<String>> {
    match fs::read_to_string(path) {
        Ok(text) => Ok(Some(text)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => anyhow::bail!("cannot read {}: {e}", path.display()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(eval_csv: &str, metrics: Option<&str>) -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        fs::write(dir.path().join("eval.csv"), eval_csv).unwrap();
        if let Some(metrics) = metrics {
            fs::write(dir.path().join("metrics.jsonl"), metrics).unwrap();
        }
        dir
    }

    #[test]
    fn runs_meet_on_the_steps_all_of_them_logged() {
        let finished = vec![(0, 1.0), (10, 2.0), (20, 3.0)];
        let unfinished = vec![(0, 5.0), (10, 6.0)];
        assert_eq!(on_common_steps(&[finished.clone(), unfinished]), (vec![0, 10], vec![vec![1.0, 2.0], vec![5.0, 6.0]]));
        assert_eq!(on_common_steps(&[finished]).0, vec![0, 10, 20]);
        assert_eq!(on_common_steps(&[]), (Vec::new(), Vec::new()));
    }

    #[test]
    fn eval_columns_and_train_keys_are_series_and_gaps_are_skipped() {
        let dir = run(
            "step,return_mean,return_std,length_mean,bias_states,bias_mean\n0,1,0,5,0,\n10,2,0.5,5,3,-1.5\n",
            Some("{\"kind\":\"eval\",\"step\":0,\"return_mean\":1.0}\n{\"kind\":\"train\",\"step\":5,\"corr\":0.25}\n{\"kind\":\"train\",\"step\":10,\"corr\":0.125}\n"),
        );
        assert_eq!(read(dir.path(), "bias_mean").unwrap(), Some(vec![(10, -1.5)]), "the unmeasured first bias is skipped");
        assert_eq!(read(dir.path(), "return_std").unwrap(), Some(vec![(0, 0.0), (10, 0.5)]));
        assert_eq!(read(dir.path(), "corr").unwrap(), Some(vec![(5, 0.25), (10, 0.125)]));
        assert_eq!(read(dir.path(), "beta").unwrap(), None);
        assert_eq!(logged_keys(dir.path()).unwrap(), ["return_mean", "return_std", "length_mean", "bias_states", "bias_mean", "corr"]);
    }

    #[test]
    fn an_old_run_without_metrics_jsonl_still_has_its_eval_columns() {
        let dir = run("step,return_mean,return_std,length_mean\n0,1,0,5\n", None);
        assert_eq!(read(dir.path(), "length_mean").unwrap(), Some(vec![(0, 5.0)]));
        assert_eq!(read(dir.path(), "bias_mean").unwrap(), None);
        assert_eq!(logged_keys(dir.path()).unwrap(), ["return_mean", "return_std", "length_mean"]);
    }

    #[test]
    fn a_half_written_last_line_is_skipped_but_a_broken_middle_line_is_an_error() {
        let dir = run("step,return_mean\n", Some("{\"kind\":\"train\",\"step\":5,\"corr\":0.5}\n{\"kind\":\"tr"));
        assert_eq!(read(dir.path(), "corr").unwrap(), Some(vec![(5, 0.5)]));
        fs::write(dir.path().join("metrics.jsonl"), "{\"kind\nx\n{\"step\":1,\"corr\":1}\n").unwrap();
        let err = read(dir.path(), "corr").unwrap_err().to_string();
        assert!(err.contains("metrics.jsonl: line 1 is not a JSON object"), "{err}");
    }

    #[test]
    fn resources_csv_columns_are_series_and_a_resumed_processs_rows_win() {
        let dir = run("step,return_mean\n", None);
        let resources = "step,steps_per_sec,rss_mib,run_dir_mib,checkpoint_write_s\n0,,100.0,0.0,\n10000,150.0,200.0,5.0,0.5\n20000,151.0,210.0,9.0,\n10000,,205.0,5.0,\n20000,149.0,211.0,9.0,\n";
        fs::write(dir.path().join(RESOURCES_FILE), resources).unwrap();
        assert_eq!(read(dir.path(), "rss_mib").unwrap(), Some(vec![(0, 100.0), (10_000, 205.0), (20_000, 211.0)]));
        assert_eq!(read(dir.path(), "checkpoint_write_s").unwrap(), Some(vec![]), "the resumed rows have none");
        assert!(logged_keys(dir.path()).unwrap().contains(&"run_dir_mib".to_owned()));
    }

    #[test]
    fn the_end_is_the_mean_of_the_last_window_values() {
        assert_eq!(end_and_training_mean(&[1.0, 2.0, 3.0, 6.0], 2), (4.5, 3.0));
        assert_eq!(end_and_training_mean(&[1.0, 2.0], 10), (1.5, 1.5));
    }
}
