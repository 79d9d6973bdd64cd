//! Helpers shared by the CLI's integration tests: run the `d2q` binary, check one-line errors.

#![allow(dead_code)] // each test file uses its own subset

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

/// Runs the `d2q` binary with `args` in `cwd`.
pub fn d2q(args: &[&str], cwd: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_d2q")).args(args).current_dir(cwd).output().expect("d2q starts")
}

/// The commit of the repository the tests run in, as d2q names it (`git rev-parse --short=12
/// HEAD`); `None` outside a git checkout, where d2q names none.
pub fn repository_commit() -> Option<String> {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let out = Command::new("git").arg("-C").arg(repo).args(["rev-parse", "--short=12", "HEAD"]).output().ok()?;
    out.status.success().then(|| String::from_utf8_lossy(&out.stdout).trim().to_owned())
}

/// A command line split at spaces: `words("train --steps 300")`.
pub fn words(line: &str) -> Vec<&str> {
    line.split_whitespace().collect()
}

/// Asserts a failed command: exit code 1, exactly one line on stderr starting with `error:` and
/// containing every `needle`, no panic.
pub fn assert_one_line_error(out: &Output, needles: &[&str]) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "stderr: {stderr}");
    assert!(!stderr.contains("panicked") && !stderr.contains("backtrace"), "no panic: {stderr}");
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "one line: {stderr}");
    assert!(lines[0].starts_with("error: "), "{stderr}");
    for needle in needles {
        assert!(lines[0].contains(needle), "`{needle}` in: {stderr}");
    }
}

/// Asserts a run that failed once training had been announced: exit code 1, no panic, the
/// announcement and then one `error:` line containing every `needle`.
pub fn assert_run_error(out: &Output, needles: &[&str]) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "stderr: {stderr}");
    assert!(!stderr.contains("panicked") && !stderr.contains("backtrace") && !stderr.contains("Traceback"), "no panic: {stderr}");
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    let (error, before) = lines.split_last().expect("an error line");
    assert!(before.iter().all(|l| l.starts_with("training ")), "only the announcement before the error: {stderr}");
    assert!(error.starts_with("error: "), "{stderr}");
    for needle in needles {
        assert!(error.contains(needle), "`{needle}` in: {stderr}");
    }
}

/// Writes `text` to `dir/name`; returns the path as a string.
pub fn write(dir: &Path, name: &str, text: &str) -> String {
    let path = dir.join(name);
    fs::write(&path, text).unwrap();
    path.to_str().unwrap().to_owned()
}

/// Every file under `dir` with its bytes, but the lock files (`d2q.lock`: who last held a run's or
/// a sweep's lock, rewritten by every writer that gets it, not a result).
pub fn snapshot(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut files = BTreeMap::new();
    let mut stack = vec![dir.to_owned()];
    while let Some(folder) = stack.pop() {
        for entry in fs::read_dir(&folder).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else if path.file_name().is_some_and(|name| name != d2q_framework::run::dir_lock::LOCK_FILE) {
                files.insert(path.clone(), fs::read(&path).unwrap());
            }
        }
    }
    files
}

/// Starts the `d2q` binary with `args` in `cwd` without waiting for it; its stderr is captured
/// (for tests that stop it with a signal), its stdout dropped.
pub fn spawn_d2q(args: &[&str], cwd: &Path) -> Child {
    Command::new(env!("CARGO_BIN_EXE_d2q")).args(args).current_dir(cwd).stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap()
}

/// Polls `found` until it gives a value, while `child` keeps running (`seconds` at most).
pub fn wait_until<T>(child: &mut Child, what: &str, seconds: u64, mut found: impl FnMut() -> Option<T>) -> T {
    let deadline = Instant::now() + Duration::from_secs(seconds);
    loop {
        if let Some(value) = found() {
            return value;
        }
        assert!(child.try_wait().unwrap().is_none(), "the process ended before {what}");
        assert!(Instant::now() < deadline, "no {what} after {seconds} s");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Waits until `run_dir` holds the checkpoint of `step`, while `child` (the run, or the sweep
/// that trains it) keeps running.
pub fn wait_for_checkpoint(run_dir: &Path, step: u64, child: &mut Child) {
    let path = run_dir.join(format!("checkpoints/step-{step:012}.ckpt"));
    wait_until(child, &format!("checkpoint {}", path.display()), 120, || path.exists().then_some(()));
}
