//! Agents: the learning algorithms (TD3, D2Q, DDPG, ...), behind one surface.

use std::path::Path;

use crate::api::checkpoint::State;
use crate::api::config_error::ConfigError;
use crate::api::plugin_config::{options_without_type, parse_plugin, plugin_kind, Registration};
use crate::api::replay_buffer::{Batch, ReplayBufferChoice};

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

/// An agent's own estimates of the value of state-action pairs, for measuring its estimation
/// bias against the returns its policy actually collects ([`crate::run::estimation_bias`]).
#[derive(Clone, Debug, PartialEq)]
pub struct ValueEstimates {
    /// The discount the values are in (the agent's `gamma`): the returns they are compared
    /// against are discounted by it.
    pub gamma: f64,
    /// The algorithm's value estimate of each pair, the one its actor maximises: DDPG's critic,
    /// TD3's `q1`, D2Q's `Q = q1 - beta (q2 - E[q2])`, SAC's `min(q1, q2)`.
    pub estimate: Vec<f64>,
    /// Each twin critic's value of each pair, `[q1, q2]`, for an agent with two critics.
    pub twins: Option<[Vec<f64>; 2]>,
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
/// algorithm offers the same surface: build (through its [`AlgorithmConfig`]), act, update,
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
    /// Whether [`Agent::restore`] can continue a run. The trainer writes no checkpoints for an
    /// agent that cannot (the autograd references), so a stopped run of it is trained again from
    /// the start instead of failing on resume.
    fn can_resume(&self) -> bool {
        true
    }
    /// The agent's value estimates of the pairs `(obs[i], actions[i])` (`obs` holds `n x obs_dim`
    /// numbers row by row, `actions` `n x act_dim` in `[-1, 1]`), from its online networks. It
    /// must change nothing a later update or action depends on (no generator is drawn).
    /// Default: `None`, an agent without value estimates; its evaluations then record no bias.
    fn value_estimates(&mut self, _obs: &[f32], _actions: &[f32]) -> Option<ValueEstimates> {
        None
    }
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

/// An algorithm and its hyperparameters: what `algo` and `[agent]` hold together.
///
/// Implement it for the algorithm's config struct (`#[serde(deny_unknown_fields, default)]`,
/// a doc comment with the default on every field) under `#[typetag::serde(name = "td3")]`, and
/// submit `AlgorithmPlugin::of::<YourConfig>()` with `inventory::submit!`. A config's `algo`
/// is the `type` of its `[agent]` table (see [`crate::api::plugin_config`]).
#[typetag::serde(tag = "type")]
pub trait AlgorithmConfig: dyn_clone::DynClone + std::fmt::Debug + Send + Sync {
    /// One line shown by `d2q list`.
    fn description(&self) -> &'static str;
    /// Checks what serde cannot (ranges, relations); error paths are key names (`batch_size`).
    fn validate(&self) -> Result<(), ConfigError>;
    /// The agent, its networks initialised from torch's global generator.
    fn build(&self, ctx: &AgentContext) -> Result<Box<dyn Agent>, ConfigError>;
    /// What the agent and its replay buffer will hold in memory for a task of these
    /// dimensions (checked against the machine before anything is allocated); empty when
    /// unknown.
    fn memory_needs(&self, _obs_dim: usize, _act_dim: usize) -> Vec<crate::api::memory::MemoryNeed> {
        Vec::new()
    }
    /// The ranges of the numeric keys, as `validate` checks them (the bad-input tests walk
    /// them); empty when none are declared.
    fn bounds(&self) -> Vec<crate::api::bounds::Bound> {
        Vec::new()
    }
    /// Settles the settings that depend on the machine (`precision = "auto"`) for networks on
    /// `device`, before the config is recorded: a run's `config.toml` names what it used.
    /// Default: nothing to settle.
    fn resolve_for(&mut self, _device: tch::Device) {}
}

dyn_clone::clone_trait_object!(AlgorithmConfig);

plugin_kind!(AlgorithmConfig, "algorithm");

/// Registration of an algorithm; submit `AlgorithmPlugin::of::<YourConfig>()` with
/// `inventory::submit!`.
pub type AlgorithmPlugin = Registration<dyn AlgorithmConfig>;

/// The `[agent]` table parsed, once, by the algorithm `algo`: typed and validated.
///
/// # Errors
/// An unknown `algo` (path `algo`, with the registered ones), or a bad key (its path under
/// `agent`: `agent.batch_size`, `agent.critic`).
pub fn parse_agent(algo: &str, agent: &toml::Table) -> Result<Box<dyn AlgorithmConfig>, ConfigError> {
    let mut table = agent.clone();
    if table.contains_key("type") {
        return Err(ConfigError::new("agent.type", format!("the algorithm is named by `algo` (here \"{algo}\"), not by a `type` in [agent]; remove it")));
    }
    table.insert("type".into(), toml::Value::String(algo.to_owned()));
    parse_plugin::<dyn AlgorithmConfig>(table).map_err(|e| if e.path == "type" { ConfigError::new("algo", e.message) } else { e.under("agent") })
}

/// The resolved `[agent]` table of `config`: every key, defaults included (what a run's
/// `config.toml` records).
pub fn agent_table(config: &dyn AlgorithmConfig) -> toml::Table {
    options_without_type(config)
}
