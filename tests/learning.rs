//! Each algorithm learns Pendulum-v1 with a fixed seed and a small budget.
//!
//! Budget: 8000 env steps, the first 1000 random, then one update per step at the paper's
//! network size (400-300). A random or untrained policy scores about -1250 over the 10
//! evaluation episodes; the thresholds below leave room for libtorch's numerics across machines
//! but fail for a broken update rule. Measured with seed 0 on this project's machines (final
//! evaluation): TD3 -159, D2Q -157, DDPG -153; with bfloat16 products TD3 -331, D2Q -158. A single
//! seed's final evaluation moves by hundreds under float-rounding changes (D2Q has ended at -157,
//! -238 and -478 across implementations that agree to 1e-5 per step), so this is a smoke test of
//! learning, not a measure of it.
//!
//! The runs share torch's global generator and thread pool, so they take turns.

use std::sync::Mutex;

use d2q_framework::config::{self, Override};
use d2q_framework::trainer::{self, TrainOptions};

static ONE_RUN_AT_A_TIME: Mutex<()> = Mutex::new(());

/// Trains `algo` on Pendulum-v1 with the budget above and the hidden layers' products in
/// `precision`; returns the first and last evaluation.
fn train_pendulum(algo: &str, precision: &str) -> (f64, f64) {
    let _turn = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    d2q_cli::link_plugins();
    let overrides: Vec<Override> = [
        format!("algo={algo}"),
        "env=Pendulum-v1".into(),
        "seed=0".into(),
        "steps=8000".into(),
        "start_steps=1000".into(),
        "eval_every=4000".into(),
        "eval_episodes=10".into(),
        format!("agent.precision={precision}"),
    ]
    .iter()
    .map(|entry| entry.parse().unwrap())
    .collect();
    let resolved = config::load(None, &overrides).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let summary = trainer::train(&resolved, &dir.path().join("run"), &TrainOptions::default()).unwrap();
    (summary.evals.first().unwrap().return_mean, summary.final_eval().return_mean)
}

fn assert_learns(algo: &str, precision: &str, threshold: f64, margin: f64) {
    let (first, last) = train_pendulum(algo, precision);
    assert!(first < -900.0, "{algo}: the untrained policy is poor: {first}");
    assert!(last > threshold, "{algo} reaches a return above {threshold} on Pendulum-v1 in 8000 steps, got {last}");
    assert!(last - first > margin, "{algo} improves the evaluation return by more than {margin}: {first} -> {last}");
}

#[test]
fn td3_learns_pendulum() {
    assert_learns("td3", "f32", -400.0, 700.0);
}

#[test]
fn d2q_learns_pendulum() {
    assert_learns("d2q", "f32", -400.0, 700.0);
}

#[test]
fn ddpg_learns_pendulum() {
    assert_learns("ddpg", "f32", -400.0, 700.0);
}

/// bfloat16 products (`agent.precision = "bf16"`) learn to the same thresholds.
#[test]
fn td3_learns_pendulum_with_bf16_products() {
    assert_learns("td3", "bf16", -400.0, 700.0);
}

#[test]
fn d2q_learns_pendulum_with_bf16_products() {
    assert_learns("d2q", "bf16", -400.0, 700.0);
}
