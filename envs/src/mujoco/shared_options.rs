//! The `[env_options]` several MuJoCo tasks share, as Gymnasium's v5 files repeat the same keyword
//! arguments: each task's options struct flattens the parts it has (`#[serde(flatten)]`), so a
//! key is written, documented and checked once. The defaults are each task's own, set in its file.

use serde::{Deserialize, Serialize};

use super::sim::squared_norm;

/// The simulation's options, which every task has.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SimOptions {
    /// Model file: a Gymnasium asset name (in the venv's `gymnasium/envs/mujoco/assets`), or a
    /// path starting with `.`, `/` or `~`. `xml` is accepted as a short name.
    pub xml_file: String,
    /// MuJoCo steps per env step.
    pub frame_skip: usize,
    /// Truncation: Gymnasium's registered `max_episode_steps`.
    pub max_episode_steps: u32,
}

impl SimOptions {
    /// The options of a task whose model is the Gymnasium asset `xml_file`.
    pub fn new(xml_file: &str, frame_skip: usize, max_episode_steps: u32) -> Self {
        Self { xml_file: xml_file.into(), frame_skip, max_episode_steps }
    }
}

/// The reward of the locomotion tasks (HalfCheetah, Hopper, Walker2d, Ant): forward speed
/// against control cost, from a noisy initial state.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LocomotionOptions {
    /// Weight of the forward velocity `dx/dt` in the reward.
    pub forward_reward_weight: f64,
    /// Weight of `|a|^2` in the cost.
    pub ctrl_cost_weight: f64,
    /// Scale of the noise added to the initial state at reset.
    pub reset_noise_scale: f64,
}

impl LocomotionOptions {
    /// `forward_reward_weight * x_velocity`.
    pub fn forward_reward(&self, x_velocity: f64) -> f64 {
        self.forward_reward_weight * x_velocity
    }

    /// `ctrl_cost_weight * |action|^2`.
    pub fn ctrl_cost(&self, action: &[f64]) -> f64 {
        self.ctrl_cost_weight * squared_norm(action)
    }
}

/// The health of the tasks that can fall (Hopper, Walker2d, Ant): a reward for staying healthy
/// and, by default, the end of the episode when not.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct HealthOptions {
    /// Reward of every step that ends healthy.
    pub healthy_reward: f64,
    /// End the episode when unhealthy.
    pub terminate_when_unhealthy: bool,
    /// Range of the torso height (open for the walkers, closed for Ant, as Gymnasium).
    pub healthy_z_range: (f64, f64),
}

impl HealthOptions {
    /// `healthy_reward` if `healthy`, else 0.
    pub fn survive_reward(&self, healthy: bool) -> f64 {
        if healthy {
            self.healthy_reward
        } else {
            0.0
        }
    }

    /// Whether a step that ends with this health ends the episode.
    pub fn terminated(&self, healthy: bool) -> bool {
        !healthy && self.terminate_when_unhealthy
    }
}
