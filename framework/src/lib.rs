//! d2q's framework: the traits every plugin implements ([`Env`], [`Critic`], [`Agent`],
//! [`ReplayBuffer`]), the registry that finds plugins by name, the run configuration, and the
//! off-policy training loop.
//!
//! Dependencies point one way: algorithm and environment crates depend on this one, never the
//! reverse. Environments speak plain `f64` slices ([`Env`]); only critics, agents and replay
//! buffers see `tch` tensors.

pub mod agent;
pub mod backprop;
pub mod checkpoint;
pub mod config;
pub mod critic;
pub mod env;
pub mod layers;
pub mod mkl;
pub mod optimizer;
pub mod plugin_config;
pub mod registry;
pub mod replay_buffer;
pub mod run_dir;
pub mod space;
pub mod target_network;
pub mod trainer;

pub use agent::{ActMode, Agent, AgentContext, AlgorithmConfig, AlgorithmPlugin, Metrics, ReplaySettings};
pub use config::{ConfigError, Override, RunConfig};
pub use critic::{Critic, CriticChoice, CriticConfig, CriticEnsemble, CriticOutput, CriticPlugin, CriticSpec, MlpCritic, MlpCriticConfig};
pub use env::{Env, EnvError, EnvPlugin, Step};
pub use replay_buffer::{Batch, ReplayBuffer, ReplayBufferChoice, ReplayBufferConfig, ReplayBufferPlugin, Transition, UniformReplayBuffer, UniformReplayBufferConfig};
pub use space::BoxSpace;

/// Makes this crate's tests that seed or draw from torch's global generator take turns (cargo
/// runs tests in parallel threads, and a draw by one would change what another seeded).
#[cfg(test)]
pub(crate) fn torch_generator_turn() -> std::sync::MutexGuard<'static, ()> {
    static TURN: std::sync::Mutex<()> = std::sync::Mutex::new(());
    TURN.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Re-exported so plugin crates register with the same `inventory` version as the registry.
pub use inventory;
/// Re-exported so plugin crates build networks against the same `tch` as the framework.
pub use tch;
