//! The replay buffer the update benchmarks sample from (`training.rs`, `update_threads.rs`).

use d2q_framework::{ReplayBuffer, Transition, UniformReplayBuffer};

/// A buffer of `n` random transitions.
pub fn filled_buffer(n: usize, obs_dim: usize, act_dim: usize) -> UniformReplayBuffer {
    let mut buffer = UniformReplayBuffer::new(n, obs_dim, act_dim, 0);
    let mut x = 0.1f32;
    let mut next = || {
        x = (x * 3.7 + 0.31).fract();
        2.0 * x - 1.0
    };
    for _ in 0..n {
        let obs: Vec<f32> = (0..obs_dim).map(|_| next()).collect();
        let action: Vec<f32> = (0..act_dim).map(|_| next()).collect();
        let next_obs: Vec<f32> = (0..obs_dim).map(|_| next()).collect();
        buffer.push(Transition { obs: &obs, action: &action, reward: next(), next_obs: &next_obs, terminated: false });
    }
    buffer
}
