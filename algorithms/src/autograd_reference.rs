//! TD3 and D2Q on plain libtorch: autograd for every gradient, libtorch's own Adam, separately
//! built networks. These are the references the fast path (written-out passes, fused twin
//! critics, the Rust Adam of `d2q_framework::optimizer`) is checked against: update for update
//! in this file's tests, and run for run with `--algo td3-autograd` or `--algo d2q-autograd`
//! (same `[agent]` keys as `td3` and `d2q`, several times slower).
//!
//! The update follows Stable-Baselines3 2.9.2's `TD3.train()` line by line (critic step, then
//! every `policy_delay` updates the actor step and the Polyak updates; the critics are frozen
//! during the actor's pass, as Spinning Up does, so their gradients stay the critic loss's),
//! and for D2Q the equations as `d2q.rs` cites them:
//!
//! ```text
//! a'   = clip(pi'(s') + clip(eps, -c, c), -1, 1)
//! TD3: y = r + gamma (1 - d) min(q1'(s', a'), q2'(s', a'))
//!      L_q = MSE(q1, y) + MSE(q2, y);                 L_pi = -mean q1(s, pi(s))
//! D2Q: corr = mean cosine(f_q1(s, a), f_q2(s, a)),  beta = corr (detached)        Eq. (coveff)
//!      Q = q1 - beta (q2 - E[q2]),  E[q2] = q2' at the same point                 Eq. (dqlearning)
//!      y = r + gamma (1 - d) min(Q'(s', a'), q2'(s', a'))                         Eq. (tgtvalue)
//!      L_q = MSE(q1, y) + MSE(q2, y) + lambda corr^2                              Eq. (qdloss)
//!      L_pi = -mean Q(s, pi(s))                                                    Algorithm 1
//! ```
//!
//! Nothing here is shared with the fast path but the layers' parameter holder ([`Dense`], whose
//! initialisation draws from torch's generator in the same order, so equal seeds give equal
//! initial weights) and the noise generator's stream ([`networks::gaussian`]).

use std::path::Path;

use d2q_framework::checkpoint::State;
use d2q_framework::config::ensure;
use d2q_framework::layers::{linear, Dense, Precision};
use d2q_framework::{ActMode, Agent, AgentContext, Batch, ConfigError, Metrics, ReplaySettings, ValueEstimates};
use rand::SeedableRng;
use rand_pcg::Pcg64;
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module, OptimizerConfig, VarStore};
use tch::{Device, Kind, Reduction, Tensor};

use crate::algorithm_plugin::algorithm_plugin;
use crate::d2q::{ActorObjective, Beta, CorrFeatures, D2qConfig, Expectation, TargetMin};
use crate::hyperparameters::{ActorCriticConfig, Precisions, TwinDelayedConfig};
use crate::networks::{self, NOISE_SEED};
use crate::td3::Td3Config;

/// A ReLU MLP over [`Dense`] layers, differentiated by autograd; `tanh` after the output layer
/// for actors.
struct Mlp {
    layers: Vec<Dense>,
    tanh: bool,
}

impl Mlp {
    /// Layers `input -> hidden... -> output` under `path` (`hidden/0`, ..., `out`), drawn in
    /// that order, weight before bias, as the fast path draws them.
    fn new(path: &nn::Path, input: i64, hidden: &[i64], output: i64, tanh: bool) -> Self {
        let mut layers = Vec::new();
        let mut width = input;
        for (i, &h) in hidden.iter().enumerate() {
            layers.push(linear(&(path / "hidden" / i.to_string()), width, h));
            width = h;
        }
        layers.push(linear(&(path / "out"), width, output));
        Self { layers, tanh }
    }

    /// `(output, last hidden layer's activations)`.
    fn forward(&self, x: &Tensor) -> (Tensor, Tensor) {
        let (out, hidden) = self.layers.split_last().expect("an output layer");
        let features = hidden.iter().fold(x.shallow_clone(), |h, layer| layer.forward(&h).relu());
        let y = out.forward(&features);
        (if self.tanh { y.tanh() } else { y }, features)
    }
}

/// `q1`, `q2` on `concat(s, a)`: `((q1, f1), (q2, f2))`.
fn twin(critics: &[Mlp; 2], obs: &Tensor, action: &Tensor) -> [(Tensor, Tensor); 2] {
    let x = Tensor::cat(&[obs, action], 1);
    [critics[0].forward(&x), critics[1].forward(&x)]
}

/// The algorithm a reference agent runs.
enum Algorithm {
    Td3,
    D2q(D2qConfig),
}

/// The hyperparameters both algorithms read, taken from their configs.
struct Common {
    lr: f64,
    gamma: f64,
    tau: f64,
    exploration_noise: f64,
    policy_noise: f64,
    noise_clip: f64,
    policy_delay: u64,
    replay: ReplaySettings,
}

impl Common {
    fn new(common: &ActorCriticConfig, twin_delayed: &TwinDelayedConfig) -> Self {
        let (lr, gamma, tau, exploration_noise) = (common.lr, common.gamma, common.tau, common.exploration_noise);
        let TwinDelayedConfig { policy_noise, noise_clip, policy_delay } = *twin_delayed;
        Self { lr, gamma, tau, exploration_noise, policy_noise, noise_clip, policy_delay, replay: common.replay_settings() }
    }
}

/// D2Q's `beta` (Section 3.2) for a batch with features' cosine `corr` and values `q1`, `q2`,
/// detached.
fn reference_beta(rule: &Beta, corr: &Tensor, q1: &Tensor, q2: &Tensor) -> Tensor {
    match rule {
        Beta::Corr => corr.detach(),
        Beta::Zero => Tensor::from(0f32),
        Beta::Fixed(b) => Tensor::from(*b as f32),
        Beta::Cov => tch::no_grad(|| {
            let (d1, d2) = (q1 - q1.mean(Kind::Float), q2 - q2.mean(Kind::Float));
            (&d1 * &d2).mean(Kind::Float) / (d1.square().mean(Kind::Float) + 1e-8)
        }),
    }
}

/// TD3 or D2Q on autograd and libtorch's Adam (see the module doc).
pub struct AutogradAgent {
    algorithm: Algorithm,
    common: Common,
    act_dim: i64,
    actor_vs: VarStore,
    actor_target_vs: VarStore,
    critic_vs: VarStore,
    critic_target_vs: VarStore,
    actor: Mlp,
    actor_target: Mlp,
    critics: [Mlp; 2],
    critics_target: [Mlp; 2],
    actor_opt: nn::Optimizer,
    critic_opt: nn::Optimizer,
    rng: Pcg64,
    updates: u64,
}

impl AutogradAgent {
    /// TD3 (seed torch's generator first, as for [`crate::td3::Td3::new`]).
    pub fn td3(ctx: &AgentContext, config: Td3AutogradConfig) -> Result<Self, ConfigError> {
        config.validate()?;
        let Autograd(config) = config;
        let common = Common::new(&config.common, &config.twin_delayed);
        Self::build(ctx, &config.common.hidden, common, Algorithm::Td3)
    }

    /// D2Q (seed torch's generator first, as for [`crate::d2q::D2q::new`]).
    pub fn d2q(ctx: &AgentContext, config: D2qAutogradConfig) -> Result<Self, ConfigError> {
        config.validate()?;
        let Autograd(config) = config;
        let common = Common::new(&config.common, &config.twin_delayed);
        let hidden = config.common.hidden.clone();
        Self::build(ctx, &hidden, common, Algorithm::D2q(config))
    }

    /// Actor, then `q1` and `q2` (the fast path's draw order), then the targets as copies.
    fn build(ctx: &AgentContext, hidden: &[i64], common: Common, algorithm: Algorithm) -> Result<Self, ConfigError> {
        let (obs_dim, act_dim) = (ctx.obs_dim as i64, ctx.act_dim as i64);
        let actor_net = |vs: &VarStore| Mlp::new(&vs.root(), obs_dim, hidden, act_dim, true);
        let critic_nets = |vs: &VarStore| [1, 2].map(|i| Mlp::new(&(vs.root() / format!("q{i}")), obs_dim + act_dim, hidden, 1, false));
        let (actor_vs, critic_vs) = (VarStore::new(ctx.device), VarStore::new(ctx.device));
        let actor = actor_net(&actor_vs);
        let critics = critic_nets(&critic_vs);
        let (mut actor_target_vs, mut critic_target_vs) = (VarStore::new(ctx.device), VarStore::new(ctx.device));
        let (actor_target, critics_target) = (actor_net(&actor_target_vs), critic_nets(&critic_target_vs));
        actor_target_vs.copy(&actor_vs).expect("same structure");
        critic_target_vs.copy(&critic_vs).expect("same structure");
        actor_target_vs.freeze();
        critic_target_vs.freeze();
        let adam = |vs: &VarStore| nn::Adam::default().build(vs, common.lr).map_err(|e| ConfigError::new("lr", e.to_string()));
        Ok(Self {
            actor_opt: adam(&actor_vs)?,
            critic_opt: adam(&critic_vs)?,
            rng: Pcg64::seed_from_u64(ctx.seed ^ NOISE_SEED),
            updates: 0,
            act_dim,
            algorithm,
            common,
            actor_vs,
            actor_target_vs,
            critic_vs,
            critic_target_vs,
            actor,
            actor_target,
            critics,
            critics_target,
        })
    }

    /// Parameters of `pi`, the critics (`q1.`, `q2.` prefixes), `pi'` and the critics' targets,
    /// in [`networks::Stores`]' order.
    pub fn stores(&self) -> networks::Stores<'_> {
        [&self.actor_vs, &self.critic_vs, &self.actor_target_vs, &self.critic_target_vs]
    }

    /// `a' = clip(pi'(s') + clip(eps, -c, c), -1, 1)`, with `eps` drawn now.
    fn smoothed_next_action(&mut self, next_obs: &Tensor) -> Tensor {
        let batch = next_obs.size()[0];
        let c = &self.common;
        let noise = networks::gaussian_tensor(&mut self.rng, batch, self.act_dim as usize, c.policy_noise, next_obs.device());
        let noise = noise.clamp(-c.noise_clip, c.noise_clip);
        (self.actor_target.forward(next_obs).0 + noise).clamp(-1.0, 1.0)
    }

    /// `theta' <- tau theta + (1 - tau) theta'`, as SB3's `polyak_update`.
    fn soft_update_targets(&self) {
        let tau = self.common.tau;
        tch::no_grad(|| {
            for (target, online) in [(&self.actor_target_vs, &self.actor_vs), (&self.critic_target_vs, &self.critic_vs)] {
                let online = online.variables();
                for (name, mut t) in target.variables() {
                    let _ = t.g_mul_scalar_(1.0 - tau);
                    let _ = t.g_add_(&(&online[&name] * tau));
                }
            }
        });
    }

    fn update_td3(&mut self, batch: &Batch) -> Metrics {
        let gamma = self.common.gamma;
        let y = tch::no_grad(|| {
            let next_action = self.smoothed_next_action(&batch.next_obs);
            let [(q1_next, _), (q2_next, _)] = twin(&self.critics_target, &batch.next_obs, &next_action);
            &batch.reward + (1.0 - &batch.terminated) * gamma * q1_next.minimum(&q2_next)
        });
        let [(q1, _), (q2, _)] = twin(&self.critics, &batch.obs, &batch.action);
        let critic_loss = q1.mse_loss(&y, Reduction::Mean) + q2.mse_loss(&y, Reduction::Mean);
        self.critic_opt.backward_step(&critic_loss);
        let mut metrics = vec![
            ("critic_loss", critic_loss.double_value(&[])),
            ("q1_mean", q1.mean(Kind::Float).double_value(&[])),
            ("q2_mean", q2.mean(Kind::Float).double_value(&[])),
            ("target_mean", y.mean(Kind::Float).double_value(&[])),
        ];
        if self.updates.is_multiple_of(self.common.policy_delay) {
            self.critic_vs.freeze();
            let action = self.actor.forward(&batch.obs).0;
            let q1_pi = self.critics[0].forward(&Tensor::cat(&[&batch.obs, &action], 1)).0;
            let actor_loss = -q1_pi.mean(Kind::Float);
            self.actor_opt.backward_step(&actor_loss);
            self.critic_vs.unfreeze();
            self.soft_update_targets();
            metrics.push(("actor_loss", actor_loss.double_value(&[])));
        }
        metrics
    }

    fn update_d2q(&mut self, batch: &Batch) -> Metrics {
        let Algorithm::D2q(c) = &self.algorithm else { unreachable!("update_d2q runs D2Q") };
        let (lambda, beta_rule, actor_objective, target_min, expectation) = (c.lambda, c.beta.clone(), c.actor_objective, c.target_min, c.expectation);
        let gamma = self.common.gamma;
        let [(q1, f1), (q2, f2)] = twin(&self.critics, &batch.obs, &batch.action);
        // Eq. (coveff) and Section 3.2.
        let corr = Tensor::cosine_similarity(&f1, &f2, 1, 1e-8).mean(Kind::Float);
        let beta = reference_beta(&beta_rule, &corr, &q1, &q2);
        let expected = |q2: &Tensor, q2_target: &dyn Fn() -> Tensor| match expectation {
            Expectation::BatchMean => q2.mean(Kind::Float).detach(),
            _ => q2_target(),
        };
        // Eq. (tgtvalue) with Eq. (dqlearning) on the target critics.
        let y = tch::no_grad(|| {
            let next_action = self.smoothed_next_action(&batch.next_obs);
            let [(q1_next, _), (q2_next, _)] = twin(&self.critics_target, &batch.next_obs, &next_action);
            let q_next = &q1_next - &beta * (&q2_next - expected(&q2_next, &|| q2_next.shallow_clone()));
            let first = if target_min == TargetMin::QAndQ2 { q_next } else { q1_next };
            &batch.reward + (1.0 - &batch.terminated) * gamma * first.minimum(&q2_next)
        });
        // Eq. (qdloss).
        let critic_loss = q1.mse_loss(&y, Reduction::Mean) + q2.mse_loss(&y, Reduction::Mean) + corr.square() * lambda;
        self.critic_opt.backward_step(&critic_loss);
        let mut metrics = vec![
            ("critic_loss", critic_loss.double_value(&[])),
            ("corr", corr.double_value(&[])),
            ("beta", beta.double_value(&[])),
            ("q1_mean", q1.mean(Kind::Float).double_value(&[])),
            ("q2_mean", q2.mean(Kind::Float).double_value(&[])),
            ("target_mean", y.mean(Kind::Float).double_value(&[])),
        ];
        // Algorithm 1: the actor maximises Q(s, pi(s)).
        if self.updates.is_multiple_of(self.common.policy_delay) {
            self.critic_vs.freeze();
            let action = self.actor.forward(&batch.obs).0;
            let x = Tensor::cat(&[&batch.obs, &action], 1);
            let q1_pi = self.critics[0].forward(&x).0;
            let objective = match actor_objective {
                ActorObjective::Q1 => q1_pi,
                ActorObjective::Q => {
                    let q2_pi = self.critics[1].forward(&x).0;
                    let q2_target_pi = || self.critics_target[1].forward(&x).0;
                    &q1_pi - &beta * (&q2_pi - expected(&q2_pi, &q2_target_pi))
                }
            };
            let actor_loss = -objective.mean(Kind::Float);
            self.actor_opt.backward_step(&actor_loss);
            self.critic_vs.unfreeze();
            self.soft_update_targets();
            metrics.push(("actor_loss", actor_loss.double_value(&[])));
        }
        metrics
    }
}

impl Agent for AutogradAgent {
    fn act(&mut self, obs: &[f32], mode: ActMode) -> Vec<f32> {
        let obs = Tensor::from_slice(obs).view([1, -1]).to_device(self.actor_vs.device());
        let action = tch::no_grad(|| self.actor.forward(&obs).0).to_device(Device::Cpu);
        let mut action = Vec::<f32>::try_from(action.view([-1])).expect("float32 actions");
        if mode == ActMode::Explore {
            let noise = networks::gaussian(&mut self.rng, action.len(), self.common.exploration_noise);
            for (a, n) in action.iter_mut().zip(noise) {
                *a = (*a + n).clamp(-1.0, 1.0);
            }
        }
        action
    }

    fn update(&mut self, batch: &Batch) -> Metrics {
        let batch = &batch.to_device(self.actor_vs.device());
        self.updates += 1;
        match self.algorithm {
            Algorithm::Td3 => self.update_td3(batch),
            Algorithm::D2q(_) => self.update_d2q(batch),
        }
    }

    fn replay_settings(&self) -> ReplaySettings {
        self.common.replay.clone()
    }

    fn save(&self, dir: &Path) -> anyhow::Result<()> {
        networks::save_stores(dir, self.stores())
    }

    fn load(&mut self, dir: &Path) -> anyhow::Result<()> {
        networks::load_stores(dir, [&mut self.actor_vs, &mut self.critic_vs, &mut self.actor_target_vs, &mut self.critic_target_vs])
    }

    /// The networks only: libtorch's Adam does not expose its moments, so a checkpoint of a
    /// reference run cannot be resumed (see [`Agent::restore`] below).
    fn checkpoint(&self, state: &mut State) -> anyhow::Result<()> {
        networks::put_stores(state, self.stores())
    }

    fn restore(&mut self, _state: &State) -> anyhow::Result<()> {
        anyhow::bail!("the autograd reference agents cannot resume (libtorch's Adam keeps its moments to itself); train the run again from the start")
    }

    fn can_resume(&self) -> bool {
        false
    }

    /// TD3's `q1`, or D2Q's `Q = q1 - beta (q2 - E[q2])` with `beta` and `E[q2]` computed as
    /// its update does, over these pairs (the written-out agents' definitions, by autograd's
    /// networks).
    fn value_estimates(&mut self, obs: &[f32], actions: &[f32]) -> Option<ValueEstimates> {
        let (device, act_dim) = (self.actor_vs.device(), self.act_dim as usize);
        Some(networks::value_estimates(obs, actions, act_dim, device, self.common.gamma, true, |obs, action| {
            let [(q1, f1), (q2, f2)] = twin(&self.critics, obs, action);
            let q = match &self.algorithm {
                Algorithm::Td3 => q1.shallow_clone(),
                Algorithm::D2q(c) => {
                    let corr = Tensor::cosine_similarity(&f1, &f2, 1, 1e-8).mean(Kind::Float);
                    let beta = reference_beta(&c.beta, &corr, &q1, &q2);
                    let expected = match c.expectation {
                        Expectation::BatchMean => q2.mean(Kind::Float),
                        _ => twin(&self.critics_target, obs, action)[1].0.shallow_clone(),
                    };
                    &q1 - beta * (&q2 - expected)
                }
            };
            (q, Some([q1, q2]))
        }))
    }
}

/// A reference's config: the `[agent]` keys of the algorithm it implements (`C`), trained by
/// [`AutogradAgent`]. It reads through to `C`'s hyperparameters.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Autograd<C>(pub C);

impl<C> std::ops::Deref for Autograd<C> {
    type Target = C;
    fn deref(&self) -> &C {
        &self.0
    }
}

impl<C> std::ops::DerefMut for Autograd<C> {
    fn deref_mut(&mut self) -> &mut C {
        &mut self.0
    }
}

/// `td3-autograd`: TD3's `[agent]` keys.
pub type Td3AutogradConfig = Autograd<Td3Config>;

/// `d2q-autograd`: D2Q's `[agent]` keys.
pub type D2qAutogradConfig = Autograd<D2qConfig>;

/// What every reference implements: the `mlp` critic in float32 (where `"auto"` means float32).
fn check_mlp_f32(common: &ActorCriticConfig) -> Result<(), ConfigError> {
    ensure(common.critic.name() == "mlp", "critic", "the autograd reference builds the `mlp` critic only")?;
    let mut float32 = common.clone();
    float32.resolve_precisions_to_f32(tch::Device::Cpu);
    ensure(
        float32.precisions() == Precisions::all(Precision::F32),
        "precision",
        "the autograd reference computes in float32 only (precision = \"f32\", no other per-network precision)",
    )
}

impl Td3AutogradConfig {
    /// TD3's checks, and what the reference implements of TD3: everything but other critics and bf16.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.0.validate()?;
        check_mlp_f32(&self.common)
    }
}

impl D2qAutogradConfig {
    /// D2Q's checks, and what the reference implements of D2Q.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.0.validate()?;
        check_mlp_f32(&self.common)?;
        ensure(self.expectation != Expectation::RunningMean, "expectation", "the autograd reference implements \"target\" and \"batch-mean\" only")?;
        ensure(self.corr_features == CorrFeatures::LastHidden, "corr_features", "the autograd reference implements \"last-hidden\" only")
    }
}

algorithm_plugin!(
    "td3-autograd",
    Td3AutogradConfig,
    "TD3 on plain autograd and libtorch's Adam: the slow reference `td3` is checked against (same [agent] keys)",
    critics: 2,
    bounds: [ActorCriticConfig::BOUNDS, TwinDelayedConfig::BOUNDS],
    precisions: ActorCriticConfig::resolve_precisions_to_f32,
    build: AutogradAgent::td3,
);

algorithm_plugin!(
    "d2q-autograd",
    D2qAutogradConfig,
    "D2Q on plain autograd and libtorch's Adam: the slow reference `d2q` is checked against (same [agent] keys)",
    critics: 2,
    bounds: [ActorCriticConfig::BOUNDS, TwinDelayedConfig::BOUNDS, D2qConfig::BOUNDS],
    precisions: ActorCriticConfig::resolve_precisions_to_f32,
    build: AutogradAgent::d2q,
);

#[cfg(test)]
mod tests {
    //! The fast path against this reference, update for update: the same initial weights, the
    //! same batches (InvertedDoublePendulum-v5's shapes: 9-dim observations, 1-dim actions; the
    //! paper's 400-300 networks and batch 100), the same noise stream; every parameter of actor,
    //! critics and targets compared after every update.

    use super::*;
    use crate::d2q::D2q;
    use crate::networks::{ActorNetworks, CriticNetworks};
    use crate::td3::Td3;
    use crate::test_support::config;
    use d2q_framework::layers::PrecisionChoice;

    const OBS: i64 = 9;
    const ACT: i64 = 1;
    const BATCH: i64 = 100;

    fn ctx() -> AgentContext {
        AgentContext { obs_dim: OBS as usize, act_dim: ACT as usize, seed: 0, device: Device::Cpu }
    }

    /// Batch `k` of a fixed sequence: observations of the task's scale, actions spread over
    /// `[-1, 1]` with some at the bounds, rewards around 9 (the task's alive bonus), 10% terminal.
    /// Drawn from a generator of its own (torch's global one is shared with the other tests).
    fn batch(k: u64) -> Batch {
        let mut rng = Pcg64::seed_from_u64(k);
        let mut normal = |rows: i64, cols: i64, std: f64| Tensor::from_slice(&networks::gaussian(&mut rng, (rows * cols) as usize, std)).view([rows, cols]);
        Batch {
            obs: normal(BATCH, OBS, 2.0),
            action: normal(BATCH, ACT, 2.0).tanh(),
            reward: normal(BATCH, 1, 0.5) + 9.0,
            next_obs: normal(BATCH, OBS, 2.0),
            terminated: normal(BATCH, 1, 1.0).gt(1.28).to_kind(Kind::Float),
        }
    }

    /// The fused critics' variable `name` of member `m` in a separate critic's layout.
    fn member_of(fused: &VarStore, name: &str, m: i64) -> Tensor {
        let t = fused.variables()[name].get(m);
        if name.ends_with("weight") {
            t.transpose(0, 1)
        } else {
            t
        }
    }

    /// Copies the fast path's weights into the reference (both were built from torch's shared
    /// generator, which the other tests draw from meanwhile).
    fn copy_weights(reference: &mut AutogradAgent, actor: &ActorNetworks, critics: &CriticNetworks) {
        reference.actor_vs.copy(&actor.vs).unwrap();
        reference.actor_target_vs.copy(&actor.target_vs).unwrap();
        tch::no_grad(|| {
            for (vs, fused) in [(&reference.critic_vs, &critics.vs), (&reference.critic_target_vs, &critics.target_vs)] {
                for (name, mut var) in vs.variables() {
                    let (member, name) = name.split_once('.').unwrap();
                    var.copy_(&member_of(fused, name, if member == "q1" { 0 } else { 1 }));
                }
            }
        });
    }

    /// How far a parameter element may be from autograd's, as a fraction of the largest magnitude
    /// in its tensor.
    const TOLERANCE: f64 = 2e-4;

    /// A gradient element below this fraction of its tensor's largest is "nearly zero".
    const NEARLY_ZERO: f64 = 1e-3;

    /// Per tensor (named as in the reference's online stores, `actor hidden.0.weight`,
    /// `critic q1.out.bias`), the elements whose autograd gradient has been nearly zero.
    ///
    /// Why they are let off: Adam divides each gradient element by its own running magnitude
    /// (on its first step, `lr * g / (|g| + 1e-8)`: a step of `lr` whatever `|g|` is), so an
    /// element whose gradient is a difference of nearly equal terms takes a step of a sign or
    /// size that rounding decides, and its moments remember it. A wrong update changes
    /// elements whose gradient is not nearly zero.
    type Excused = std::collections::HashMap<String, Tensor>;

    /// Adds to `excused` the elements of the reference's online networks whose current gradient
    /// is nearly zero: the critics' after every update, the actor's after its steps.
    fn excuse_nearly_zero_gradients(excused: &mut Excused, reference: &AutogradAgent, actor_stepped: bool) {
        let stores = [("actor", &reference.actor_vs, actor_stepped), ("critic", &reference.critic_vs, true)];
        for (label, vs, stepped) in stores {
            if !stepped {
                continue;
            }
            for (name, var) in vs.variables() {
                let g = var.grad().abs();
                let nearly_zero = g.le(g.max().double_value(&[]) * NEARLY_ZERO);
                let key = format!("{label} {name}");
                let mask = match excused.get(&key) {
                    Some(old) => old.logical_or(&nearly_zero),
                    None => nearly_zero,
                };
                excused.insert(key, mask);
            }
        }
    }

    /// The largest difference between any parameter of the two, relative to the largest magnitude
    /// in the parameter's tensor, with the tensor's name; the number of elements let off; and the
    /// first tensor in which more than one element in a hundred is further than [`TOLERANCE`]
    /// from autograd's and not [`Excused`] (a target's elements are let off where its online
    /// network's are).
    ///
    /// Why a count as well: a pre-activation within rounding of zero is on in one path and off
    /// in the other, which changes that unit's share of the gradient (a row of its layer's
    /// weights, its bias) for one sample. A wrong update changes whole tensors.
    fn compare(reference: &AutogradAgent, actor: &ActorNetworks, critics: &CriticNetworks, excused: &Excused) -> ((f64, String), i64, Option<String>) {
        let (mut worst, mut let_off, mut off) = ((0.0, String::new()), 0, None);
        let mut check = |what: &str, online: String, ours: Tensor, theirs: &Tensor| {
            let scale = theirs.abs().max().double_value(&[]).max(1e-3);
            let diff = (ours - theirs).abs() / scale;
            let max = diff.max().double_value(&[]);
            if max >= worst.0 {
                worst = (max, what.to_owned());
            }
            let far = diff.gt(TOLERANCE);
            let far_and_excused = match excused.get(&online) {
                Some(mask) => far.logical_and(mask).sum(Kind::Int64).int64_value(&[]),
                None => 0,
            };
            let_off += far_and_excused;
            let over = far.sum(Kind::Int64).int64_value(&[]) - far_and_excused;
            if over > theirs.numel() as i64 / 100 && off.is_none() {
                off = Some(format!(
                    "{what}: {over} of its {} elements differ from autograd's by more than {TOLERANCE:e} of its scale (at most {max:.2e}) whose gradient is not nearly zero",
                    theirs.numel()
                ));
            }
        };
        for (label, fast, slow) in [("actor", &actor.vs, &reference.actor_vs), ("actor target", &actor.target_vs, &reference.actor_target_vs)] {
            for (name, var) in slow.variables() {
                check(&format!("{label} {name}"), format!("actor {name}"), fast.variables()[&name].detach(), &var);
            }
        }
        for (label, fast, slow) in [("critic", &critics.vs, &reference.critic_vs), ("critic target", &critics.target_vs, &reference.critic_target_vs)] {
            for (name, var) in slow.variables() {
                let (member, inner) = name.split_once('.').unwrap();
                check(&format!("{label} {name}"), format!("critic {name}"), member_of(fast, inner, if member == "q1" { 0 } else { 1 }), &var);
            }
        }
        (worst, let_off, off)
    }

    /// Runs `updates` updates through `fast` and `reference`, each from the same parameters
    /// (the fast path's, copied into the reference first, so that a difference is one update's
    /// and not an accumulation), and checks every parameter after each ([`compare`]) and the
    /// logged losses. Returns the worst relative difference seen.
    fn lockstep<A: Agent>(fast: &mut A, nets: Networks<A>, reference: &mut AutogradAgent, updates: u64) -> f64 {
        let (mut worst_seen, mut excused): (f64, Excused) = (0.0, Excused::new());
        for k in 1..=updates {
            let (actor, critics) = nets(fast);
            copy_weights(reference, actor, critics);
            let b = batch(k);
            let (ours, theirs) = (fast.update(&b), reference.update(&b));
            for (name, value) in &theirs {
                let mine = ours.iter().find(|(n, _)| n == name).unwrap_or_else(|| panic!("update {k}: the fast path logs no {name}")).1;
                assert!((mine - value).abs() <= 1e-4 * value.abs().max(1.0), "update {k}: {name} {mine} against autograd's {value}");
            }
            excuse_nearly_zero_gradients(&mut excused, reference, theirs.iter().any(|(n, _)| *n == "actor_loss"));
            let (actor, critics) = nets(fast);
            let ((worst, _), let_off, off) = compare(reference, actor, critics, &excused);
            assert!(off.is_none(), "update {k}: {}", off.unwrap_or_default());
            if let_off > 0 {
                eprintln!("update {k}: {let_off} elements with a nearly-zero gradient differ");
            }
            worst_seen = worst_seen.max(worst);
        }
        worst_seen
    }

    /// How to reach a fast agent's networks.
    type Networks<A> = fn(&A) -> (&ActorNetworks, &CriticNetworks);

    /// Copies `fast`'s initial weights into `reference`, then [`lockstep`].
    fn from_the_same_start<A: Agent>(mut fast: A, nets: Networks<A>, mut reference: AutogradAgent, updates: u64) -> f64 {
        let (actor, critics) = nets(&fast);
        copy_weights(&mut reference, actor, critics);
        assert_eq!(compare(&reference, actor, critics, &Excused::new()).0 .0, 0.0, "same start");
        let worst = lockstep(&mut fast, nets, &mut reference, updates);
        assert_eq!(nets(&fast).0.opt.steps(), updates / 2, "the actor stepped every second update");
        worst
    }

    /// The fast path in float32 (not the machine's `"auto"`) against the reference.
    fn td3_lockstep(mut config: Td3Config, updates: u64) -> f64 {
        config.common.precision = PrecisionChoice::F32;
        from_the_same_start(
            Td3::new(&ctx(), config.clone()).unwrap(),
            |a| (a.actor(), a.critics()),
            AutogradAgent::td3(&ctx(), Autograd(config)).unwrap(),
            updates,
        )
    }

    /// The fast path in float32 (not the machine's `"auto"`) against the reference.
    fn d2q_lockstep(mut config: D2qConfig, updates: u64) -> f64 {
        config.common.precision = PrecisionChoice::F32;
        from_the_same_start(
            D2q::new(&ctx(), config.clone()).unwrap(),
            |a| (a.actor(), a.critics()),
            AutogradAgent::d2q(&ctx(), Autograd(config)).unwrap(),
            updates,
        )
    }

    /// The paper's TD3: 24 updates, 12 critic-only and 12 with the actor and the targets.
    #[test]
    fn td3_updates_equal_autograds_update_for_update() {
        let worst = td3_lockstep(Td3Config::default(), 24);
        eprintln!("td3: worst relative parameter difference over 24 updates: {worst:.2e}");
    }

    /// Settings under which every part of the update weighs: smoothing noise clipped on about
    /// a third of the samples and pushed past the action bounds, targets that move ten times
    /// faster, a shorter horizon.
    #[test]
    fn td3_updates_equal_autograds_with_clipped_noise_and_fast_targets() {
        let worst = td3_lockstep(config("policy_noise = 0.5\nnoise_clip = 0.5\ntau = 0.05\ngamma = 0.9"), 12);
        eprintln!("td3, clipped noise and fast targets: worst relative parameter difference {worst:.2e}");
    }

    /// The paper's D2Q (lambda 2, beta = corr, E[q2] from the target critic): critic steps of
    /// Eq. (qdloss) and actor steps on Q(s, pi(s)) = q1 - beta (q2 - q2').
    #[test]
    fn d2q_updates_equal_autograds_update_for_update() {
        let worst = d2q_lockstep(D2qConfig::default(), 24);
        eprintln!("d2q: worst relative parameter difference over 24 updates: {worst:.2e}");
    }

    /// With a large lambda the decorrelation term dominates the critics' gradient, and a fixed
    /// beta of 0.9 makes the control variate dominate the actor's: a wrong gradient of either
    /// shows at once.
    #[test]
    fn d2q_decorrelation_and_control_variate_gradients_equal_autograds() {
        let fixed = d2q_lockstep(config("lambda = 50.0\nbeta = 0.9\ntau = 0.05\npolicy_noise = 0.5"), 6);
        let cov = d2q_lockstep(config("lambda = 50.0\nbeta = \"cov\"\nexpectation = \"batch-mean\"\ntarget_min = \"q1-q2\""), 6);
        eprintln!("d2q, lambda 50: worst relative parameter difference {fixed:.2e} (beta 0.9), {cov:.2e} (beta = cov)");
    }

    /// Each network goes to its own file and checkpoint section (the fast path's names), so the
    /// final weights of a reference run load like any other run's.
    #[test]
    fn save_and_checkpoint_name_every_network_as_the_fast_path_does() {
        let mut reference = AutogradAgent::td3(&ctx(), config("hidden = [8]")).unwrap();
        for k in 1..=2 {
            reference.update(&batch(k)); // the targets now differ from the online networks
        }
        let dir = tempfile::tempdir().unwrap();
        reference.save(dir.path()).unwrap();
        let mut state = State::new();
        reference.checkpoint(&mut state).unwrap();
        let mut other = AutogradAgent::td3(&ctx(), config("hidden = [8]")).unwrap();
        other.load(dir.path()).unwrap();
        let mut from_state = AutogradAgent::td3(&ctx(), config("hidden = [8]")).unwrap();
        for (name, vs) in networks::STATE_SECTIONS.iter().zip([
            &mut from_state.actor_vs,
            &mut from_state.critic_vs,
            &mut from_state.actor_target_vs,
            &mut from_state.critic_target_vs,
        ]) {
            state.load_var_store(name, vs).unwrap();
        }
        for (i, (mine, theirs)) in reference.stores().iter().zip(other.stores()).enumerate() {
            for (name, t) in mine.variables() {
                assert!(t.equal(&theirs.variables()[&name]), "file {}: {name}", networks::NETWORK_FILES[i]);
                assert!(t.equal(&from_state.stores()[i].variables()[&name]), "section {}: {name}", networks::STATE_SECTIONS[i]);
            }
        }
        assert!(!reference.actor_vs.variables()["out.bias"].equal(&reference.actor_target_vs.variables()["out.bias"]), "targets moved apart");
        assert!(reference.restore(&state).unwrap_err().to_string().contains("cannot resume"));
    }
}
