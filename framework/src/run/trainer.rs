//! The off-policy training loop of the TD3 reference code (Fujimoto et al. 2018, `main.py`).
//!
//! 1. For the first `start_steps` steps, act uniformly at random in the action box.
//! 2. After that, act with the policy plus the agent's exploration noise, and run one update per
//!    env step on a batch sampled uniformly from the replay buffer.
//! 3. Store `terminated` only: time-limit truncations bootstrap like any other transition.
//! 4. Every `eval_every` steps (and once before training), run `eval_episodes` episodes of the
//!    deterministic policy on a separate env, reseeded with `seed + 100` each time as in the
//!    reference, so every evaluation sees the same start states.
//!
//! Beyond the reference, for long runs that must survive a crash or a Ctrl-C:
//!
//! - Every episode starts with a reset seeded by [`episode_seed`] (the first with the run's
//!   seed, as in the reference). A checkpoint then needs no env internals: resuming resets the
//!   env with the current episode's seed and replays the episode's actions, which rebuilds the
//!   physics state exactly.
//! - Every `checkpoint_every` steps, at the end, and when interrupted, a checkpoint holds the
//!   agent, the replay buffer, every generator and counter, and the log files' lengths
//!   ([`crate::api::checkpoint`]). Resumed from it, a run continues bit for bit as if it had never
//!   stopped (on the CPU with the same thread count). An agent that cannot resume
//!   ([`Agent::can_resume`]) gets no checkpoints: a stopped run of it is trained again.
//! - A non-finite action, reward, observation, loss or Q value stops the run with an error that
//!   names the step and the quantity, before anything of that step is checkpointed.

use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use serde::{Deserialize, Serialize};

use crate::api::agent::{ActMode, Agent, AgentContext};
use crate::api::checkpoint::{f32_bytes, f32s, Checkpoints, State};
use crate::api::env::Env;
use crate::api::registry;
use crate::api::replay_buffer::{ReplayBuffer, Transition};
use crate::api::space::BoxSpace;
use crate::nn::run_threads;
use crate::run::config::{ConfigError, ResolvedConfig, RunConfig};
use crate::run::dir_lock::DirLock;
use crate::run::estimation_bias::EstimationBias;
use crate::run::policy_evaluation::run_episode;
use crate::run::resource_usage::{dir_mib, resident_mib, ResourceSample, RESOURCES_EVERY};
use crate::run::run_dir::{has_final_weights, save_final_weights, EvalResult, LogLengths, RunDir};

/// Offset of the evaluation env's seed from the run seed (the TD3 reference's `seed + 100`).
pub const EVAL_SEED_OFFSET: u64 = 100;

/// The seed of the reset that starts episode `episode` (0-based) of a run seeded `seed`: the
/// run's seed itself for the first, as in the reference, then a fixed odd stride apart.
pub fn episode_seed(seed: u64, episode: u64) -> u64 {
    seed.wrapping_add(episode.wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

/// How a training run starts, stops and reports.
#[derive(Clone, Debug, Default)]
pub struct TrainOptions {
    /// Show a progress bar on stderr (hidden anyway when stderr is not a terminal).
    pub progress: bool,
    /// Overwrite an existing run directory.
    pub force: bool,
    /// Continue the run in the directory from its newest good checkpoint.
    pub resume: bool,
    /// When this becomes true (a Ctrl-C or SIGTERM handler sets it), the run finishes its
    /// current step, writes a checkpoint, flushes the logs and returns [`Interrupted`].
    pub interrupt: Option<Arc<AtomicBool>>,
    /// Stop as an interrupt would once this many steps are done (to train in slices, and for
    /// tests of resumption).
    pub stop_after: Option<u64>,
}

/// The error a run returns when it was interrupted: it stopped after a step and wrote a
/// checkpoint there.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Interrupted {
    /// Steps done.
    pub step: u64,
    /// The checkpoint written; `None` for an agent that cannot resume ([`Agent::can_resume`]).
    pub checkpoint: Option<PathBuf>,
    /// The run directory (what `--resume` takes).
    pub run_dir: PathBuf,
}

impl fmt::Display for Interrupted {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.checkpoint {
            Some(checkpoint) => write!(
                f,
                "interrupted after step {}; checkpoint {} written; continue with: d2q train --resume {}",
                self.step,
                checkpoint.display(),
                self.run_dir.display()
            ),
            None => write!(
                f,
                "interrupted after step {}; this agent cannot resume, so no checkpoint was written; train {} again from the start (d2q train with --force)",
                self.step,
                self.run_dir.display()
            ),
        }
    }
}

impl std::error::Error for Interrupted {}

/// What a finished run reports.
#[derive(Clone, Debug)]
pub struct TrainSummary {
    /// Every evaluation, the untrained policy's first (those before a resume included).
    pub evals: Vec<EvalResult>,
    /// Environment steps trained by this call (fewer than `steps` after a resume; 0 when the
    /// run had already finished).
    pub steps_trained: u64,
    /// Environment steps per second of this call (evaluations included).
    pub steps_per_sec: f64,
}

impl TrainSummary {
    /// The last evaluation.
    pub fn final_eval(&self) -> &EvalResult {
        self.evals.last().expect("a run evaluates at least once")
    }
}

/// Builds the env a config names with its `[env_options]`.
pub fn build_env(name: &str, options: &toml::Table) -> anyhow::Result<Box<dyn Env>> {
    let plugin = registry::find_env(name)?;
    (plugin.build)(name, options).map_err(|e: ConfigError| anyhow::anyhow!("{}", e.under_env_options()))
}

/// Averages of named values since the last log line: update metrics (a metric an update did not
/// report, the delayed actor loss, is averaged over the updates that did) and the env's `info`
/// numbers (as `info.<name>`).
#[derive(Default, Serialize, Deserialize)]
struct MetricsWindow {
    sums: Vec<(String, f64, u32)>,
}

impl MetricsWindow {
    /// Adds each `(name, value)` under `prefix + name`; a name's string is allocated only the
    /// first time it is seen, so the per-step path does not allocate.
    fn add<'a>(&mut self, prefix: &str, values: impl IntoIterator<Item = (&'a str, f64)>) {
        for (name, value) in values {
            let matches = |n: &str| n.strip_prefix(prefix) == Some(name);
            match self.sums.iter_mut().find(|(n, _, _)| matches(n)) {
                Some((_, sum, count)) => {
                    *sum += value;
                    *count += 1;
                }
                None => self.sums.push((format!("{prefix}{name}"), value, 1)),
            }
        }
    }

    fn drain_into(&mut self, row: &mut serde_json::Map<String, serde_json::Value>) {
        for (name, sum, count) in self.sums.drain(..) {
            row.insert(name, (sum / f64::from(count)).into());
        }
    }
}

/// The agent of `config` for a task of these dimensions, its networks initialised from the
/// run's seed on the run's device (a warning when that device falls back to the CPU).
pub fn build_agent(config: &ResolvedConfig, obs_dim: usize, act_dim: usize) -> anyhow::Result<Box<dyn Agent>> {
    let run = &config.run;
    let (device, warning) = run.device.resolve();
    if let Some(warning) = warning {
        eprintln!("warning: {warning}");
    }
    tch::manual_seed(run.seed as i64);
    let ctx = AgentContext { obs_dim, act_dim, seed: run.seed, device };
    without_panics("building the agent's networks", || config.agent.build(&ctx).map_err(|e| anyhow::anyhow!("{}", e.under("agent"))))
}

pub(crate) fn to_f32(values: &[f64]) -> Vec<f32> {
    values.iter().map(|&v| v as f32).collect()
}

/// Runs `episodes` episodes of the deterministic policy, reseeding `env` with `seed` first, and
/// measures the agent's estimation bias on the states they visit.
pub fn evaluate(agent: &mut dyn Agent, env: &mut dyn Env, episodes: u64, seed: u64, step: u64) -> anyhow::Result<EvalResult> {
    let mut done = Vec::with_capacity(episodes as usize);
    for index in 0..episodes {
        done.push(run_episode(agent, env, if index == 0 { Some(seed) } else { None }, ActMode::Deterministic, &mut |_| Ok(()))?);
    }
    let bias = EstimationBias::measure(agent, &done);
    let n = episodes as f64;
    let mean = done.iter().map(|e| e.ret).sum::<f64>() / n;
    let std = (done.iter().map(|e| (e.ret - mean).powi(2)).sum::<f64>() / n).sqrt();
    Ok(EvalResult { step, return_mean: mean, return_std: std, length_mean: done.iter().map(|e| e.length as f64).sum::<f64>() / n, bias })
}

fn progress_bar(steps: u64, show: bool) -> ProgressBar {
    let bar = ProgressBar::with_draw_target(Some(steps), if show { ProgressDrawTarget::stderr() } else { ProgressDrawTarget::hidden() });
    bar.set_style(
        ProgressStyle::with_template("{bar:30.cyan/blue} {human_pos}/{human_len} steps  {rate}  ETA {eta}  {msg}")
            .expect("the template is valid")
            .with_key("rate", steps_per_sec)
            .progress_chars("=> "),
    );
    bar
}

/// The `{rate}` of a progress bar: steps per second to one decimal (`165.7 steps/s`; indicatif's own
/// `{per_sec}` prints four decimals and a thousands comma, `1,036.9121/s`).
pub fn steps_per_sec(state: &indicatif::ProgressState, out: &mut dyn std::fmt::Write) {
    let _ = write!(out, "{:.1} steps/s", state.per_sec());
}

/// The trainer's own state between two steps: what a checkpoint holds besides the agent and
/// the replay buffer (section `trainer`).
#[derive(Serialize, Deserialize)]
struct Progress {
    /// Steps done.
    step: u64,
    /// Episodes finished.
    episodes: u64,
    /// Return of the episode in progress so far.
    episode_return: f64,
    /// Env-unit actions applied since the current episode's reset, concatenated: replayed on
    /// resume to rebuild the env's state.
    episode_actions: Vec<f64>,
    /// Returns of the episodes finished since the last log row.
    returns_window: Vec<f64>,
    /// Update and info averages since the last log row.
    window: MetricsWindow,
    /// Generator of the uniform actions of the first `start_steps` steps.
    rng: Pcg64,
    /// Every evaluation so far.
    evals: Vec<EvalResult>,
    /// The log files' lengths when the checkpoint was written.
    logs: Option<LogLengths>,
}

/// Checkpoint sections the trainer owns (the agent's start with `agent/`, the buffer's with
/// `buffer/`).
const CONFIG_SECTION: &str = "run/config";
const PROGRESS_SECTION: &str = "trainer";
const OBS_SECTION: &str = "trainer/obs";

/// Trains the agent a resolved config describes, writing everything into `run_dir`; with
/// `options.resume`, continues the run there from its newest good checkpoint.
///
/// # Errors
/// [`Interrupted`] when stopped by `options.interrupt` or `options.stop_after`; otherwise a
/// one-line message (a bad checkpoint, a config that changes what the resumed run trains, an
/// env error, a diverged update, another process holding the run directory's lock
/// ([`DirLock`])). A resume that fails changes no file.
pub fn train(config: &ResolvedConfig, run_dir: &Path, options: &TrainOptions) -> anyhow::Result<TrainSummary> {
    // One writer per run, before anything is read or written: a second `train` of this
    // directory (a resume, a --force, a sweep's retry) is refused while this one lives.
    let _lock = DirLock::acquire(run_dir, "run directory")?;
    // The threads used, as config.toml records them: at most the machine's cores.
    let (threads, warning) = run_threads::capped(config.run.threads);
    if let Some(warning) = warning {
        eprintln!("warning: {warning}");
    }
    let run = &RunConfig { threads, ..config.run.clone() };
    run_threads::set_run_threads(threads);
    let checkpoints = Checkpoints::new(run_dir, run.keep_checkpoints);
    // Read and check the checkpoint before anything is built or written, so that a bad one, or
    // a config that does not fit it, changes no file.
    let reading = Instant::now();
    let resumed = match options.resume {
        true => Some(read_checkpoint(&checkpoints, run, run_dir)?),
        false => None,
    };
    let read_secs = reading.elapsed().as_secs_f64();

    let env = build_env(&run.env, &run.env_options)?;
    let eval_env = build_env(&run.env, &run.env_options)?;
    let obs_dim = env.observation_space().dim();
    let act_space = env.action_space().clone();
    anyhow::ensure!(act_space.is_bounded(), "{}: the action space must be bounded to train a deterministic policy", run.env);
    let agent = build_agent(config, obs_dim, act_space.dim())?;
    if !agent.can_resume() && run.checkpoint_every > 0 {
        eprintln!("note: this agent cannot resume a run, so it writes no checkpoints (checkpoint_every = {} is not used)", run.checkpoint_every);
    }
    let replay = agent.replay_settings();
    let buffer = replay.buffer.0.build(replay.capacity, obs_dim, act_space.dim(), run.seed.wrapping_add(1))?;

    let mut trainer = Trainer {
        run,
        run_dir: run_dir.to_owned(),
        env,
        eval_env,
        act_space,
        agent,
        buffer,
        batch_size: replay.batch_size,
        checkpoints,
        obs: Vec::new(),
        refill_to: 0,
        last_sample: None,
        checkpoint_write: None,
        progress: Progress {
            step: 0,
            episodes: 0,
            episode_return: 0.0,
            episode_actions: Vec::new(),
            returns_window: Vec::new(),
            window: MetricsWindow::default(),
            rng: Pcg64::seed_from_u64(run.seed.wrapping_add(2)),
            evals: Vec::new(),
            logs: None,
        },
    };
    let dir = match resumed {
        None => trainer.start(options.force)?,
        Some((state, progress)) => {
            trainer.restore(&state, progress)?;
            if trainer.progress.step == run.steps {
                if !has_final_weights(run_dir) {
                    // Stopped after its last checkpoint, before its final weights were all written.
                    trainer.write_final_weights(run_dir)?;
                    eprintln!("{} had finished its {} steps without its final weights; wrote them from its final checkpoint", run_dir.display(), run.steps);
                } else {
                    eprintln!("{} already finished its {} steps; pass a larger --steps to train on", run_dir.display(), run.steps);
                }
                return Ok(TrainSummary { evals: trainer.progress.evals, steps_trained: 0, steps_per_sec: 0.0 });
            }
            let logs = trainer.progress.logs.clone().context("the checkpoint does not record the log files' lengths")?;
            eprintln!("resuming {} at step {} of {} (checkpoint read in {read_secs:.2} s)", run_dir.display(), trainer.progress.step, run.steps);
            RunDir::reopen(run_dir, &run.to_toml(), &logs)?
        }
    };
    dir.record_machine(trainer.progress.step)?;
    trainer.train(dir, options)
}

/// `build()` with a panic turned into a one-line error: libtorch's allocator fails through a
/// panic in tch when a tensor cannot be allocated (a size the memory estimate let through), and
/// a panic prints a backtrace, not a message a user can act on.
fn without_panics<T>(what: &str, build: impl FnOnce() -> anyhow::Result<T>) -> anyhow::Result<T> {
    // The panic hook is the process's: one swap at a time, so that runs built on other threads
    // (tests) cannot leave the silent one in place.
    static SWAP: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _one_at_a_time = SWAP.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(build));
    std::panic::set_hook(hook);
    result.unwrap_or_else(|payload| {
        let message = payload.downcast_ref::<String>().map(String::as_str).or_else(|| payload.downcast_ref::<&str>().copied()).unwrap_or("a panic");
        // tch's message is libtorch's error as Rust debug text: its frames after an escaped "\n".
        let first = message.split("\\n").next().and_then(|m| m.lines().next()).unwrap_or(message);
        let first = first.find("DefaultCPUAllocator: ").map_or(first, |at| &first[at..]).trim();
        Err(anyhow::anyhow!("{what} failed: {first} (lower agent.hidden or agent.buffer_size)"))
    })
}

/// The newest good checkpoint of a run and the trainer's progress in it, after checking that
/// `run` may continue it.
fn read_checkpoint(checkpoints: &Checkpoints, run: &RunConfig, run_dir: &Path) -> anyhow::Result<(State, Progress)> {
    let (_, path, state) = checkpoints.latest_good().with_context(|| format!("--resume {}", run_dir.display()))?;
    let saved = std::str::from_utf8(state.get(CONFIG_SECTION)?).ok().and_then(|text| toml::from_str::<RunConfig>(text).ok());
    let mut saved = saved.with_context(|| format!("checkpoint {} holds no readable config", path.display()))?;
    // Compare like with like: the saved `[agent]` as today's plugin resolves it (a critic an
    // older d2q wrote as a name, `"layernorm-mlp"`, is the table of its defaults now).
    if let Ok(agent) = crate::api::agent::parse_agent(&saved.algo, &saved.agent) {
        saved.agent = crate::api::agent::agent_table(&*agent);
    }
    run.check_resumable_from(&saved).map_err(|e| anyhow::anyhow!("--resume {}: {e}", run_dir.display()))?;
    let progress: Progress = state.json(PROGRESS_SECTION)?;
    let step = progress.step;
    anyhow::ensure!(
        step <= run.steps,
        "--resume {}: the checkpoint is at step {step}, past steps = {}; pass --steps {step} or more",
        run_dir.display(),
        run.steps
    );
    Ok((state, progress))
}

/// One run in progress: everything the loop touches.
struct Trainer<'a> {
    run: &'a RunConfig,
    run_dir: PathBuf,
    env: Box<dyn Env>,
    eval_env: Box<dyn Env>,
    act_space: BoxSpace,
    agent: Box<dyn Agent>,
    buffer: Box<dyn ReplayBuffer>,
    batch_size: usize,
    checkpoints: Checkpoints,
    /// The current observation.
    obs: Vec<f32>,
    /// Updates wait until the buffer holds this many transitions: 0, except after resuming from
    /// a checkpoint without the buffer.
    refill_to: usize,
    /// When and at which step this process last sampled its resources.
    last_sample: Option<(Instant, u64)>,
    /// The step of the newest checkpoint this process wrote and how long writing it took.
    checkpoint_write: Option<(u64, f64)>,
    progress: Progress,
}

impl Trainer<'_> {
    /// Evaluates the policy on the eval env, reseeded with `seed + 100`.
    fn evaluate(&mut self, step: u64) -> anyhow::Result<EvalResult> {
        let seed = self.run.seed.wrapping_add(EVAL_SEED_OFFSET);
        evaluate(self.agent.as_mut(), self.eval_env.as_mut(), self.run.eval_episodes, seed, step)
    }

    /// A finished run's end: its final weights as one set, and its final checkpoint alone kept.
    fn write_final_weights(&self, run_dir: &Path) -> anyhow::Result<()> {
        save_final_weights(self.agent.as_ref(), run_dir).context("saving the final weights")?;
        self.checkpoints.prune(1)
    }

    /// A new run: creates the run directory, evaluates the untrained policy, resets the env.
    fn start(&mut self, force: bool) -> anyhow::Result<RunDir> {
        let mut dir = RunDir::create(&self.run_dir, &self.run.to_toml(), force)?;
        let eval = self.evaluate(0)?;
        dir.log_eval(&eval)?;
        self.progress.evals.push(eval);
        self.obs = to_f32(&self.env.reset(Some(episode_seed(self.run.seed, 0)))?);
        Ok(dir)
    }

    /// Restores agent, buffer and counters (`progress`, read from `state`) from a checkpoint and
    /// rebuilds the env's episode by replaying its actions from the episode's seeded reset.
    fn restore(&mut self, state: &State, progress: Progress) -> anyhow::Result<()> {
        self.agent.restore(state).context("restoring the agent from the checkpoint")?;
        let transitions = self.buffer.restore(state).context("restoring the replay buffer from the checkpoint")?;
        self.progress = progress;
        if !transitions && self.progress.step > 0 {
            self.refill_to = (self.run.start_steps as usize).max(self.batch_size).min(self.buffer.capacity());
            eprintln!(
                "note: the checkpoint holds no replay buffer (checkpoint_buffer = false); updates pause until {} new transitions are collected",
                self.refill_to
            );
        }
        let mut obs = self.env.reset(Some(episode_seed(self.run.seed, self.progress.episodes)))?;
        for action in self.progress.episode_actions.chunks(self.act_space.dim()) {
            match self.env.step(action) {
                Ok(step) => obs = step.obs,
                Err(_) => break, // a replay that ends early fails the comparison below
            }
        }
        self.obs = to_f32(&obs);
        if self.obs != f32s(state.get(OBS_SECTION)?)? {
            eprintln!(
                "warning: replaying the current episode's {} actions on {} did not reproduce the observation at the checkpoint (is the env deterministic?); the resumed run goes on from the replayed state and will differ from an uninterrupted one",
                self.progress.episode_actions.len() / self.act_space.dim().max(1),
                self.run.env
            );
        }
        Ok(())
    }

    /// The loop, from the current step to the end; `dir` is flushed whatever happens.
    fn train(mut self, mut dir: RunDir, options: &TrainOptions) -> anyhow::Result<TrainSummary> {
        let bar = progress_bar(self.run.steps, options.progress);
        bar.set_position(self.progress.step);
        if let Some(eval) = self.progress.evals.last() {
            bar.set_message(format!("eval {:.1} @ {}", eval.return_mean, eval.step));
        }
        let (started, first_step) = (Instant::now(), self.progress.step);
        self.sample_resources(&dir)?;
        let result = self.train_loop(&mut dir, options, &bar);
        bar.finish_and_clear();
        let flushed = dir.flush();
        result?;
        flushed?;
        self.write_final_weights(dir.path())?;
        let steps_trained = self.run.steps - first_step;
        let elapsed = started.elapsed().max(Duration::from_nanos(1)).as_secs_f64();
        Ok(TrainSummary { evals: self.progress.evals, steps_trained, steps_per_sec: steps_trained as f64 / elapsed })
    }

    fn train_loop(&mut self, dir: &mut RunDir, options: &TrainOptions, bar: &ProgressBar) -> anyhow::Result<()> {
        let run = self.run;
        let mut window_start = (Instant::now(), self.progress.step);
        while self.progress.step < run.steps {
            self.step()?;
            let done = self.progress.step;
            if done.is_multiple_of(run.log_every) {
                self.log(dir, done)?;
                let elapsed = window_start.0.elapsed().as_secs_f64().max(1e-9);
                dir.log_tensorboard(done, &[("time/steps_per_sec".into(), (done - window_start.1) as f64 / elapsed)])?;
                window_start = (Instant::now(), done);
            }
            if done.is_multiple_of(run.eval_every) || done == run.steps {
                let eval = self.evaluate(done)?;
                dir.log_eval(&eval)?;
                bar.set_message(format!("eval {:.1} @ {done}", eval.return_mean));
                self.progress.evals.push(eval);
            }
            let interrupted = options.interrupt.as_ref().is_some_and(|flag| flag.load(Ordering::SeqCst)) || options.stop_after == Some(done);
            let scheduled = run.checkpoint_every > 0 && done.is_multiple_of(run.checkpoint_every);
            let checkpoint = match (interrupted || scheduled || done == run.steps) && self.agent.can_resume() {
                true => Some(self.checkpoint(dir)?),
                false => None,
            };
            if done.is_multiple_of(RESOURCES_EVERY) || done == run.steps || interrupted {
                self.sample_resources(dir)?;
            }
            if interrupted && done < run.steps {
                return Err(Interrupted { step: done, checkpoint, run_dir: self.run_dir.clone() }.into());
            }
            if done.is_multiple_of(100) || done == run.steps {
                bar.set_position(done);
            }
        }
        Ok(())
    }

    /// Appends this step's memory, disk use and throughput to `resources.csv`.
    fn sample_resources(&mut self, dir: &RunDir) -> anyhow::Result<()> {
        let step = self.progress.step;
        let now = Instant::now();
        let steps_per_sec =
            self.last_sample.filter(|&(_, at)| step > at).map(|(then, at)| (step - at) as f64 / now.duration_since(then).as_secs_f64().max(1e-9));
        let checkpoint_write_s = self.checkpoint_write.filter(|&(at, _)| at == step).map(|(_, secs)| secs);
        dir.record_resources(&ResourceSample { step, steps_per_sec, rss_mib: resident_mib(), run_dir_mib: dir_mib(&self.run_dir), checkpoint_write_s })?;
        self.last_sample = Some((now, step));
        Ok(())
    }

    /// One env step, its transition, and (after `start_steps`) one update.
    fn step(&mut self) -> anyhow::Result<()> {
        let (run, t) = (self.run, self.progress.step);
        let unit_action = if t < run.start_steps {
            (0..self.act_space.dim()).map(|_| self.progress.rng.random_range(-1.0..=1.0)).collect()
        } else {
            let action = self.agent.act(&self.obs, ActMode::Explore);
            if let Some(bad) = action.iter().find(|a| !a.is_finite()) {
                anyhow::bail!("step {}: the policy's action is {bad}: the run diverged; {}", t + 1, self.kept());
            }
            action
        };
        let env_action = self.act_space.from_unit(&unit_action);
        let step = self.env.step(&env_action).with_context(|| format!("step {}", t + 1))?;
        if !step.reward.is_finite() || step.obs.iter().any(|o| !o.is_finite()) {
            anyhow::bail!("step {}: {} returned a non-finite reward or observation (reward {}); {}", t + 1, run.env, step.reward, self.kept());
        }
        let next_obs = to_f32(&step.obs);
        self.buffer.push(Transition { obs: &self.obs, action: &unit_action, reward: step.reward as f32, next_obs: &next_obs, terminated: step.terminated });
        self.obs = next_obs;
        let p = &mut self.progress;
        p.episode_return += step.reward;
        p.episode_actions.extend_from_slice(&env_action);
        p.window.add("info.", step.info.iter().map(|(k, v)| (k.as_str(), *v)));

        if t >= run.start_steps && self.buffer.len() >= self.refill_to {
            let batch = self.buffer.sample(self.batch_size);
            let metrics = self.agent.update(&batch);
            if let Some((name, value)) = metrics.iter().find(|(_, v)| !v.is_finite()) {
                anyhow::bail!("step {}: the update's {name} is {value}: the run diverged; {}", t + 1, self.kept());
            }
            self.progress.window.add("", metrics);
        }
        let p = &mut self.progress;
        p.step += 1;
        if step.terminated || step.truncated {
            p.returns_window.push(p.episode_return);
            p.episodes += 1;
            p.episode_return = 0.0;
            p.episode_actions.clear();
            self.obs = to_f32(&self.env.reset(Some(episode_seed(run.seed, p.episodes)))?);
        }
        Ok(())
    }

    /// What a divergence error says about the checkpoints left.
    fn kept(&self) -> String {
        match self.checkpoints.list().ok().and_then(|all| all.last().cloned()) {
            Some((_, path)) => format!(
                "the last good checkpoint {} is kept (resuming it repeats the divergence unless its cause changes, for example the env's rewards)",
                path.display()
            ),
            None => "no checkpoint was written yet; a smaller agent.lr may help".into(),
        }
    }

    /// Appends the averaged window to `metrics.jsonl`.
    fn log(&mut self, dir: &mut RunDir, done: u64) -> anyhow::Result<()> {
        let p = &mut self.progress;
        let mut row = serde_json::Map::new();
        row.insert("kind".into(), "train".into());
        row.insert("step".into(), done.into());
        row.insert("episodes".into(), p.episodes.into());
        if !p.returns_window.is_empty() {
            let mean = p.returns_window.iter().sum::<f64>() / p.returns_window.len() as f64;
            row.insert("train_return_mean".into(), mean.into());
            p.returns_window.clear();
        }
        p.window.drain_into(&mut row);
        dir.log(&row)
    }

    /// Writes a checkpoint of the current step.
    fn checkpoint(&mut self, dir: &mut RunDir) -> anyhow::Result<PathBuf> {
        let writing = Instant::now();
        self.progress.logs = Some(dir.lengths()?);
        let mut state = State::new();
        state.put(CONFIG_SECTION, self.run.to_toml().into_bytes());
        state.put_json(PROGRESS_SECTION, &self.progress);
        state.put(OBS_SECTION, f32_bytes(&self.obs));
        self.agent.checkpoint(&mut state).context("checkpointing the agent")?;
        self.buffer.checkpoint(&mut state, self.run.checkpoint_buffer);
        let path = self.checkpoints.save(self.progress.step, &state)?;
        self.checkpoint_write = Some((self.progress.step, writing.elapsed().as_secs_f64()));
        Ok(path)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_panic_while_building_is_a_one_line_error() {
        let err = without_panics("building x", || -> anyhow::Result<()> { panic!("a failure\nbacktrace ...") }).unwrap_err();
        assert_eq!(err.to_string(), "building x failed: a failure (lower agent.hidden or agent.buffer_size)");
        // What tch's panic says when libtorch cannot allocate (seen under `ulimit -v`).
        let tch = r#"called `Result::unwrap()` on an `Err` value: Torch("[enforce fail at alloc_cpu.cpp:127] err == 0. DefaultCPUAllocator: can't allocate memory: you tried to allocate 1152000000 bytes. Error code 12 (Cannot allocate memory)\nframe #0: c10::ThrowEnforceNotMet")"#;
        let err = without_panics("building x", || -> anyhow::Result<()> { panic!("{tch}") }).unwrap_err();
        assert_eq!(
            err.to_string(),
            "building x failed: DefaultCPUAllocator: can't allocate memory: you tried to allocate 1152000000 bytes. Error code 12 (Cannot allocate memory) (lower agent.hidden or agent.buffer_size)"
        );
        assert_eq!(without_panics("building x", || Ok(7)).unwrap(), 7);
    }
}
