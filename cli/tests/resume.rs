//! `d2q train` stopped by SIGKILL, Ctrl-C or SIGTERM resumes with `--resume` and ends exactly
//! where an uninterrupted run ends; bad input, including bad checkpoints and resumes that would
//! change what is trained, gives one line and leaves every existing file as it was.

use std::fs;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;

mod common;
use common::{assert_one_line_error, assert_run_error, d2q, snapshot, spawn_d2q, wait_for_checkpoint, words, write};

/// A Pendulum-v1 TD3 run of about three seconds, checkpointing every 500 steps.
const RUN: &str = "train --algo td3 --env Pendulum-v1 --steps 3000 --seed 1 --quiet --set start_steps=200 --set checkpoint_every=500 --set eval_episodes=2 --set eval_every=1000 --set log_every=100 --set agent.hidden=[32,32]";

fn run_args(run_dir: &str) -> Vec<&str> {
    words(RUN).into_iter().chain(["--run-dir", run_dir]).collect()
}

/// Steps of the `kind` rows of a `metrics.jsonl`, every line parsed as JSON.
fn steps(metrics: &str, kind: &str) -> Vec<u64> {
    metrics
        .lines()
        .map(|line| serde_json::from_str::<serde_json::Value>(line).unwrap_or_else(|e| panic!("{e}: {line}")))
        .filter(|row| row["kind"] == kind)
        .map(|row| row["step"].as_u64().unwrap())
        .collect()
}

/// An uninterrupted run of [`RUN`], trained once per test binary, to compare against.
fn reference() -> &'static Path {
    static REFERENCE: std::sync::OnceLock<(tempfile::TempDir, PathBuf)> = std::sync::OnceLock::new();
    let (_, path) = REFERENCE.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let out = d2q(&run_args("reference"), dir.path());
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let path = dir.path().join("reference");
        (dir, path)
    });
    path
}

fn assert_matches_reference(run_dir: &Path) {
    let metrics = fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
    assert_eq!(steps(&metrics, "train"), (1..=30).map(|k| k * 100).collect::<Vec<_>>(), "every train row once, in order");
    assert_eq!(steps(&metrics, "eval"), [0, 1000, 2000, 3000], "every evaluation once");
    assert_eq!(metrics, fs::read_to_string(reference().join("metrics.jsonl")).unwrap(), "the same numbers as an uninterrupted run");
    for file in ["eval.csv", "actor.safetensors", "critic.safetensors", "actor_target.safetensors", "critic_target.safetensors"] {
        assert!(fs::read(run_dir.join(file)).unwrap() == fs::read(reference().join(file)).unwrap(), "{file} differs");
    }
}

/// Starts [`RUN`] in a new folder and kills it (SIGKILL) once it has checkpointed `step`.
fn killed_after_checkpoint(step: u64) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let mut child = spawn_d2q(&run_args("run"), dir.path());
    let run_dir = dir.path().join("run");
    wait_for_checkpoint(&run_dir, step, &mut child);
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    (dir, run_dir)
}

#[test]
fn a_run_killed_with_sigkill_resumes_and_logs_every_step_once() {
    let (dir, run_dir) = killed_after_checkpoint(1000);
    let metrics = fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
    assert!(steps(&metrics, "eval").contains(&1000), "the kill came after the checkpoint at 1000");

    let out = d2q(&["train", "--resume", "run", "--quiet"], dir.path());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("resuming run at step "), "{stderr}");
    assert_matches_reference(&run_dir);
}

#[test]
fn a_half_written_last_line_is_dropped_on_resume() {
    let (dir, run_dir) = killed_after_checkpoint(500);
    // What a kill in the middle of a write leaves.
    fs::OpenOptions::new().append(true).open(run_dir.join("metrics.jsonl")).unwrap().write_all(b"{\"kind\":\"train\",\"st").unwrap();
    let out = d2q(&["train", "--resume", "run", "--quiet"], dir.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_matches_reference(&run_dir);
}

/// A disk that fills, for real: the run under a file-size limit (`ulimit -f`) that the first
/// checkpoints fit and a later one does not (the replay buffer in it grows with the steps). The
/// run stops at that write with one line naming the file and the cause, the earlier checkpoint and
/// the log lines stay, and `--resume` without the limit ends as the uninterrupted run does.
#[test]
fn a_checkpoint_write_that_fails_stops_the_run_and_resume_continues_once_there_is_room() {
    let full = fs::metadata(reference().join("checkpoints/step-000000003000.ckpt")).unwrap().len();
    let limit_kib = full * 65 / 100 / 1024;
    let dir = tempfile::tempdir().unwrap();
    // bash's `ulimit -f` counts KiB (POSIX sh's counts 512-byte blocks).
    let out = Command::new("bash")
        .arg("-c")
        .arg(format!("ulimit -f {limit_kib} && exec \"$0\" \"$@\""))
        .arg(env!("CARGO_BIN_EXE_d2q"))
        .args(run_args("run"))
        .current_dir(dir.path())
        .output()
        .unwrap();
    assert_run_error(&out, &["cannot write checkpoint run/checkpoints/step-", "File too large"]);
    let run_dir = dir.path().join("run");
    let left: Vec<String> = fs::read_dir(run_dir.join("checkpoints")).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
    assert!(
        !left.is_empty() && left.iter().all(|name| name.ends_with(".ckpt") && !name.starts_with('.')),
        "an earlier checkpoint and no partial file: {left:?}"
    );
    let metrics = fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
    assert!(metrics.ends_with('\n') && steps(&metrics, "train").len() < 30, "complete lines, stopped early");

    let out = d2q(&["train", "--resume", "run", "--quiet"], dir.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_matches_reference(&run_dir);
}

#[test]
fn ctrl_c_and_sigterm_checkpoint_say_how_to_resume_and_exit_130() {
    for signal in ["INT", "TERM"] {
        let dir = tempfile::tempdir().unwrap();
        let mut child = spawn_d2q(&run_args("run"), dir.path());
        let run_dir = dir.path().join("run");
        wait_for_checkpoint(&run_dir, 500, &mut child);
        let status = Command::new("kill").arg(format!("-{signal}")).arg(child.id().to_string()).status().unwrap();
        assert!(status.success());
        let out = child.wait_with_output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(130), "SIG{signal}: {stderr}");
        let last = stderr.lines().last().unwrap_or_default();
        assert!(last.starts_with("interrupted after step ") && last.ends_with("continue with: d2q train --resume run"), "SIG{signal}: {stderr}");
        let step: u64 = last["interrupted after step ".len()..].split(';').next().unwrap().parse().unwrap();
        assert!(run_dir.join(format!("checkpoints/step-{step:012}.ckpt")).exists(), "SIG{signal}: the checkpoint of step {step}");
        let metrics = fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
        assert_eq!(steps(&metrics, "train").last().copied(), Some(step / 100 * 100), "SIG{signal}: the logs were flushed up to the stop");

        let out = d2q(&["train", "--resume", "run", "--quiet"], dir.path());
        assert!(out.status.success(), "SIG{signal}: {}", String::from_utf8_lossy(&out.stderr));
        assert_matches_reference(&run_dir);
    }
}

#[test]
fn a_finished_run_resumed_with_more_steps_trains_on() {
    let dir = tempfile::tempdir().unwrap();
    let args: Vec<&str> = run_args("run").into_iter().map(|a| if a == "3000" { "2000" } else { a }).collect();
    assert!(d2q(&args, dir.path()).status.success());
    let out = d2q(&["train", "--resume", "run", "--quiet"], dir.path());
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("already finished its 2000 steps"));
    let out = d2q(&["train", "--resume", "run", "--steps", "3000", "--quiet"], dir.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let metrics = fs::read_to_string(dir.path().join("run/metrics.jsonl")).unwrap();
    assert_eq!(steps(&metrics, "train"), (1..=30).map(|k| k * 100).collect::<Vec<_>>());
    let config = fs::read_to_string(dir.path().join("run/config.toml")).unwrap();
    assert!(config.contains("steps = 3000"), "config.toml shows the new length: {config}");
}

#[test]
fn bad_input_gives_one_line_and_leaves_every_file_untouched() {
    let dir = tempfile::tempdir().unwrap();
    let cwd = dir.path();
    let short: Vec<&str> = run_args("run").into_iter().map(|a| if a == "3000" { "600" } else { a }).collect();
    assert!(d2q(&short, cwd).status.success());
    for damaged in ["corrupt", "truncated"] {
        let copy = cwd.join(damaged);
        fs::create_dir_all(copy.join("checkpoints")).unwrap();
        for file in snapshot(&cwd.join("run")).keys() {
            fs::copy(file, copy.join(file.strip_prefix(cwd.join("run")).unwrap())).unwrap();
        }
    }
    let checkpoint = |run: &str| cwd.join(run).join("checkpoints/step-000000000600.ckpt");
    let mut bytes = fs::read(checkpoint("corrupt")).unwrap();
    let middle = bytes.len() / 2;
    bytes[middle] ^= 1;
    fs::write(checkpoint("corrupt"), bytes).unwrap();
    let bytes = fs::read(checkpoint("truncated")).unwrap();
    fs::write(checkpoint("truncated"), &bytes[..bytes.len() - 1000]).unwrap();
    let malformed = write(cwd, "malformed.toml", "steps = 100\nseed = = 3\n");
    let unknown = write(cwd, "unknown.toml", "algo = \"td3\"\n\n[agent]\nbatch_sise = 64\n");
    let before = snapshot(cwd);
    let (malformed_at, unknown_at) = (format!("{malformed}:2:8: invalid TOML"), format!("{unknown}:4:"));

    let cases: Vec<(Vec<&str>, Vec<&str>)> = vec![
        (vec!["train", "--config", &malformed, "--run-dir", "new"], vec![&malformed_at]),
        (vec!["train", "--config", &unknown, "--run-dir", "new"], vec![&unknown_at, "unknown field `batch_sise`"]),
        (vec!["train", "--set", "agent.lr=fast", "--run-dir", "new"], vec!["--set agent.lr=fast", "expected a number"]),
        (vec!["train", "--set", "agent.tau=0", "--run-dir", "new"], vec!["--set agent.tau=0", "must be in (0, 1]"]),
        (vec!["train", "--set", "agent.tau=1.5", "--run-dir", "new"], vec!["--set agent.tau=1.5", "must be in (0, 1]"]),
        (vec!["train", "--set", "agent.gamma=1.0", "--run-dir", "new"], vec!["--set agent.gamma=1.0", "must be in [0, 1)"]),
        (vec!["train", "--algo", "d2q", "--set", "agent.lambda=-0.1", "--run-dir", "new"], vec!["--set agent.lambda=-0.1", "non-negative"]),
        (
            vec!["train", "--set", "agent.batch_size=256", "--set", "agent.buffer_size=100", "--run-dir", "new"],
            vec!["agent.buffer_size", "must be at least batch_size (256)"],
        ),
        (short.clone(), vec!["already holds a run", "--force"]),
        (vec!["train", "--resume", "corrupt", "--steps", "900"], vec!["step-000000000600.ckpt is corrupt (checksum mismatch)", "cannot be resumed"]),
        (vec!["train", "--resume", "truncated", "--steps", "900"], vec!["step-000000000600.ckpt is truncated", "cannot be resumed"]),
        (vec!["train", "--resume", "run", "--set", "agent.hidden=[64, 64]"], vec!["`agent.hidden`: is [64, 64] here but [32, 32] in the run being resumed"]),
        (vec!["train", "--resume", "run", "--algo", "d2q"], vec!["--resume run: `algo`: is \"d2q\" here but \"td3\" in the run being resumed"]),
        (vec!["train", "--resume", "run", "--env", "InvertedPendulum-v5"], vec!["`env`: is \"InvertedPendulum-v5\" here but \"Pendulum-v1\""]),
        (vec!["train", "--resume", "run", "--seed", "2"], vec!["`seed`: is 2 here but 1"]),
        (vec!["train", "--resume", "run", "--steps", "300"], vec!["the checkpoint is at step 600, past steps = 300"]),
        (vec!["train", "--resume", "nowhere"], vec!["--resume nowhere: no run there"]),
    ];
    for (args, needles) in &cases {
        let out = d2q(args, cwd);
        assert_one_line_error(&out, needles);
        assert!(snapshot(cwd) == before, "`d2q {}` changed a file", args.join(" "));
    }
}

#[test]
fn a_run_stopped_before_its_final_weights_gets_them_from_its_final_checkpoint() {
    // Killed after its last checkpoint, before its final weights were written (a Ray test's
    // killed driver hit this under load): the curve is complete and the weights are missing. A
    // sweep resumes it, and the resume writes the weights the run would have written.
    let dir = tempfile::tempdir().unwrap();
    let sweep = "algo = \"td3\"\nenv = \"Pendulum-v1\"\nsteps = 600\nstart_steps = 200\neval_every = 300\neval_episodes = 1\ncheckpoint_every = 300\n\n[agent]\nhidden = [16, 16]\n\n[sweep]\nseeds = \"0\"\n";
    fs::write(dir.path().join("one.toml"), sweep).unwrap();
    let args = ["sweep", "one.toml", "--jobs", "1", "--out", "sw", "--quiet"];
    assert!(d2q(&args, dir.path()).status.success());
    let run = dir.path().join("sw/runs/seed0");
    let weights: Vec<(PathBuf, Vec<u8>)> = snapshot(&run).into_iter().filter(|(path, _)| path.extension().is_some_and(|e| e == "safetensors")).collect();
    assert_eq!(weights.len(), 4, "actor, critic and their targets");
    for (path, _) in &weights {
        fs::remove_file(path).unwrap();
    }
    let dry = String::from_utf8_lossy(&d2q(&[&args[..], &["--dry-run"]].concat(), dir.path()).stdout).into_owned();
    assert!(dry.contains("seed0  resume"), "{dry}");
    let out = d2q(&args, dir.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for (path, bytes) in &weights {
        assert!(fs::read(path).unwrap() == *bytes, "{} as the run wrote it", path.display());
    }
    assert!(!run.join(".final-weights").exists(), "no staging folder left");
    let dry = String::from_utf8_lossy(&d2q(&[&args[..], &["--dry-run"]].concat(), dir.path()).stdout).into_owned();
    assert!(dry.contains("seed0  skip (finished)"), "{dry}");
}
