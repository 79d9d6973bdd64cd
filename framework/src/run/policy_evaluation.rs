//! Evaluating a trained policy outside training (`d2q eval`): the run's agent with its final
//! weights (or a checkpoint's), on the run's env or a changed one, for any number of episodes.
//!
//! Episodes run as the trainer's evaluations do: the first reset seeded, the later ones
//! continuing the env's stream, the deterministic policy unless asked to explore. With the
//! run's own env, episode count and the default seed, the mean return is the run's final
//! evaluation.

use std::path::{Path, PathBuf};

use anyhow::Context;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use crate::api::agent::{ActMode, Agent};
use crate::api::checkpoint::{Checkpoints, State};
use crate::api::env::{Env, EnvError, Frame};
use crate::run::config::{ResolvedConfig, RunConfig};
use crate::run::estimation_bias::StateValues;
use crate::run::trainer::{build_agent, build_env, to_f32, EVAL_SEED_OFFSET};

/// What to evaluate and how.
#[derive(Clone, Debug, Default)]
pub struct EvalOptions {
    /// Episodes to run.
    pub episodes: u64,
    /// Seed of the first reset; `None`: the run's evaluation seed (its `seed` + 100).
    pub seed: Option<u64>,
    /// A checkpoint file to take the weights from instead of the final weights.
    pub checkpoint: Option<PathBuf>,
    /// Act with the training noise instead of deterministically.
    pub explore: bool,
    /// Show a progress bar on stderr.
    pub progress: bool,
}

/// Filming the first episodes of an evaluation (`d2q eval --video`): what to render, and where
/// the frames go.
pub struct Film<'a> {
    /// Frame width in pixels.
    pub width: u32,
    /// Frame height in pixels.
    pub height: u32,
    /// A camera of the env's model by name; `None`: the env's default view.
    pub camera: Option<String>,
    /// How many of the first episodes to film.
    pub episodes: u64,
    /// Receives the frames.
    pub sink: &'a mut dyn FrameSink,
}

/// Where filmed frames go (a video encoder).
pub trait FrameSink {
    /// Called once, before the first frame, with the env's real-time frame rate if it knows it;
    /// returns how often to render: every `n`th move of the env (1: after the reset and after
    /// every step).
    fn start(&mut self, env_fps: Option<f64>) -> anyhow::Result<u64>;
    /// One rendered frame of a filmed episode (`episode` counts from 0).
    fn frame(&mut self, episode: u64, frame: Frame) -> anyhow::Result<()>;
}

/// One evaluated episode.
#[derive(Clone, Debug, PartialEq)]
pub struct Episode {
    /// Undiscounted return.
    pub ret: f64,
    /// Steps.
    pub length: u64,
    /// The env's numeric info entries, each summed over the episode.
    pub info: Vec<(String, f64)>,
    /// What the episode visited, for measuring the agent's estimation bias.
    pub trajectory: Trajectory,
}

/// The states an episode visited, the actions taken there and the rewards they earned.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Trajectory {
    /// The observation before each step, `length x obs_dim` numbers row by row.
    pub obs: Vec<f32>,
    /// The agent's action at each step, in `[-1, 1]`, `length x act_dim` numbers.
    pub actions: Vec<f32>,
    /// The reward of each step.
    pub rewards: Vec<f64>,
    /// Whether the episode ended by termination (its last state is terminal) rather than by a
    /// time limit.
    pub terminated: bool,
}

/// The episodes of one evaluation, and what was evaluated.
#[derive(Clone, Debug)]
pub struct Evaluation {
    /// Where the weights came from ("final weights", "checkpoint PATH").
    pub weights: String,
    /// The seed of the first reset.
    pub seed: u64,
    /// The episodes, in order.
    pub episodes: Vec<Episode>,
    /// Why no frame was filmed although frames were asked for (the env cannot render).
    pub not_filmed: Option<String>,
    /// The agent's value estimates and the returns of every state the episodes visited, from
    /// which the trainer's evaluations measure the estimation bias ([`StateValues::bias`]);
    /// `None` for an agent without value estimates, and when acting with exploration noise.
    pub states: Option<StateValues>,
}

impl Evaluation {
    /// Mean and population std of `value` over the episodes.
    pub fn mean_std(&self, value: impl Fn(&Episode) -> f64) -> (f64, f64) {
        let values: Vec<f64> = self.episodes.iter().map(value).collect();
        let n = values.len().max(1) as f64;
        let mean = values.iter().sum::<f64>() / n;
        (mean, (values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n).sqrt())
    }
}

/// Evaluates the policy of the run in `run_dir`, trained under `trained`, with `config` (the
/// run's config, perhaps with another env or env options).
///
/// # Errors
/// One line when the env's spaces differ from the run's, when the run has neither final weights
/// nor a checkpoint (or `options.checkpoint` does not read or fit), when the env fails, or when
/// filming fails.
///
/// With `film`, its first episodes are rendered into its sink; when the env cannot render
/// ([`EnvError::CannotRender`]: no EGL, say) the episodes run unfilmed and
/// [`Evaluation::not_filmed`] says why.
pub fn evaluate_policy(
    config: &ResolvedConfig,
    trained: &RunConfig,
    run_dir: &Path,
    options: &EvalOptions,
    mut film: Option<Film<'_>>,
) -> anyhow::Result<Evaluation> {
    let run = &config.run;
    // Any thread count gives the run's own bytes (`nn::run_threads`); more than the cores only waits.
    crate::nn::run_threads::set_run_threads(crate::nn::run_threads::capped(run.threads).0);
    let mut env = build_env(&run.env, &run.env_options)?;
    let (obs_dim, act_dim) = (env.observation_space().dim(), env.action_space().dim());
    if run.env != trained.env || run.env_options != trained.env_options {
        let original = build_env(&trained.env, &trained.env_options)?;
        let shape = (original.observation_space().dim(), original.action_space().dim());
        anyhow::ensure!(
            shape == (obs_dim, act_dim),
            "{} has {obs_dim}-dim observations and {act_dim}-dim actions, but the policy was trained on {} with {}-dim observations and {}-dim actions; evaluate it on an env of the same shapes",
            run.env,
            trained.env,
            shape.0,
            shape.1
        );
    }
    let mut agent = build_agent(config, obs_dim, act_dim)?;
    let weights = load_weights(agent.as_mut(), run_dir, run, options.checkpoint.as_deref())?;

    let seed = options.seed.unwrap_or(run.seed.wrapping_add(EVAL_SEED_OFFSET));
    let mode = if options.explore { ActMode::Explore } else { ActMode::Deterministic };
    let mut every = 1;
    let mut not_filmed = None;
    if let Some(to_film) = &mut film {
        // An env that cannot render (no EGL) is still evaluated: the numbers are worth having.
        match env.start_rendering(to_film.width, to_film.height, to_film.camera.as_deref()) {
            Ok(()) => every = to_film.sink.start(env.render_fps())?.max(1),
            Err(EnvError::CannotRender(why)) => {
                not_filmed = Some(why);
                film = None;
            }
            Err(err) => return Err(err.into()),
        }
    }
    let mut moves = 0_u64;
    let bar = progress_bar(options.episodes, options.progress);
    let mut episodes = Vec::with_capacity(options.episodes as usize);
    for index in 0..options.episodes {
        let seed = if index == 0 { Some(seed) } else { None };
        let episode = match &mut film {
            Some(film) if index < film.episodes => run_episode(agent.as_mut(), env.as_mut(), seed, mode, &mut |env: &mut dyn Env| {
                moves += 1;
                if (moves - 1).is_multiple_of(every) {
                    film.sink.frame(index, env.render()?)?;
                }
                Ok(())
            })?,
            _ => run_episode(agent.as_mut(), env.as_mut(), seed, mode, &mut |_: &mut dyn Env| Ok(()))?,
        };
        bar.set_message(format!("last return {:.1}", episode.ret));
        bar.inc(1);
        episodes.push(episode);
    }
    bar.finish_and_clear();
    let states = if options.explore { None } else { StateValues::of(agent.as_mut(), &episodes) };
    Ok(Evaluation { weights, seed, episodes, not_filmed, states })
}

/// One episode of `agent` on `env` (reseeded with `seed` when given, else continuing its stream),
/// acting in `mode`: what both the trainer's evaluations and `d2q eval` run. `after_move` sees
/// the env after the reset and after every step (to render it).
pub fn run_episode(
    agent: &mut dyn Agent,
    env: &mut dyn Env,
    seed: Option<u64>,
    mode: ActMode,
    after_move: &mut dyn FnMut(&mut dyn Env) -> anyhow::Result<()>,
) -> anyhow::Result<Episode> {
    let mut obs = env.reset(seed)?;
    after_move(env)?;
    let mut episode = Episode { ret: 0.0, length: 0, info: Vec::new(), trajectory: Trajectory::default() };
    loop {
        let observed = to_f32(&obs);
        let action = agent.act(&observed, mode);
        let step = env.step(&env.action_space().from_unit(&action))?;
        after_move(env)?;
        let trajectory = &mut episode.trajectory;
        trajectory.obs.extend_from_slice(&observed);
        trajectory.actions.extend_from_slice(&action);
        trajectory.rewards.push(step.reward);
        trajectory.terminated = step.terminated;
        episode.ret += step.reward;
        episode.length += 1;
        for (name, value) in step.info {
            match episode.info.iter_mut().find(|(n, _)| *n == name) {
                Some((_, sum)) => *sum += value,
                None => episode.info.push((name, value)),
            }
        }
        obs = step.obs;
        if step.terminated || step.truncated {
            return Ok(episode);
        }
    }
}

/// Loads `checkpoint`'s agent, else the run's final weights, else its newest good checkpoint;
/// says which.
fn load_weights(agent: &mut dyn Agent, run_dir: &Path, run: &RunConfig, checkpoint: Option<&Path>) -> anyhow::Result<String> {
    let restore = |agent: &mut dyn Agent, state: &State, path: &Path| {
        agent.restore(state).with_context(|| format!("checkpoint {} does not fit this run's agent", path.display()))
    };
    if let Some(path) = checkpoint {
        restore(agent, &State::read(path)?, path)?;
        return Ok(format!("checkpoint {}", path.display()));
    }
    if crate::run::run_dir::has_final_weights(run_dir) {
        agent.load(run_dir)?;
        return Ok(format!("final weights in {}", run_dir.display()));
    }
    let (step, path, state) = Checkpoints::new(run_dir, run.keep_checkpoints)
        .latest_good()
        .with_context(|| format!("{} has no final weights (the run is unfinished) and no usable checkpoint", run_dir.display()))?;
    restore(agent, &state, &path)?;
    Ok(format!("checkpoint of step {step} ({}; the run is unfinished)", path.display()))
}

fn progress_bar(episodes: u64, show: bool) -> ProgressBar {
    let bar = ProgressBar::with_draw_target(Some(episodes), if show { ProgressDrawTarget::stderr() } else { ProgressDrawTarget::hidden() });
    bar.set_style(
        ProgressStyle::with_template("{bar:30.cyan/blue} {pos}/{len} episodes  ETA {eta}  {msg}").expect("the template is valid").progress_chars("=> "),
    );
    bar
}
