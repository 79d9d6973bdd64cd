//! SAC's stochastic policy: a tanh-squashed diagonal Gaussian, as Stable-Baselines3 2.9.2's SAC
//! `Actor` (`sac/policies.py`) with its `SquashedDiagGaussianDistribution`.
//!
//! ```text
//! [mu, log sigma] = net(s)                 log sigma clamped to [LOG_STD_MIN, LOG_STD_MAX]
//! u = mu + sigma eps,  eps ~ N(0, I)       the reparameterised sample
//! a = tanh(u)                              in (-1, 1)^act_dim
//! log pi(a|s) = sum_i log N(u_i; mu_i, sigma_i^2) - sum_i log(1 - a_i^2 + 1e-6)
//! ```
//!
//! The last line is the change of variables through `tanh` (Haarnoja et al. 2018, "Soft
//! Actor-Critic Algorithms and Applications", Appendix C), with SB3's `1e-6` inside the log.
//! The network is an [`Actor`] with a linear output, its passes written out
//! ([`d2q_framework::backprop`]); the sample and its log-probability are a few tensor ops after
//! it, which autograd differentiates.

use d2q_framework::backprop::OutputActivation;
use d2q_framework::layers::Precision;
use tch::{nn, Kind, Tensor};

use crate::actor::Actor;

/// Lower clamp of `log sigma` (SB3's `LOG_STD_MIN`).
pub const LOG_STD_MIN: f64 = -20.0;
/// Upper clamp of `log sigma` (SB3's `LOG_STD_MAX`).
pub const LOG_STD_MAX: f64 = 2.0;
/// The `epsilon` in the tanh correction `log(1 - a^2 + epsilon)` (SB3's `TanhBijector`).
pub const TANH_EPSILON: f64 = 1e-6;

/// The policy network: ReLU hidden layers, then one linear layer of `2 act_dim` outputs, the
/// mean `mu(s)` and then `log sigma(s)`, as an [`Actor`] (its passes written out). SB3 has two
/// heads, `mu` and `log_std`, over the same features: the same layer in two halves, with the same
/// initialisation (it depends on the input width only). Layers under `path` (`hidden/0`, ...,
/// `out`); the hidden layers' products run in `precision`.
///
/// # Panics
/// If `hidden` is empty (configs validate this first).
pub fn gaussian_actor(path: &nn::Path, obs_dim: i64, act_dim: i64, hidden: &[i64], precision: Precision) -> Actor {
    Actor::with_output(path, obs_dim, 2 * act_dim, hidden, precision, OutputActivation::Linear)
}

/// `mu` and `log sigma` (clamped) of the network's output `[batch, 2 act_dim]`.
fn mean_and_log_std(out: &Tensor) -> (Tensor, Tensor) {
    let halves = out.chunk(2, 1);
    (halves[0].shallow_clone(), halves[1].clamp(LOG_STD_MIN, LOG_STD_MAX))
}

/// The squashed sample `a = tanh(mu + sigma eps)` `[batch, act_dim]` and its log-probability
/// `log pi(a|s)` `[batch, 1]` (see the module's formula), for the network output `out` and
/// standard-normal `eps`. Both are differentiable through `out`: the reparameterisation trick.
pub fn squashed_sample(out: &Tensor, eps: &Tensor) -> (Tensor, Tensor) {
    let (mu, log_std) = mean_and_log_std(out);
    let std = log_std.exp();
    let u = &mu + &std * eps;
    let action = u.tanh();
    // log N(u; mu, sigma^2) as torch.distributions.Normal.log_prob computes it (its log sigma
    // is log(exp(log sigma)), rounded as there).
    let log_normal = -(&u - &mu).square() / (std.square() * 2.0) - std.log() - (2.0 * std::f64::consts::PI).sqrt().ln();
    let correction = ((action.square().neg() + 1.0) + TANH_EPSILON).log();
    let log_prob = log_normal.sum_dim_intlist([1].as_slice(), true, Kind::Float) - correction.sum_dim_intlist([1].as_slice(), true, Kind::Float);
    (action, log_prob)
}

/// The deterministic action `tanh(mu)` (SB3's `deterministic=True`).
pub fn mean_action(out: &Tensor) -> Tensor {
    mean_and_log_std(out).0.tanh()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) {
        assert!((a - b).abs() < 1e-5 * b.abs().max(1.0), "{a} vs {b}");
    }

    #[test]
    fn the_squashed_log_probability_by_hand() {
        // One sample, two action dimensions: mu = (0.5, -1), log sigma = (0, ln 0.5), eps = (1, -2).
        let out = Tensor::from_slice(&[0.5f32, -1.0, 0.0, 0.5f32.ln()]).view([1, 4]);
        let eps = Tensor::from_slice(&[1.0f32, -2.0]).view([1, 2]);
        let (action, log_prob) = squashed_sample(&out, &eps);
        // u = (0.5 + 1, -1 + 0.5 * -2) = (1.5, -2); a = tanh(u) = (0.905148, -0.964028)
        let a: Vec<f32> = Vec::try_from(action.view([-1])).unwrap();
        close(f64::from(a[0]), 0.905_148);
        close(f64::from(a[1]), -0.964_028);
        // log N: -eps^2/2 - log sigma - 0.918939 = (-0.5 - 0 - 0.918939) + (-2 + 0.693147 - 0.918939) = -3.644730
        // correction: log(1 - 0.819293 + 1e-6) + log(1 - 0.929349 + 1e-6) = -1.710875 - 2.649991 = -4.360866
        // log pi = -3.644730 + 4.360866 = 0.716136
        close(log_prob.double_value(&[0, 0]), 0.716_136);
        assert_eq!(log_prob.size(), [1, 1]);
        let mean: Vec<f32> = Vec::try_from(mean_action(&out).view([-1])).unwrap();
        close(f64::from(mean[0]), 0.5f64.tanh());
        close(f64::from(mean[1]), (-1.0f64).tanh());
    }

    #[test]
    fn log_sigma_is_clamped_as_sb3_clamps_it() {
        // log sigma = 5 is clamped to 2 and gets no gradient; -30 is clamped to -20.
        let out = Tensor::from_slice(&[0.0f32, 0.0, 5.0, -30.0]).view([1, 4]).set_requires_grad(true);
        let eps = Tensor::from_slice(&[1.0f32, 1.0]).view([1, 2]);
        let (action, log_prob) = squashed_sample(&out, &eps);
        let a: Vec<f32> = Vec::try_from(action.detach().view([-1])).unwrap();
        close(f64::from(a[0]), 2.0f64.exp().tanh());
        close(f64::from(a[1]), (-20.0f64).exp().tanh());
        let grad = Tensor::run_backward(&[log_prob.sum(Kind::Float)], &[&out], false, false).remove(0);
        assert_eq!(grad.double_value(&[0, 2]), 0.0, "no gradient past the upper clamp");
        assert_eq!(grad.double_value(&[0, 3]), 0.0, "no gradient past the lower clamp");
    }
}
