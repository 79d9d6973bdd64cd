//! What the learning tests of d2q's crates share: the kernels every run is pinned to, and a
//! `d2q train` process that is stopped as soon as its curve shows what the test asserts.

use std::fs::{self, File};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

/// The code paths MKL, libtorch and oneDNN take, pinned to AVX2 whatever the CPU offers.
///
/// Why: each library picks its kernels by CPU (AVX-512 here), and kernels of other widths
/// round sums in another order. A run is a chaotic function of its rounding, so a seed that
/// learns by 20,000 steps on one CPU may stay pinned at an action bound on another (measured:
/// TD3 seed 0 on InvertedPendulum-v5 learned by 13,000 steps with AVX-512 kernels and never
/// with these). Pinned, the seeds of the learning tests should take the same path on every
/// x86-64 CPU with AVX2 (MKL's conditional numerical reproducibility promises it; d2q's own
/// loops compute the same with or without AVX-512), so that their thresholds hold on CI's
/// machines as on the ones they were measured on.
pub const SAME_KERNELS_ON_EVERY_CPU: [(&str, &str); 3] = [("MKL_CBWR", "AVX2"), ("ATEN_CPU_CAPABILITY", "avx2"), ("ONEDNN_MAX_CPU_ISA", "AVX2")];

/// `(step, return_mean)` of every complete row of `run`'s `eval.csv` (none before it exists).
pub fn eval_curve(run: &Path) -> Vec<(u64, f64)> {
    let text = fs::read_to_string(run.join("eval.csv")).unwrap_or_default();
    // A row still being written has no newline yet.
    let complete = &text[..text.rfind('\n').map_or(0, |end| end + 1)];
    complete
        .lines()
        .skip(1)
        .map(|line| {
            let mut fields = line.split(',');
            let step = fields.next().and_then(|s| s.parse().ok());
            let mean = fields.next().and_then(|s| s.parse().ok());
            step.zip(mean).unwrap_or_else(|| panic!("{}: a row of eval.csv reads `{line}`", run.display()))
        })
        .collect()
}

/// Runs `train` (a `d2q train ... --run-dir RUN`, kernels pinned) and returns its evaluation
/// curve, stopping the process as soon as an evaluation's mean return is above `learned`: a
/// test that asserts "the best evaluation is above `learned`" needs nothing after that one, and
/// the budget's remaining steps are most of the suite's time. `D2Q_LEARNING_FULL=1` trains the
/// whole budget instead (to measure the curves the tests' comments record).
///
/// # Panics
/// When the process fails; the message holds its stderr.
pub fn train_until_learned(mut train: Command, run: &Path, learned: f64) -> Vec<(u64, f64)> {
    let stderr_path = run.with_extension("stderr");
    let stderr = File::create(&stderr_path).expect("the run's stderr file can be created");
    let mut child = train.envs(SAME_KERNELS_ON_EVERY_CPU).stdout(Stdio::null()).stderr(stderr).spawn().expect("d2q starts");
    let stop_early = std::env::var_os("D2Q_LEARNING_FULL").is_none();
    loop {
        if let Some(status) = child.try_wait().expect("the run can be waited for") {
            let stderr = fs::read_to_string(&stderr_path).unwrap_or_default();
            assert!(status.success(), "{train:?} failed: {stderr}");
            return eval_curve(run);
        }
        let curve = eval_curve(run);
        if stop_early && curve.iter().any(|&(_, mean)| mean > learned) {
            // Killed, not interrupted: an interrupt would write a checkpoint nobody reads.
            let _ = child.kill();
            let _ = child.wait();
            return curve;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_curve_skips_a_row_still_being_written() {
        let dir = std::env::temp_dir().join(format!("d2q-test-support-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        assert!(eval_curve(&dir).is_empty());
        fs::write(dir.join("eval.csv"), "step,return_mean,return_std,length_mean\n0,-1350.5,20,200\n1000,-80").unwrap();
        assert_eq!(eval_curve(&dir), [(0, -1350.5)]);
        fs::write(dir.join("eval.csv"), "step,return_mean,return_std,length_mean\n0,-1350.5,20,200\n1000,-80.25,3,200\n").unwrap();
        assert_eq!(eval_curve(&dir), [(0, -1350.5), (1000, -80.25)]);
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_run_that_learns_is_stopped_and_a_failing_one_reports_its_stderr() {
        let dir = std::env::temp_dir().join(format!("d2q-test-support-run-{}", std::process::id()));
        let run = dir.join("run");
        fs::create_dir_all(&run).unwrap();
        // A stand-in for `d2q train`: one evaluation above the threshold, then it would sleep
        // for a minute; it must be stopped long before.
        let mut learns = Command::new("sh");
        learns.arg("-c").arg("printf 'step,return_mean\\n0,-900\\n1000,-100\\n' > eval.csv; sleep 60").current_dir(&run);
        let started = std::time::Instant::now();
        assert_eq!(train_until_learned(learns, &run, -300.0), [(0, -900.0), (1000, -100.0)]);
        assert!(started.elapsed() < Duration::from_secs(30));
        fs::remove_file(run.join("eval.csv")).unwrap();
        let mut fails = Command::new("sh");
        fails.arg("-c").arg("echo 'error: no such env' >&2; exit 2").current_dir(&run);
        let panic = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| train_until_learned(fails, &run, -300.0))).unwrap_err();
        assert!(panic.downcast_ref::<String>().is_some_and(|m| m.contains("error: no such env")));
        fs::remove_dir_all(&dir).unwrap();
    }
}
