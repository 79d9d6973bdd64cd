//! The hyperparameters TD3, D2Q and DDPG share, defined once: each algorithm's config
//! flattens [`ActorCriticConfig`] (and TD3 and D2Q [`TwinDelayedConfig`]) into its `[agent]`
//! table, so every algorithm reads the same keys with the same meaning and defaults, as in
//! Stable-Baselines3. serde's `flatten` loses error paths and unknown keys; the framework's
//! `parse_section` (what every plugin's parse goes through) puts both back.

use d2q_framework::api::memory::{mlp_params, trained_network_bytes, MemoryNeed};
use d2q_framework::config::{check_bounds, ensure, to_table, Bound};
use d2q_framework::critic::CriticChoice;
use d2q_framework::layers::{Precision, PrecisionChoice};
use d2q_framework::replay_buffer::ReplayBufferChoice;
use d2q_framework::{ConfigError, ReplaySettings};
use serde::{Deserialize, Deserializer, Serialize};

/// What every actor-critic algorithm reads from `[agent]`, with the D2Q paper's settings
/// (Section 4, which are the TD3 paper's) as defaults.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ActorCriticConfig {
    /// Hidden layer widths of the actor and of each critic. Default `[400, 300]` (TD3 paper;
    /// D2Q uses "the same networks as TD3").
    pub hidden: Vec<i64>,
    /// Critic plugin: a name (`"layernorm-mlp"`) or a table of its `type` and options.
    /// Default `"mlp"`.
    pub critic: CriticChoice,
    /// Adam learning rate of actor and critics. Default 1e-3 (paper).
    pub lr: f64,
    /// Transitions per update. Default 100 (paper).
    pub batch_size: usize,
    /// Replay buffer capacity. Default 1,000,000 (paper).
    pub buffer_size: usize,
    /// Replay buffer plugin: a name or a table of its `type` and options. Default `"uniform"`.
    pub replay_buffer: ReplayBufferChoice,
    /// What the hidden layers' matrix products run in: `"f32"` (default), `"bf16"` (bfloat16
    /// products with float32 weights, gradients, optimizer and outputs; much faster on CPUs with
    /// AMX, see docs/performance.md), or `"auto"`: bf16 on a CPU with AMX-BF16 or AVX512-BF16,
    /// f32 on other CPUs and with `device = "cuda"`, settled where the config is resolved (by
    /// `d2q train`, or by `d2q sweep` for all its runs) and recorded as the one used. `"f32"`
    /// stays the default until bf16's learning is checked on a CPU with AMX (docs/results.md).
    pub precision: PrecisionChoice,
    /// `precision` for the online actor's pass in the policy update only (acting is float32
    /// always). Default: `precision`. With `critic_precision` and `target_precision`, what an
    /// ablation of bf16 per network sets.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub actor_precision: Option<PrecisionChoice>,
    /// `precision` for the online critics only (their training pass, and the Q the actor's
    /// update reads). Default: `precision`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub critic_precision: Option<PrecisionChoice>,
    /// `precision` for the target actor and target critics (the TD target). Default:
    /// `precision`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub target_precision: Option<PrecisionChoice>,
    /// Discount factor. Default 0.99.
    pub gamma: f64,
    /// Target network averaging rate. Default 0.005 (paper).
    pub tau: f64,
    /// Std of the Gaussian exploration noise, as a fraction of the action range's half-width.
    /// Default 0.1 (paper; the TD3 paper's DDPG also uses Gaussian rather than
    /// Ornstein-Uhlenbeck noise).
    pub exploration_noise: f64,
}

impl Default for ActorCriticConfig {
    fn default() -> Self {
        Self {
            hidden: vec![400, 300],
            critic: CriticChoice::default(),
            lr: 1e-3,
            batch_size: 100,
            buffer_size: 1_000_000,
            replay_buffer: ReplayBufferChoice::default(),
            precision: PrecisionChoice::F32,
            actor_precision: None,
            critic_precision: None,
            target_precision: None,
            gamma: 0.99,
            tau: 0.005,
            exploration_noise: 0.1,
        }
    }
}

impl ActorCriticConfig {
    /// The ranges of the numeric keys.
    pub const BOUNDS: [Bound; 6] = [
        Bound::positive("lr"),
        Bound::at_least("batch_size", 1),
        Bound::at_least("buffer_size", 1),
        Bound::interval("gamma", 0.0, false, 1.0, true),
        Bound::interval("tau", 0.0, true, 1.0, false),
        Bound::non_negative("exploration_noise"),
    ];

    /// Checks ranges (the plugins' names and options were checked as they were parsed); error
    /// paths are the key names (`tau`, `gamma`, ...).
    pub fn validate(&self) -> Result<(), ConfigError> {
        ensure(!self.hidden.is_empty() && self.hidden.iter().all(|&h| h > 0), "hidden", "must be a non-empty list of positive widths, like [400, 300]")?;
        check_bounds(&to_table(self), &Self::BOUNDS)?;
        ensure(self.buffer_size >= self.batch_size, "buffer_size", format!("must be at least batch_size ({})", self.batch_size))
    }

    /// The precision of each network: `precision`, overridden per network where set. An
    /// `"auto"` that [`ActorCriticConfig::resolve_precisions`] has not settled (a config built
    /// without `d2q train`'s resolution) is settled for the CPU.
    pub fn precisions(&self) -> Precisions {
        let of = |choice: Option<PrecisionChoice>| choice.unwrap_or(self.precision).resolve(tch::Device::Cpu);
        Precisions { actor: of(self.actor_precision), critics: of(self.critic_precision), targets: of(self.target_precision) }
    }

    /// Replaces every `"auto"` precision by the one it stands for with networks on `device`.
    pub fn resolve_precisions(&mut self, device: tch::Device) {
        self.precision = self.precision.resolve(device).into();
        for choice in [&mut self.actor_precision, &mut self.critic_precision, &mut self.target_precision].into_iter().flatten() {
            *choice = choice.resolve(device).into();
        }
    }

    /// [`ActorCriticConfig::resolve_precisions`] for an algorithm that computes in float32 only
    /// (the autograd references): its `"auto"` is float32 on every machine.
    pub fn resolve_precisions_to_f32(&mut self, _device: tch::Device) {
        for choice in
            [Some(&mut self.precision), self.actor_precision.as_mut(), self.critic_precision.as_mut(), self.target_precision.as_mut()].into_iter().flatten()
        {
            if *choice == PrecisionChoice::Auto {
                *choice = PrecisionChoice::F32;
            }
        }
    }

    /// The replay buffer these settings ask for.
    pub fn replay_settings(&self) -> ReplaySettings {
        ReplaySettings { buffer: self.replay_buffer.clone(), capacity: self.buffer_size, batch_size: self.batch_size }
    }

    /// What these settings hold in memory for a task of `obs_dim` and `act_dim` with `critics`
    /// critics: the replay buffer (float32 rows of observation, action, reward, next
    /// observation and `terminated`), and the actor and critics (MLPs of `hidden`) with their
    /// targets and Adam's moments.
    pub fn memory_needs(&self, obs_dim: usize, act_dim: usize, critics: usize) -> Vec<MemoryNeed> {
        let row = (2 * obs_dim + act_dim + 2) as u64 * 4;
        let params = mlp_params(obs_dim, &self.hidden, act_dim).saturating_add(mlp_params(obs_dim + act_dim, &self.hidden, 1).saturating_mul(critics as u64));
        vec![
            MemoryNeed { what: "the replay buffer", bytes: row.saturating_mul(self.buffer_size as u64), key: "agent.buffer_size" },
            MemoryNeed { what: "the networks, their targets and Adam's moments", bytes: trained_network_bytes(params), key: "agent.hidden" },
        ]
    }
}

/// What the hidden layers' products of each network run in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Precisions {
    /// The online actor.
    pub actor: Precision,
    /// The online critics.
    pub critics: Precision,
    /// The target actor and the target critics.
    pub targets: Precision,
}

impl Precisions {
    /// Every network in `precision`.
    pub fn all(precision: Precision) -> Self {
        Self { actor: precision, critics: precision, targets: precision }
    }
}

/// A key that takes a name or a number (`beta = "corr"` or `beta = 0.5`, `ent_coef = "auto"`
/// or `ent_coef = 0.2`), read for the key's own type to interpret.
#[derive(Clone, Debug, PartialEq)]
pub enum NameOrNumber {
    /// A string.
    Name(String),
    /// A number (a TOML integer too).
    Number(f64),
}

impl NameOrNumber {
    /// Reads a string or a number; anything else is an error saying `expected {expected}`.
    pub fn deserialize<'de, D: Deserializer<'de>>(deserializer: D, expected: &str) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Raw {
            Number(f64),
            Integer(i64),
            Name(String),
        }
        Ok(match Raw::deserialize(deserializer).map_err(|_| serde::de::Error::custom(format!("expected {expected}")))? {
            Raw::Number(value) => Self::Number(value),
            Raw::Integer(value) => Self::Number(value as f64),
            Raw::Name(name) => Self::Name(name),
        })
    }
}

/// TD3's target policy smoothing and delayed policy updates, which D2Q keeps.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TwinDelayedConfig {
    /// Std of the target policy smoothing noise (fraction of the action half-range). Default
    /// 0.2 (paper).
    pub policy_noise: f64,
    /// Clip of the target policy smoothing noise. Default 0.5 (TD3; the D2Q paper is silent).
    pub noise_clip: f64,
    /// Update the actor and the targets every this many critic updates. Default 2 (TD3).
    pub policy_delay: u64,
}

impl Default for TwinDelayedConfig {
    fn default() -> Self {
        Self { policy_noise: 0.2, noise_clip: 0.5, policy_delay: 2 }
    }
}

impl TwinDelayedConfig {
    /// The ranges of the numeric keys.
    pub const BOUNDS: [Bound; 3] = [Bound::non_negative("policy_noise"), Bound::non_negative("noise_clip"), Bound::at_least("policy_delay", 1)];

    /// Checks ranges; error paths are the key names.
    pub fn validate(&self) -> Result<(), ConfigError> {
        check_bounds(&to_table(self), &Self::BOUNDS)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::d2q::D2qConfig;
    use crate::ddpg::DdpgConfig;
    use crate::td3::Td3Config;
    use d2q_framework::agent::parse_agent;

    fn agent_error(algo: &str, text: &str) -> ConfigError {
        parse_agent(algo, &toml::from_str(text).unwrap()).expect_err("an error")
    }

    #[test]
    fn shared_keys_parse_into_every_algorithm_alike() {
        let text = "lr = 3e-4\nbatch_size = 256\nhidden = [64, 64]\ncritic = \"mlp\"\npolicy_delay = 3";
        let td3: Td3Config = d2q_framework::config::parse_section(&toml::from_str(text).unwrap()).unwrap();
        let d2q: D2qConfig = d2q_framework::config::parse_section(&toml::from_str(text).unwrap()).unwrap();
        assert_eq!(td3.common, d2q.common);
        assert_eq!((td3.common.lr, td3.common.batch_size, td3.common.hidden.clone()), (3e-4, 256, vec![64, 64]));
        assert_eq!((td3.twin_delayed.policy_delay, d2q.twin_delayed.policy_delay), (3, 3));
        assert_eq!(d2q.lambda, D2qConfig::default().lambda, "D2Q's own keys keep their defaults");
    }

    #[test]
    fn errors_in_shared_keys_name_the_key_for_every_algorithm() {
        for algo in ["td3", "d2q", "ddpg", "td3-autograd", "d2q-autograd"] {
            let err = agent_error(algo, "batch_size = \"big\"");
            assert_eq!(err.path, "agent.batch_size", "{algo}: {err}");
            assert!(err.message.contains("expected a non-negative integer"), "{algo}: {err}");
            let err = agent_error(algo, "batch_sise = 10");
            assert_eq!(err.path, "agent.batch_sise", "{algo}");
            assert!(err.message.starts_with("unknown field `batch_sise`") && err.message.contains("`batch_size`"), "{algo}: {err}");
            let err = agent_error(algo, "tau = 2.0");
            assert_eq!(err.path, "agent.tau", "{algo}");
        }
        let err = agent_error("d2q", "lambda = \"two\"");
        assert_eq!(err.path, "agent.lambda", "{err}");
        let err = agent_error("td3", "policy_delay = -1");
        assert_eq!(err.path, "agent.policy_delay", "{err}");
        let err = agent_error("ddpg", "policy_delay = 2");
        assert_eq!(err.path, "agent.policy_delay", "DDPG has no policy delay: {err}");
        let err = agent_error("td3", "critic = { type = \"mlp\", widen = 3 }");
        assert_eq!(err.path, "agent.critic", "{err}");
    }

    #[test]
    fn the_shared_keys_are_written_back_flat() {
        let table = d2q_framework::config::to_table(&DdpgConfig::default());
        assert!(["hidden", "lr", "tau", "critic", "replay_buffer"].iter().all(|k| table.contains_key(*k)), "{table:?}");
        assert!(!table.contains_key("common"));
    }
}
