//! The networks an actor-critic agent owns, each with its target copy and its optimizer.
//!
//! TD3, D2Q and DDPG build these the same way, in the reference code's order (actor, then the
//! critics, then the targets as copies), so that equal seeds give equal initial weights across
//! algorithms.

use std::path::Path;

use anyhow::Context;
use d2q_framework::checkpoint::State;
use d2q_framework::critic::{build_ensemble, CriticEnsemble, CriticPlugin, CriticSpec};
use d2q_framework::layers::Precision;
use d2q_framework::optimizer::Adam;
use d2q_framework::registry;
use d2q_framework::target_network::{hard_update, soft_update};
use d2q_framework::{ActMode, AgentContext, ConfigError};
use rand_distr::{Distribution, StandardNormal};
use rand_pcg::Pcg64;
use tch::nn::VarStore;
use tch::{Device, Tensor};

use crate::actor::Actor;

/// The deterministic actor `pi`, its target `pi'`, and Adam over `pi`'s parameters.
pub struct ActorNetworks {
    /// Parameters of `pi`.
    pub vs: VarStore,
    /// Parameters of `pi'` (frozen: only soft updates change them).
    pub target_vs: VarStore,
    /// `pi`.
    pub online: Actor,
    /// `pi'`.
    pub target: Actor,
    /// Adam over `vs`.
    pub opt: Adam,
}

/// `n` critics `q_1..q_n`, their targets, and one Adam over all online critics.
///
/// The critics are an ensemble: with the `mlp` plugin one fused network whose layers carry a
/// leading member dimension, so `q1` and `q2` cost one op sequence.
pub struct CriticNetworks {
    /// Parameters of every online critic.
    pub vs: VarStore,
    /// Parameters of every target critic (frozen).
    pub target_vs: VarStore,
    /// `q_1..q_n`.
    pub online: Box<dyn CriticEnsemble>,
    /// `q_1'..q_n'`.
    pub target: Box<dyn CriticEnsemble>,
    /// Adam over `vs`.
    pub opt: Adam,
}

/// What to build: the hyperparameters that shape the networks.
#[derive(Clone, Copy, Debug)]
pub struct NetworkSpec<'a> {
    /// Hidden widths of the actor and of each critic.
    pub hidden: &'a [i64],
    /// Critic plugin name.
    pub critic: &'a str,
    /// Number of critics (1 for DDPG, 2 for TD3 and D2Q).
    pub critics: usize,
    /// Adam learning rate of both optimizers.
    pub lr: f64,
    /// What the hidden layers' products run in.
    pub precision: Precision,
}

/// Builds actor and critics from torch's global generator (seed it first with
/// `tch::manual_seed`) and copies them into their targets.
pub fn build(ctx: &AgentContext, spec: NetworkSpec<'_>) -> Result<(ActorNetworks, CriticNetworks), ConfigError> {
    let plugin = registry::find::<CriticPlugin>(spec.critic).map_err(|e| ConfigError::new("critic", e.to_string()))?;
    let (obs_dim, act_dim) = (ctx.obs_dim as i64, ctx.act_dim as i64);
    let critic_spec = CriticSpec { obs_dim, act_dim, hidden: spec.hidden.to_vec(), precision: spec.precision };
    let critics = |vs: &VarStore| build_ensemble(plugin, &vs.root(), &critic_spec, spec.critics);
    let adam = |vs: &VarStore| Adam::new(vs, spec.lr);

    // Online networks first, actor then critics as in the reference, so the initial weights
    // draw from torch's generator in its order; the targets are overwritten with copies.
    let actor_vs = VarStore::new(ctx.device);
    let actor = Actor::new(&actor_vs.root(), obs_dim, act_dim, spec.hidden, spec.precision);
    let critic_vs = VarStore::new(ctx.device);
    let online_critics = critics(&critic_vs);

    let mut actor_target_vs = VarStore::new(ctx.device);
    let actor_target = Actor::new(&actor_target_vs.root(), obs_dim, act_dim, spec.hidden, spec.precision);
    let mut critic_target_vs = VarStore::new(ctx.device);
    let target_critics = critics(&critic_target_vs);
    hard_update(&mut actor_target_vs, &actor_vs);
    hard_update(&mut critic_target_vs, &critic_vs);
    actor_target_vs.freeze();
    critic_target_vs.freeze();

    let actor = ActorNetworks { opt: adam(&actor_vs), vs: actor_vs, target_vs: actor_target_vs, online: actor, target: actor_target };
    let critics = CriticNetworks {
        opt: adam(&critic_vs),
        vs: critic_vs,
        target_vs: critic_target_vs,
        online: online_critics,
        target: target_critics,
    };
    Ok((actor, critics))
}

impl ActorNetworks {
    /// The action for one observation; with [`ActMode::Explore`], plus Gaussian noise of std
    /// `noise_std` clipped back into `[-1, 1]` (the reference's `(pi(s) + N(0, sigma)).clip`).
    pub fn act(&self, obs: &[f32], mode: ActMode, noise_std: f64, rng: &mut Pcg64) -> Vec<f32> {
        let obs = Tensor::from_slice(obs).view([1, -1]).to_device(self.vs.device());
        let action = tch::no_grad(|| self.online.forward(&obs)).to_device(Device::Cpu);
        let mut action = Vec::<f32>::try_from(action.view([-1])).expect("actor output is float32");
        if mode == ActMode::Explore {
            let noise = gaussian(rng, action.len(), noise_std);
            for (a, n) in action.iter_mut().zip(noise) {
                *a = (*a + n).clamp(-1.0, 1.0);
            }
        }
        action
    }

    /// `pi' <- tau pi + (1 - tau) pi'`.
    pub fn soft_update(&self, tau: f64) {
        soft_update(&self.target_vs, &self.vs, tau);
    }
}

impl CriticNetworks {
    /// `q' <- tau q + (1 - tau) q'` for every critic.
    pub fn soft_update(&self, tau: f64) {
        soft_update(&self.target_vs, &self.vs, tau);
    }
}

/// Seed offset of every agent's noise generator (exploration and target smoothing), so its
/// stream differs from the replay buffer's and the trainer's. The same for all algorithms, so
/// that D2Q reduced to TD3 draws TD3's noise.
pub const NOISE_SEED: u64 = 0x7d3;

/// `n` draws of `N(0, std^2)` from `rng`, as float32.
pub fn gaussian(rng: &mut Pcg64, n: usize, std: f64) -> Vec<f32> {
    (0..n)
        .map(|_| {
            let z: f64 = StandardNormal.sample(rng);
            (std * z) as f32
        })
        .collect()
}

/// A `[batch, act_dim]` tensor of `N(0, std^2)` draws from `rng` on `device` (target policy
/// smoothing).
pub fn gaussian_tensor(rng: &mut Pcg64, batch: i64, act_dim: usize, std: f64, device: Device) -> Tensor {
    Tensor::from_slice(&gaussian(rng, batch as usize * act_dim, std)).view([batch, act_dim as i64]).to_device(device)
}

/// File names under which [`save`] writes actor, critics and their targets.
pub const NETWORK_FILES: [&str; 4] = ["actor.safetensors", "critic.safetensors", "actor_target.safetensors", "critic_target.safetensors"];

/// Writes every network as safetensors into `dir`.
pub fn save(dir: &Path, actor: &ActorNetworks, critics: &CriticNetworks) -> anyhow::Result<()> {
    for (name, vs) in NETWORK_FILES.iter().zip([&actor.vs, &critics.vs, &actor.target_vs, &critics.target_vs]) {
        vs.save(dir.join(name)).with_context(|| format!("writing {}", dir.join(name).display()))?;
    }
    Ok(())
}

/// Reads every network written by [`save`] from `dir`.
pub fn load(dir: &Path, actor: &mut ActorNetworks, critics: &mut CriticNetworks) -> anyhow::Result<()> {
    let stores = [&mut actor.vs, &mut critics.vs, &mut actor.target_vs, &mut critics.target_vs];
    for (name, vs) in NETWORK_FILES.iter().zip(stores) {
        vs.load(dir.join(name)).with_context(|| format!("reading {}", dir.join(name).display()))?;
    }
    Ok(())
}

/// Checkpoint sections of actor, critics and their targets, in [`NETWORK_FILES`]' order.
const STATE_SECTIONS: [&str; 4] = ["agent/actor", "agent/critic", "agent/actor_target", "agent/critic_target"];

/// Stores every network, both optimizers' moments and step counts, and the noise generator
/// `rng`: what all three algorithms share of [`d2q_framework::Agent::checkpoint`].
pub fn checkpoint(state: &mut State, actor: &ActorNetworks, critics: &CriticNetworks, rng: &Pcg64) -> anyhow::Result<()> {
    for (name, vs) in STATE_SECTIONS.iter().zip([&actor.vs, &critics.vs, &actor.target_vs, &critics.target_vs]) {
        state.put_var_store(*name, vs)?;
    }
    actor.opt.save_state(state, "agent/actor_adam")?;
    critics.opt.save_state(state, "agent/critic_adam")?;
    state.put_json("agent/noise_rng", rng);
    Ok(())
}

/// Restores what [`checkpoint`] stored.
pub fn restore(state: &State, actor: &mut ActorNetworks, critics: &mut CriticNetworks, rng: &mut Pcg64) -> anyhow::Result<()> {
    let stores = [&mut actor.vs, &mut critics.vs, &mut actor.target_vs, &mut critics.target_vs];
    for (name, vs) in STATE_SECTIONS.iter().zip(stores) {
        state.load_var_store(name, vs)?;
    }
    actor.opt.load_state(state, "agent/actor_adam")?;
    critics.opt.load_state(state, "agent/critic_adam")?;
    *rng = state.json("agent/noise_rng")?;
    Ok(())
}
