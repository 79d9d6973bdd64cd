//! The registry holds every plugin d2q ships, once the plugin crates are linked.

use d2q_framework::registry::{self, names};
use d2q_framework::{AlgorithmPlugin, CriticPlugin, EnvPlugin, ReplayBufferPlugin};

#[test]
fn registry_holds_every_expected_plugin() {
    d2q_cli::link_plugins();
    assert_eq!(names::<AlgorithmPlugin>(), ["d2q", "d2q-autograd", "ddpg", "sac", "td3", "td3-autograd"]);
    assert!(names::<CriticPlugin>().contains(&"mlp"));
    assert!(names::<ReplayBufferPlugin>().contains(&"uniform"));
    assert!(names::<EnvPlugin>().contains(&"Pendulum-v1"));
    let listing = d2q_framework::api::listing::listing();
    for name in ["td3", "d2q", "ddpg", "sac", "mlp", "uniform", "Pendulum-v1"] {
        assert!(listing.lines().any(|l| l.trim_start().starts_with(name)), "`d2q list` shows {name}:\n{listing}");
    }
}

#[test]
fn unknown_names_list_the_known_ones() {
    d2q_cli::link_plugins();
    let err = registry::find::<AlgorithmPlugin>("td4").unwrap_err().to_string();
    assert!(err.starts_with("unknown algorithm `td4`; known: ") && err.contains("td3"), "{err}");
}

/// Every run config in `configs/` resolves; the paper-task configs (`d2q-*-v5.toml`, and SAC's
/// `sac-*-v5.toml`) keep the paper's protocol, and D2Q's also run the baselines.
/// (Sweep files, with a `[sweep]` table, are planned by `every_shipped_sweep_file_plans` in
/// cli/tests/experiments.rs.)
#[test]
fn every_shipped_config_resolves() {
    d2q_cli::link_plugins();
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
    // configs/ and the folders in it (configs/results/), but for configs/references/: published
    // tables for `d2q report --reference`, not run configs (published_results.rs reads them).
    let mut files: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().path()).collect();
    let folders: Vec<_> = files.iter().filter(|p| p.is_dir() && !p.ends_with("references")).cloned().collect();
    files.retain(|p| p.is_file());
    for folder in folders {
        files.extend(std::fs::read_dir(folder).unwrap().map(|e| e.unwrap().path()));
    }
    files.sort();
    assert!(files.len() >= 10, "{files:?}");
    for file in files {
        let text = std::fs::read_to_string(&file).unwrap();
        if toml::from_str::<toml::Table>(&text).unwrap().contains_key("sweep") {
            continue;
        }
        let resolved = d2q_framework::config::load(Some(&file), &[]).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
        let name = file.file_name().unwrap().to_string_lossy().into_owned();
        if name.starts_with("sac-") && name.ends_with("-v5.toml") {
            assert_eq!((resolved.run.algo.as_str(), resolved.run.steps, resolved.run.eval_every), ("sac", 1_000_000, 5000), "{}", file.display());
        } else if name.ends_with("-v5.toml") {
            assert_eq!((resolved.run.algo.as_str(), resolved.run.steps, resolved.run.eval_every), ("d2q", 1_000_000, 5000), "{}", file.display());
            for algo in ["td3", "ddpg", "sac"] {
                let set: d2q_framework::Override = format!("algo={algo}").parse().unwrap();
                d2q_framework::config::load(Some(&file), &[set]).unwrap_or_else(|e| panic!("{} with {algo}: {e}", file.display()));
            }
        }
    }
}
