//! The deterministic policy network shared by TD3, D2Q and DDPG.

use d2q_framework::backprop::{Gradients, Mlp, OutputActivation, Tape};
use d2q_framework::layers::{linear, linear_stack, Precision};
use tch::{nn, Tensor};

/// `pi(s)`: ReLU hidden layers, then `tanh`, so actions lie in `[-1, 1]^act_dim` (the trainer
/// scales them to the env's bounds, as the TD3 reference multiplies by `max_action`).
///
/// Its forward and backward passes are written out ([`d2q_framework::backprop`]).
#[derive(Debug)]
pub struct Actor {
    mlp: Mlp,
}

impl Actor {
    /// Builds the layers under `path` (`hidden/0`, ..., `out`); the hidden layers' products run
    /// in `precision`, the output layer's in float32.
    ///
    /// # Panics
    /// If `hidden` is empty (configs validate this first).
    pub fn new(path: &nn::Path, obs_dim: i64, act_dim: i64, hidden: &[i64], precision: Precision) -> Self {
        let last = *hidden.last().expect("an actor needs at least one hidden layer");
        let (hidden, out) = (linear_stack(&(path / "hidden"), obs_dim, hidden, precision), linear(&(path / "out"), last, act_dim));
        Self { mlp: Mlp::dense(&hidden, &out, OutputActivation::Tanh) }
    }

    /// Actions for a batch of observations `[batch, obs_dim]`, in `[-1, 1]`.
    pub fn forward(&self, obs: &Tensor) -> Tensor {
        self.mlp.forward(&obs.unsqueeze(0), false).0.y.squeeze_dim(0)
    }

    /// [`Actor::forward`] with float32 products whatever the precision: for acting on one
    /// observation, where bfloat16 casts cost more than they save.
    pub fn forward_float32(&self, obs: &Tensor) -> Tensor {
        self.mlp.forward_float32(&obs.unsqueeze(0)).squeeze_dim(0)
    }

    /// Actions as [`Actor::forward`] gives them, and what [`Actor::backward`] needs.
    pub fn forward_recorded(&self, obs: &Tensor) -> (Tensor, Tape) {
        let (out, tape) = tch::no_grad(|| self.mlp.forward(&obs.unsqueeze(0), true));
        (out.y.squeeze_dim(0), tape.expect("a recorded pass"))
    }

    /// The gradients of every parameter, given `dL/daction` `[batch, act_dim]` of a recorded pass.
    pub fn backward(&self, tape: &Tape, grad_action: &Tensor) -> Gradients {
        tch::no_grad(|| self.mlp.backward(tape, &grad_action.unsqueeze(0), None, true, false))
    }
}
