//! The off-policy training loop of the TD3 reference code (Fujimoto et al. 2018, `main.py`).
//!
//! 1. For the first `start_steps` steps, act uniformly at random in the action box.
//! 2. After that, act with the policy plus the agent's exploration noise, and run one update per
//!    env step on a batch sampled uniformly from the replay buffer.
//! 3. Store `terminated` only: time-limit truncations bootstrap like any other transition.
//! 4. Every `eval_every` steps (and once before training), run `eval_episodes` episodes of the
//!    deterministic policy on a separate env, reseeded with `seed + 100` each time as in the
//!    reference, so every evaluation sees the same start states.

use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::Context;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

use crate::agent::{ActMode, Agent, AgentContext};
use crate::config::{ConfigError, ResolvedConfig};
use crate::env::Env;
use crate::registry;
use crate::replay_buffer::{ReplayBuffer, ReplayBufferPlugin, Transition};
use crate::run_dir::{EvalResult, RunDir};

/// Offset of the evaluation env's seed from the run seed (the TD3 reference's `seed + 100`).
pub const EVAL_SEED_OFFSET: u64 = 100;

/// How a training run reports while it works.
#[derive(Clone, Debug, Default)]
pub struct TrainOptions {
    /// Show a progress bar on stderr (hidden anyway when stderr is not a terminal).
    pub progress: bool,
    /// Overwrite an existing run directory.
    pub force: bool,
}

/// What a finished run reports.
#[derive(Clone, Debug)]
pub struct TrainSummary {
    /// Every evaluation, the untrained policy's first.
    pub evals: Vec<EvalResult>,
    /// Environment steps per second over the whole run (evaluations included).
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
#[derive(Default)]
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

fn to_f32(values: &[f64]) -> Vec<f32> {
    values.iter().map(|&v| v as f32).collect()
}

/// Runs `episodes` episodes of the deterministic policy, reseeding `env` with `seed` first.
pub fn evaluate(agent: &mut dyn Agent, env: &mut dyn Env, episodes: u64, seed: u64, step: u64) -> anyhow::Result<EvalResult> {
    let mut returns = Vec::with_capacity(episodes as usize);
    let mut lengths = Vec::with_capacity(episodes as usize);
    for episode in 0..episodes {
        let mut obs = env.reset(if episode == 0 { Some(seed) } else { None })?;
        let (mut ret, mut len) = (0.0, 0u64);
        loop {
            let action = agent.act(&to_f32(&obs), ActMode::Deterministic);
            let step = env.step(&env.action_space().from_unit(&action))?;
            ret += step.reward;
            len += 1;
            obs = step.obs;
            if step.terminated || step.truncated {
                break;
            }
        }
        returns.push(ret);
        lengths.push(len as f64);
    }
    let n = episodes as f64;
    let mean = returns.iter().sum::<f64>() / n;
    let std = (returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt();
    Ok(EvalResult { step, return_mean: mean, return_std: std, length_mean: lengths.iter().sum::<f64>() / n })
}

fn progress_bar(steps: u64, show: bool) -> ProgressBar {
    let bar = ProgressBar::with_draw_target(Some(steps), if show { ProgressDrawTarget::stderr() } else { ProgressDrawTarget::hidden() });
    bar.set_style(
        ProgressStyle::with_template("{bar:30.cyan/blue} {human_pos}/{human_len} steps  {per_sec}  ETA {eta}  {msg}")
            .expect("the template is valid")
            .progress_chars("=> "),
    );
    bar
}

/// Trains the agent a resolved config describes, writing everything into `run_dir`.
pub fn train(config: &ResolvedConfig, run_dir: &Path, options: &TrainOptions) -> anyhow::Result<TrainSummary> {
    let run = &config.run;
    tch::set_num_threads(run.threads as i32);

    let mut env = build_env(&run.env, &run.env_options)?;
    let mut eval_env = build_env(&run.env, &run.env_options)?;
    let obs_dim = env.observation_space().dim();
    let act_space = env.action_space().clone();
    anyhow::ensure!(act_space.is_bounded(), "{}: the action space must be bounded to train a deterministic policy", run.env);

    let (device, warning) = run.device.resolve();
    if let Some(warning) = warning {
        eprintln!("warning: {warning}");
    }
    tch::manual_seed(run.seed as i64);
    let ctx = AgentContext { obs_dim, act_dim: act_space.dim(), seed: run.seed, device };
    let mut agent = (config.algorithm.build)(&ctx, &run.agent).map_err(|e| anyhow::anyhow!("{}", e.under("agent")))?;
    let replay = agent.replay_settings();
    let buffer_plugin = registry::find::<ReplayBufferPlugin>(&replay.buffer)?;
    let mut buffer: Box<dyn ReplayBuffer> = (buffer_plugin.build)(replay.capacity, obs_dim, act_space.dim(), run.seed.wrapping_add(1));
    let mut rng = Pcg64::seed_from_u64(run.seed.wrapping_add(2));

    let mut dir = RunDir::create(run_dir, &run.to_toml(), options.force)?;
    let bar = progress_bar(run.steps, options.progress);
    let started = Instant::now();
    let eval_seed = run.seed.wrapping_add(EVAL_SEED_OFFSET);

    let mut evals = vec![evaluate(agent.as_mut(), eval_env.as_mut(), run.eval_episodes, eval_seed, 0)?];
    dir.log_eval(&evals[0])?;
    bar.set_message(format!("eval {:.1}", evals[0].return_mean));

    let mut obs = to_f32(&env.reset(Some(run.seed))?);
    let (mut episode_return, mut episodes, mut returns_window) = (0.0, 0u64, Vec::new());
    let mut window = MetricsWindow::default();
    let mut window_start = (Instant::now(), 0u64);
    let mut unit_action = vec![0f32; act_space.dim()];
    for t in 0..run.steps {
        if t < run.start_steps {
            unit_action.iter_mut().for_each(|a| *a = rng.random_range(-1.0..=1.0));
        } else {
            unit_action = agent.act(&obs, ActMode::Explore);
        }
        let step = env.step(&act_space.from_unit(&unit_action)).with_context(|| format!("step {t}"))?;
        let next_obs = to_f32(&step.obs);
        buffer.push(Transition { obs: &obs, action: &unit_action, reward: step.reward as f32, next_obs: &next_obs, terminated: step.terminated });
        episode_return += step.reward;
        obs = next_obs;
        window.add("info.", step.info.iter().map(|(k, v)| (k.as_str(), *v)));

        if t >= run.start_steps {
            let batch = buffer.sample(replay.batch_size);
            window.add("", agent.update(&batch));
        }
        if step.terminated || step.truncated {
            returns_window.push(episode_return);
            episodes += 1;
            episode_return = 0.0;
            obs = to_f32(&env.reset(None)?);
        }

        let done = t + 1;
        if done % run.log_every == 0 {
            let elapsed = window_start.0.elapsed().as_secs_f64().max(1e-9);
            let mut row = serde_json::Map::new();
            row.insert("kind".into(), "train".into());
            row.insert("step".into(), done.into());
            row.insert("episodes".into(), episodes.into());
            row.insert("steps_per_sec".into(), ((done - window_start.1) as f64 / elapsed).into());
            if !returns_window.is_empty() {
                let mean = returns_window.iter().sum::<f64>() / returns_window.len() as f64;
                row.insert("train_return_mean".into(), mean.into());
                returns_window.clear();
            }
            window.drain_into(&mut row);
            dir.log(&row)?;
            window_start = (Instant::now(), done);
        }
        if done % run.eval_every == 0 {
            let eval = evaluate(agent.as_mut(), eval_env.as_mut(), run.eval_episodes, eval_seed, done)?;
            dir.log_eval(&eval)?;
            bar.set_message(format!("eval {:.1} @ {done}", eval.return_mean));
            evals.push(eval);
        }
        if done % 100 == 0 || done == run.steps {
            bar.set_position(done);
        }
    }
    if run.steps % run.eval_every != 0 {
        let eval = evaluate(agent.as_mut(), eval_env.as_mut(), run.eval_episodes, eval_seed, run.steps)?;
        dir.log_eval(&eval)?;
        evals.push(eval);
    }
    bar.finish_and_clear();
    agent.save(dir.path()).context("saving the final weights")?;
    dir.flush()?;
    let elapsed = started.elapsed().max(Duration::from_nanos(1)).as_secs_f64();
    Ok(TrainSummary { evals, steps_per_sec: run.steps as f64 / elapsed })
}
