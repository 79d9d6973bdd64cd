//! What a run costs the machine while it trains: its resident memory, the size of its run
//! directory and its throughput, sampled every [`RESOURCES_EVERY`] steps into `resources.csv`.
//!
//! A long run (1M steps, a full replay buffer, checkpoints written many times) must not grow
//! without bound or slow down late; this file is how one tells. Its numbers are wall-clock and
//! machine facts, so they stay out of `metrics.jsonl` (whose bytes the seed alone decides), and
//! the file is not cut back on resume: like `machine.log` it is the run's history, and a resumed
//! process's rows follow the stopped one's, their steps starting again at the checkpoint.

use std::fs;
use std::path::Path;

/// Steps between two samples (and one at the start and one at the end of each process).
pub const RESOURCES_EVERY: u64 = 10_000;

/// The file's name in the run directory.
pub const RESOURCES_FILE: &str = "resources.csv";

/// The file's header line.
pub const RESOURCES_HEADER: &str = "step,steps_per_sec,rss_mib,run_dir_mib,checkpoint_write_s";

/// One row of `resources.csv`.
#[derive(Clone, Debug, PartialEq)]
pub struct ResourceSample {
    /// Environment steps done.
    pub step: u64,
    /// Env steps per second since the previous sample of this process (`None` for its first).
    pub steps_per_sec: Option<f64>,
    /// The process's resident memory (`VmRSS`), in MiB; `None` where `/proc` is missing.
    pub rss_mib: Option<f64>,
    /// Bytes of every file under the run directory, in MiB (checkpoints included).
    pub run_dir_mib: f64,
    /// Seconds it took to write the checkpoint of this step, if one was written.
    pub checkpoint_write_s: Option<f64>,
}

impl ResourceSample {
    /// The sample as a CSV line (no newline); unknown values are empty fields.
    pub fn csv_line(&self) -> String {
        let field = |value: Option<f64>, decimals: usize| value.map_or(String::new(), |v| format!("{v:.decimals$}"));
        format!("{},{},{},{:.1},{}", self.step, field(self.steps_per_sec, 1), field(self.rss_mib, 1), self.run_dir_mib, field(self.checkpoint_write_s, 3))
    }
}

/// This process's resident memory in MiB, from `/proc/self/status`; `None` off Linux.
pub fn resident_mib() -> Option<f64> {
    resident_mib_of(&fs::read_to_string("/proc/self/status").ok()?)
}

/// The `VmRSS` line of a `/proc/<pid>/status` text, in MiB.
pub fn resident_mib_of(status: &str) -> Option<f64> {
    let line = status.lines().find(|line| line.starts_with("VmRSS:"))?;
    let kib: f64 = line.trim_start_matches("VmRSS:").trim().trim_end_matches("kB").trim().parse().ok()?;
    Some(kib / 1024.0)
}

/// The bytes of every regular file under `dir` (following no links), in MiB; files that vanish
/// while it walks (a checkpoint being pruned) count as nothing.
pub fn dir_mib(dir: &Path) -> f64 {
    fn bytes(dir: &Path) -> u64 {
        let Ok(entries) = fs::read_dir(dir) else { return 0 };
        entries
            .flatten()
            .map(|entry| match entry.file_type() {
                Ok(kind) if kind.is_dir() => bytes(&entry.path()),
                Ok(kind) if kind.is_file() => entry.metadata().map_or(0, |m| m.len()),
                _ => 0,
            })
            .sum()
    }
    bytes(dir) as f64 / (1024.0 * 1024.0)
}

/// The training time a `resources.csv` accounts for: the steps its samples cover and the
/// wall-clock seconds they took (each sample with a rate covers the steps since the sample before
/// it, so a resumed process's first sample adds nothing), and the newest sample's step and rate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrainingTime {
    /// Steps trained over all the samples with a rate (steps trained twice after a kill count twice).
    pub steps: u64,
    /// Seconds those steps took.
    pub seconds: f64,
    /// The step of the newest sample.
    pub last_step: u64,
    /// The newest sample's rate, the pace of the last up to [`RESOURCES_EVERY`] steps.
    pub last_rate: Option<f64>,
}

/// [`TrainingTime`] of a `resources.csv` text; `None` when it has no sample. Lines that are not
/// `step,steps_per_sec,...` (the header, a line cut short by a kill) are passed over.
pub fn training_time(csv: &str) -> Option<TrainingTime> {
    let samples: Vec<(u64, Option<f64>)> = csv
        .lines()
        .filter(|line| line.split(',').count() == RESOURCES_HEADER.split(',').count())
        .filter_map(|line| {
            let mut fields = line.split(',');
            let step = fields.next()?.trim().parse::<u64>().ok()?;
            let rate = fields.next()?.trim();
            let rate = if rate.is_empty() { None } else { Some(rate.parse::<f64>().ok().filter(|r| r.is_finite() && *r > 0.0)?) };
            Some((step, rate))
        })
        .collect();
    let &(last_step, last_rate) = samples.last()?;
    let mut time = TrainingTime { steps: 0, seconds: 0.0, last_step, last_rate };
    for pair in samples.windows(2) {
        let ((before, _), (step, rate)) = (pair[0], pair[1]);
        if let Some(rate) = rate {
            let steps = step.saturating_sub(before);
            time.steps += steps;
            time.seconds += steps as f64 / rate;
        }
    }
    Some(time)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_training_time_adds_each_samples_steps_over_its_rate() {
        // 10k random steps at 2000/s, 10k at 100/s, killed and resumed at 15k (its first sample
        // has no rate), 5k at 50/s.
        let csv = format!("{RESOURCES_HEADER}\n0,,300.0,0.0,\n10000,2000.0,350.0,0.0,\n20000,100.0,350.0,8.0,0.1\n15000,,310.0,8.0,\n20000,50.0,320.0,8.0,\n");
        let time = training_time(&csv).unwrap();
        assert_eq!(time, TrainingTime { steps: 25_000, seconds: 5.0 + 100.0 + 100.0, last_step: 20_000, last_rate: Some(50.0) });
        let cut_short = format!("{RESOURCES_HEADER}\n0,,300.0,0.0,\n10000,20");
        assert_eq!(training_time(&cut_short), Some(TrainingTime { steps: 0, seconds: 0.0, last_step: 0, last_rate: None }));
        assert_eq!(training_time(RESOURCES_HEADER), None);
    }

    #[test]
    fn resident_memory_is_read_from_the_vmrss_line() {
        let status = "Name:\td2q\nVmPeak:\t  999 kB\nVmRSS:\t  204800 kB\nThreads:\t3\n";
        assert_eq!(resident_mib_of(status), Some(200.0));
        assert_eq!(resident_mib_of("Name:\td2q\n"), None);
        assert!(resident_mib().is_some_and(|mib| mib > 1.0), "this test process has a resident set");
    }

    #[test]
    fn a_directory_counts_its_files_and_subfolders() {
        let dir = tempfile::tempdir().unwrap();
        fs::write(dir.path().join("a"), vec![0_u8; 1024 * 1024]).unwrap();
        fs::create_dir(dir.path().join("checkpoints")).unwrap();
        fs::write(dir.path().join("checkpoints/b"), vec![0_u8; 512 * 1024]).unwrap();
        assert_eq!(dir_mib(dir.path()), 1.5);
        assert_eq!(dir_mib(&dir.path().join("missing")), 0.0);
    }

    #[test]
    fn a_sample_is_one_csv_line_with_empty_unknowns() {
        let sample = ResourceSample { step: 10_000, steps_per_sec: Some(171.26), rss_mib: Some(812.04), run_dir_mib: 3.26, checkpoint_write_s: None };
        assert_eq!(sample.csv_line(), "10000,171.3,812.0,3.3,");
        assert_eq!(RESOURCES_HEADER.split(',').count(), sample.csv_line().split(',').count());
        let first = ResourceSample { step: 0, steps_per_sec: None, rss_mib: None, run_dir_mib: 0.0, checkpoint_write_s: Some(1.5) };
        assert_eq!(first.csv_line(), "0,,,0.0,1.500");
    }
}
