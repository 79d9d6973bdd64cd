//! Experience replay: the store of past transitions that off-policy agents learn from.

use std::fmt;

use tch::Tensor;

use crate::api::checkpoint::State;
use crate::api::config_error::ConfigError;
use crate::api::plugin_config::{plugin_kind, Choice, Registration};

/// One transition `(s, a, r, s', terminated)` as the trainer pushes it.
///
/// Actions are the agent's, in `[-1, 1]^n` (before the env's rescaling). Only `terminated` is
/// stored: a truncated transition bootstraps like any other.
#[derive(Clone, Copy, Debug)]
pub struct Transition<'a> {
    /// Observation before the action.
    pub obs: &'a [f32],
    /// Action taken, in the agent's `[-1, 1]` units.
    pub action: &'a [f32],
    /// Reward received.
    pub reward: f32,
    /// Observation after the action.
    pub next_obs: &'a [f32],
    /// Whether `next_obs` is terminal.
    pub terminated: bool,
}

/// A sampled minibatch, each field a float32 tensor with the batch on dimension 0.
#[derive(Debug)]
pub struct Batch {
    /// `[batch, obs_dim]`
    pub obs: Tensor,
    /// `[batch, act_dim]`
    pub action: Tensor,
    /// `[batch, 1]`
    pub reward: Tensor,
    /// `[batch, obs_dim]`
    pub next_obs: Tensor,
    /// `[batch, 1]`, 1.0 where `next_obs` is terminal, else 0.0.
    pub terminated: Tensor,
}

impl Batch {
    /// The batch on `device` (shallow copies when it is there already).
    pub fn to_device(&self, device: tch::Device) -> Batch {
        Batch {
            obs: self.obs.to_device(device),
            action: self.action.to_device(device),
            reward: self.reward.to_device(device),
            next_obs: self.next_obs.to_device(device),
            terminated: self.terminated.to_device(device),
        }
    }
}

/// A replay buffer.
pub trait ReplayBuffer {
    /// Stores a transition, evicting according to the buffer's policy when full.
    fn push(&mut self, transition: Transition<'_>);
    /// Number of transitions stored.
    fn len(&self) -> usize;
    /// Whether nothing is stored yet.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Maximum number of transitions held.
    fn capacity(&self) -> usize;
    /// Samples `batch_size` transitions.
    ///
    /// # Panics
    /// If the buffer is empty.
    fn sample(&mut self, batch_size: usize) -> Batch;
    /// Stores the sampling generator and, if `transitions`, every stored transition, in sections
    /// named `buffer/...`.
    fn checkpoint(&self, state: &mut State, transitions: bool);
    /// Restores what [`ReplayBuffer::checkpoint`] stored into a buffer built with the same
    /// capacity and dimensions; returns whether transitions were restored (without them the
    /// buffer is left empty).
    ///
    /// # Errors
    /// If the checkpoint's buffer has another capacity or other dimensions.
    fn restore(&mut self, state: &State) -> anyhow::Result<bool>;
}

/// A replay buffer plugin: its options, and how it builds a buffer. What
/// `agent.replay_buffer` holds (see [`crate::api::plugin_config`]).
#[typetag::serde(tag = "type")]
pub trait ReplayBufferConfig: dyn_clone::DynClone + fmt::Debug + Send + Sync {
    /// One line shown by `d2q list`.
    fn description(&self) -> &'static str;
    /// Checks what serde cannot (ranges, relations); error paths are option names.
    fn validate(&self) -> Result<(), ConfigError> {
        Ok(())
    }
    /// A buffer for `capacity` transitions of the given dimensions; `seed` seeds sampling.
    ///
    /// # Errors
    /// When its memory cannot be had: one line that says what to lower.
    fn build(&self, capacity: usize, obs_dim: usize, act_dim: usize, seed: u64) -> anyhow::Result<Box<dyn ReplayBuffer>>;
}

dyn_clone::clone_trait_object!(ReplayBufferConfig);

plugin_kind!(ReplayBufferConfig, "replay buffer");

/// Registration of a replay buffer plugin; submit `ReplayBufferPlugin::of::<YourOptions>()`
/// with `inventory::submit!`.
pub type ReplayBufferPlugin = Registration<dyn ReplayBufferConfig>;

/// The value of `agent.replay_buffer`: a replay buffer plugin with its options.
pub type ReplayBufferChoice = Choice<dyn ReplayBufferConfig>;
