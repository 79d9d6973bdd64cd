//! d2q's framework: the traits every plugin implements ([`Env`], [`Critic`], [`Agent`],
//! [`ReplayBuffer`]), the registry that finds plugins by name, the run configuration, and the
//! off-policy training loop, in four groups by job: [`api`] (what a plugin implements), [`run`]
//! (running one), [`nn`] (the network engine) and [`plugins`] (the ones shipped here). No
//! module imports one that imports it back: `plugins` and `run` build on `api`; `api`'s critic
//! traits name `nn`'s pass types (`Tape`, `Gradients`, `Precision`), and `nn`'s Adam saves into
//! `api`'s checkpoint `State`, which imports nothing.
//!
//! Dependencies point one way: algorithm and environment crates depend on this one, never the
//! reverse. Environments speak plain `f64` slices ([`Env`]); only critics, agents and replay
//! buffers see `tch` tensors.

/// What plugins implement and how they are found: the four traits, their config traits and
/// registrations, spaces, config errors, the registry and `d2q list`'s text.
pub mod api {
    pub mod agent;
    pub mod bounds;
    pub mod checkpoint;
    pub mod config_error;
    pub mod critic;
    pub mod env;
    pub mod listing;
    pub mod memory;
    pub mod plugin_config;
    pub mod registry;
    pub mod replay_buffer;
    pub mod space;
}

/// Running a run: the run configuration, the off-policy trainer, the run directory and its
/// files.
pub mod run {
    pub mod atomic_write;
    pub mod config;
    pub mod dir_lock;
    pub mod estimation_bias;
    pub mod machine;
    pub mod policy_evaluation;
    pub mod resource_usage;
    pub mod run_dir;
    pub mod trainer;
}

/// The neural-network engine under the algorithms: layers on libtorch, written-out forward
/// and backward passes, the cosine similarity D2Q decorrelates with, MKL's products, Adam with
/// its state exposed, soft updates.
pub mod nn {
    pub mod backprop;
    pub mod cosine;
    pub mod layers;
    pub mod mkl;
    pub mod optimizer;
    pub mod run_threads;
    pub mod target_network;
}

/// The plugins d2q ships in this crate: the `mlp` critic and the `uniform` replay buffer.
pub mod plugins {
    pub mod mlp_critic;
    pub mod uniform_replay_buffer;
}

// The modules at their earlier, flat paths (`d2q_framework::critic`), which plugin crates use.
pub use api::{agent, checkpoint, critic, env, plugin_config, registry, replay_buffer, space};
pub use nn::{backprop, layers, mkl, optimizer, target_network};
pub use run::{config, policy_evaluation, run_dir, trainer};

pub use agent::{ActMode, Agent, AgentContext, AlgorithmConfig, AlgorithmPlugin, Metrics, ReplaySettings, ValueEstimates};
pub use api::config_error::ConfigError;
pub use config::{Override, RunConfig};
pub use critic::{Critic, CriticChoice, CriticConfig, CriticEnsemble, CriticOutput, CriticPlugin, CriticRng, CriticSpec, PassContext, PassKind};
pub use env::{Env, EnvError, EnvPlugin, Frame, Step};
pub use plugins::mlp_critic::{MlpCritic, MlpCriticConfig};
pub use plugins::uniform_replay_buffer::{UniformReplayBuffer, UniformReplayBufferConfig};
pub use replay_buffer::{Batch, ReplayBuffer, ReplayBufferChoice, ReplayBufferConfig, ReplayBufferPlugin, Transition};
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
