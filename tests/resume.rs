//! Checkpoints and exact resumption through the trainer, for every algorithm: a run stopped at
//! step k and resumed ends with bit-identical weights and identical logs to one that never
//! stopped; equal seeds give equal logs; a diverging run stops with an error naming the step and
//! the quantity, keeping its last good checkpoint.
//!
//! The runs share torch's global generator and thread pool, so they take turns.

use std::fs;
use std::path::Path;
use std::sync::Mutex;

use d2q_framework::config::{self, Override};
use d2q_framework::trainer::{self, Interrupted, TrainOptions, TrainSummary};

static ONE_RUN_AT_A_TIME: Mutex<()> = Mutex::new(());

/// A small Pendulum-v1 run of `algo` (another env with `env=...` in `extra`): 700 steps
/// (episodes of 200, so a stop at a step that is not a multiple of 200 lands mid-episode),
/// updates from step 150, checkpoints every 250.
fn config(algo: &str, extra: &[&str]) -> config::ResolvedConfig {
    let base = [
        format!("algo={algo}"),
        "env=Pendulum-v1".into(),
        "seed=5".into(),
        "steps=700".into(),
        "start_steps=150".into(),
        "eval_every=300".into(),
        "eval_episodes=2".into(),
        "log_every=100".into(),
        "checkpoint_every=250".into(),
        "agent.hidden=[32, 32]".into(),
        "agent.batch_size=32".into(),
    ];
    let overrides: Vec<Override> = base.iter().map(String::as_str).chain(extra.iter().copied()).map(|e| e.parse().unwrap()).collect();
    d2q_cli::link_plugins();
    config::load(None, &overrides).unwrap()
}

fn train(config: &config::ResolvedConfig, dir: &Path, options: TrainOptions) -> anyhow::Result<TrainSummary> {
    let _turn = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    trainer::train(config, dir, &options)
}

/// The files two runs must agree on byte for byte: the logs and every network the agent saved
/// (SAC has no target actor but an entropy coefficient).
fn compared(run: &Path) -> Vec<String> {
    let mut files: Vec<String> =
        fs::read_dir(run).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).filter(|n| n.ends_with(".safetensors")).collect();
    assert!(files.len() >= 3, "{}: the agent saved {files:?}", run.display());
    files.sort();
    files.extend(["metrics.jsonl".to_owned(), "eval.csv".to_owned()]);
    files
}

fn assert_same_files(a: &Path, b: &Path, what: &str) {
    for file in compared(a) {
        let (x, y) = (fs::read(a.join(&file)).unwrap(), fs::read(b.join(&file)).unwrap());
        assert!(x == y, "{what}: {file} differs");
    }
}

/// Trains once straight through, once stopped after `stop` steps and resumed; compares.
fn assert_resumes_exactly(algo: &str, extra: &[&str], stop: u64) {
    let config = config(algo, extra);
    let root = tempfile::tempdir().unwrap();
    let (straight, stopped) = (root.path().join("straight"), root.path().join("stopped"));
    train(&config, &straight, TrainOptions::default()).unwrap();

    let err = train(&config, &stopped, TrainOptions { stop_after: Some(stop), ..TrainOptions::default() }).unwrap_err();
    let interrupted = err.downcast_ref::<Interrupted>().unwrap_or_else(|| panic!("{algo}: {err:#}"));
    assert_eq!(interrupted.step, stop);
    assert!(interrupted.checkpoint.as_ref().is_some_and(|c| c.ends_with(format!("step-{stop:012}.ckpt"))), "{interrupted}");
    let summary = train(&config, &stopped, TrainOptions { resume: true, ..TrainOptions::default() }).unwrap();
    assert_eq!(summary.steps_trained, 700 - stop);
    assert_eq!(summary.evals.iter().map(|e| e.step).collect::<Vec<_>>(), [0, 300, 600, 700], "evaluations from before the stop are kept");
    assert_same_files(&straight, &stopped, &format!("{algo} stopped at {stop} and resumed"));
}

/// A run computes the same bytes at any `threads` (its products on that many MKL threads, in
/// MKL's strict reproducibility mode: framework/src/nn/run_threads.rs), for every algorithm in
/// float32 and bfloat16, the autograd references in float32. 400-300 networks, so that MKL splits the products. On a one-core
/// machine `threads = 2` is capped to 1 and the comparison shows nothing: it says so.
#[test]
fn every_algorithm_trains_the_same_bytes_on_one_and_two_threads() {
    if d2q_framework::nn::run_threads::cores() < 2 {
        eprintln!("note: this machine gives the tests one core, so threads = 2 runs on one thread; the comparison below checks nothing");
    }
    let written_out = ["td3", "d2q", "ddpg", "sac"].map(|algo| (algo, ["f32", "bf16"].as_slice()));
    // The autograd references multiply through libtorch, which calls the same MKL products.
    let autograd = ["td3-autograd", "d2q-autograd"].map(|algo| (algo, ["f32"].as_slice()));
    for (algo, precisions) in written_out.into_iter().chain(autograd) {
        for &precision in precisions {
            let settings = |threads: &str| {
                let precision = format!("agent.precision={precision}");
                config(algo, &["agent.hidden=[400, 300]", "steps=400", &precision, threads])
            };
            let root = tempfile::tempdir().unwrap();
            let (one, two) = (root.path().join("one"), root.path().join("two"));
            train(&settings("threads=1"), &one, TrainOptions::default()).unwrap();
            train(&settings("threads=2"), &two, TrainOptions::default()).unwrap();
            assert_same_files(&one, &two, &format!("{algo} {precision} on one and two threads"));
        }
    }
}

#[test]
fn td3_resumes_bit_for_bit() {
    assert_resumes_exactly("td3", &[], 333);
}

#[test]
fn d2q_resumes_bit_for_bit() {
    assert_resumes_exactly("d2q", &[], 401);
}

#[test]
fn d2q_with_a_running_mean_resumes_bit_for_bit() {
    // Also a stop during the random start steps, and the mean's own state.
    assert_resumes_exactly("d2q", &["agent.expectation=running-mean"], 120);
}

#[test]
fn ddpg_resumes_bit_for_bit() {
    assert_resumes_exactly("ddpg", &[], 250);
}

#[test]
fn sac_resumes_bit_for_bit() {
    assert_resumes_exactly("sac", &[], 333);
}

#[test]
fn a_native_mujoco_env_resumes_bit_for_bit() {
    // Hopper-v5 episodes end early under a poor policy: the stop lands in a later episode, whose
    // state the resume rebuilds by replaying its actions through MuJoCo.
    assert_resumes_exactly("td3", &["env=Hopper-v5"], 333);
}

#[test]
fn a_gymnasium_env_resumes_bit_for_bit() {
    assert_resumes_exactly("td3", &["env=gym:Pendulum-v1"], 333);
}

#[test]
fn an_agent_that_cannot_resume_writes_no_checkpoints_and_says_to_start_over() {
    let config = config("td3-autograd", &[]);
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("run");
    // Past the scheduled checkpoint at 250.
    let err = train(&config, &dir, TrainOptions { stop_after: Some(333), ..TrainOptions::default() }).unwrap_err();
    let interrupted = err.downcast_ref::<Interrupted>().unwrap_or_else(|| panic!("{err:#}"));
    assert_eq!((interrupted.step, &interrupted.checkpoint), (333, &None));
    assert!(interrupted.to_string().contains("cannot resume, so no checkpoint was written; train"), "{interrupted}");
    let written = fs::read_dir(dir.join("checkpoints")).map_or(0, |files| files.count());
    assert_eq!(written, 0, "no checkpoint files");
    let err = train(&config, &dir, TrainOptions { resume: true, ..TrainOptions::default() }).unwrap_err();
    assert!(format!("{err:#}").contains("holds no checkpoint to resume from"), "{err:#}");
    // Trained again from the start, it finishes.
    let summary = train(&config, &dir, TrainOptions { force: true, ..TrainOptions::default() }).unwrap();
    assert_eq!(summary.steps_trained, 700);
}

#[test]
fn the_same_seed_gives_identical_logs_and_weights_twice() {
    let config = config("d2q", &[]);
    let root = tempfile::tempdir().unwrap();
    let (a, b) = (root.path().join("a"), root.path().join("b"));
    train(&config, &a, TrainOptions::default()).unwrap();
    train(&config, &b, TrainOptions::default()).unwrap();
    assert_same_files(&a, &b, "two runs with one seed");
    let other = self::config("d2q", &["seed=6"]);
    let c = root.path().join("c");
    train(&other, &c, TrainOptions::default()).unwrap();
    assert_ne!(fs::read(a.join("metrics.jsonl")).unwrap(), fs::read(c.join("metrics.jsonl")).unwrap(), "another seed, other numbers");
}

#[test]
fn a_run_resumed_without_its_buffer_refills_it_and_finishes() {
    let config = config("td3", &["checkpoint_buffer=false"]);
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("run");
    train(&config, &dir, TrainOptions { stop_after: Some(400), ..TrainOptions::default() }).unwrap_err();
    let checkpoint = fs::metadata(dir.join("checkpoints/step-000000000400.ckpt")).unwrap().len();
    assert!(checkpoint < 200_000, "no transitions in the checkpoint: {checkpoint} bytes");
    let summary = train(&config, &dir, TrainOptions { resume: true, ..TrainOptions::default() }).unwrap();
    assert_eq!(summary.final_eval().step, 700);
    let metrics = fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
    let train_rows: Vec<&str> = metrics.lines().filter(|l| l.contains("\"kind\":\"train\"")).collect();
    assert_eq!(train_rows.len(), 7);
    // Updates pause for start_steps (150) new transitions after the resume at 400: the row of
    // steps 401-500 averages only the updates from step 551 on, so no update ran in it.
    assert!(!train_rows[4].contains("critic_loss"), "{}", train_rows[4]);
    assert!(train_rows[5].contains("critic_loss"), "{}", train_rows[5]);
}

#[test]
fn a_diverging_run_stops_naming_the_step_and_quantity_and_keeps_its_last_checkpoint() {
    // A learning rate this large blows the critics up within a few updates.
    let config = config("td3", &["agent.lr=1e30", "checkpoint_every=100"]);
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("run");
    let err = format!("{:#}", train(&config, &dir, TrainOptions::default()).unwrap_err());
    let step: u64 = err.strip_prefix("step ").and_then(|rest| rest.split(':').next()).and_then(|n| n.parse().ok()).unwrap_or_else(|| panic!("{err}"));
    assert!((151..200).contains(&step), "diverges soon after updates begin at 151: {err}");
    assert!(err.contains("the run diverged") && (err.contains(" is NaN") || err.contains(" is inf") || err.contains(" is -inf")), "{err}");
    assert!(["critic_loss", "q1_mean", "q2_mean", "target_mean", "actor_loss", "action"].iter().any(|q| err.contains(q)), "names the quantity: {err}");
    assert!(err.contains("step-000000000100.ckpt is kept"), "{err}");
    let kept: Vec<String> = fs::read_dir(dir.join("checkpoints")).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
    assert_eq!(kept, ["step-000000000100.ckpt"], "nothing of the diverged steps is checkpointed");
    assert!(!dir.join("actor.safetensors").exists(), "no final weights from a diverged run");
}
