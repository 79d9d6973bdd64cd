//! The plugin is selectable by name from d2q's CLI once linked, and D2Q trains with it.

use std::path::Path;
use std::process::Command;

fn run(bin: &str, args: &[&str], cwd: &Path) -> std::process::Output {
    Command::new(bin).args(args).current_dir(cwd).output().expect("binary starts")
}

#[test]
fn d2q_trains_a_few_hundred_steps_with_the_plugin_critic() {
    let dir = tempfile::tempdir().unwrap();
    let bin = env!("CARGO_BIN_EXE_d2q-layernorm");
    let listing = String::from_utf8(run(bin, &["list"], dir.path()).stdout).unwrap();
    assert!(listing.contains("layernorm-mlp"), "{listing}");
    assert!(listing.contains("  mlp "), "d2q's own plugins are linked too:\n{listing}");

    // The plugin and its option come from a config file, as a user writes them.
    let config_file = dir.path().join("layernorm.toml");
    std::fs::write(
        &config_file,
        "algo = \"d2q\"\nenv = \"Pendulum-v1\"\nsteps = 400\nstart_steps = 100\neval_every = 200\neval_episodes = 1\nlog_every = 100\n\n\
         [agent]\nhidden = [32, 32]\n\n[agent.critic]\ntype = \"layernorm-mlp\"\neps = 1e-3\n",
    )
    .unwrap();
    let out = run(bin, &["train", "--config", config_file.to_str().unwrap(), "--run-dir", "run", "--quiet"], dir.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let run_dir = dir.path().join("run");
    let config: toml::Table = toml::from_str(&std::fs::read_to_string(run_dir.join("config.toml")).unwrap()).unwrap();
    assert_eq!(config["agent"]["critic"]["type"].as_str(), Some("layernorm-mlp"));
    assert_eq!(config["agent"]["critic"]["eps"].as_float(), Some(1e-3), "the option is recorded in the resolved config");
    let weights = std::fs::read(run_dir.join("critic.safetensors")).unwrap();
    let header = String::from_utf8_lossy(&weights[..weights.len().min(4096)]);
    assert!(header.contains("q1.norm.0.weight") && header.contains("q2.norm.1.bias"), "the saved critics are layer-normalised");
    let metrics = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
    assert!(metrics.lines().any(|l| l.contains("\"decorrelation_loss\"")), "D2Q updated with the plugin critic");

    // `eval` builds the plugin critic again from the run's config and loads its weights: the
    // run's own settings give its final evaluation.
    let out = run(bin, &["eval", "run", "--episodes", "1", "--quiet"], dir.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let eval = std::fs::read_to_string(run_dir.join("eval.csv")).unwrap();
    let last: f64 = eval.lines().last().unwrap().split(',').nth(1).unwrap().parse().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains(&format!("return {last:.1} ± 0.0")), "{stdout} against eval.csv's {last}");
}

/// A bad option is a one-line error that names it, and leaves no run behind.
#[test]
fn a_bad_option_names_itself() {
    let dir = tempfile::tempdir().unwrap();
    let bin = env!("CARGO_BIN_EXE_d2q-layernorm");
    for (setting, expected) in [
        ("agent.critic={type=\"layernorm-mlp\",eps=-1}", "option `eps` must be a positive number, got -1"),
        ("agent.critic={type=\"layernorm-mlp\",epsilon=1}", "unknown option `epsilon`, expected `eps`"),
    ] {
        let out = run(bin, &["train", "--algo", "d2q", "--set", setting, "--run-dir", "run"], dir.path());
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{stderr}");
        assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
        assert!(stderr.contains(&format!("--set {setting}: {expected}")), "{stderr}");
        assert!(!dir.path().join("run").exists());
    }
}
