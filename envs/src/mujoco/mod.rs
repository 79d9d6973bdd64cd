//! Native MuJoCo tasks, step for step as Gymnasium 1.4.0's v5 environments: the seven tasks of
//! the D2Q paper (HalfCheetah, Hopper, Walker2d, Ant, Reacher, InvertedPendulum,
//! InvertedDoublePendulum). The paper used the v2 tasks, which need the unmaintained mujoco-py;
//! v5 is their maintained successor.
//!
//! Each task reads Gymnasium's own model file from the venv's `gymnasium/envs/mujoco/assets`
//! (or a user's file through `[env_options] xml_file`), and takes Gymnasium's keyword arguments
//! as `[env_options]`, plus `max_episode_steps`.

pub mod ant;
pub mod half_cheetah;
pub mod inverted_double_pendulum;
pub mod inverted_pendulum;
pub mod planar_walker;
pub mod reacher;
pub mod sim;

use d2q_framework::config::parse_table;
use d2q_framework::{ConfigError, Env, EnvPlugin};
use serde::de::DeserializeOwned;
use serde::Serialize;

pub use sim::MujocoSim;

/// A native MuJoCo task: an [`Env`] whose physical state can be set, for parity tests against
/// Gymnasium and for users who start episodes from chosen states.
pub trait MujocoTask: Env {
    /// The simulation.
    fn sim(&self) -> &MujocoSim;
    /// Gymnasium's `set_state(qpos, qvel)` (then `mj_forward`); returns the observation there.
    fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Vec<f64>;
}

/// The names of the native MuJoCo tasks.
pub const TASKS: [&str; 7] = ["Ant-v5", "HalfCheetah-v5", "Hopper-v5", "InvertedDoublePendulum-v5", "InvertedPendulum-v5", "Reacher-v5", "Walker2d-v5"];

/// Builds a native MuJoCo task by name, as a [`MujocoTask`].
pub fn make(name: &str, options: &toml::Table) -> Result<Box<dyn MujocoTask>, ConfigError> {
    use planar_walker::{PlanarWalker, Walker};
    Ok(match name {
        "Hopper-v5" => Box::new(PlanarWalker::new(Walker::Hopper, options)?),
        "Walker2d-v5" => Box::new(PlanarWalker::new(Walker::Walker2d, options)?),
        "HalfCheetah-v5" => Box::new(half_cheetah::HalfCheetah::new(options)?),
        "Ant-v5" => Box::new(ant::Ant::new(options)?),
        "Reacher-v5" => Box::new(reacher::Reacher::new(options)?),
        "InvertedPendulum-v5" => Box::new(inverted_pendulum::InvertedPendulum::new(options)?),
        "InvertedDoublePendulum-v5" => Box::new(inverted_double_pendulum::InvertedDoublePendulum::new(options)?),
        other => return Err(ConfigError::new("env", format!("`{other}` is not a native MuJoCo task; known: {}", TASKS.join(", ")))),
    })
}

/// The task's options: its `defaults` with the user's `[env_options]` on top; unknown keys and
/// wrong types are errors naming the key.
fn parse_options<T: Serialize + DeserializeOwned>(defaults: T, options: &toml::Table) -> Result<T, ConfigError> {
    let mut merged = toml::Table::try_from(defaults).expect("task options serialise to a table");
    merged.extend(options.clone());
    parse_table(&merged)
}

fn build(name: &str, options: &toml::Table) -> Result<Box<dyn Env>, ConfigError> {
    Ok(make(name, options)?)
}

macro_rules! register {
    ($($name:literal: $description:literal),* $(,)?) => {
        $(d2q_framework::inventory::submit! { EnvPlugin { name: $name, description: $description, build } })*
    };
}

register! {
    "Ant-v5": "native MuJoCo Ant-v5 (Gymnasium 1.4.0 parity; 105-dim obs with contact forces, 8 actions)",
    "HalfCheetah-v5": "native MuJoCo HalfCheetah-v5 (Gymnasium 1.4.0 parity; 17-dim obs, 6 actions)",
    "Hopper-v5": "native MuJoCo Hopper-v5 (Gymnasium 1.4.0 parity; 11-dim obs, 3 actions)",
    "InvertedDoublePendulum-v5": "native MuJoCo InvertedDoublePendulum-v5 (Gymnasium 1.4.0 parity; 9-dim obs, 1 action)",
    "InvertedPendulum-v5": "native MuJoCo InvertedPendulum-v5 (Gymnasium 1.4.0 parity; 4-dim obs, 1 action)",
    "Reacher-v5": "native MuJoCo Reacher-v5 (Gymnasium 1.4.0 parity; 10-dim obs, 2 actions, 50 steps)",
    "Walker2d-v5": "native MuJoCo Walker2d-v5 (Gymnasium 1.4.0 parity; 17-dim obs, 6 actions)",
}
