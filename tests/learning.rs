//! TD3 learns Pendulum-v1 with a fixed seed and a small budget.
//!
//! Budget: 8000 env steps, the first 1000 random, then one update per step at the paper's
//! network size (400-300). With seed 0 the deterministic policy goes from about -1250 (untrained)
//! to about -160 over 10 evaluation episodes; a random policy scores about -1200. The thresholds
//! leave room for libtorch's numerics across machines but fail for any broken update rule.

use d2q_framework::config::{self, Override};
use d2q_framework::trainer::{self, TrainOptions};

fn set(entry: &str) -> Override {
    entry.parse().unwrap()
}

#[test]
fn td3_learns_pendulum() {
    d2q_cli::link_plugins();
    let overrides = [
        set("algo=td3"),
        set("env=Pendulum-v1"),
        set("seed=0"),
        set("steps=8000"),
        set("start_steps=1000"),
        set("eval_every=4000"),
        set("eval_episodes=10"),
    ];
    let resolved = config::load(None, &overrides).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let summary = trainer::train(&resolved, &dir.path().join("run"), &TrainOptions::default()).unwrap();
    let first = summary.evals.first().unwrap().return_mean;
    let last = summary.final_eval().return_mean;
    assert!(first < -900.0, "the untrained policy is poor: {first}");
    assert!(last > -400.0, "TD3 reaches a return above -400 on Pendulum-v1 in 8000 steps, got {last}");
    assert!(last - first > 700.0, "TD3 improves the evaluation return by more than 700: {first} -> {last}");
}
