//! Published results that `d2q report --reference FILE` sets beside its own: a paper's table of
//! max average returns (mean ± std over its seeds) read from a small TOML file, and each report
//! row tested against the published row of its algorithm by Welch's t-test on the summaries.
//!
//! ```toml
//! name = "paper"                       # rows read `td3 (paper)`
//! source = "the D2Q paper's Table 1: max average return over 5 trials of 1M samples, Gym v2"
//! seeds = 5                            # the runs behind each published mean
//! steps = 1000000                      # optional: the budget of each run, which the report checks
//!
//! [max_average_return.td3]             # an algorithm, as the report's row labels name it
//! HalfCheetah = [9636.95, 859.06]      # a task (matches the column HalfCheetah-v5): [mean, std]
//! Ant = 1005.3                         # or the mean alone, when the table gives no std
//! ```

use std::fs;
use std::path::Path;

use crate::report::CellStats;
use crate::statistics::{self, Summary, WelchTest};

/// A reference file: a published table's max average returns.
#[derive(Clone, Debug, PartialEq)]
pub struct PublishedTable {
    /// Short name, appended to its rows' labels (`paper`).
    pub name: String,
    /// Where the numbers come from, in words.
    pub source: String,
    /// Runs (seeds) behind each published mean.
    pub seeds: usize,
    /// Environment steps of each published run, when the file says.
    pub steps: Option<u64>,
    /// Its numbers, by algorithm then task, in the file's order of algorithms (sorted by name).
    pub rows: Vec<PublishedResult>,
}

/// One published number: an algorithm's max average return on a task.
#[derive(Clone, Debug, PartialEq)]
pub struct PublishedResult {
    /// The algorithm, as a report row label names it (`td3`).
    pub algo: String,
    /// The task without its version (`HalfCheetah`): the published env's version may not be ours.
    pub task: String,
    /// Mean over the seeds.
    pub mean: f64,
    /// Standard deviation over the seeds, when published.
    pub std: Option<f64>,
}

/// A report row against the published row of its algorithm on one env.
#[derive(Clone, Debug, PartialEq)]
pub struct AgainstPublished {
    /// The report row's label.
    pub label: String,
    /// The env (the report's column).
    pub env: String,
    /// The published number it is compared with.
    pub published: PublishedResult,
    /// The row's mean minus the published mean.
    pub difference: f64,
    /// Welch's test, when both sides have a spread and two runs or more.
    pub test: Option<WelchTest>,
}

/// The task an env name is: without a `gym:` prefix and a `-vN` version (`gym:Hopper-v5` is
/// `Hopper`), so that a table of v2 tasks sits beside v5 columns.
pub fn task_of(env: &str) -> &str {
    let name = env.strip_prefix("gym:").unwrap_or(env);
    match name.rsplit_once("-v") {
        Some((task, version)) if !version.is_empty() && version.chars().all(|c| c.is_ascii_digit()) => task,
        _ => name,
    }
}

impl PublishedTable {
    /// Reads a reference file.
    ///
    /// # Errors
    /// A file that cannot be read or is not TOML, a missing or unknown key, a number that is not
    /// a finite mean or `[mean, std]` with `std >= 0`: one line naming the file and the key.
    pub fn read(path: &Path) -> anyhow::Result<PublishedTable> {
        let shown = path.display();
        let text = fs::read_to_string(path)
            .map_err(|e| anyhow::anyhow!("--reference {shown}: cannot read it ({e}); give a TOML file of published results (configs/references/)"))?;
        let table: toml::Table = text.parse().map_err(|e: toml::de::Error| anyhow::anyhow!("--reference {shown}: not TOML: {}", e.message()))?;
        for key in table.keys() {
            anyhow::ensure!(
                matches!(key.as_str(), "name" | "source" | "seeds" | "steps" | "max_average_return"),
                "--reference {shown}: unknown key `{key}`; a reference file has name, source, seeds, steps (optional) and [max_average_return.ALGO] tables"
            );
        }
        let text_of = |key: &str| match table.get(key) {
            Some(toml::Value::String(s)) if !s.trim().is_empty() => Ok(s.clone()),
            _ => Err(anyhow::anyhow!("--reference {shown}: `{key}` must be a non-empty string")),
        };
        let (name, source) = (text_of("name")?, text_of("source")?);
        let seeds = match table.get("seeds") {
            Some(toml::Value::Integer(n)) if *n >= 1 => *n as usize,
            _ => anyhow::bail!("--reference {shown}: `seeds` must be the number of runs behind each published mean, 1 or more"),
        };
        let steps = match table.get("steps") {
            None => None,
            Some(toml::Value::Integer(n)) if *n >= 1 => Some(*n as u64),
            Some(_) => anyhow::bail!("--reference {shown}: `steps` must be the environment steps of each published run, 1 or more"),
        };
        let Some(toml::Value::Table(algos)) = table.get("max_average_return") else {
            anyhow::bail!("--reference {shown}: no [max_average_return.ALGO] table; add one per algorithm, a `Task = [mean, std]` line per task");
        };
        let mut rows = Vec::new();
        for (algo, tasks) in algos {
            let toml::Value::Table(tasks) = tasks else {
                anyhow::bail!("--reference {shown}: `max_average_return.{algo}` must be a table of `Task = [mean, std]` lines");
            };
            for (task, value) in tasks {
                let number = |v: &toml::Value| v.as_float().or(v.as_integer().map(|i| i as f64)).filter(|x| x.is_finite());
                let (mean, std) = match value {
                    toml::Value::Array(pair) if pair.len() == 2 => (number(&pair[0]), number(&pair[1]).filter(|s| *s >= 0.0).map(Some)),
                    other => (number(other), Some(None)),
                };
                let (Some(mean), Some(std)) = (mean, std) else {
                    anyhow::bail!("--reference {shown}: `max_average_return.{algo}.{task}` = {value}: give [mean, std] (std >= 0) or the mean alone");
                };
                rows.push(PublishedResult { algo: algo.clone(), task: task.clone(), mean, std });
            }
        }
        Ok(PublishedTable { name, source, seeds, steps, rows })
    }

    /// The published result of `algo` on `env`'s task, if the table has one.
    pub fn find(&self, algo: &str, env: &str) -> Option<&PublishedResult> {
        self.rows.iter().find(|r| r.algo.eq_ignore_ascii_case(algo) && r.task == task_of(env))
    }

    /// The table's algorithms with a result on some of `envs`, in its order.
    pub fn algos_on(&self, envs: &[String]) -> Vec<&str> {
        let mut algos: Vec<&str> = Vec::new();
        for row in self.rows.iter().filter(|r| envs.iter().any(|env| task_of(env) == r.task)) {
            if !algos.contains(&row.algo.as_str()) {
                algos.push(&row.algo);
            }
        }
        algos
    }

    /// Each report cell whose label is an algorithm of the table, against its published result:
    /// the difference of the means and Welch's test, the report's population std over its `n`
    /// seeds taken to the sample std (times `sqrt(n / (n - 1))`) and the published std read as a
    /// sample std over [`PublishedTable::seeds`].
    pub fn compare(&self, stats: &[CellStats]) -> Vec<AgainstPublished> {
        stats
            .iter()
            .filter_map(|cell| {
                let published = self.find(&cell.label, &cell.env)?;
                let (mean, population_std) = cell.max_average;
                let n = cell.seeds;
                let ours = Summary { mean, std: if n > 1 { population_std * (n as f64 / (n - 1) as f64).sqrt() } else { 0.0 }, n };
                let test = published.std.and_then(|std| statistics::welch_t_test(ours, Summary { mean: published.mean, std, n: self.seeds }));
                Some(AgainstPublished {
                    label: cell.label.clone(),
                    env: cell.env.clone(),
                    published: published.clone(),
                    difference: mean - published.mean,
                    test,
                })
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::statistics::Interval;

    fn write(text: &str) -> (tempfile::TempDir, std::path::PathBuf) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ref.toml");
        fs::write(&path, text).unwrap();
        (dir, path)
    }

    #[test]
    fn tasks_drop_their_version_and_the_gym_prefix() {
        assert_eq!(task_of("HalfCheetah-v5"), "HalfCheetah");
        assert_eq!(task_of("gym:Hopper-v2"), "Hopper");
        assert_eq!(task_of("Pendulum-v1"), "Pendulum");
        assert_eq!(task_of("my-env"), "my-env", "no version");
    }

    #[test]
    fn a_reference_file_reads_means_with_and_without_std() {
        let (_dir, path) =
            write("name = \"paper\"\nsource = \"Table 1\"\nseeds = 5\n\n[max_average_return.td3]\nHalfCheetah = [9636.95, 859.06]\nReacher = -3.6\nInvertedPendulum = [1000, 0]\n");
        let table = PublishedTable::read(&path).unwrap();
        assert_eq!((table.name.as_str(), table.source.as_str(), table.seeds, table.steps), ("paper", "Table 1", 5, None));
        assert_eq!(
            table.find("TD3", "HalfCheetah-v5"),
            Some(&PublishedResult { algo: "td3".into(), task: "HalfCheetah".into(), mean: 9636.95, std: Some(859.06) })
        );
        assert_eq!(table.find("td3", "Reacher-v5").map(|r| (r.mean, r.std)), Some((-3.6, None)));
        assert_eq!(table.find("td3", "InvertedPendulum-v5").map(|r| (r.mean, r.std)), Some((1000.0, Some(0.0))), "integers are numbers");
        assert_eq!(table.find("d2q", "HalfCheetah-v5"), None);
        assert_eq!(table.algos_on(&["Hopper-v5".into()]), Vec::<&str>::new());
    }

    #[test]
    fn the_shipped_table_1_reads_with_every_task_of_the_paper() {
        let table = PublishedTable::read(Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/references/paper-table1.toml"))).unwrap();
        assert_eq!((table.seeds, table.steps), (5, Some(1_000_000)));
        let tasks = |algo: &str| table.rows.iter().filter(|r| r.algo == algo).count();
        assert_eq!([tasks("d2q"), tasks("td3"), tasks("ddpg"), tasks("ppo"), tasks("sac")], [7, 7, 7, 7, 4], "SAC: NA on three tasks");
        let envs: Vec<String> =
            ["HalfCheetah", "Hopper", "Walker2d", "Ant", "Reacher", "InvertedPendulum", "InvertedDoublePendulum"].iter().map(|t| format!("{t}-v5")).collect();
        assert!(envs.iter().all(|env| table.find("d2q", env).is_some() && table.find("td3", env).is_some()), "Gymnasium's task names");
        assert_eq!(table.find("d2q", "HalfCheetah-v5").map(|r| (r.mean, r.std)), Some((9958.3, Some(935.70))));
        assert_eq!(table.find("td3", "Hopper-v5").map(|r| (r.mean, r.std)), Some((3223.75, Some(514.2))));
    }

    #[test]
    fn bad_reference_files_are_one_line_errors_naming_the_key() {
        let base = "name = \"paper\"\nsource = \"Table 1\"\nseeds = 5\n";
        for (text, expected) in [
            (
                format!("{base}[max_average_return.td3]\nHopper = [1, -2]\n"),
                "`max_average_return.td3.Hopper` = [1, -2]: give [mean, std] (std >= 0) or the mean alone",
            ),
            (format!("{base}[max_average_return.td3]\nHopper = \"high\"\n"), "`max_average_return.td3.Hopper` = \"high\""),
            (format!("{base}colour = 1\n"), "unknown key `colour`"),
            (base.to_owned(), "no [max_average_return.ALGO] table"),
            ("name = \"paper\"\nseeds = 5\n".to_owned(), "`source` must be a non-empty string"),
            (base.replace("seeds = 5", "seeds = 0"), "`seeds` must be the number of runs"),
            (format!("{base}steps = \"1M\"\n[max_average_return.td3]\nHopper = 1\n"), "`steps` must be the environment steps"),
            ("name = \n".to_owned(), "not TOML"),
        ] {
            let (_dir, path) = write(&text);
            let err = PublishedTable::read(&path).unwrap_err().to_string();
            assert!(err.starts_with(&format!("--reference {}: ", path.display())) && err.contains(expected) && !err.contains('\n'), "{err}");
        }
        let err = PublishedTable::read(Path::new("/nonexistent/ref.toml")).unwrap_err().to_string();
        assert!(err.contains("cannot read it"), "{err}");
    }

    #[test]
    fn rows_of_a_published_algorithm_get_the_difference_and_welchs_test() {
        let (_dir, path) =
            write("name = \"paper\"\nsource = \"Table 1\"\nseeds = 5\n[max_average_return.d2q]\nHopper = [8.0, 3.0]\n[max_average_return.td3]\nHopper = 7.0\n");
        let table = PublishedTable::read(&path).unwrap();
        let cell = |label: &str, mean: f64, population_std: f64, seeds: usize| CellStats {
            label: label.into(),
            env: "Hopper-v5".into(),
            seeds,
            max_average: (mean, population_std),
            final_return: (0.0, 0.0),
            iqm: Interval { estimate: 0.0, low: 0.0, high: 0.0 },
            failures: None,
        };
        // Population std sqrt(3) over 4 seeds is the sample std 2: the hand-worked test of
        // statistics::welch_t_test (10 ± 2 over 4 against 8 ± 3 over 5).
        let stats = [cell("d2q", 10.0, 3.0_f64.sqrt(), 4), cell("td3", 9.0, 1.0, 3), cell("lambda=2", 10.0, 1.0, 5)];
        let against = table.compare(&stats);
        assert_eq!(against.len(), 2, "lambda=2 names no algorithm of the table");
        let d2q = &against[0];
        assert_eq!((d2q.label.as_str(), d2q.difference), ("d2q", 2.0));
        let expected = statistics::welch_t_test(Summary { mean: 10.0, std: 2.0, n: 4 }, Summary { mean: 8.0, std: 3.0, n: 5 }).unwrap();
        let test = d2q.test.unwrap();
        assert!((test.t - expected.t).abs() < 1e-12 && (test.df - expected.df).abs() < 1e-9 && (test.p_value - expected.p_value).abs() < 1e-12);
        assert_eq!((against[1].difference, against[1].test), (2.0, None), "no published std, no test");
    }
}
