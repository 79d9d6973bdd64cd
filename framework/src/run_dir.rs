//! The run directory: the resolved config, the metrics logs and the final weights of one run.
//!
//! ```text
//! runs/td3-Pendulum-v1-seed0/
//!   config.toml     every setting the run used, defaults included (re-run it with --config)
//!   metrics.jsonl   one JSON object per line: "train" (averaged update metrics) and "eval" rows
//!   eval.csv        step, return_mean, return_std, length_mean
//!   *.safetensors   final weights of every network
//! ```

use std::fs::{self, File};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::Context;

/// Files a run writes; an existing directory holding any of them is refused unless forced.
const RUN_FILES: [&str; 3] = ["config.toml", "metrics.jsonl", "eval.csv"];

/// One evaluation of the deterministic policy.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalResult {
    /// Environment steps trained when the evaluation ran.
    pub step: u64,
    /// Mean undiscounted return over the evaluation episodes.
    pub return_mean: f64,
    /// Population standard deviation of those returns.
    pub return_std: f64,
    /// Mean episode length.
    pub length_mean: f64,
}

/// An open run directory with its log files.
pub struct RunDir {
    path: PathBuf,
    metrics: BufWriter<File>,
    eval: BufWriter<File>,
}

impl RunDir {
    /// Creates `path` and its log files and writes `config_toml` into it.
    ///
    /// Refuses a directory that already holds a run unless `force` is set, so no earlier result
    /// is overwritten by accident.
    pub fn create(path: &Path, config_toml: &str, force: bool) -> anyhow::Result<Self> {
        Self::ensure_free(path, force)?;
        fs::create_dir_all(path).with_context(|| format!("cannot create run directory {}", path.display()))?;
        let create = |name: &str| -> anyhow::Result<BufWriter<File>> {
            let file = path.join(name);
            Ok(BufWriter::new(File::create(&file).with_context(|| format!("cannot create {}", file.display()))?))
        };
        fs::write(path.join("config.toml"), config_toml).with_context(|| format!("cannot write {}/config.toml", path.display()))?;
        let metrics = create("metrics.jsonl")?;
        let mut eval = create("eval.csv")?;
        writeln!(eval, "step,return_mean,return_std,length_mean")?;
        Ok(Self { path: path.to_owned(), metrics, eval })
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

    /// Appends one JSON object to `metrics.jsonl`.
    pub fn log(&mut self, row: &serde_json::Map<String, serde_json::Value>) -> anyhow::Result<()> {
        serde_json::to_writer(&mut self.metrics, row)?;
        self.metrics.write_all(b"\n")?;
        Ok(())
    }

    /// Appends an evaluation to `eval.csv` and `metrics.jsonl`, and flushes both so a crash
    /// never loses a finished evaluation.
    pub fn log_eval(&mut self, eval: &EvalResult) -> anyhow::Result<()> {
        writeln!(self.eval, "{},{},{},{}", eval.step, eval.return_mean, eval.return_std, eval.length_mean)?;
        let mut row = serde_json::Map::new();
        row.insert("kind".into(), "eval".into());
        row.insert("step".into(), eval.step.into());
        row.insert("return_mean".into(), eval.return_mean.into());
        row.insert("return_std".into(), eval.return_std.into());
        row.insert("length_mean".into(), eval.length_mean.into());
        self.log(&row)?;
        self.flush()
    }

    /// Flushes the log files.
    pub fn flush(&mut self) -> anyhow::Result<()> {
        self.metrics.flush()?;
        self.eval.flush()?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refuses_to_overwrite_a_run_unless_forced() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("r");
        let mut rd = RunDir::create(&run, "steps = 1\n", false).unwrap();
        rd.log_eval(&EvalResult { step: 5, return_mean: -1.5, return_std: 0.5, length_mean: 200.0 }).unwrap();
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
}
