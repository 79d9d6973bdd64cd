//! The `d2q` binary end to end: bad input gives one line on stderr and a non-zero exit, never a
//! panic; a small run writes a complete run directory.

use std::fs;
use std::path::Path;
use std::process::{Command, Output};

mod common;
use common::{assert_one_line_error, assert_run_error, d2q, words, write};

#[test]
fn unknown_algorithm_lists_the_known_ones() {
    let dir = tempfile::tempdir().unwrap();
    let out = d2q(&["train", "--algo", "td4", "--env", "Pendulum-v1"], dir.path());
    assert_one_line_error(&out, &["--algo td4", "unknown algorithm `td4`", "known: ", "td3"]);
    assert!(!dir.path().join("runs").exists(), "nothing written");
}

#[test]
fn the_version_names_the_commit_d2q_was_built_from() {
    let out = d2q(&["--version"], Path::new("."));
    assert!(out.status.success());
    let printed = String::from_utf8_lossy(&out.stdout);
    match common::repository_commit() {
        // `+changes` follows when the code differs from the commit.
        Some(head) => assert!(printed.starts_with(&format!("d2q 0.1.0 (commit {head}")), "{printed}"),
        None => assert_eq!(printed.trim(), "d2q 0.1.0"),
    }
}

#[test]
fn unknown_critic_lists_the_known_ones() {
    let dir = tempfile::tempdir().unwrap();
    let out = d2q(&["train", "--algo", "d2q", "--set", "agent.critic=layernorm-mlp"], dir.path());
    assert_one_line_error(&out, &["--set agent.critic=layernorm-mlp", "unknown critic `layernorm-mlp`", "known: mlp"]);
}

/// Numbers an env's types accept but its physics cannot use are refused before anything is
/// written, naming the key.
#[test]
fn non_finite_and_out_of_range_env_options_name_their_key() {
    let dir = tempfile::tempdir().unwrap();
    for (env, setting, message) in [
        ("Pendulum-v1", "env_options.g=nan", "must be finite, got NaN"),
        ("Hopper-v5", "env_options.healthy_z_range=[2.0, 0.7]", "its low end must not exceed its high end"),
        ("HalfCheetah-v5", "env_options.reset_noise_scale=-0.1", "must be a non-negative number"),
        ("InvertedPendulum-v5", "env_options.reset_noise_scale=-1", "must be a non-negative number, got -1"),
    ] {
        let out = d2q(&["train", "--env", env, "--set", setting], dir.path());
        assert_one_line_error(&out, &[&format!("--set {setting}: "), message]);
        assert!(!dir.path().join("runs").exists(), "nothing written for {setting}");
    }
}

/// A run that asks for more memory than the machine has is refused before anything is
/// allocated or written, at the key that sizes the largest part (these once aborted, panicked in
/// libtorch, or were killed by the kernel).
#[test]
fn a_run_that_cannot_fit_in_memory_is_one_line_naming_the_key() {
    let dir = tempfile::tempdir().unwrap();
    for (setting, key) in [
        ("agent.buffer_size=100000000000", "lower agent.buffer_size"),
        ("agent.hidden=[100000,100000]", "lower agent.hidden"),
        ("agent.hidden=[2000000000]", "lower agent.hidden"),
    ] {
        let out = d2q(&["train", "--algo", "td3", "--steps", "300", "--set", setting], dir.path());
        assert_one_line_error(&out, &[&format!("--set {setting}: needs about "), "this machine allows about", key]);
        assert!(!dir.path().join("runs").exists(), "nothing written for {setting}");
    }
}

#[test]
fn unknown_env_lists_the_native_ones_and_the_gym_prefix() {
    let dir = tempfile::tempdir().unwrap();
    let out = d2q(&["train", "--env", "Pendulum-v9"], dir.path());
    assert_one_line_error(&out, &["unknown env `Pendulum-v9`", "Pendulum-v1", "Hopper-v5", "Ant-v5", "gym:<id>"]);
}

#[test]
fn bad_env_options_name_the_key_and_its_line() {
    let dir = tempfile::tempdir().unwrap();
    let config = write(dir.path(), "c.toml", "env = \"Hopper-v5\"\n\n[env_options]\nxml_file = \"./missing.xml\"\n");
    assert_one_line_error(&d2q(&["train", "--config", &config], dir.path()), &[&format!("{config}:4:"), "env_options.xml_file", "does not exist"]);
    let out = d2q(&["train", "--env", "Ant-v5", "--set", "env_options.healthy_z=1"], dir.path());
    assert_one_line_error(&out, &["--set env_options.healthy_z=1", "unknown field `healthy_z`"]);
    assert!(!dir.path().join("runs").exists(), "nothing written");
}

#[test]
fn unknown_config_key_names_the_key_and_its_line() {
    let dir = tempfile::tempdir().unwrap();
    let config = write(dir.path(), "c.toml", "algo = \"td3\"\nsteps = 100\n\n[agent]\nlr = 0.001\nbatch_sise = 64\n");
    let out = d2q(&["train", "--config", &config], dir.path());
    assert_one_line_error(&out, &[&format!("{config}:6:"), "agent.batch_sise", "unknown field `batch_sise`", "batch_size"]);
    let config = write(dir.path(), "d.toml", "stepz = 100\n");
    assert_one_line_error(&d2q(&["train", "--config", &config], dir.path()), &[&format!("{config}:1:"), "unknown field `stepz`"]);
}

#[test]
fn missing_config_file() {
    let dir = tempfile::tempdir().unwrap();
    let out = d2q(&["train", "--config", "no/such.toml"], dir.path());
    assert_one_line_error(&out, &["config file no/such.toml not found"]);
}

#[test]
fn malformed_toml_shows_line_and_column() {
    let dir = tempfile::tempdir().unwrap();
    let config = write(dir.path(), "bad.toml", "steps = 100\nseed = = 3\n");
    assert_one_line_error(&d2q(&["train", "--config", &config], dir.path()), &[&format!("{config}:2:"), "invalid TOML"]);
}

#[test]
fn negative_batch_size_in_file_and_in_set() {
    let dir = tempfile::tempdir().unwrap();
    let config = write(dir.path(), "c.toml", "[agent]\nbatch_size = -5\n");
    assert_one_line_error(&d2q(&["train", "--config", &config], dir.path()), &[&format!("{config}:2:"), "agent.batch_size", "non-negative integer"]);
    let out = d2q(&["train", "--set", "agent.batch_size=-5"], dir.path());
    assert_one_line_error(&out, &["--set agent.batch_size=-5", "non-negative integer"]);
    let out = d2q(&["train", "--set", "agent.batch_size=0"], dir.path());
    assert_one_line_error(&out, &["--set agent.batch_size=0", "at least 1"]);
}

#[test]
fn set_with_a_value_of_the_wrong_type() {
    let dir = tempfile::tempdir().unwrap();
    assert_one_line_error(&d2q(&["train", "--set", "steps=many"], dir.path()), &["--set steps=many", "invalid type: string \"many\""]);
    assert_one_line_error(&d2q(&["train", "--set", "agent.lr=fast"], dir.path()), &["--set agent.lr=fast", "expected a number"]);
    assert_one_line_error(&d2q(&["train", "--set", "agent.tau=2.0"], dir.path()), &["--set agent.tau=2.0", "(0, 1]"]);
}

#[test]
fn list_names_every_shipped_plugin() {
    let dir = tempfile::tempdir().unwrap();
    let out = d2q(&["list"], dir.path());
    assert!(out.status.success());
    let stdout = String::from_utf8(out.stdout).unwrap();
    for name in ["td3", "d2q", "ddpg", "mlp", "uniform", "Pendulum-v1"] {
        assert!(stdout.lines().any(|l| l.trim_start().starts_with(&format!("{name} "))), "{name} in:\n{stdout}");
    }
}

#[test]
fn a_small_run_writes_a_complete_run_directory_and_refuses_to_overwrite_it() {
    let dir = tempfile::tempdir().unwrap();
    let args = words("train --algo td3 --env Pendulum-v1 --steps 300 --seed 3 --run-dir run --quiet --set start_steps=100 --set eval_every=200 --set eval_episodes=2 --set log_every=100 --set agent.hidden=[32,32]");
    let out = d2q(&args, dir.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let run = dir.path().join("run");
    let config: toml::Table = toml::from_str(&fs::read_to_string(run.join("config.toml")).unwrap()).unwrap();
    assert_eq!(config["steps"].as_integer(), Some(300));
    assert_eq!(config["seed"].as_integer(), Some(3));
    assert_eq!(config["agent"]["batch_size"].as_integer(), Some(100), "defaults are written out");
    assert_eq!(config["agent"]["hidden"].as_array().unwrap().len(), 2);

    let eval = fs::read_to_string(run.join("eval.csv")).unwrap();
    let steps: Vec<&str> = eval.lines().skip(1).map(|l| l.split(',').next().unwrap()).collect();
    assert_eq!(steps, ["0", "200", "300"], "evaluations before training, every eval_every, and at the end");
    let metrics = fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let train_rows: Vec<&str> = metrics.lines().filter(|l| l.contains("\"kind\":\"train\"")).collect();
    assert_eq!(train_rows.len(), 3);
    assert!(train_rows[2].contains("\"critic_loss\""), "{}", train_rows[2]);
    assert!(!metrics.contains("steps_per_sec"), "no wall-clock numbers in metrics.jsonl: it must be reproducible");
    assert!(!train_rows[0].contains("critic_loss"), "no updates during start_steps");
    for file in ["actor", "critic", "actor_target", "critic_target"] {
        assert!(run.join(format!("{file}.safetensors")).metadata().unwrap().len() > 0);
    }
    let checkpoints: Vec<String> = fs::read_dir(run.join("checkpoints")).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
    assert_eq!(checkpoints, ["step-000000000300.ckpt"], "a finished run keeps its final checkpoint only");

    let before = fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let out = d2q(&args, dir.path());
    assert_one_line_error(&out, &["already holds a run", "--force"]);
    assert_eq!(fs::read_to_string(run.join("metrics.jsonl")).unwrap(), before, "nothing overwritten");
}

// --- gym: envs, bridged from Gymnasium through the venv's Python -----------------------------

/// Folder of the Python module with the bridge's test envs (`gym:d2q_test_envs:<Name>-v0`).
const TEST_ENVS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../envs/tests/python");

fn d2q_with(args: &[&str], cwd: &Path, vars: &[(&str, &str)]) -> Output {
    let mut command = Command::new(env!("CARGO_BIN_EXE_d2q"));
    command.args(args).current_dir(cwd);
    for (key, value) in vars {
        command.env(key, value);
    }
    command.output().expect("d2q starts")
}

#[test]
fn td3_trains_on_a_bridged_gymnasium_pendulum() {
    let dir = tempfile::tempdir().unwrap();
    let args = words("train --algo td3 --env gym:Pendulum-v1 --steps 300 --run-dir run --quiet --set start_steps=100 --set eval_every=200 --set eval_episodes=1 --set agent.hidden=[32,32]");
    let out = d2q(&args, dir.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let eval = fs::read_to_string(dir.path().join("run/eval.csv")).unwrap();
    let rows: Vec<Vec<f64>> = eval.lines().skip(1).map(|l| l.split(',').take(4).map(|v| v.parse().unwrap()).collect()).collect();
    assert_eq!(rows.iter().map(|r| r[0]).collect::<Vec<_>>(), [0.0, 200.0, 300.0], "{eval}");
    // 200-step episodes cut by the time limit: no state has the 459 steps left its return needs.
    assert!(eval.lines().skip(1).all(|l| l.ends_with(",0,,,,,,")), "the bias columns count no state: {eval}");
    for row in &rows {
        assert!((-2000.0..0.0).contains(&row[1]), "a Pendulum return is in (-2000, 0): {eval}");
        assert_eq!(row[3], 200.0, "episodes end at the 200-step time limit: {eval}");
    }
}

#[test]
fn list_shows_the_gym_family() {
    let dir = tempfile::tempdir().unwrap();
    let stdout = String::from_utf8(d2q(&["list"], dir.path()).stdout).unwrap();
    assert!(stdout.lines().any(|l| l.trim_start().starts_with("gym: ") && l.contains("Gymnasium")), "{stdout}");
}

#[test]
fn gym_env_without_gymnasium_says_how_to_get_it() {
    let dir = tempfile::tempdir().unwrap();
    let empty_venv = dir.path().to_str().unwrap();
    let out = d2q_with(&["train", "--env", "gym:Pendulum-v1", "--steps", "10"], dir.path(), &[("D2Q_VENV", empty_venv)]);
    assert_run_error(
        &out,
        &["gymnasium", &format!("the Python venv {empty_venv} (set by D2Q_VENV) cannot import"), "No module named 'gymnasium'", "./setup/setup.sh"],
    );
    assert!(!dir.path().join("runs").exists(), "nothing written");
}

#[test]
fn unknown_gym_id_shows_gymnasiums_message() {
    let dir = tempfile::tempdir().unwrap();
    let out = d2q(&["train", "--env", "gym:Pendulum-v9", "--steps", "10"], dir.path());
    assert_run_error(&out, &["--env gym:Pendulum-v9: VersionNotFound: Environment version `v9` for environment `Pendulum` doesn't exist"]);
    assert_eq!(String::from_utf8_lossy(&out.stderr).matches("gym:Pendulum-v9").count(), 1, "the name is said once");
}

#[test]
fn discrete_gym_env_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let out = d2q(&["train", "--env", "gym:CartPole-v1", "--steps", "10"], dir.path());
    assert_run_error(&out, &["--env gym:CartPole-v1: unsupported action space Discrete(2): d2q trains continuous-action agents"]);
}

#[test]
fn python_exceptions_in_reset_and_step_are_one_line_errors() {
    let dir = tempfile::tempdir().unwrap();
    for (fail_in, error) in [("reset", "reset raised RuntimeError: reset failed on purpose"), ("step", "step raised ValueError: step failed on purpose")] {
        let option = format!("env_options.fail_in={fail_in}");
        let args = ["train", "--env", "gym:d2q_test_envs:Raising-v0", "--steps", "10", "--set", &option, "--run-dir", fail_in];
        let out = d2q_with(&args, dir.path(), &[("PYTHONPATH", TEST_ENVS)]);
        assert_run_error(&out, &[&format!("gym:d2q_test_envs:Raising-v0: {error}"), "d2q_test_envs.py:"]);
    }
}

#[test]
fn gym_envs_find_their_python_whatever_path_holds() {
    // With only /usr/bin on PATH, Python's default start-up would take Debian's standard library.
    let dir = tempfile::tempdir().unwrap();
    let args = words("train --env gym:Pendulum-v1 --steps 20 --quiet --run-dir run --set start_steps=20 --set eval_episodes=1 --set agent.hidden=[8]");
    let out = d2q_with(&args, dir.path(), &[("PATH", "/usr/bin:/bin")]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn a_native_mujoco_run_logs_the_envs_info_numbers() {
    let dir = tempfile::tempdir().unwrap();
    let args = words("train --algo d2q --env Hopper-v5 --steps 200 --run-dir run --quiet --set start_steps=100 --set eval_every=200 --set eval_episodes=1 --set log_every=100 --set agent.hidden=[32,32]");
    let out = d2q(&args, dir.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let metrics = fs::read_to_string(dir.path().join("run/metrics.jsonl")).unwrap();
    let last_train = metrics.lines().rfind(|l| l.contains("\"kind\":\"train\"")).unwrap();
    for key in ["info.x_velocity", "info.reward_survive", "info.reward_ctrl", "corr", "beta"] {
        assert!(last_train.contains(&format!("\"{key}\"")), "{key} in {last_train}");
    }
}

#[test]
fn a_sweep_file_given_to_train_says_to_use_sweep() {
    let dir = tempfile::tempdir().unwrap();
    let config = write(dir.path(), "s.toml", "algo = \"td3\"\n\n[sweep]\nseeds = \"0..2\"\n");
    assert_one_line_error(&d2q(&["train", "--config", &config], dir.path()), &["is a sweep file", "d2q sweep"]);
}

#[test]
fn precision_auto_is_recorded_as_the_precision_the_run_used() {
    // What this CPU offers, read here independently of d2q: bfloat16 instructions or not.
    let cpuinfo = fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let flags = cpuinfo.lines().find(|l| l.starts_with("flags")).unwrap_or_default();
    let has_bf16 = flags.split_whitespace().any(|f| f == "amx_bf16" || f == "avx512_bf16");
    for (device, want) in [("cpu", if has_bf16 { "bf16" } else { "f32" }), ("cuda", "f32")] {
        let dir = tempfile::tempdir().unwrap();
        let command = format!(
            "train --steps 150 --run-dir run --quiet --set device={device} --set agent.precision=auto --set agent.target_precision=auto --set start_steps=100 --set eval_every=150 --set eval_episodes=1 --set agent.hidden=[16,16]"
        );
        let args = words(&command);
        let out = d2q(&args, dir.path());
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let config: toml::Table = toml::from_str(&fs::read_to_string(dir.path().join("run/config.toml")).unwrap()).unwrap();
        assert_eq!(config["agent"]["precision"].as_str(), Some(want), "device {device}: {config:?}");
        assert_eq!(config["agent"]["target_precision"].as_str(), Some(want), "device {device}");
        // The recorded config trains again as it is: no "auto" left to resolve differently.
        let again = d2q(&["train", "--config", "run/config.toml", "--run-dir", "again", "--quiet"], dir.path());
        assert!(again.status.success(), "{}", String::from_utf8_lossy(&again.stderr));
        assert_eq!(fs::read_to_string(dir.path().join("again/eval.csv")).unwrap(), fs::read_to_string(dir.path().join("run/eval.csv")).unwrap());
    }
    assert_one_line_error(&d2q(&["train", "--set", "agent.precision=fast"], Path::new(".")), &["agent.precision", "`fast`", "auto"]);
}

#[test]
fn device_cuda_without_a_gpu_falls_back_to_the_cpu_and_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let args = words(
        "train --steps 150 --run-dir run --quiet --set device=cuda --set start_steps=100 --set eval_every=150 --set eval_episodes=1 --set agent.hidden=[16,16]",
    );
    let out = d2q(&args, dir.path());
    let stderr = String::from_utf8_lossy(&out.stderr);
    if out.status.success() && stderr.contains("warning: device = \"cuda\"") {
        assert!(stderr.contains("training on the CPU"), "{stderr}");
        // The lean CPU install: libtorch's CUDA library lacks the CUDA libraries, and the warning
        // says which and how to install them. A CUDA install on a machine without a GPU: none seen.
        let cpu_only = stderr.contains("libtorch's CUDA library does not load (") && stderr.contains("D2Q_TORCH=cuda");
        assert!(cpu_only || stderr.contains("libtorch sees no CUDA GPU"), "{stderr}");
    } else {
        // A machine whose libtorch sees a GPU trains there without a warning.
        assert!(out.status.success(), "{stderr}");
        assert!(!stderr.contains("warning: device"), "{stderr}");
    }
    let config = fs::read_to_string(dir.path().join("run/config.toml")).unwrap();
    assert!(config.contains("device = \"cuda\""), "the resolved config records the choice");
    assert_one_line_error(&d2q(&["train", "--set", "device=tpu"], dir.path()), &["--set device=tpu", "unknown variant `tpu`"]);
}

#[test]
fn every_algorithm_records_its_estimation_bias_at_every_evaluation() {
    // Hopper's early episodes terminate, so every visited state's return is exact and counts.
    for (algo, twins) in [("td3", true), ("d2q", true), ("ddpg", false), ("sac", true), ("td3-autograd", true), ("d2q-autograd", true)] {
        let dir = tempfile::tempdir().unwrap();
        let line = format!(
            "train --algo {algo} --env Hopper-v5 --steps 200 --run-dir run --quiet --set start_steps=100 --set eval_every=100 --set eval_episodes=2 --set agent.batch_size=32 --set agent.hidden=[16,16]"
        );
        let args = words(&line);
        let out = d2q(&args, dir.path());
        assert!(out.status.success(), "{algo}: {}", String::from_utf8_lossy(&out.stderr));
        let eval = fs::read_to_string(dir.path().join("run/eval.csv")).unwrap();
        let mut lines = eval.lines();
        let header: Vec<&str> = lines.next().unwrap().split(',').collect();
        let mut expected = vec!["step", "return_mean", "return_std", "length_mean", "bias_states", "bias_mean", "bias_std", "bias_normalized"];
        if twins {
            expected.extend(["q1_bias", "q2_bias", "error_corr"]);
        }
        assert_eq!(header, expected, "{algo}");
        let rows: Vec<Vec<f64>> = lines.map(|l| l.split(',').map(|f| f.parse().unwrap()).collect()).collect();
        assert_eq!(rows.len(), 3, "{algo}: evaluations at 0, 100 and 200");
        for row in &rows {
            let (length_mean, states) = (row[3], row[4]);
            assert_eq!(states, 2.0 * length_mean, "{algo}: both terminated episodes count whole: {row:?}");
            assert!(row[5].is_finite() && row[6] >= 0.0, "{algo}: {row:?}");
            if twins {
                assert!((-1.0..=1.0).contains(&row[10]), "{algo}: error_corr is a correlation: {row:?}");
            }
        }
        let metrics = fs::read_to_string(dir.path().join("run/metrics.jsonl")).unwrap();
        let last_eval = metrics.lines().rfind(|l| l.contains("\"kind\":\"eval\"")).unwrap();
        assert!(last_eval.contains("\"bias_mean\"") && last_eval.contains("\"bias_normalized\""), "{algo}: {last_eval}");
    }
}
