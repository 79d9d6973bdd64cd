//! The environment interface: Gymnasium's `reset`/`step` API over plain numeric slices.
//!
//! Nothing here knows about tensors, so an environment can be written and tested without the NN
//! library.

use crate::api::config_error::ConfigError;
use crate::api::space::BoxSpace;

/// What one call to [`Env::step`] returns, as in Gymnasium's API.
///
/// `terminated` and `truncated` stay apart: a terminal state has no future value, a truncated
/// episode (a time limit) does, and the trainer bootstraps through truncation.
#[derive(Clone, Debug, PartialEq)]
pub struct Step {
    /// Observation after the action.
    pub obs: Vec<f64>,
    /// Reward for the transition.
    pub reward: f64,
    /// The episode reached a terminal state of the task (for example a fall).
    pub terminated: bool,
    /// The episode was cut short by something outside the task, usually a time limit.
    pub truncated: bool,
    /// Named numeric diagnostics (reward components and the like).
    pub info: Vec<(String, f64)>,
}

/// An error raised by an environment at run time.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    /// The action's length differs from the action space's dimension.
    #[error("{env}: action has {got} values, but the action space has {expected}")]
    ActionLength {
        /// Env id.
        env: String,
        /// Dimension of the action space.
        expected: usize,
        /// Length of the action given.
        got: usize,
    },
    /// The action holds a NaN or an infinity.
    #[error("{env}: action[{index}] is {value}, actions must be finite numbers")]
    NonFiniteAction {
        /// Env id.
        env: String,
        /// First offending index.
        index: usize,
        /// Its value.
        value: f64,
    },
    /// `step` was called before `reset`, or after the episode ended without a new `reset`.
    #[error("{env}: step called without an active episode; call reset first")]
    NeedsReset {
        /// Env id.
        env: String,
    },
    /// The env cannot render frames here: it does not draw, or the machine has no graphics
    /// context (EGL) for it. Evaluations go on without frames.
    #[error("{0}")]
    CannotRender(String),
    /// Any other failure, with its message.
    #[error("{0}")]
    Other(String),
}

/// A reinforcement-learning environment with continuous observations and actions.
///
/// Object-safe, so the trainer holds a `Box<dyn Env>` built from a name by the registry.
pub trait Env {
    /// The env's id, as it is registered (for example `Pendulum-v1`).
    fn id(&self) -> &str;
    /// The observation space.
    fn observation_space(&self) -> &BoxSpace;
    /// The action space (always bounded).
    fn action_space(&self) -> &BoxSpace;
    /// Starts a new episode. `Some(seed)` reseeds the env's random generator first; `None`
    /// continues its stream, as in Gymnasium.
    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, EnvError>;
    /// Applies an action of length `action_space().dim()`.
    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError>;
    /// Makes the env able to [`render`](Env::render) frames of `width` x `height` pixels from
    /// `camera` (a camera of the env's model by name; `None`: the env's default view, as
    /// Gymnasium's `render_mode="rgb_array"` shows it). Call it before the first reset of the
    /// episodes to film. By default an env does not render ([`EnvError::CannotRender`]).
    fn start_rendering(&mut self, _width: u32, _height: u32, _camera: Option<&str>) -> Result<(), EnvError> {
        Err(EnvError::CannotRender(format!("{} does not render frames", self.id())))
    }
    /// The current state as an image, after [`start_rendering`](Env::start_rendering).
    fn render(&mut self) -> Result<Frame, EnvError> {
        Err(EnvError::CannotRender(format!("{} does not render frames", self.id())))
    }
    /// Frames per second that play the env in real time (Gymnasium's `render_fps`, `1 / dt`), if
    /// the env knows it.
    fn render_fps(&self) -> Option<f64> {
        None
    }
}

/// An RGB image: `height` rows of `width` pixels, three bytes each, the top row first.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Frame {
    /// Pixels per row.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// `width * height * 3` bytes, row after row.
    pub rgb: Vec<u8>,
}

/// Checks an action against the env's action space: right length and finite values.
///
/// Envs call this at the top of `step`; out-of-range values are not an error (envs clip, as
/// Gymnasium's do).
pub fn check_action(env: &str, space: &BoxSpace, action: &[f64]) -> Result<(), EnvError> {
    if action.len() != space.dim() {
        return Err(EnvError::ActionLength { env: env.to_owned(), expected: space.dim(), got: action.len() });
    }
    match action.iter().position(|a| !a.is_finite()) {
        Some(index) => Err(EnvError::NonFiniteAction { env: env.to_owned(), index, value: action[index] }),
        None => Ok(()),
    }
}

/// Registration of an environment under a name; submit one with `inventory::submit!`.
///
/// A name ending in `:` registers a family: `"gym:"` serves every `env = "gym:<id>"`, and its
/// `build` receives the whole name.
#[derive(Debug)]
pub struct EnvPlugin {
    /// The name a config uses (`env = "Pendulum-v1"`), or a family prefix ending in `:`.
    pub name: &'static str,
    /// One line shown by `d2q list`.
    pub description: &'static str,
    /// Builds the env called `name` (as the config wrote it) from the config's `[env_options]`
    /// table (empty when absent).
    pub build: EnvBuilder,
}

/// An env plugin's constructor: the env's name as the config wrote it and its `[env_options]`.
pub type EnvBuilder = fn(name: &str, options: &toml::Table) -> Result<Box<dyn Env>, ConfigError>;

inventory::collect!(EnvPlugin);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn check_action_rejects_wrong_length_and_non_finite_values() {
        let space = BoxSpace::uniform(2, -1.0, 1.0);
        assert!(check_action("E", &space, &[0.0, 5.0]).is_ok(), "out of range is clipped by the env, not an error");
        let err = check_action("E", &space, &[0.0]).unwrap_err();
        assert_eq!(err.to_string(), "E: action has 1 values, but the action space has 2");
        let err = check_action("E", &space, &[0.0, f64::NAN]).unwrap_err();
        assert_eq!(err.to_string(), "E: action[1] is NaN, actions must be finite numbers");
    }
}
