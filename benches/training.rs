//! Criterion benchmarks of d2q's hot path: one update of each algorithm at the paper's network
//! size, replay sampling, action selection, and env stepping (native and bridged from Gymnasium).
//!
//! `cargo bench -p d2q-benches` (after ./setup/setup.sh); one torch thread, as training uses.

use criterion::{criterion_group, criterion_main, Criterion};
use d2q_envs::pendulum::{Pendulum, PendulumOptions};
use d2q_envs::GymEnv;
use d2q_framework::config::{self, Override};
use d2q_framework::trainer::{self, TrainOptions};
use d2q_framework::{ActMode, AgentContext, Env, ReplayBuffer};

#[path = "made_up_buffer.rs"]
mod made_up_buffer;
use made_up_buffer::filled_buffer;

/// One update (batch 100 from a filled buffer) and one exploring action of every algorithm,
/// with its defaults (400-300 networks) in float32 and in bfloat16 products, at the observation
/// and action sizes of three tasks.
fn updates(c: &mut Criterion) {
    d2q_algorithms::link();
    tch::set_num_threads(1);
    for algo in ["td3", "d2q", "ddpg"] {
        for precision in ["f32", "bf16"] {
            let mut agent_table = toml::Table::new();
            agent_table.insert("precision".into(), precision.into());
            let config = d2q_framework::agent::parse_agent(algo, &agent_table).unwrap();
            // (task, obs_dim, act_dim): Pendulum-v1, Hopper-v5, HalfCheetah-v5.
            for (task, obs_dim, act_dim) in [("pendulum", 3, 1), ("hopper", 11, 3), ("halfcheetah", 17, 6)] {
                tch::manual_seed(0);
                let mut agent = config.build(&AgentContext { obs_dim, act_dim, seed: 0, device: tch::Device::Cpu }).unwrap();
                let mut buffer = filled_buffer(10_000, obs_dim, act_dim);
                c.bench_function(&format!("update/{algo}/{precision}/{task}"), |b| {
                    b.iter(|| {
                        let batch = buffer.sample(100);
                        agent.update(&batch)
                    })
                });
                let obs = vec![0.1f32; obs_dim];
                c.bench_function(&format!("act_explore/{algo}/{precision}/{task}"), |b| b.iter(|| agent.act(&obs, ActMode::Explore)));
            }
        }
    }
}

/// A short end-to-end training run through the real trainer: TD3 (400-300) on Pendulum-v1 for
/// 300 steps, 100 of them random, one evaluation episode at the start and at the end.
fn training_loop(c: &mut Criterion) {
    d2q_algorithms::link();
    d2q_envs::link();
    let overrides: Vec<Override> =
        ["algo=td3", "env=Pendulum-v1", "steps=300", "start_steps=100", "eval_every=300", "eval_episodes=1"].iter().map(|o| o.parse().unwrap()).collect();
    let resolved = config::load(None, &overrides).unwrap();
    let dir = std::env::temp_dir().join(format!("d2q-bench-training-loop-{}", std::process::id()));
    let options = TrainOptions { progress: false, force: true, ..TrainOptions::default() };
    let mut group = c.benchmark_group("training_loop");
    group.sample_size(10);
    group.bench_function("td3/Pendulum-v1/300_steps", |b| b.iter(|| trainer::train(&resolved, &dir, &options).unwrap().steps_per_sec));
    group.finish();
    let _ = std::fs::remove_dir_all(&dir);
}

fn replay_sample(c: &mut Criterion) {
    let mut buffer = filled_buffer(100_000, 17, 6);
    c.bench_function("replay_sample/uniform_b100_obs17", |b| b.iter(|| buffer.sample(100)));
}

/// Pendulum-v1 steps, native and through the pyo3 bridge (Gymnasium's Python Pendulum-v1 in the
/// embedded interpreter, with the conversions and the GIL taken per step).
fn env_step(c: &mut Criterion) {
    let mut native = Pendulum::new(PendulumOptions::default());
    let mut bridged = GymEnv::new("Pendulum-v1", &Default::default()).unwrap();
    for (name, env) in [("env_step/Pendulum-v1", &mut native as &mut dyn Env), ("env_step/gym:Pendulum-v1", &mut bridged)] {
        env.reset(Some(0)).unwrap();
        c.bench_function(name, |b| {
            b.iter(|| {
                let step = env.step(&[0.5]).unwrap();
                if step.truncated {
                    env.reset(None).unwrap();
                }
                step.reward
            })
        });
    }
}

/// Forward and backward of twin 400-300 critics at Hopper's sizes (batch 100): two separate
/// critics and the fused ensemble through autograd, and the fused ensemble's written-out passes
/// (what training runs), in float32 and bfloat16.
fn twin_critics(c: &mut Criterion) {
    use d2q_framework::critic::{build_ensemble, CriticSpec, SeparateCritics};
    use d2q_framework::layers::Precision;
    use d2q_framework::MlpCriticConfig;
    use tch::{nn::VarStore, Device, Kind, Tensor};
    tch::set_num_threads(1);
    let plugin = &MlpCriticConfig {};
    let obs = Tensor::randn([100, 11], (Kind::Float, Device::Cpu));
    let act = Tensor::randn([100, 3], (Kind::Float, Device::Cpu));
    let rng = d2q_framework::CriticRng::new(0);
    let pass = d2q_framework::PassContext::new(d2q_framework::PassKind::Training, &rng);
    for precision in [Precision::F32, Precision::Bf16] {
        let spec = CriticSpec { obs_dim: 11, act_dim: 3, hidden: vec![400, 300], precision };
        let separate_vs = VarStore::new(Device::Cpu);
        let separate = SeparateCritics::new(plugin, &separate_vs.root(), &spec, 2);
        let fused_vs = VarStore::new(Device::Cpu);
        let fused = build_ensemble(plugin, &fused_vs.root(), &spec, 2);
        let name = if precision == Precision::F32 { "f32" } else { "bf16" };
        for (kind, critics, vs) in [("separate", &separate as &dyn d2q_framework::CriticEnsemble, &separate_vs), ("fused", fused.as_ref(), &fused_vs)] {
            let params: Vec<Tensor> = vs.trainable_variables();
            c.bench_function(&format!("twin_critics/{kind}/{name}/hopper"), |b| {
                b.iter(|| {
                    let q = critics.forward(&obs, &act, pass).q;
                    Tensor::run_backward(&[q.square().mean(Kind::Float)], &params, false, false)
                })
            });
        }
        let explicit = fused.explicit().expect("the mlp ensemble has written-out passes");
        c.bench_function(&format!("twin_critics/written-out/{name}/hopper"), |b| {
            b.iter(|| {
                let (out, tape) = explicit.forward_recorded(0..2, &obs, &act, pass);
                let q = out.q.set_requires_grad(true);
                let grad_q = Tensor::run_backward(&[q.square().mean(Kind::Float)], &[&q], false, false);
                explicit.backward(0..2, &tape, &grad_q[0], None, true, false)
            })
        });
    }
}

/// The parts of one TD3 update at the paper's sizes (Hopper-v5: 11-dim observations, 3 actions,
/// 400-300 networks, batch 100, float32), each timed alone: what issue 40's parallel update can
/// overlap. The target pass (target actor and both target critics) needs nothing from the
/// online critics' pass; the twin critics' products are independent member by member; the
/// actor's step needs the critics' step done; the soft updates are per tensor.
fn update_phases(c: &mut Criterion) {
    use d2q_algorithms::hyperparameters::ActorCriticConfig;
    use d2q_algorithms::networks::{self, NetworkSpec};
    use d2q_framework::PassKind;
    tch::set_num_threads(1);
    tch::manual_seed(0);
    let (obs_dim, act_dim) = (11, 3);
    let common = ActorCriticConfig::default();
    let ctx = AgentContext { obs_dim, act_dim, seed: 0, device: tch::Device::Cpu };
    let (mut actor, mut critics) = networks::build(&ctx, NetworkSpec::new(&common, 2)).unwrap();
    let mut buffer = filled_buffer(10_000, obs_dim, act_dim);
    let batch = buffer.sample(100);
    let y = tch::no_grad(|| batch.reward.shallow_clone());
    for threads in [1, 2] {
        d2q_framework::nn::run_threads::set_run_threads(threads);
        let mut group = c.benchmark_group(format!("update_phases/td3/f32/hopper/{threads}"));
        group.bench_function("sample", |b| b.iter(|| buffer.sample(100)));
        group.bench_function("target_pass", |b| {
            b.iter(|| {
                tch::no_grad(|| {
                    let next_action = actor.target.forward(&batch.next_obs);
                    critics.target.forward(&batch.next_obs, &next_action, critics.pass(PassKind::Target)).q
                })
            })
        });
        let next_action = tch::no_grad(|| actor.target.forward(&batch.next_obs));
        group.bench_function("target_actor", |b| b.iter(|| tch::no_grad(|| actor.target.forward(&batch.next_obs))));
        group.bench_function("target_critics", |b| {
            b.iter(|| tch::no_grad(|| critics.target.forward(&batch.next_obs, &next_action, critics.pass(PassKind::Target)).q))
        });
        group.bench_function("critic_forward", |b| b.iter(|| critics.forward_for_step(&batch.obs, &batch.action).out.q));
        group.bench_function("critic_forward_backward_adam", |b| {
            b.iter(|| {
                let pass = critics.forward_for_step(&batch.obs, &batch.action);
                let grad_q = networks::mse_gradient(&pass.out.q, &y);
                critics.step_with_gradients(pass, &grad_q, None);
            })
        });
        group.bench_function("actor_step", |b| {
            b.iter(|| {
                let mut pass = actor.forward_for_step(&batch.obs);
                let _q1 = pass.critic(&*critics.online, 0..1, &critics.rng).q;
                actor.step_with_gradients(pass, &[networks::negative_mean_gradient(1.0, 100, tch::Device::Cpu)]);
            })
        });
        group.bench_function("soft_updates", |b| {
            b.iter(|| {
                critics.soft_update(0.005);
                actor.soft_update(0.005);
            })
        });
        group.finish();
    }
    d2q_framework::nn::run_threads::set_run_threads(1);
}

/// One update of TD3 and D2Q (Hopper-v5 sizes, 400-300, float32) with the products on one and
/// on two MKL threads (`threads`, framework/src/nn/run_threads.rs). On a shared virtual machine
/// `cargo run --release -p d2q-benches --bin update_threads` is steadier (alternating blocks).
fn update_threads(c: &mut Criterion) {
    d2q_algorithms::link();
    tch::set_num_threads(1);
    for algo in ["td3", "d2q"] {
        let config = d2q_framework::agent::parse_agent(algo, &toml::Table::new()).unwrap();
        for threads in [1, 2] {
            d2q_framework::nn::run_threads::set_run_threads(threads);
            tch::manual_seed(0);
            let mut agent = config.build(&AgentContext { obs_dim: 11, act_dim: 3, seed: 0, device: tch::Device::Cpu }).unwrap();
            let mut buffer = filled_buffer(10_000, 11, 3);
            c.bench_function(&format!("update_threads/{algo}/f32/hopper/{threads}"), |b| b.iter(|| agent.update(&buffer.sample(100))));
        }
    }
    d2q_framework::nn::run_threads::set_run_threads(1);
}

criterion_group!(benches, updates, update_threads, update_phases, twin_critics, training_loop, replay_sample, env_step);
criterion_main!(benches);
