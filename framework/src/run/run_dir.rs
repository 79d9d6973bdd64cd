//! The run directory: the resolved config, the metrics logs and the final weights of one run.
//!
//! ```text
//! runs/td3-Pendulum-v1-seed0/
//!   config.toml     every setting the run used, defaults included (re-run it with --config)
//!   metrics.jsonl   one JSON object per line: "train" (averaged update metrics) and "eval" rows
//!   eval.csv        step, return_mean, return_std, length_mean
//!   machine.log     one line per start or resume: the step, d2q's version and the CPU (`machine.rs`)
//!   resources.csv   memory, disk use and throughput every 10k steps (`resource_usage.rs`)
//!   events.out.tfevents.<time>.d2q   the same scalars for TensorBoard (`tensorboard --logdir runs/`)
//!   *.safetensors   final weights of every network
//!   checkpoints/step-<step>.ckpt   the newest checkpoints (see `checkpoint.rs`), for --resume
//! ```
//!
//! `metrics.jsonl` and `eval.csv` hold only what the seed determines (no wall-clock numbers),
//! so two runs with the same config, seed and thread count write identical files; throughput
//! goes to TensorBoard (`time/steps_per_sec`) and the progress bar.

pub mod event_file;

use std::fs::{self, File};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::{Deserialize, Serialize};

use crate::api::checkpoint::Checkpoints;
use crate::run::atomic_write::write_atomically;
use crate::run::estimation_bias::EstimationBias;
use crate::run::machine;
use crate::run::resource_usage::{ResourceSample, RESOURCES_FILE, RESOURCES_HEADER};
use event_file::{EventFile, EVENT_FILE_PREFIX};

/// Where a run records the machines it ran on, one [`machine::log_line`] per start or resume.
pub const MACHINE_LOG: &str = "machine.log";

/// The file of a run's final weights that is written last ([`save_final_weights`]), so its
/// presence means the whole set is there: the actor's, which every d2q agent saves.
pub const FINAL_WEIGHTS_LAST: &str = "actor.safetensors";

/// Whether `dir` holds a run's final weights, all of them.
pub fn has_final_weights(dir: &Path) -> bool {
    dir.join(FINAL_WEIGHTS_LAST).is_file()
}

/// Writes `agent`'s final weights into the run directory `dir` as one set: saved into a staging
/// folder first, then renamed into place with [`FINAL_WEIGHTS_LAST`] last, so a process killed
/// while saving leaves either the earlier files or the whole set, never an actor beside missing
/// critics (a sweep counts a run with a complete curve but no final weights as unfinished).
pub fn save_final_weights(agent: &dyn crate::api::agent::Agent, dir: &Path) -> anyhow::Result<()> {
    let staging = dir.join(".final-weights");
    if staging.exists() {
        fs::remove_dir_all(&staging).with_context(|| format!("cannot remove {}", staging.display()))?;
    }
    fs::create_dir(&staging).with_context(|| format!("cannot create {}", staging.display()))?;
    agent.save(&staging)?;
    let mut files: Vec<PathBuf> = fs::read_dir(&staging)?.map(|entry| entry.map(|e| e.path())).collect::<Result<_, _>>()?;
    files.sort_by_key(|path| path.file_name().is_some_and(|name| name == FINAL_WEIGHTS_LAST));
    for file in files {
        let target = dir.join(file.file_name().expect("a file in the staging folder has a name"));
        fs::rename(&file, &target).with_context(|| format!("cannot move {} to {}", file.display(), target.display()))?;
    }
    fs::remove_dir(&staging).with_context(|| format!("cannot remove {}", staging.display()))
}

/// Files a run writes; an existing directory holding any of them is refused unless forced.
const RUN_FILES: [&str; 3] = ["config.toml", "metrics.jsonl", "eval.csv"];

/// How long each log file was when a checkpoint was written; resuming cuts the files back to
/// these lengths, which drops whatever was logged after the checkpoint (it is logged again)
/// and a line half-written by a killed run.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct LogLengths {
    /// Bytes of `metrics.jsonl`.
    pub metrics: u64,
    /// Bytes of `eval.csv`.
    pub eval: u64,
    /// File name of the TensorBoard event file.
    pub events_file: String,
    /// Bytes of that event file.
    pub events: u64,
}

/// One evaluation of the deterministic policy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalResult {
    /// Environment steps trained when the evaluation ran.
    pub step: u64,
    /// Mean undiscounted return over the evaluation episodes.
    pub return_mean: f64,
    /// Population standard deviation of those returns.
    pub return_std: f64,
    /// Mean episode length.
    pub length_mean: f64,
    /// The agent's estimation bias on the evaluation's episodes; `None` for an agent without
    /// value estimates (and in checkpoints written before d2q measured it).
    #[serde(default)]
    pub bias: Option<EstimationBias>,
}

impl EvalResult {
    /// The evaluation's named numbers in `eval.csv`'s column order after `step`; a bias value
    /// that could not be measured is `None` (an empty field, a `null`-free JSON row).
    pub fn columns(&self) -> Vec<(&'static str, Option<f64>)> {
        let mut columns = vec![("return_mean", Some(self.return_mean)), ("return_std", Some(self.return_std)), ("length_mean", Some(self.length_mean))];
        columns.extend(self.bias.iter().flat_map(EstimationBias::columns));
        columns
    }
}

/// An open run directory with its log files.
pub struct RunDir {
    path: PathBuf,
    metrics: BufWriter<File>,
    eval: BufWriter<File>,
    /// `eval.csv`'s columns after `step`, once its header is written: a run resumed from before
    /// a column existed (the bias columns) keeps its header, and its rows keep to it.
    eval_columns: Option<Vec<String>>,
    events: EventFile,
}

impl RunDir {
    /// Creates `path` and its log files and writes `config_toml` into it.
    ///
    /// Refuses a directory that already holds a run unless `force` is set, so no earlier result
    /// is overwritten by accident. A forced run also removes the old run's TensorBoard event
    /// files, which TensorBoard would otherwise show mixed with the new ones.
    pub fn create(path: &Path, config_toml: &str, force: bool) -> anyhow::Result<Self> {
        Self::ensure_free(path, force)?;
        fs::create_dir_all(path).with_context(|| format!("cannot create run directory {}", path.display()))?;
        if force {
            remove_event_files(path)?;
            // An old run's checkpoints would otherwise be what `--resume` finds.
            Checkpoints::new(path, 1).prune(0)?;
        }
        let create = |name: &str| -> anyhow::Result<BufWriter<File>> {
            let file = path.join(name);
            Ok(BufWriter::new(File::create(&file).with_context(|| format!("cannot create {}", file.display()))?))
        };
        fs::write(path.join("config.toml"), config_toml).with_context(|| format!("cannot write {}/config.toml", path.display()))?;
        let metrics = create("metrics.jsonl")?;
        // A forced run's machine.log and resources.csv start again with it, as its other logs do.
        drop(create(MACHINE_LOG)?);
        if force {
            let _ = fs::remove_file(path.join(RESOURCES_FILE));
        }
        // The header comes with the first row, whose columns say what the agent measures.
        let eval = create("eval.csv")?;
        let events = EventFile::create(path)?;
        Ok(Self { path: path.to_owned(), metrics, eval, eval_columns: None, events })
    }

    /// Reopens the run in `path` to continue it from a checkpoint: cuts each log file back to
    /// its length in `lengths` and appends from there, and rewrites `config.toml` (atomically)
    /// with `config_toml`.
    ///
    /// # Errors
    /// If a log file is missing or shorter than at the checkpoint (it was edited or replaced);
    /// then no file is changed.
    pub fn reopen(path: &Path, config_toml: &str, lengths: &LogLengths) -> anyhow::Result<Self> {
        let files = [("metrics.jsonl", lengths.metrics), ("eval.csv", lengths.eval), (lengths.events_file.as_str(), lengths.events)];
        for (name, len) in files {
            let file = path.join(name);
            let actual = fs::metadata(&file).with_context(|| format!("cannot resume: {} is missing", file.display()))?.len();
            anyhow::ensure!(
                actual >= len,
                "cannot resume: {} has {actual} bytes, fewer than the {len} it had at the checkpoint (was it edited or replaced?)",
                file.display()
            );
        }
        write_atomically(&path.join("config.toml"), config_toml.as_bytes()).with_context(|| format!("cannot write {}/config.toml", path.display()))?;
        let open = |name: &str, len: u64| -> anyhow::Result<File> {
            let file = path.join(name);
            let handle = File::options().append(true).open(&file).with_context(|| format!("cannot open {}", file.display()))?;
            handle.set_len(len).with_context(|| format!("cannot truncate {}", file.display()))?;
            Ok(handle)
        };
        let metrics = BufWriter::new(open("metrics.jsonl", lengths.metrics)?);
        let eval_path = path.join("eval.csv");
        let header = fs::read_to_string(&eval_path).with_context(|| format!("cannot read {}", eval_path.display()))?;
        let eval_columns = header.lines().next().filter(|_| lengths.eval > 0).map(|line| line.split(',').skip(1).map(str::to_owned).collect());
        let eval = BufWriter::new(open("eval.csv", lengths.eval)?);
        let events_path = path.join(&lengths.events_file);
        let events = EventFile::append(events_path, open(&lengths.events_file, lengths.events)?);
        Ok(Self { path: path.to_owned(), metrics, eval, eval_columns, events })
    }

    /// Appends a line to `machine.log`: the step the run starts or resumes at and the machine it
    /// runs on ([`machine::log_line`]). Not cut back on resume: it is the run's history.
    pub fn record_machine(&self, step: u64) -> anyhow::Result<()> {
        let file = self.path.join(MACHINE_LOG);
        let mut log = File::options().create(true).append(true).open(&file).with_context(|| format!("cannot open {}", file.display()))?;
        writeln!(log, "{}", machine::log_line(step)).with_context(|| format!("cannot write {}", file.display()))
    }

    /// Appends a row to `resources.csv` (creating it with its header), flushed at once so the
    /// series survives a killed run. Not cut back on resume, as `machine.log` is not.
    pub fn record_resources(&self, sample: &ResourceSample) -> anyhow::Result<()> {
        let file = self.path.join(RESOURCES_FILE);
        let new = !file.exists();
        let mut log = File::options().create(true).append(true).open(&file).with_context(|| format!("cannot open {}", file.display()))?;
        let header = if new { format!("{RESOURCES_HEADER}\n") } else { String::new() };
        writeln!(log, "{header}{}", sample.csv_line()).with_context(|| format!("cannot write {}", file.display()))
    }

    /// Flushes every log file and returns their lengths, for a checkpoint.
    pub fn lengths(&mut self) -> anyhow::Result<LogLengths> {
        self.flush()?;
        let len = |file: &Path| fs::metadata(file).map(|m| m.len()).with_context(|| format!("cannot stat {}", file.display()));
        let events_file = self.events.path().file_name().and_then(|n| n.to_str()).context("event file name")?.to_owned();
        Ok(LogLengths {
            metrics: len(&self.path.join("metrics.jsonl"))?,
            eval: len(&self.path.join("eval.csv"))?,
            events: len(self.events.path())?,
            events_file,
        })
    }

    /// Adds scalars to the TensorBoard event file only (wall-clock numbers such as throughput,
    /// which would make `metrics.jsonl` differ between identical runs).
    pub fn log_tensorboard(&mut self, step: u64, scalars: &[(String, f64)]) -> anyhow::Result<()> {
        self.events.scalars(step, scalars)
    }

    /// Fails if `path` already holds a run and `force` is not set.
    pub fn ensure_free(path: &Path, force: bool) -> anyhow::Result<()> {
        if force {
            return Ok(());
        }
        match RUN_FILES.iter().map(|f| path.join(f)).find(|f| f.exists()) {
            Some(existing) => anyhow::bail!(
                "run directory {} already holds a run ({} exists); choose another --run-dir, or pass --force to overwrite it",
                path.display(),
                existing.display()
            ),
            None => Ok(()),
        }
    }

    /// The directory.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends one JSON object to `metrics.jsonl`, and its numbers to the TensorBoard event file
    /// as scalars tagged `<kind>/<name>` (`train/critic_loss`, `eval/return_mean`) at its `step`.
    pub fn log(&mut self, row: &serde_json::Map<String, serde_json::Value>) -> anyhow::Result<()> {
        let cannot = || format!("cannot write {}/metrics.jsonl", self.path.display());
        serde_json::to_writer(&mut self.metrics, row).with_context(cannot)?;
        self.metrics.write_all(b"\n").with_context(cannot)?;
        let kind = row.get("kind").and_then(|k| k.as_str()).unwrap_or("metrics");
        let step = row.get("step").and_then(|s| s.as_u64()).unwrap_or(0);
        let scalars: Vec<(String, f64)> =
            row.iter().filter(|(name, _)| name.as_str() != "step").filter_map(|(name, value)| Some((format!("{kind}/{name}"), value.as_f64()?))).collect();
        if !scalars.is_empty() {
            self.events.scalars(step, &scalars)?;
        }
        Ok(())
    }

    /// Appends an evaluation to `eval.csv` and `metrics.jsonl`, and flushes both so a crash
    /// never loses a finished evaluation.
    pub fn log_eval(&mut self, eval: &EvalResult) -> anyhow::Result<()> {
        let columns = eval.columns();
        let cannot = || format!("cannot write {}/eval.csv", self.path.display());
        if self.eval_columns.is_none() {
            let names: Vec<String> = columns.iter().map(|(name, _)| (*name).to_owned()).collect();
            writeln!(self.eval, "step,{}", names.join(",")).with_context(cannot)?;
            self.eval_columns = Some(names);
        }
        let header = self.eval_columns.as_deref().unwrap_or_default();
        let value_of = |name: &str| columns.iter().find(|(n, _)| *n == name).and_then(|(_, v)| *v);
        let fields: Vec<String> = header.iter().map(|name| value_of(name).map_or(String::new(), |v| v.to_string())).collect();
        writeln!(self.eval, "{},{}", eval.step, fields.join(",")).with_context(cannot)?;
        let mut row = serde_json::Map::new();
        row.insert("kind".into(), "eval".into());
        row.insert("step".into(), eval.step.into());
        for (name, value) in columns {
            if let Some(value) = value {
                row.insert(name.into(), value.into());
            }
        }
        self.log(&row)?;
        self.flush()
    }

    /// Flushes the log files.
    pub fn flush(&mut self) -> anyhow::Result<()> {
        let name = |file: &str| format!("cannot write {}/{file}", self.path.display());
        self.metrics.flush().with_context(|| name("metrics.jsonl"))?;
        self.eval.flush().with_context(|| name("eval.csv"))?;
        self.events.flush()
    }
}

/// Removes the TensorBoard event files of an earlier run in `dir`.
fn remove_event_files(dir: &Path) -> anyhow::Result<()> {
    for entry in fs::read_dir(dir).with_context(|| format!("cannot read run directory {}", dir.display()))? {
        let path = entry?.path();
        if path.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with(EVENT_FILE_PREFIX)) {
            fs::remove_file(&path).with_context(|| format!("cannot remove the old event file {}", path.display()))?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refuses_to_overwrite_a_run_unless_forced() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("r");
        let mut rd = RunDir::create(&run, "steps = 1\n", false).unwrap();
        rd.log_eval(&EvalResult { step: 5, return_mean: -1.5, return_std: 0.5, length_mean: 200.0, bias: None }).unwrap();
        drop(rd);
        let err = RunDir::create(&run, "steps = 2\n", false).err().unwrap().to_string();
        assert!(err.contains("already holds a run") && err.contains("--force"), "{err}");
        assert_eq!(fs::read_to_string(run.join("config.toml")).unwrap(), "steps = 1\n", "refusal leaves files untouched");
        assert_eq!(fs::read_to_string(run.join("eval.csv")).unwrap(), "step,return_mean,return_std,length_mean\n5,-1.5,0.5,200\n");
        let metrics = fs::read_to_string(run.join("metrics.jsonl")).unwrap();
        assert_eq!(metrics, "{\"kind\":\"eval\",\"step\":5,\"return_mean\":-1.5,\"return_std\":0.5,\"length_mean\":200.0}\n");
        RunDir::create(&run, "steps = 2\n", true).unwrap();
        assert_eq!(fs::read_to_string(run.join("config.toml")).unwrap(), "steps = 2\n");
    }

    #[test]
    fn reopening_cuts_the_logs_back_to_the_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("r");
        let mut rd = RunDir::create(&run, "steps = 1\n", false).unwrap();
        let eval = |step| EvalResult { step, return_mean: -1.0, return_std: 0.0, length_mean: 1.0, bias: None };
        rd.log_eval(&eval(0)).unwrap();
        let lengths = rd.lengths().unwrap();
        let before = fs::read_to_string(run.join("metrics.jsonl")).unwrap();
        rd.log_eval(&eval(10)).unwrap();
        drop(rd);
        // A killed run can leave half a line.
        fs::OpenOptions::new().append(true).open(run.join("metrics.jsonl")).unwrap().write_all(b"{\"kind\":\"tr").unwrap();

        let mut rd = RunDir::reopen(&run, "steps = 2\n", &lengths).unwrap();
        assert_eq!(fs::read_to_string(run.join("metrics.jsonl")).unwrap(), before, "rows after the checkpoint and the half line are gone");
        rd.log_eval(&eval(10)).unwrap();
        drop(rd);
        assert_eq!(fs::read_to_string(run.join("eval.csv")).unwrap().lines().count(), 3, "header, step 0, step 10 once");
        assert_eq!(fs::read_to_string(run.join("config.toml")).unwrap(), "steps = 2\n");
        let events = event_file::tests::decode(&event_files(&run)[0]);
        assert_eq!(events.iter().map(|e| e.step).collect::<Vec<_>>(), [0, 0, 10], "version record, eval 0, eval 10 once");

        // A log shorter than at the checkpoint was tampered with: refuse, change nothing.
        fs::write(run.join("eval.csv"), "step\n").unwrap();
        let err = RunDir::reopen(&run, "steps = 3\n", &lengths).err().unwrap().to_string();
        assert!(err.contains("eval.csv has 5 bytes, fewer than"), "{err}");
        assert_eq!(fs::read_to_string(run.join("config.toml")).unwrap(), "steps = 2\n");
    }

    #[test]
    fn a_run_resumed_from_before_the_bias_columns_keeps_its_header() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("r");
        let mut rd = RunDir::create(&run, "steps = 1\n", false).unwrap();
        rd.log_eval(&EvalResult { step: 0, return_mean: -1.0, return_std: 0.0, length_mean: 1.0, bias: None }).unwrap();
        let lengths = rd.lengths().unwrap();
        drop(rd);
        let bias = EstimationBias { states: 3, mean: Some(0.5), std: Some(0.25), normalized: Some(0.1), twins: None };
        let mut rd = RunDir::reopen(&run, "steps = 2\n", &lengths).unwrap();
        rd.log_eval(&EvalResult { step: 10, return_mean: -2.0, return_std: 0.0, length_mean: 1.0, bias: Some(bias) }).unwrap();
        drop(rd);
        let eval = fs::read_to_string(run.join("eval.csv")).unwrap();
        assert_eq!(eval, "step,return_mean,return_std,length_mean\n0,-1,0,1\n10,-2,0,1\n", "the old header's columns only");
        let metrics = fs::read_to_string(run.join("metrics.jsonl")).unwrap();
        assert!(metrics.lines().last().unwrap().contains("\"bias_mean\":0.5"), "the bias still reaches metrics.jsonl: {metrics}");
    }

    #[test]
    fn machine_log_keeps_a_line_per_start_and_resume_until_a_forced_run() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("r");
        let mut rd = RunDir::create(&run, "steps = 1\n", false).unwrap();
        rd.record_machine(0).unwrap();
        let lengths = rd.lengths().unwrap();
        drop(rd);
        RunDir::reopen(&run, "steps = 2\n", &lengths).unwrap().record_machine(5000).unwrap();
        let log = fs::read_to_string(run.join(MACHINE_LOG)).unwrap();
        assert_eq!(log, format!("{}\n{}\n", machine::log_line(0), machine::log_line(5000)));
        drop(RunDir::create(&run, "steps = 3\n", true).unwrap());
        assert_eq!(fs::read_to_string(run.join(MACHINE_LOG)).unwrap(), "", "a forced run starts its own history");
    }

    #[test]
    fn resources_csv_gets_a_header_once_keeps_its_rows_on_resume_and_restarts_when_forced() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("r");
        let mut rd = RunDir::create(&run, "steps = 1\n", false).unwrap();
        let sample = |step| ResourceSample { step, steps_per_sec: None, rss_mib: Some(100.0), run_dir_mib: 1.0, checkpoint_write_s: None };
        rd.record_resources(&sample(0)).unwrap();
        let lengths = rd.lengths().unwrap();
        rd.record_resources(&sample(10_000)).unwrap();
        drop(rd);
        RunDir::reopen(&run, "steps = 2\n", &lengths).unwrap().record_resources(&sample(0)).unwrap();
        let text = fs::read_to_string(run.join(RESOURCES_FILE)).unwrap();
        let steps: Vec<&str> = text.lines().map(|line| line.split(',').next().unwrap()).collect();
        assert_eq!(steps, ["step", "0", "10000", "0"], "the stopped process's rows stay, the resumed one's follow");
        drop(RunDir::create(&run, "steps = 3\n", true).unwrap());
        assert!(!run.join(RESOURCES_FILE).exists(), "a forced run starts its own series");
    }

    fn event_files(dir: &Path) -> Vec<PathBuf> {
        let mut files: Vec<PathBuf> =
            fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).filter(|p| p.file_name().unwrap().to_str().unwrap().starts_with(EVENT_FILE_PREFIX)).collect();
        files.sort();
        files
    }

    #[test]
    fn train_and_eval_rows_reach_the_tensorboard_event_file() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("r");
        let mut rd = RunDir::create(&run, "steps = 1\n", false).unwrap();
        let mut row = serde_json::Map::new();
        row.insert("kind".into(), "train".into());
        row.insert("step".into(), 1000.into());
        row.insert("critic_loss".into(), 0.5.into());
        row.insert("info.x_velocity".into(), (-2.0).into());
        rd.log(&row).unwrap();
        rd.log_eval(&EvalResult { step: 5000, return_mean: -150.25, return_std: 3.5, length_mean: 200.0, bias: None }).unwrap();
        drop(rd);

        let files = event_files(&run);
        assert_eq!(files.len(), 1, "{files:?}");
        let events = event_file::tests::decode(&files[0]);
        assert_eq!(events.len(), 3, "version record, one train row, one eval row");
        assert_eq!(events[0].file_version.as_deref(), Some("brain.Event:2"));
        assert_eq!(events[1].step, 1000);
        assert_eq!(events[1].scalars, [("train/critic_loss".to_owned(), 0.5), ("train/info.x_velocity".to_owned(), -2.0)]);
        assert_eq!(events[2].step, 5000);
        let eval_tags: Vec<(&str, f32)> = events[2].scalars.iter().map(|(t, v)| (t.as_str(), *v)).collect();
        assert_eq!(eval_tags, [("eval/return_mean", -150.25), ("eval/return_std", 3.5), ("eval/length_mean", 200.0)]);
    }

    #[test]
    fn a_forced_run_replaces_the_old_event_files() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("r");
        drop(RunDir::create(&run, "steps = 1\n", false).unwrap());
        let old = event_files(&run);
        // A different name than the new file will get, whatever the clock says.
        fs::rename(&old[0], run.join(format!("{EVENT_FILE_PREFIX}1.d2q"))).unwrap();
        fs::write(run.join("notes.txt"), "mine").unwrap();
        fs::create_dir(run.join("checkpoints")).unwrap();
        fs::write(run.join("checkpoints/step-000000000001.ckpt"), "old").unwrap();
        drop(RunDir::create(&run, "steps = 2\n", true).unwrap());
        assert!(!run.join("checkpoints/step-000000000001.ckpt").exists(), "the old run's checkpoints are gone");
        let files = event_files(&run);
        assert_eq!(files.len(), 1, "{files:?}");
        assert_ne!(files[0], run.join(format!("{EVENT_FILE_PREFIX}1.d2q")), "the old run's events are gone");
        assert_eq!(fs::read_to_string(run.join("notes.txt")).unwrap(), "mine", "other files stay");
    }
}
