//! The schema-wide bad-input test: every key of the run config and of every algorithm's
//! `[agent]`, walked from the config types themselves (their defaults and their declared
//! `BOUNDS`), gets bad values through `--set`: NaN and both infinities for every number, the
//! values just outside every declared range, and an unknown value for every string. Each must
//! end in one `error:` line naming the `--set`, exit code 1, no panic, and no run directory.
//! A key added later is covered without editing this file.

mod common;

use std::path::Path;

use common::{assert_one_line_error, d2q};
use d2q_framework::config::{to_table, Bound, RunConfig};
use d2q_framework::plugin_config::options_without_type;
use d2q_framework::AlgorithmPlugin;

/// `--set` values that must be refused for `key`, whose default is `value`.
fn bad_values(key: &str, value: &toml::Value, bounds: &[Bound]) -> Vec<String> {
    let mut bad = match value {
        toml::Value::Integer(_) | toml::Value::Float(_) => vec!["nan".to_owned(), "inf".to_owned(), "-inf".to_owned()],
        toml::Value::String(_) => vec!["no-such-value".to_owned()],
        _ => Vec::new(),
    };
    for bound in bounds.iter().filter(|b| b.key == key) {
        bad.extend(bound.just_outside().into_iter().map(|v| if bound.integer { format!("{}", v as i64) } else { format!("{v:?}") }));
    }
    bad
}

/// Every `(--algo, --set argument)` to try (no `--algo` for the run's own keys).
fn cases() -> Vec<(Option<&'static str>, String)> {
    d2q_algorithms::link();
    let mut cases = Vec::new();
    for (key, value) in to_table(&RunConfig::default()) {
        for bad in bad_values(&key, &value, &RunConfig::BOUNDS) {
            cases.push((None, format!("{key}={bad}")));
        }
    }
    for name in ["td3", "d2q", "ddpg", "sac"] {
        let plugin = d2q_framework::inventory::iter::<AlgorithmPlugin>.into_iter().find(|p| (p.defaults)().typetag_name() == name).expect("registered");
        let defaults = (plugin.defaults)();
        let bounds = defaults.bounds();
        for (key, value) in options_without_type(&*defaults) {
            for bad in bad_values(&key, &value, &bounds) {
                cases.push((Some(name), format!("agent.{key}={bad}")));
            }
        }
    }
    cases
}

fn check(algo: Option<&str>, set: &str, cwd: &Path, run_dir: &str) {
    let mut args = vec!["train", "--run-dir", run_dir, "--quiet", "--set", set];
    if let Some(algo) = algo {
        args.extend(["--algo", algo]);
    }
    if !set.starts_with("steps=") {
        // Should a bad value slip through, the run stays short.
        args.extend(["--steps", "100"]);
    }
    let out = d2q(&args, cwd);
    let needle = format!("--set {set}");
    assert_one_line_error(&out, &[&needle]);
    assert!(!cwd.join(run_dir).exists(), "{needle} left a run directory behind");
}

#[test]
fn every_key_refuses_every_bad_value_with_one_line_and_no_run_directory() {
    let cases = cases();
    assert!(cases.len() > 100, "the walk found {} cases", cases.len());
    for key in [
        "agent.tau=1.000001",
        "agent.gamma=1.0",
        "agent.lambda=-1e-9",
        "agent.policy_delay=0",
        "steps=0",
        "agent.lr=nan",
        "agent.expectation=no-such-value",
        "device=no-such-value",
    ] {
        assert!(cases.iter().any(|(_, set)| set == key), "{key} among the cases");
    }
    let dir = tempfile::tempdir().unwrap();
    // Two processes at a time: each spends most of its time loading libtorch.
    type Numbered<'a, T> = Vec<(usize, &'a T)>;
    let chunks: Vec<Numbered<_>> = {
        let indexed: Vec<_> = cases.iter().enumerate().collect();
        let half = indexed.len().div_ceil(2);
        indexed.chunks(half).map(|c| c.to_vec()).collect()
    };
    std::thread::scope(|scope| {
        for chunk in &chunks {
            let cwd = dir.path();
            scope.spawn(move || {
                for (i, (algo, set)) in chunk {
                    check(*algo, set, cwd, &format!("run-{i}"));
                }
            });
        }
    });
}
