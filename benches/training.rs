//! Criterion benchmarks of d2q's hot path: one TD3 update at the paper's network size, replay
//! sampling, action selection, and native env stepping.
//!
//! `cargo bench -p d2q-benches` (after ./setup/setup.sh); one torch thread, as training uses.

use criterion::{criterion_group, criterion_main, Criterion};
use d2q_algorithms::td3::{Td3, Td3Config};
use d2q_envs::pendulum::{Pendulum, PendulumOptions};
use d2q_framework::{ActMode, Agent, AgentContext, Env, ReplayBuffer, Transition, UniformReplayBuffer};

/// A buffer of `n` random transitions.
fn filled_buffer(n: usize, obs_dim: usize, act_dim: usize) -> UniformReplayBuffer {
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

fn td3_update(c: &mut Criterion) {
    tch::set_num_threads(1);
    // (name, obs_dim, act_dim): Pendulum-v1, Hopper-v5, HalfCheetah-v5.
    for (name, obs_dim, act_dim) in [("pendulum", 3, 1), ("hopper", 11, 3), ("halfcheetah", 17, 6)] {
        tch::manual_seed(0);
        let mut agent = Td3::new(&AgentContext { obs_dim, act_dim, seed: 0 }, Td3Config::default()).unwrap();
        let mut buffer = filled_buffer(10_000, obs_dim, act_dim);
        c.bench_function(&format!("td3_update/{name}"), |b| {
            b.iter(|| {
                let batch = buffer.sample(100);
                agent.update(&batch)
            })
        });
        let obs = vec![0.1f32; obs_dim];
        c.bench_function(&format!("td3_act_explore/{name}"), |b| b.iter(|| agent.act(&obs, ActMode::Explore)));
    }
}

fn replay_sample(c: &mut Criterion) {
    let mut buffer = filled_buffer(100_000, 17, 6);
    c.bench_function("replay_sample/uniform_b100_obs17", |b| b.iter(|| buffer.sample(100)));
}

fn env_step(c: &mut Criterion) {
    let mut env = Pendulum::new(PendulumOptions::default());
    env.reset(Some(0)).unwrap();
    c.bench_function("env_step/Pendulum-v1", |b| {
        b.iter(|| {
            let step = env.step(&[0.5]).unwrap();
            if step.truncated {
                env.reset(None).unwrap();
            }
            step.reward
        })
    });
}

criterion_group!(benches, td3_update, replay_sample, env_step);
criterion_main!(benches);
