//! TD3: Twin Delayed Deep Deterministic policy gradient (Fujimoto, van Hoof & Meger, 2018,
//! "Addressing Function Approximation Error in Actor-Critic Methods"), following the authors'
//! reference code `TD3.py`, with the D2Q paper's experimental settings as defaults.
//!
//! Per update, on a batch `(s, a, r, s', d)` (`d` = terminated):
//!
//! ```text
//! a'  = clip(pi'(s') + clip(eps, -c, c), -1, 1),   eps ~ N(0, sigma~^2)   target policy smoothing
//! y   = r + gamma (1 - d) min(q1'(s', a'), q2'(s', a'))                    clipped double Q
//! L_q = MSE(q1(s, a), y) + MSE(q2(s, a), y)                                both critics, one step
//! every `policy_delay` updates:
//!   L_pi = -mean(q1(s, pi(s)))                                             deterministic policy gradient
//!   theta' <- tau theta + (1 - tau) theta'                                 for actor and both critics
//! ```
//!
//! Actions live in `[-1, 1]`: the noise scales (`exploration_noise`, `policy_noise`,
//! `noise_clip`) are fractions of the action range, exactly as the reference multiplies them by
//! `max_action`.

use std::path::Path;

use anyhow::Context;
use d2q_framework::config::{ensure, parse_table, to_table};
use d2q_framework::critic::{CriticPlugin, CriticSpec};
use d2q_framework::registry;
use d2q_framework::replay_buffer::ReplayBufferPlugin;
use d2q_framework::target_network::{hard_update, soft_update};
use d2q_framework::{ActMode, Agent, AgentContext, AlgorithmPlugin, Batch, ConfigError, Critic, Metrics, ReplaySettings};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_pcg::Pcg64;
use serde::{Deserialize, Serialize};
use tch::nn::{self, OptimizerConfig, VarStore};
use tch::{Device, Kind, Reduction, Tensor};

use crate::actor::Actor;

/// TD3's hyperparameters (`[agent]`), with the D2Q paper's settings (Section 4) as defaults.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Td3Config {
    /// Hidden layer widths of the actor and of each critic. Default `[400, 300]` (TD3 paper).
    pub hidden: Vec<i64>,
    /// Critic plugin name. Default `"mlp"`.
    pub critic: String,
    /// Adam learning rate of actor and critics. Default 1e-3 (paper).
    pub lr: f64,
    /// Transitions per update. Default 100 (paper).
    pub batch_size: usize,
    /// Replay buffer capacity. Default 1,000,000 (paper).
    pub buffer_size: usize,
    /// Replay buffer plugin name. Default `"uniform"`.
    pub replay_buffer: String,
    /// Discount factor. Default 0.99.
    pub gamma: f64,
    /// Target network averaging rate. Default 0.005 (paper).
    pub tau: f64,
    /// Std of the Gaussian exploration noise, as a fraction of the action range's half-width.
    /// Default 0.1 (paper).
    pub exploration_noise: f64,
    /// Std of the target policy smoothing noise. Default 0.2 (paper).
    pub policy_noise: f64,
    /// Clip of the target policy smoothing noise. Default 0.5 (TD3).
    pub noise_clip: f64,
    /// Update the actor and the targets every this many critic updates. Default 2 (TD3).
    pub policy_delay: u64,
}

impl Default for Td3Config {
    fn default() -> Self {
        Self {
            hidden: vec![400, 300],
            critic: "mlp".into(),
            lr: 1e-3,
            batch_size: 100,
            buffer_size: 1_000_000,
            replay_buffer: "uniform".into(),
            gamma: 0.99,
            tau: 0.005,
            exploration_noise: 0.1,
            policy_noise: 0.2,
            noise_clip: 0.5,
            policy_delay: 2,
        }
    }
}

impl Td3Config {
    /// Checks ranges and plugin names.
    pub fn validate(&self) -> Result<(), ConfigError> {
        ensure(!self.hidden.is_empty() && self.hidden.iter().all(|&h| h > 0), "hidden", "must be a non-empty list of positive widths, like [400, 300]")?;
        ensure(self.lr > 0.0 && self.lr.is_finite(), "lr", format!("must be a positive number, got {}", self.lr))?;
        ensure(self.batch_size > 0, "batch_size", "must be at least 1")?;
        ensure(self.buffer_size >= self.batch_size, "buffer_size", format!("must be at least batch_size ({})", self.batch_size))?;
        ensure((0.0..1.0).contains(&self.gamma), "gamma", format!("must be in [0, 1), got {}", self.gamma))?;
        ensure(self.tau > 0.0 && self.tau <= 1.0, "tau", format!("must be in (0, 1], got {}", self.tau))?;
        for (key, v) in [("exploration_noise", self.exploration_noise), ("policy_noise", self.policy_noise), ("noise_clip", self.noise_clip)] {
            ensure(v >= 0.0 && v.is_finite(), key, format!("must be a non-negative number, got {v}"))?;
        }
        ensure(self.policy_delay >= 1, "policy_delay", "must be at least 1")?;
        registry::find::<CriticPlugin>(&self.critic).map_err(|e| ConfigError::new("critic", e.to_string()))?;
        registry::find::<ReplayBufferPlugin>(&self.replay_buffer).map_err(|e| ConfigError::new("replay_buffer", e.to_string()))?;
        Ok(())
    }
}

/// Target policy smoothing: `clip(pi'(s') + clip(eps, -c, c), -1, 1)`, where `noise` is `eps`.
pub fn smoothed_target_action(target_action: &Tensor, noise: &Tensor, noise_clip: f64) -> Tensor {
    (target_action + noise.clamp(-noise_clip, noise_clip)).clamp(-1.0, 1.0)
}

/// Clipped double-Q target: `y = r + gamma (1 - terminated) min(q1', q2')`.
pub fn clipped_double_q_target(reward: &Tensor, terminated: &Tensor, q1_next: &Tensor, q2_next: &Tensor, gamma: f64) -> Tensor {
    reward + (1.0 - terminated) * gamma * q1_next.minimum(q2_next)
}

/// The TD3 agent: actor, twin critics and their target copies, two Adam optimizers.
pub struct Td3 {
    config: Td3Config,
    act_dim: usize,
    actor_vs: VarStore,
    actor_target_vs: VarStore,
    critic_vs: VarStore,
    critic_target_vs: VarStore,
    actor: Actor,
    actor_target: Actor,
    q1: Box<dyn Critic>,
    q2: Box<dyn Critic>,
    q1_target: Box<dyn Critic>,
    q2_target: Box<dyn Critic>,
    actor_opt: nn::Optimizer,
    critic_opt: nn::Optimizer,
    rng: Pcg64,
    updates: u64,
}

impl Td3 {
    /// Builds the networks (initialised from torch's global generator: seed it first with
    /// `tch::manual_seed`) and copies them into the targets.
    pub fn new(ctx: &AgentContext, config: Td3Config) -> Result<Self, ConfigError> {
        config.validate()?;
        let critic_plugin = registry::find::<CriticPlugin>(&config.critic).map_err(|e| ConfigError::new("critic", e.to_string()))?;
        let (obs_dim, act_dim) = (ctx.obs_dim as i64, ctx.act_dim as i64);
        let spec = CriticSpec { obs_dim, act_dim, hidden: config.hidden.clone() };
        let build_critics = |vs: &VarStore| ((critic_plugin.build)(&(vs.root() / "q1"), &spec), (critic_plugin.build)(&(vs.root() / "q2"), &spec));

        // Online networks first, in the reference's order (actor, then critics), so the init
        // draws from torch's generator as the reference's do; targets are then overwritten.
        let actor_vs = VarStore::new(Device::Cpu);
        let actor = Actor::new(&actor_vs.root(), obs_dim, act_dim, &config.hidden);
        let critic_vs = VarStore::new(Device::Cpu);
        let (q1, q2) = build_critics(&critic_vs);
        let mut actor_target_vs = VarStore::new(Device::Cpu);
        let actor_target = Actor::new(&actor_target_vs.root(), obs_dim, act_dim, &config.hidden);
        let mut critic_target_vs = VarStore::new(Device::Cpu);
        let (q1_target, q2_target) = build_critics(&critic_target_vs);
        hard_update(&mut actor_target_vs, &actor_vs);
        hard_update(&mut critic_target_vs, &critic_vs);
        actor_target_vs.freeze();
        critic_target_vs.freeze();

        let adam = |vs: &VarStore| nn::Adam::default().build(vs, config.lr).expect("Adam builds over a VarStore");
        Ok(Self {
            actor_opt: adam(&actor_vs),
            critic_opt: adam(&critic_vs),
            act_dim: ctx.act_dim,
            rng: Pcg64::seed_from_u64(ctx.seed ^ 0x7d3),
            updates: 0,
            config,
            actor_vs,
            actor_target_vs,
            critic_vs,
            critic_target_vs,
            actor,
            actor_target,
            q1,
            q2,
            q1_target,
            q2_target,
        })
    }

    /// The hyperparameters.
    pub fn config(&self) -> &Td3Config {
        &self.config
    }

    /// Online (actor, critics) and target (actor, critics) variable stores, for inspection.
    pub fn var_stores(&self) -> [&VarStore; 4] {
        [&self.actor_vs, &self.critic_vs, &self.actor_target_vs, &self.critic_target_vs]
    }

    /// `n` standard-normal draws from the agent's generator, times `std`.
    fn gaussian(&mut self, n: usize, std: f64) -> Vec<f32> {
        (0..n)
            .map(|_| {
                let z: f64 = StandardNormal.sample(&mut self.rng);
                (std * z) as f32
            })
            .collect()
    }
}

impl Agent for Td3 {
    fn act(&mut self, obs: &[f32], mode: ActMode) -> Vec<f32> {
        let obs = Tensor::from_slice(obs).view([1, -1]);
        let action = tch::no_grad(|| self.actor.forward(&obs));
        let mut action = Vec::<f32>::try_from(action.view([-1])).expect("actor output is float32");
        if mode == ActMode::Explore {
            let noise = self.gaussian(self.act_dim, self.config.exploration_noise);
            for (a, n) in action.iter_mut().zip(noise) {
                *a = (*a + n).clamp(-1.0, 1.0);
            }
        }
        action
    }

    fn update(&mut self, batch: &Batch) -> Metrics {
        self.updates += 1;
        let c = self.config.clone();
        let batch_size = batch.obs.size()[0];

        let noise = Tensor::from_slice(&self.gaussian(batch_size as usize * self.act_dim, c.policy_noise)).view([batch_size, -1]);
        let target = tch::no_grad(|| {
            let next_action = smoothed_target_action(&self.actor_target.forward(&batch.next_obs), &noise, c.noise_clip);
            let q1_next = self.q1_target.forward(&batch.next_obs, &next_action).q;
            let q2_next = self.q2_target.forward(&batch.next_obs, &next_action).q;
            clipped_double_q_target(&batch.reward, &batch.terminated, &q1_next, &q2_next, c.gamma)
        });

        let q1 = self.q1.forward(&batch.obs, &batch.action).q;
        let q2 = self.q2.forward(&batch.obs, &batch.action).q;
        let critic_loss = q1.mse_loss(&target, Reduction::Mean) + q2.mse_loss(&target, Reduction::Mean);
        self.critic_opt.backward_step(&critic_loss);

        let mut metrics = vec![
            ("critic_loss", critic_loss.double_value(&[])),
            ("q1_mean", q1.mean(Kind::Float).double_value(&[])),
            ("q2_mean", q2.mean(Kind::Float).double_value(&[])),
            ("target_mean", target.mean(Kind::Float).double_value(&[])),
        ];

        if self.updates % c.policy_delay == 0 {
            let actor_loss = -self.q1.forward(&batch.obs, &self.actor.forward(&batch.obs)).q.mean(Kind::Float);
            self.actor_opt.backward_step(&actor_loss);
            soft_update(&self.critic_target_vs, &self.critic_vs, c.tau);
            soft_update(&self.actor_target_vs, &self.actor_vs, c.tau);
            metrics.push(("actor_loss", actor_loss.double_value(&[])));
        }
        metrics
    }

    fn replay_settings(&self) -> ReplaySettings {
        ReplaySettings { buffer: self.config.replay_buffer.clone(), capacity: self.config.buffer_size, batch_size: self.config.batch_size }
    }

    fn save(&self, dir: &Path) -> anyhow::Result<()> {
        for (name, vs) in NETWORK_FILES.iter().zip(self.var_stores()) {
            vs.save(dir.join(name)).with_context(|| format!("writing {}", dir.join(name).display()))?;
        }
        Ok(())
    }

    fn load(&mut self, dir: &Path) -> anyhow::Result<()> {
        let stores = [&mut self.actor_vs, &mut self.critic_vs, &mut self.actor_target_vs, &mut self.critic_target_vs];
        for (name, vs) in NETWORK_FILES.iter().zip(stores) {
            vs.load(dir.join(name)).with_context(|| format!("reading {}", dir.join(name).display()))?;
        }
        Ok(())
    }
}

/// Files [`Agent::save`] writes, in the order of [`Td3::var_stores`].
const NETWORK_FILES: [&str; 4] = ["actor.safetensors", "critic.safetensors", "actor_target.safetensors", "critic_target.safetensors"];

fn resolve(agent: &toml::Table) -> Result<toml::Table, ConfigError> {
    let config: Td3Config = parse_table(agent)?;
    config.validate()?;
    Ok(to_table(&config))
}

fn build(ctx: &AgentContext, agent: &toml::Table) -> Result<Box<dyn Agent>, ConfigError> {
    Ok(Box::new(Td3::new(ctx, parse_table(agent)?)?))
}

d2q_framework::inventory::submit! {
    AlgorithmPlugin { name: "td3", description: "TD3 (Fujimoto et al. 2018): twin critics, clipped double Q, delayed policy updates", resolve, build }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(values: &[f32]) -> Tensor {
        Tensor::from_slice(values).view([-1, 1])
    }

    fn values(t: &Tensor) -> Vec<f32> {
        Vec::<f32>::try_from(t.flatten(0, -1)).unwrap()
    }

    #[test]
    fn clipped_double_q_target_by_hand() {
        let y = clipped_double_q_target(&t(&[1.0, 0.5, -1.0, 2.0]), &t(&[0.0, 1.0, 0.0, 0.0]), &t(&[10.0, 4.0, -2.0, 3.0]), &t(&[8.0, 6.0, -1.0, 5.0]), 0.5);
        // 1 + 0.5 * min(10, 8) = 5;  terminal: 0.5;  -1 + 0.5 * (-2) = -2;  2 + 0.5 * 3 = 3.5
        assert_eq!(values(&y), vec![5.0, 0.5, -2.0, 3.5]);
    }

    #[test]
    fn smoothed_target_action_clips_noise_then_action() {
        let a = smoothed_target_action(&t(&[0.0, 0.9, -0.2, 0.1]), &t(&[0.7, 0.3, -0.1, -0.6]), 0.5);
        // 0 + 0.5 (noise clipped);  0.9 + 0.3 -> 1 (action clipped);  -0.3;  0.1 - 0.5 = -0.4
        let got = values(&a);
        let want = [0.5, 1.0, -0.3, -0.4];
        assert!(got.iter().zip(want).all(|(g, w)| (g - w).abs() < 1e-6), "{got:?}");
    }

    fn tiny(policy_delay: u64) -> Td3 {
        tch::manual_seed(0);
        let config = Td3Config { hidden: vec![8, 8], batch_size: 4, buffer_size: 10, policy_delay, tau: 0.5, ..Td3Config::default() };
        Td3::new(&AgentContext { obs_dim: 3, act_dim: 2, seed: 0 }, config).unwrap()
    }

    fn tiny_batch() -> Batch {
        let r = |shape: [i64; 2]| Tensor::randn(shape, (Kind::Float, Device::Cpu));
        Batch { obs: r([4, 3]), action: r([4, 2]).tanh(), reward: r([4, 1]), next_obs: r([4, 3]), terminated: Tensor::zeros([4, 1], (Kind::Float, Device::Cpu)) }
    }

    fn snapshot(vs: &VarStore) -> Vec<(String, Tensor)> {
        let mut vars: Vec<_> = vs.variables().into_iter().map(|(n, t)| (n, t.detach().copy())).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        vars
    }

    fn changed(before: &[(String, Tensor)], vs: &VarStore) -> bool {
        let now = vs.variables();
        before.iter().any(|(n, t)| !now[n].allclose(t, 0.0, 0.0, false))
    }

    #[test]
    fn targets_start_equal_and_the_actor_waits_for_the_policy_delay() {
        let mut agent = tiny(2);
        let [actor, critic, actor_target, critic_target] = agent.var_stores().map(snapshot);
        assert!(!changed(&actor, &agent.actor_target_vs) && !changed(&critic, &agent.critic_target_vs), "targets start as copies");

        let batch = tiny_batch();
        let first = agent.update(&batch);
        assert!(!first.iter().any(|(n, _)| *n == "actor_loss"), "update 1 of 2: critics only");
        assert!(changed(&critic, &agent.critic_vs), "critics step every update");
        assert!(!changed(&actor, &agent.actor_vs), "actor waits");
        assert!(!changed(&actor_target, &agent.actor_target_vs) && !changed(&critic_target, &agent.critic_target_vs), "targets wait");

        let critic_before = snapshot(&agent.critic_vs);
        let target_before = snapshot(&agent.critic_target_vs);
        let second = agent.update(&batch);
        assert!(second.iter().any(|(n, _)| *n == "actor_loss"), "update 2 of 2 updates the actor");
        assert!(changed(&actor, &agent.actor_vs));
        // The targets moved by tau = 0.5 towards the critics after their second step.
        let now_online = agent.critic_vs.variables();
        for (name, old_target) in &target_before {
            let expected = old_target * 0.5 + &now_online[name] * 0.5;
            assert!(agent.critic_target_vs.variables()[name].allclose(&expected, 1e-6, 1e-6, false), "{name}");
        }
        assert!(changed(&critic_before, &agent.critic_vs));
    }

    #[test]
    fn critic_loss_matches_the_definition() {
        // With tau = 1 and one update, recompute the loss from the pre-update networks.
        let mut agent = tiny(1000);
        let batch = tiny_batch();
        let q1 = agent.q1.forward(&batch.obs, &batch.action).q.detach();
        let q2 = agent.q2.forward(&batch.obs, &batch.action).q.detach();
        let mut probe = Pcg64::seed_from_u64(0x7d3);
        let noise: Vec<f32> = (0..8)
            .map(|_| {
                let z: f64 = StandardNormal.sample(&mut probe);
                (0.2 * z) as f32
            })
            .collect();
        let noise = Tensor::from_slice(&noise).view([4, 2]);
        let next_action = smoothed_target_action(&agent.actor_target.forward(&batch.next_obs), &noise, 0.5);
        let y = clipped_double_q_target(
            &batch.reward,
            &batch.terminated,
            &agent.q1_target.forward(&batch.next_obs, &next_action).q,
            &agent.q2_target.forward(&batch.next_obs, &next_action).q,
            0.99,
        )
        .detach();
        let expected = (&q1 - &y).square().mean(Kind::Float) + (&q2 - &y).square().mean(Kind::Float);
        let metrics = agent.update(&batch);
        let loss = metrics.iter().find(|(n, _)| *n == "critic_loss").unwrap().1;
        assert!((loss - expected.double_value(&[])).abs() < 1e-5, "{loss} vs {}", expected.double_value(&[]));
    }

    #[test]
    fn exploration_noise_is_bounded_and_deterministic_acting_is_repeatable() {
        let mut agent = tiny(2);
        let obs = [0.1, -0.2, 0.3];
        let a = agent.act(&obs, ActMode::Deterministic);
        assert_eq!(a, agent.act(&obs, ActMode::Deterministic));
        assert_eq!(a.len(), 2);
        let noisy = agent.act(&obs, ActMode::Explore);
        assert_ne!(a, noisy);
        assert!(noisy.iter().all(|v| (-1.0..=1.0).contains(v)));
    }

    #[test]
    fn save_then_load_restores_every_network() {
        let dir = tempfile::tempdir().unwrap();
        let mut agent = tiny(1);
        agent.update(&tiny_batch());
        agent.save(dir.path()).unwrap();
        let saved: Vec<_> = agent.var_stores().map(snapshot).into_iter().collect();
        let mut other = tiny(1);
        other.load(dir.path()).unwrap();
        for (before, vs) in saved.iter().zip(other.var_stores()) {
            assert!(!changed(before, vs));
        }
    }

    #[test]
    fn validation_names_the_bad_key() {
        let bad = |c: Td3Config| c.validate().unwrap_err().path;
        assert_eq!(bad(Td3Config { tau: 0.0, ..Td3Config::default() }), "tau");
        assert_eq!(bad(Td3Config { gamma: 1.0, ..Td3Config::default() }), "gamma");
        assert_eq!(bad(Td3Config { batch_size: 0, ..Td3Config::default() }), "batch_size");
        assert_eq!(bad(Td3Config { buffer_size: 10, batch_size: 100, ..Td3Config::default() }), "buffer_size");
        assert_eq!(bad(Td3Config { hidden: vec![], ..Td3Config::default() }), "hidden");
        assert_eq!(bad(Td3Config { critic: "nope".into(), ..Td3Config::default() }), "critic");
    }
}
