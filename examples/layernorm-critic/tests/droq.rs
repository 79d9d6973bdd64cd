//! The DroQ critic (`droq-mlp`) through d2q's trainer: its dropout masks come from the agent's
//! critic generator, saved in checkpoints, so a run stopped and resumed ends byte-identical to
//! one that never stopped, with units dropping throughout; and SAC with it learns two tasks.

use std::fs;
use std::path::Path;
use std::process::Command;
use std::sync::Mutex;

use d2q_framework::config::{self, Override};
use d2q_framework::trainer::{self, Interrupted, TrainOptions};
use d2q_test_support::train_until_learned;

/// The runs share torch's global generator (initial weights), so they take turns.
static ONE_RUN_AT_A_TIME: Mutex<()> = Mutex::new(());

/// A 600-step Pendulum-v1 run of `algo` with DroQ critics dropping `dropout` of their units,
/// updating from step 150 and checkpointing every 200 steps.
fn config(algo: &str, dropout: f64) -> config::ResolvedConfig {
    let settings = [
        format!("algo={algo}"),
        "env=Pendulum-v1".into(),
        "seed=3".into(),
        "steps=600".into(),
        "start_steps=150".into(),
        "eval_every=300".into(),
        "eval_episodes=1".into(),
        "log_every=50".into(),
        "checkpoint_every=200".into(),
        "agent.hidden=[32, 32]".into(),
        "agent.batch_size=32".into(),
        format!("agent.critic={{type=\"droq-mlp\",dropout={dropout}}}"),
    ];
    let overrides: Vec<Override> = settings.iter().map(|s| s.parse().unwrap()).collect();
    d2q_cli::link_plugins();
    d2q_layernorm_critic::link();
    config::load(None, &overrides).unwrap()
}

fn train(config: &config::ResolvedConfig, dir: &Path, options: TrainOptions) -> anyhow::Result<trainer::TrainSummary> {
    let _turn = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    trainer::train(config, dir, &options)
}

/// The logs and every saved network of a run, file by file.
fn files(run: &Path) -> Vec<(String, Vec<u8>)> {
    let mut names: Vec<String> = fs::read_dir(run)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|n| n.ends_with(".safetensors") || n == "metrics.jsonl" || n == "eval.csv")
        .collect();
    names.sort();
    assert!(names.len() >= 5, "{}: {names:?}", run.display());
    names.into_iter().map(|n| (n.clone(), fs::read(run.join(&n)).unwrap())).collect()
}

#[test]
fn a_run_with_dropout_resumes_byte_identical_for_d2q_and_sac() {
    for algo in ["d2q", "sac"] {
        let root = tempfile::tempdir().unwrap();
        let (straight, stopped, without) = (root.path().join("straight"), root.path().join("stopped"), root.path().join("without"));
        let with_dropout = config(algo, 0.1);
        train(&with_dropout, &straight, TrainOptions::default()).unwrap();
        // Stopped mid-way between checkpoints (at 333, after updates drew masks) and resumed.
        let err = train(&with_dropout, &stopped, TrainOptions { stop_after: Some(333), ..TrainOptions::default() }).unwrap_err();
        assert_eq!(err.downcast_ref::<Interrupted>().map(|i| i.step), Some(333), "{algo}: {err:#}");
        train(&with_dropout, &stopped, TrainOptions { resume: true, ..TrainOptions::default() }).unwrap();
        for ((name, a), (_, b)) in files(&straight).into_iter().zip(files(&stopped)) {
            assert!(a == b, "{algo}: {name} differs after the resume");
        }
        // The same run without dropout trains other weights: the masks were drawn and used.
        train(&config(algo, 0.0), &without, TrainOptions::default()).unwrap();
        let critic = |run: &Path| fs::read(run.join("critic.safetensors")).unwrap();
        assert!(critic(&straight) != critic(&without), "{algo}: dropout changed nothing");
    }
}

/// The first and the best evaluation return of `d2q-layernorm train` with SAC and DroQ critics,
/// trained until an evaluation scores above `learned` or `steps` end (kernels pinned to AVX2, as
/// for d2q's own learning tests: `cli/tests/learning.rs`).
fn best_return(env: &str, steps: &str, learned: f64, extra: &[&str]) -> (f64, f64) {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let mut command = Command::new(env!("CARGO_BIN_EXE_d2q-layernorm"));
    command.args(["train", "--algo", "sac", "--env", env, "--steps", steps, "--seed", "0", "--quiet", "--run-dir"]).arg(&run);
    for setting in ["agent.critic=droq-mlp", "start_steps=1000", "threads=1", "checkpoint_every=0"].iter().chain(extra) {
        command.args(["--set", setting]);
    }
    let returns: Vec<f64> = train_until_learned(command, &run, learned).into_iter().map(|(_, mean)| mean).collect();
    let (untrained, best) = (returns[0], returns.iter().copied().fold(f64::MIN, f64::max));
    eprintln!("sac with droq-mlp on {env}, {steps} steps: untrained {untrained:.1}, best {best:.1}, every evaluation {returns:?}");
    (untrained, best)
}

/// SAC with DroQ critics (dropout 0.01, layer norm) on Pendulum-v1: from about -1350 untrained
/// to a swing-up that holds, by the thresholds of d2q's own learning tests. Measured, seed 0:
/// -1569 untrained, -821 at 3000 steps, -188 at 4000, best -154 at 7000.
#[test]
fn sac_with_droq_critics_learns_pendulum() {
    let (untrained, best) = best_return("Pendulum-v1", "8000", -300.0, &["eval_every=1000", "eval_episodes=10"]);
    assert!(untrained < -900.0 && best > -300.0, "untrained {untrained}, best {best}");
}

/// And on native MuJoCo's InvertedPendulum-v5 (64-64 networks): from under 100 to above 500 (the
/// maximum is 1000). Measured, seed 0: 5 untrained, 138 at 10,000 steps, 1000 at 12,500 and 15,000.
#[test]
fn sac_with_droq_critics_learns_inverted_pendulum() {
    let (untrained, best) = best_return("InvertedPendulum-v5", "15000", 500.0, &["eval_every=2500", "eval_episodes=5", "agent.hidden=[64, 64]"]);
    assert!(untrained < 100.0 && best > 500.0, "untrained {untrained}, best {best}");
}
