//! Agents: the learning algorithms (TD3, D2Q, DDPG, ...), behind one surface.

use std::path::Path;

use crate::checkpoint::State;
use crate::config::ConfigError;
use crate::replay_buffer::{Batch, ReplayBufferChoice};

/// Named scalar diagnostics of one update (`critic_loss`, `q1_mean`, ...), in a stable order.
pub type Metrics = Vec<(&'static str, f64)>;

/// How [`Agent::act`] chooses an action.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ActMode {
    /// The policy's action plus the algorithm's exploration noise (for collecting data).
    Explore,
    /// The policy's action as it is (for evaluation).
    Deterministic,
}

/// What the trainer needs to know to feed an agent: the buffer it wants and the batch size.
#[derive(Clone, Debug, PartialEq)]
pub struct ReplaySettings {
    /// The replay buffer plugin, with its options.
    pub buffer: ReplayBufferChoice,
    /// Capacity of the buffer in transitions.
    pub capacity: usize,
    /// Transitions per update.
    pub batch_size: usize,
}

/// An off-policy agent.
///
/// Actions are in `[-1, 1]^act_dim`; the trainer maps them onto the env's action box. Every
/// algorithm offers the same surface: build (through its [`AlgorithmPlugin`]), act, update,
/// save, load, and checkpoint/restore for exact resumption.
pub trait Agent {
    /// The action for one observation, in `[-1, 1]^act_dim`.
    fn act(&mut self, obs: &[f32], mode: ActMode) -> Vec<f32>;
    /// One gradient update from a sampled batch; returns the update's diagnostics.
    fn update(&mut self, batch: &Batch) -> Metrics;
    /// The replay buffer and batch size this agent is configured for.
    fn replay_settings(&self) -> ReplaySettings;
    /// Writes every network (online and target) as safetensors files into `dir`.
    fn save(&self, dir: &Path) -> anyhow::Result<()>;
    /// Reads the networks written by [`Agent::save`] from `dir`.
    fn load(&mut self, dir: &Path) -> anyhow::Result<()>;
    /// Stores everything the agent needs to continue exactly as if it had never stopped:
    /// networks, targets, optimizer moments and step counts, random generators, counters.
    /// Section names start with `agent/`.
    fn checkpoint(&self, state: &mut State) -> anyhow::Result<()>;
    /// Restores what [`Agent::checkpoint`] stored, into an agent built from the same config.
    ///
    /// # Errors
    /// If a section is missing or does not fit this agent's networks.
    fn restore(&mut self, state: &State) -> anyhow::Result<()>;
}

/// What an algorithm needs to know about the task to build its networks.
#[derive(Clone, Debug)]
pub struct AgentContext {
    /// Observation dimension.
    pub obs_dim: usize,
    /// Action dimension.
    pub act_dim: usize,
    /// Seed of the agent's own random generator (exploration and target noise).
    pub seed: u64,
    /// Where the networks live and the updates run.
    pub device: tch::Device,
}

/// Registration of an algorithm under a name; submit one with `inventory::submit!`.
#[derive(Debug)]
pub struct AlgorithmPlugin {
    /// The name a config uses (`algo = "td3"`).
    pub name: &'static str,
    /// One line shown by `d2q list`.
    pub description: &'static str,
    /// Parses and validates the `[agent]` table, filling in defaults; returns the complete table.
    /// Error paths are relative to `agent` (for example `agent.batch_size`).
    pub resolve: fn(agent: &toml::Table) -> Result<toml::Table, ConfigError>,
    /// Builds the agent from a table returned by `resolve`.
    pub build: fn(ctx: &AgentContext, agent: &toml::Table) -> Result<Box<dyn Agent>, ConfigError>,
}

inventory::collect!(AlgorithmPlugin);
