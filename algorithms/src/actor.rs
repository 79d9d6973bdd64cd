//! The deterministic policy network shared by TD3, D2Q and DDPG.

use d2q_framework::layers::{linear, linear_stack, Dense, Precision};
use tch::{nn, Tensor};

/// `pi(s)`: ReLU hidden layers, then `tanh`, so actions lie in `[-1, 1]^act_dim` (the trainer
/// scales them to the env's bounds, as the TD3 reference multiplies by `max_action`).
#[derive(Debug)]
pub struct Actor {
    hidden: Vec<Dense>,
    out: Dense,
}

impl Actor {
    /// Builds the layers under `path` (`hidden/0`, ..., `out`); the hidden layers' products run
    /// in `precision`, the output layer's in float32.
    ///
    /// # Panics
    /// If `hidden` is empty (configs validate this first).
    pub fn new(path: &nn::Path, obs_dim: i64, act_dim: i64, hidden: &[i64], precision: Precision) -> Self {
        let last = *hidden.last().expect("an actor needs at least one hidden layer");
        Self { hidden: linear_stack(&(path / "hidden"), obs_dim, hidden, precision), out: linear(&(path / "out"), last, act_dim) }
    }

    /// Actions for a batch of observations `[batch, obs_dim]`, in `[-1, 1]`.
    pub fn forward(&self, obs: &Tensor) -> Tensor {
        let mut x = obs.shallow_clone();
        for layer in &self.hidden {
            x = x.apply(layer).relu();
        }
        x.apply(&self.out).tanh()
    }
}
