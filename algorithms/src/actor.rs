//! The policy network: the deterministic actor of TD3, D2Q and DDPG, and SAC's Gaussian policy
//! (`gaussian_actor.rs`), which is the same network with a linear output layer.

use d2q_framework::backprop::{Gradients, Mlp, OutputActivation, Tape};
use d2q_framework::layers::{linear, linear_stack, Precision};
use tch::{nn, Tensor};

/// `pi(s)`: ReLU hidden layers, then `tanh`, so actions lie in `[-1, 1]^act_dim` (the trainer
/// scales them to the env's bounds, as the TD3 reference multiplies by `max_action`); or, built
/// [`Actor::with_output`] a linear output layer, the parameters of SAC's Gaussian.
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
        Self::with_output(path, obs_dim, act_dim, hidden, precision, OutputActivation::Tanh)
    }

    /// The same network with `out_dim` outputs after `activation` (SAC's Gaussian policy:
    /// linear, `2 act_dim` outputs).
    ///
    /// # Panics
    /// If `hidden` is empty.
    pub fn with_output(path: &nn::Path, obs_dim: i64, out_dim: i64, hidden: &[i64], precision: Precision, activation: OutputActivation) -> Self {
        let last = *hidden.last().expect("an actor needs at least one hidden layer");
        let (hidden, out) = (linear_stack(&(path / "hidden"), obs_dim, hidden, precision), linear(&(path / "out"), last, out_dim));
        Self { mlp: Mlp::dense(&hidden, &out, activation) }
    }

    /// The outputs for a batch of observations `[batch, obs_dim]`: actions in `[-1, 1]`, or the
    /// Gaussian's parameters.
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

    /// The gradients of every parameter, given `dL/doutput` `[batch, out_dim]` of a recorded pass.
    pub fn backward(&self, tape: &Tape, grad_action: &Tensor) -> Gradients {
        tch::no_grad(|| self.mlp.backward(tape, &grad_action.unsqueeze(0), None, true, false))
    }
}
