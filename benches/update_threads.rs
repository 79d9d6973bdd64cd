//! One update of TD3 and D2Q (Hopper-v5 sizes, 400-300, float32, batch 100) at `threads = 1`
//! and `2`, timed in blocks of updates that alternate between the two, with the fastest block
//! and the median of each: on a shared virtual machine a neighbour's burst slows whole seconds
//! of a criterion run, and alternating blocks puts both thread counts through the same bursts.
//!
//! `cargo run --release -p d2q-benches --bin update_threads [ROUNDS]` (default 20 rounds of 50
//! updates per thread count and algorithm).

use std::time::Instant;

use d2q_framework::{AgentContext, ReplayBuffer};

#[path = "made_up_buffer.rs"]
mod made_up_buffer;
use made_up_buffer::filled_buffer;

fn main() {
    let rounds: usize = std::env::args().nth(1).map_or(20, |r| r.parse().expect("ROUNDS is a number"));
    const BLOCK: usize = 50;
    d2q_algorithms::link();
    for algo in ["td3", "d2q"] {
        let config = d2q_framework::agent::parse_agent(algo, &toml::Table::new()).unwrap();
        let ctx = AgentContext { obs_dim: 11, act_dim: 3, seed: 0, device: tch::Device::Cpu };
        let mut agents: Vec<_> = (0..2).map(|_| config.build(&ctx).unwrap()).collect();
        let mut buffer = filled_buffer(10_000, 11, 3);
        let mut block_ms: [Vec<f64>; 2] = [Vec::new(), Vec::new()];
        for round in 0..=rounds {
            for (i, agent) in agents.iter_mut().enumerate() {
                d2q_framework::nn::run_threads::set_run_threads(i + 1);
                let started = Instant::now();
                for _ in 0..BLOCK {
                    agent.update(&buffer.sample(100));
                }
                // Round 0 warms up.
                if round > 0 {
                    block_ms[i].push(started.elapsed().as_secs_f64() * 1e3 / BLOCK as f64);
                }
            }
        }
        let summary = |times: &mut Vec<f64>| {
            times.sort_by(f64::total_cmp);
            (times[0], times[times.len() / 2])
        };
        let (one, two) = (summary(&mut block_ms[0]), summary(&mut block_ms[1]));
        println!(
            "{algo}: one update {:.2} ms (median {:.2}) at threads = 1, {:.2} ms (median {:.2}) at 2: {:.2}x (medians {:.2}x)",
            one.0,
            one.1,
            two.0,
            two.1,
            one.0 / two.0,
            one.1 / two.1
        );
    }
    d2q_framework::nn::run_threads::set_run_threads(1);
}
