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

    let args = [
        "train",
        "--algo",
        "d2q",
        "--env",
        "Pendulum-v1",
        "--steps",
        "400",
        "--run-dir",
        "run",
        "--quiet",
        "--set",
        "agent.critic=layernorm-mlp",
        "--set",
        "agent.hidden=[32, 32]",
        "--set",
        "start_steps=100",
        "--set",
        "eval_every=200",
        "--set",
        "eval_episodes=1",
        "--set",
        "log_every=100",
    ];
    let out = run(bin, &args, dir.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let run_dir = dir.path().join("run");
    let config: toml::Table = toml::from_str(&std::fs::read_to_string(run_dir.join("config.toml")).unwrap()).unwrap();
    assert_eq!(config["agent"]["critic"].as_str(), Some("layernorm-mlp"));
    let weights = std::fs::read(run_dir.join("critic.safetensors")).unwrap();
    let header = String::from_utf8_lossy(&weights[..weights.len().min(4096)]);
    assert!(header.contains("q1.norm.0.weight") && header.contains("q2.norm.1.bias"), "the saved critics are layer-normalised");
    let metrics = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
    assert!(metrics.lines().any(|l| l.contains("\"decorrelation_loss\"")), "D2Q updated with the plugin critic");
}
