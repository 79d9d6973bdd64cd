//! Checks of the hyperparameters that TD3, D2Q and DDPG share (same names, same meaning, as in
//! Stable-Baselines3 every algorithm uses the same names).

use d2q_framework::api::memory::{mlp_params, trained_network_bytes, MemoryNeed};
use d2q_framework::config::ensure;
use d2q_framework::critic::CriticChoice;
use d2q_framework::layers::Precision;
use d2q_framework::replay_buffer::ReplayBufferChoice;
use d2q_framework::{ConfigError, ReplaySettings};

/// A view of the shared hyperparameters of an algorithm's config.
#[derive(Clone, Copy, Debug)]
pub struct Shared<'a> {
    /// Hidden widths of actor and critics.
    pub hidden: &'a [i64],
    /// Critic plugin and its options.
    pub critic: &'a CriticChoice,
    /// Adam learning rate.
    pub lr: f64,
    /// Transitions per update.
    pub batch_size: usize,
    /// Replay capacity.
    pub buffer_size: usize,
    /// Replay buffer plugin and its options.
    pub replay_buffer: &'a ReplayBufferChoice,
    /// Discount.
    pub gamma: f64,
    /// Target averaging rate.
    pub tau: f64,
    /// Std of the exploration noise.
    pub exploration_noise: f64,
    /// What the hidden layers' products run in.
    pub precision: Precision,
}

impl Shared<'_> {
    /// Checks ranges (the plugins' names and options were checked as they were parsed); error
    /// paths are the key names (`tau`, `gamma`, ...).
    pub fn validate(&self) -> Result<(), ConfigError> {
        ensure(!self.hidden.is_empty() && self.hidden.iter().all(|&h| h > 0), "hidden", "must be a non-empty list of positive widths, like [400, 300]")?;
        ensure(self.lr > 0.0 && self.lr.is_finite(), "lr", format!("must be a positive number, got {}", self.lr))?;
        ensure(self.batch_size > 0, "batch_size", "must be at least 1")?;
        ensure(self.buffer_size >= self.batch_size, "buffer_size", format!("must be at least batch_size ({})", self.batch_size))?;
        ensure((0.0..1.0).contains(&self.gamma), "gamma", format!("must be in [0, 1), got {}", self.gamma))?;
        ensure(self.tau > 0.0 && self.tau <= 1.0, "tau", format!("must be in (0, 1], got {}", self.tau))?;
        non_negative("exploration_noise", self.exploration_noise)?;
        Ok(())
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
        let params = mlp_params(obs_dim, self.hidden, act_dim).saturating_add(mlp_params(obs_dim + act_dim, self.hidden, 1).saturating_mul(critics as u64));
        vec![
            MemoryNeed { what: "the replay buffer", bytes: row.saturating_mul(self.buffer_size as u64), key: "agent.buffer_size" },
            MemoryNeed { what: "the networks, their targets and Adam's moments", bytes: trained_network_bytes(params), key: "agent.hidden" },
        ]
    }
}

/// `Ok` if `value` is a finite number >= 0.
pub fn non_negative(key: &str, value: f64) -> Result<(), ConfigError> {
    ensure(value >= 0.0 && value.is_finite(), key, format!("must be a non-negative number, got {value}"))
}
