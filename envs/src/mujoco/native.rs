//! The one [`Env`] of every native MuJoCo task: [`Native`] steps the simulation, keeps the time
//! limit and builds the [`Step`]; a [`Task`] says only what differs between tasks (the
//! observation, the reset state, the reward and termination), as Gymnasium's per-task files do
//! on top of its `MujocoEnv`.

use d2q_framework::{BoxSpace, ConfigError, Env, EnvError, Frame, Step};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use super::render::{DefaultCamera, OffscreenView};
use super::shared_options::SimOptions;
use super::sim::MujocoSim;
use super::{parse_options, MujocoTask};

/// What one MuJoCo task adds to the shared simulation. A task is its own `[env_options]` (its
/// serde fields are Gymnasium's keyword arguments) plus what it reads from the model.
pub trait Task: Serialize + DeserializeOwned {
    /// Gymnasium's defaults of the task `id` (one type may serve two tasks, as the walkers do):
    /// the simulation's options and the task's own.
    fn defaults(id: &str) -> (SimOptions, Self);
    /// Gymnasium's default view of the task `id` (its `DEFAULT_CAMERA_CONFIG`), for videos.
    fn default_camera(id: &str) -> DefaultCamera;
    /// Reads what the task needs from the loaded model (body ids, say), after its options are
    /// parsed; an error naming the key if the model lacks it. By default it needs nothing.
    fn attach(&mut self, _sim: &MujocoSim) -> Result<(), ConfigError> {
        Ok(())
    }
    /// The observation of the simulation's current state.
    fn observation(&self, sim: &MujocoSim) -> Vec<f64>;
    /// The `(qpos, qvel)` an episode starts from, drawn from `sim`'s generator (already reseeded
    /// and reset by [`MujocoSim::begin_reset`]).
    fn initial_state(&self, sim: &mut MujocoSim) -> (Vec<f64>, Vec<f64>);
    /// Applies `action` (through [`MujocoSim::do_simulation`]) and scores the transition.
    fn step(&self, sim: &mut MujocoSim, action: &[f64]) -> Result<Scored, EnvError>;
}

/// A task's score of one transition: everything of a [`Step`] but the observation and the time limit.
pub struct Scored {
    /// The reward.
    pub reward: f64,
    /// Whether the episode ended in a terminal state.
    pub terminated: bool,
    /// Gymnasium's `info` entries, in its order.
    pub info: Vec<(String, f64)>,
}

/// A task's `[env_options]`: the simulation's and the task's own keys in one table.
#[derive(Serialize, Deserialize)]
struct Options<T> {
    #[serde(flatten)]
    sim: SimOptions,
    #[serde(flatten)]
    task: T,
}

/// A native MuJoCo env: a [`Task`] over its [`MujocoSim`].
pub struct Native<T> {
    task: T,
    sim: MujocoSim,
    observation_space: BoxSpace,
    /// The offscreen renderer, once rendering started.
    view: Option<OffscreenView>,
}

impl<T: Task> Native<T> {
    /// Builds the task `id` from the user's `[env_options]` over its defaults: parses them, loads
    /// the model and builds the task.
    pub fn build(id: &'static str, options: &toml::Table) -> Result<Self, ConfigError> {
        let (sim, task) = T::defaults(id);
        let Options { sim, mut task } = parse_options(&Options { sim, task }, options)?;
        let sim = MujocoSim::load(id, &sim)?;
        task.attach(&sim)?;
        Ok(Self::new(task, sim))
    }

    /// The env of `task` on `sim`; the observation space is unbounded, of the task's observation's length.
    pub fn new(task: T, sim: MujocoSim) -> Self {
        let obs_dim = task.observation(&sim).len();
        Self { task, sim, observation_space: BoxSpace::uniform(obs_dim, f64::NEG_INFINITY, f64::INFINITY), view: None }
    }

    /// The task.
    pub fn task(&self) -> &T {
        &self.task
    }
}

impl<T: Task> Env for Native<T> {
    fn id(&self) -> &str {
        self.sim.id()
    }

    fn observation_space(&self) -> &BoxSpace {
        &self.observation_space
    }

    fn action_space(&self) -> &BoxSpace {
        self.sim.action_space()
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, EnvError> {
        self.sim.begin_reset(seed);
        let (qpos, qvel) = self.task.initial_state(&mut self.sim);
        Ok(self.set_state(&qpos, &qvel))
    }

    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        let Scored { reward, terminated, info } = self.task.step(&mut self.sim, action)?;
        Ok(Step { obs: self.task.observation(&self.sim), reward, terminated, truncated: self.sim.truncated(), info })
    }

    fn start_rendering(&mut self, width: u32, height: u32, camera: Option<&str>) -> Result<(), EnvError> {
        self.view = Some(OffscreenView::new(&self.sim, width, height, camera, T::default_camera(self.sim.id()))?);
        Ok(())
    }

    fn render(&mut self) -> Result<Frame, EnvError> {
        let id = self.sim.id();
        let view = self.view.as_mut().ok_or_else(|| EnvError::Other(format!("{id}: render called before start_rendering")))?;
        view.render(&mut self.sim)
    }

    /// Gymnasium's `render_fps`: `round(1 / dt)`.
    fn render_fps(&self) -> Option<f64> {
        Some((1.0 / self.sim.dt()).round())
    }
}

impl<T: Task> MujocoTask for Native<T> {
    fn sim(&self) -> &MujocoSim {
        &self.sim
    }

    fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Vec<f64> {
        self.sim.set_state(qpos, qvel);
        self.task.observation(&self.sim)
    }
}
