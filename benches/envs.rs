//! Env steps per second of every native env, with uniformly random actions drawn before the
//! timed loop and a reset whenever an episode ends (the protocol of
//! `benches/gymnasium_env_steps.py`, which measures Gymnasium's envs the same way).
//!
//! `cargo bench -p d2q-benches --bench envs`

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use d2q_framework::registry;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

fn native_env_steps(c: &mut Criterion) {
    d2q_envs::link();
    let mut group = c.benchmark_group("env_step");
    group.throughput(Throughput::Elements(1));
    for name in ["Pendulum-v1", "Ant-v5", "HalfCheetah-v5", "Hopper-v5", "InvertedDoublePendulum-v5", "InvertedPendulum-v5", "Reacher-v5", "Walker2d-v5"] {
        let plugin = registry::find_env(name).unwrap();
        let mut env = (plugin.build)(name, &toml::Table::new()).unwrap();
        let space = env.action_space().clone();
        let mut rng = Pcg64::seed_from_u64(0);
        let actions: Vec<Vec<f64>> = (0..1024).map(|_| space.low.iter().zip(&space.high).map(|(l, h)| rng.random_range(*l..*h)).collect()).collect();
        env.reset(Some(0)).unwrap();
        let mut k = 0;
        group.bench_function(name, |b| {
            b.iter(|| {
                let step = env.step(&actions[k % actions.len()]).unwrap();
                k += 1;
                if step.terminated || step.truncated {
                    env.reset(None).unwrap();
                }
                step.reward
            })
        });
    }
    group.finish();
}

criterion_group!(benches, native_env_steps);
criterion_main!(benches);
