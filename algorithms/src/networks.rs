//! The networks an actor-critic agent owns, each with its target copy and its optimizer.
//!
//! TD3, D2Q and DDPG build these the same way, in the reference code's order (actor, then the
//! critics, then the targets as copies), so that equal seeds give equal initial weights across
//! algorithms.

use crate::hyperparameters::{ActorCriticConfig, Precisions};
use std::path::Path;

use anyhow::Context;
use d2q_framework::checkpoint::State;
use std::ops::Range;

use d2q_framework::backprop::Tape;
use d2q_framework::critic::{build_ensemble, CriticConfig, CriticEnsemble, CriticOutput, CriticRng, CriticSpec, ExplicitCritic, PassContext, PassKind};
use d2q_framework::optimizer::Adam;
use d2q_framework::target_network::{hard_update, soft_update};
use d2q_framework::{ActMode, AgentContext, ConfigError, Metrics, ValueEstimates};
use rand_distr::{Distribution, StandardNormal};
use rand_pcg::Pcg64;
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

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
    /// The generator the critics draw from in their passes (dropout, noise): saved in
    /// checkpoints (`agent/critic_rng`); the `mlp` critic never draws from it.
    pub rng: CriticRng,
}

/// Restores the critics' generator from `agent/critic_rng`; checkpoints written before critics
/// had one keep the freshly seeded generator (no critic of theirs drew from it).
pub fn restore_critic_rng(state: &State, critics: &mut CriticNetworks) -> anyhow::Result<()> {
    if state.contains("agent/critic_rng") {
        critics.rng = state.json("agent/critic_rng")?;
    }
    Ok(())
}

/// Seed offset of the critics' generator (`seed ^ CRITIC_SEED`), so that it draws a stream of
/// its own, apart from the noise generator's.
pub const CRITIC_SEED: u64 = 0xC417_1C5E_ED00_0002;

/// What to build: the hyperparameters that shape the networks.
#[derive(Clone, Copy, Debug)]
pub struct NetworkSpec<'a> {
    /// Hidden widths of the actor and of each critic.
    pub hidden: &'a [i64],
    /// Critic plugin and its options.
    pub critic: &'a dyn CriticConfig,
    /// Number of critics (1 for DDPG, 2 for TD3 and D2Q).
    pub critics: usize,
    /// Adam learning rate of both optimizers.
    pub lr: f64,
    /// What each network's hidden layers' products run in.
    pub precision: Precisions,
}

impl<'a> NetworkSpec<'a> {
    /// The networks `common` describes, with `critics` critics.
    pub fn new(common: &'a ActorCriticConfig, critics: usize) -> Self {
        Self { hidden: &common.hidden, critic: &*common.critic.0, critics, lr: common.lr, precision: common.precisions() }
    }
}

/// Builds actor and critics from torch's global generator (seed it first with
/// `tch::manual_seed`) and copies them into their targets.
pub fn build(ctx: &AgentContext, spec: NetworkSpec<'_>) -> Result<(ActorNetworks, CriticNetworks), ConfigError> {
    let (obs_dim, act_dim) = (ctx.obs_dim as i64, ctx.act_dim as i64);
    // Online networks first, actor then critics as in the reference, so the initial weights
    // draw from torch's generator in its order; the targets are overwritten with copies.
    let actor_vs = VarStore::new(ctx.device);
    let actor = Actor::new(&actor_vs.root(), obs_dim, act_dim, spec.hidden, spec.precision.actor);
    let critics = build_critics(ctx, spec);
    let mut target_vs = VarStore::new(ctx.device);
    let target = Actor::new(&target_vs.root(), obs_dim, act_dim, spec.hidden, spec.precision.targets);
    hard_update(&mut target_vs, &actor_vs);
    target_vs.freeze();
    Ok((ActorNetworks { opt: Adam::new(&actor_vs, spec.lr), vs: actor_vs, target_vs, online: actor, target }, critics))
}

/// Builds the critics of `spec` from torch's global generator and copies them into their
/// targets: for [`build`], and for algorithms with an actor of their own (SAC).
pub fn build_critics(ctx: &AgentContext, spec: NetworkSpec<'_>) -> CriticNetworks {
    let critic_spec = |precision| CriticSpec { obs_dim: ctx.obs_dim as i64, act_dim: ctx.act_dim as i64, hidden: spec.hidden.to_vec(), precision };
    let vs = VarStore::new(ctx.device);
    let online = build_ensemble(spec.critic, &vs.root(), &critic_spec(spec.precision.critics), spec.critics);
    let mut target_vs = VarStore::new(ctx.device);
    let target = build_ensemble(spec.critic, &target_vs.root(), &critic_spec(spec.precision.targets), spec.critics);
    hard_update(&mut target_vs, &vs);
    target_vs.freeze();
    CriticNetworks { opt: Adam::new(&vs, spec.lr), vs, target_vs, online, target, rng: CriticRng::new(ctx.seed ^ CRITIC_SEED) }
}

impl ActorNetworks {
    /// The action for one observation; with [`ActMode::Explore`], plus Gaussian noise of std
    /// `noise_std` clipped back into `[-1, 1]` (the reference's `(pi(s) + N(0, sigma)).clip`).
    pub fn act(&self, obs: &[f32], mode: ActMode, noise_std: f64, rng: &mut Pcg64) -> Vec<f32> {
        let obs = Tensor::from_slice(obs).view([1, -1]).to_device(self.vs.device());
        let action = tch::no_grad(|| self.online.forward_float32(&obs)).to_device(Device::Cpu);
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

    /// A pass of `kind`, drawing from the critics' generator.
    pub fn pass(&self, kind: PassKind) -> PassContext<'_> {
        PassContext::new(kind, &self.rng)
    }

    /// Every online critic at `(obs, action)` in a [`PassKind::Training`] pass, to build a loss
    /// from and then [`step`](Self::step).
    pub fn forward_for_step(&self, obs: &Tensor, action: &Tensor) -> CriticPass {
        let pass = self.pass(PassKind::Training);
        match self.online.explicit() {
            Some(critic) => {
                let (out, tape) = critic.forward_recorded(0..self.online.members(), obs, action, pass);
                CriticPass { out: leaves(out), tape: Some(tape) }
            }
            None => CriticPass { out: self.online.forward(obs, action, pass), tape: None },
        }
    }

    /// One Adam step of every online critic on `loss`, computed from `pass.out`.
    pub fn step(&mut self, pass: CriticPass, loss: &Tensor) {
        if pass.tape.is_none() {
            return self.opt.minimize(loss);
        }
        // Autograd differentiates only the loss; the critics' own pass is written out.
        let heads = Tensor::run_backward(&[loss], &[&pass.out.q, &pass.out.features], false, false);
        let features = heads[1].defined().then_some(&heads[1]);
        self.step_with_gradients(pass, &heads[0], features);
    }

    /// One Adam step of every online critic given the loss's gradient with respect to
    /// `pass.out`: `grad_q` `[members, batch, 1]` and, when the loss reads the features,
    /// `grad_features`. For losses whose gradient is written out (D2Q's Eq. (qdloss)).
    pub fn step_with_gradients(&mut self, pass: CriticPass, grad_q: &Tensor, grad_features: Option<&Tensor>) {
        match (pass.tape, self.online.explicit()) {
            (Some(tape), Some(critic)) => {
                let grads = critic.backward(0..self.online.members(), &tape, grad_q, grad_features, true, false);
                self.opt.step(&grads.params);
            }
            _ => {
                // A critic trained by autograd: a loss whose gradient at the outputs is the given one.
                let mut surrogate = (&pass.out.q * grad_q.detach()).sum(Kind::Float);
                if let Some(grad) = grad_features {
                    surrogate = surrogate + (&pass.out.features * grad.detach()).sum(Kind::Float);
                }
                self.opt.minimize(&surrogate);
            }
        }
    }
}

/// The online critics evaluated for a training step ([`CriticNetworks::forward_for_step`]).
pub struct CriticPass {
    /// `q` `[members, batch, 1]` and `features` `[members, batch, f]`: the loss is built from
    /// these.
    pub out: CriticOutput,
    /// What the critics' own backward pass needs; `None` when autograd differentiates them.
    tape: Option<Tape>,
}

/// `out`'s tensors as autograd leaves, so that the gradient of a loss built from them can be
/// taken with respect to them.
fn leaves(out: CriticOutput) -> CriticOutput {
    CriticOutput { q: out.q.set_requires_grad(true), features: out.features.set_requires_grad(true) }
}

impl ActorNetworks {
    /// `pi(obs)`, to evaluate critics at with [`ActorPass::critic`], build the actor's loss
    /// from, and then [`step`](Self::step).
    pub fn forward_for_step<'a>(&self, obs: &Tensor) -> ActorPass<'a> {
        let (action, tape) = self.online.forward_recorded(obs);
        ActorPass { action: action.set_requires_grad(true), obs: obs.shallow_clone(), tape, critics: Vec::new(), tracked: Vec::new() }
    }

    /// One Adam step of the actor on `loss`, computed from critics evaluated through `pass`.
    pub fn step(&mut self, pass: ActorPass<'_>, loss: &Tensor) {
        let mut wanted = vec![&pass.action];
        for evaluation in &pass.critics {
            wanted.extend([&evaluation.out.q, &evaluation.out.features]);
        }
        let heads = Tensor::run_backward(&[loss], &wanted, false, false);
        let at_critics: Vec<(Option<Tensor>, Option<Tensor>)> = heads[1..]
            .chunks(2)
            .map(|grads| (grads[0].defined().then(|| grads[0].shallow_clone()), grads[1].defined().then(|| grads[1].shallow_clone())))
            .collect();
        // Autograd's share of dL/da: through critics without their own backward pass.
        let grad_action = heads[0].defined().then(|| heads[0].shallow_clone());
        self.step_from(pass, grad_action, at_critics);
    }

    /// One Adam step of the actor given the loss's gradient with respect to the `q` of each
    /// critic evaluated through `pass` ([`ActorPass::critic`]), in the order of those calls:
    /// for objectives differentiated by hand (the loss must not read the critics' features).
    pub fn step_with_gradients(&mut self, pass: ActorPass<'_>, grad_q: &[Tensor]) {
        assert_eq!(grad_q.len(), pass.tracked.len(), "one gradient per critic evaluated through the pass");
        let mut grad_action = None;
        let mut at_critics = Vec::new();
        for (grad, tracked) in grad_q.iter().zip(&pass.tracked) {
            match tracked {
                // Evaluated by autograd: dL/da through it.
                Some(q) => {
                    let grad = Tensor::run_backward(&[(q * grad.detach()).sum(Kind::Float)], &[&pass.action], false, false).remove(0);
                    grad_action = Some(grad_action.map_or_else(|| grad.shallow_clone(), |sum: Tensor| sum + &grad));
                }
                None => at_critics.push((Some(grad.shallow_clone()), None)),
            }
        }
        self.step_from(pass, grad_action, at_critics);
    }

    /// The rest of a step: `grad_action` (autograd's share of dL/da, if any) plus each
    /// written-out critic's, from `(dL/dq, dL/dfeatures)` at its outputs; then the actor's
    /// backward pass and Adam.
    fn step_from(&mut self, pass: ActorPass<'_>, grad_action: Option<Tensor>, at_critics: Vec<(Option<Tensor>, Option<Tensor>)>) {
        let mut grad_action = grad_action.unwrap_or_else(|| pass.action.zeros_like());
        for (evaluation, (grad_q, grad_features)) in pass.critics.iter().zip(at_critics) {
            if grad_q.is_none() && grad_features.is_none() {
                continue;
            }
            let grad_q = grad_q.unwrap_or_else(|| evaluation.out.q.zeros_like());
            let from_critic = evaluation.critic.backward(evaluation.members.clone(), &evaluation.tape, &grad_q, grad_features.as_ref(), false, true);
            grad_action = grad_action + from_critic.input.expect("the action's gradient");
        }
        let grads = self.online.backward(&pass.tape, &grad_action);
        self.opt.step(&grads.params);
    }
}

/// The actor evaluated for a training step ([`ActorNetworks::forward_for_step`]).
pub struct ActorPass<'a> {
    /// `pi(s)`, `[batch, act_dim]`.
    pub action: Tensor,
    obs: Tensor,
    tape: Tape,
    /// The written-out critics evaluated, in order.
    critics: Vec<CriticEvaluation<'a>>,
    /// For each critic evaluated, in order: its `q` when autograd tracks it (a critic without
    /// its own backward pass), else `None`.
    tracked: Vec<Option<Tensor>>,
}

/// A written-out critic evaluated at `(s, pi(s))`, kept for its backward pass.
struct CriticEvaluation<'a> {
    critic: &'a dyn ExplicitCritic,
    members: Range<usize>,
    tape: Tape,
    out: CriticOutput,
}

impl<'a> ActorPass<'a> {
    /// Members `members` of `critics` at `(s, pi(s))` in a [`PassKind::Actor`] pass drawing
    /// from `rng`: `q` `[members, batch, 1]` and `features` `[members, batch, f]`, through which
    /// the actor's loss reaches the actor. The critics' parameters get no gradient.
    pub fn critic(&mut self, critics: &'a dyn CriticEnsemble, members: Range<usize>, rng: &CriticRng) -> CriticOutput {
        let pass = PassContext::new(PassKind::Actor, rng);
        let out = match critics.explicit() {
            Some(critic) => {
                let (out, tape) = critic.forward_recorded(members.clone(), &self.obs, &self.action, pass);
                let out = leaves(out);
                let kept = CriticOutput { q: out.q.shallow_clone(), features: out.features.shallow_clone() };
                self.critics.push(CriticEvaluation { critic, members, tape, out: kept });
                self.tracked.push(None);
                return out;
            }
            None if members.len() == critics.members() => critics.forward(&self.obs, &self.action, pass),
            None => {
                assert_eq!(members.len(), 1, "a critic ensemble evaluates all its members or one");
                let out = critics.forward_member(members.start, &self.obs, &self.action, pass);
                CriticOutput { q: out.q.unsqueeze(0), features: out.features.unsqueeze(0) }
            }
        };
        self.tracked.push(Some(out.q.shallow_clone()));
        out
    }
}

/// For actors other than [`ActorNetworks`] (SAC's Gaussian policy): `objective(q)` of every
/// online critic's `q` `[members, batch, 1]` at `(obs, action)` in a [`PassKind::Actor`] pass
/// drawing from `rng`, and its gradient with respect to `action` `[batch, act_dim]`, through the
/// critics' own backward pass where they have one, else autograd. The critics' parameters get no
/// gradient, and `action`'s graph is not followed: the caller chains the gradient into its actor.
pub fn critics_action_gradient(
    critics: &dyn CriticEnsemble,
    rng: &CriticRng,
    obs: &Tensor,
    action: &Tensor,
    objective: impl Fn(&Tensor) -> Tensor,
) -> (Tensor, Tensor) {
    let action = action.detach();
    let pass = PassContext::new(PassKind::Actor, rng);
    match critics.explicit() {
        Some(critic) => {
            let members = 0..critics.members();
            let (out, tape) = critic.forward_recorded(members.clone(), obs, &action, pass);
            let q = out.q.set_requires_grad(true);
            let value = objective(&q);
            let grad_q = Tensor::run_backward(&[&value], &[&q], false, false).remove(0);
            let grad = critic.backward(members, &tape, &grad_q, None, false, true).input.expect("the action's gradient");
            (value.detach(), grad)
        }
        None => {
            let action = action.set_requires_grad(true);
            let value = objective(&critics.forward(obs, &action, pass).q);
            let grad = Tensor::run_backward(&[&value], &[&action], false, false).remove(0);
            (value.detach(), grad)
        }
    }
}

/// `d/dq` of `sum over members of MSE(q_m, y)` for `q` `[members, batch, 1]` and `y`
/// `[batch, 1]`: `2 (q_m - y) / batch`, every member's at once.
pub fn mse_gradient(q: &Tensor, y: &Tensor) -> Tensor {
    let batch = q.size()[1] as f64;
    tch::no_grad(|| (q.detach() - y) * (2.0 / batch))
}

/// `d/dq` of `-mean(weight q)` over `batch` samples, shaped `[1, batch, 1]` like one critic's
/// `q`: `-weight / batch` everywhere (an actor maximising the mean of `weight q`).
pub fn negative_mean_gradient(weight: f64, batch: i64, device: Device) -> Tensor {
    Tensor::full([1, batch, 1], -weight / batch as f64, (Kind::Float, device))
}

/// [`d2q_framework::Agent::value_estimates`] for networks on `device`: the pairs
/// `(obs[i], actions[i])` (row by row, `act_dim` numbers per action) as tensors `[n, obs_dim]`
/// and `[n, act_dim]`, given to `values`, which returns the algorithm's estimate `[n, 1]` and,
/// for an agent with `twins`, both critics' values; computed without gradient.
pub fn value_estimates(
    obs: &[f32],
    actions: &[f32],
    act_dim: usize,
    device: Device,
    gamma: f64,
    twins: bool,
    values: impl FnOnce(&Tensor, &Tensor) -> (Tensor, Option<[Tensor; 2]>),
) -> ValueEstimates {
    if actions.is_empty() {
        return ValueEstimates { gamma, estimate: Vec::new(), twins: twins.then(|| [Vec::new(), Vec::new()]) };
    }
    let n = (actions.len() / act_dim) as i64;
    let obs = Tensor::from_slice(obs).view([n, -1]).to_device(device);
    let actions = Tensor::from_slice(actions).view([n, act_dim as i64]).to_device(device);
    let (estimate, pair) = tch::no_grad(|| values(&obs, &actions));
    let host = |t: &Tensor| -> Vec<f64> {
        Vec::<f32>::try_from(t.to_kind(Kind::Float).to_device(Device::Cpu).flatten(0, -1)).expect("float32 values").into_iter().map(f64::from).collect()
    };
    ValueEstimates { gamma, estimate: host(&estimate), twins: pair.map(|[q1, q2]| [host(&q1), host(&q2)]) }
}

/// The single value of each named tensor, read in one copy: a read per value costs a libtorch op
/// each (and a device synchronisation each on a GPU). Every tensor has one element.
pub fn scalars(named: &[(&'static str, &Tensor)]) -> Metrics {
    let device = named.first().map_or(Device::Cpu, |(_, t)| t.device());
    if device == Device::Cpu {
        // On the CPU one read per value is cheaper than gathering them first.
        return named.iter().map(|(name, t)| (*name, t.double_value(&[]))).collect();
    }
    let values = tch::no_grad(|| {
        let flat: Vec<Tensor> = named.iter().map(|(_, t)| t.detach().to_device(device).to_kind(Kind::Double).reshape([1])).collect();
        Tensor::cat(&flat, 0).to_device(Device::Cpu)
    });
    let values = Vec::<f64>::try_from(&values).expect("float64 values");
    named.iter().zip(values).map(|((name, _), value)| (*name, value)).collect()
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

/// File names under which [`d2q_framework::Agent::save`] writes actor, critics and their targets.
pub const NETWORK_FILES: [&str; 4] = ["actor.safetensors", "critic.safetensors", "actor_target.safetensors", "critic_target.safetensors"];

/// `pi`, `q`, `pi'`, `q'`: the order of [`NETWORK_FILES`] and [`STATE_SECTIONS`].
pub type Stores<'a> = [&'a VarStore; 4];

/// `stores` as safetensors files in `dir`, named by [`NETWORK_FILES`].
pub fn save_stores(dir: &Path, stores: Stores<'_>) -> anyhow::Result<()> {
    for (name, vs) in NETWORK_FILES.iter().zip(stores) {
        vs.save(dir.join(name)).with_context(|| format!("writing {}", dir.join(name).display()))?;
    }
    Ok(())
}

/// Reads what [`save_stores`] wrote into `stores` (same order).
pub fn load_stores(dir: &Path, stores: [&mut VarStore; 4]) -> anyhow::Result<()> {
    for (name, vs) in NETWORK_FILES.iter().zip(stores) {
        vs.load(dir.join(name)).with_context(|| format!("reading {}", dir.join(name).display()))?;
    }
    Ok(())
}

/// `stores` as checkpoint sections named by [`STATE_SECTIONS`].
pub fn put_stores(state: &mut State, stores: Stores<'_>) -> anyhow::Result<()> {
    for (name, vs) in STATE_SECTIONS.iter().zip(stores) {
        state.put_var_store(*name, vs)?;
    }
    Ok(())
}

/// Checkpoint sections of actor, critics and their targets, in [`NETWORK_FILES`]' order.
pub const STATE_SECTIONS: [&str; 4] = ["agent/actor", "agent/critic", "agent/actor_target", "agent/critic_target"];

#[cfg(test)]
mod tests {
    use super::*;
    use d2q_framework::critic::SeparateCritics;
    use d2q_framework::layers::Precision;
    use d2q_framework::MlpCriticConfig;
    use tch::Kind;

    /// Actor and twin critics; the critics fused (written-out backward pass) or built
    /// separately (autograd), with initial values copied from `like` when given (other tests
    /// draw from torch's global generator meanwhile, so seeding alone does not make them equal).
    fn networks(like: Option<&(ActorNetworks, CriticNetworks)>) -> (ActorNetworks, CriticNetworks) {
        let ctx = AgentContext { obs_dim: 5, act_dim: 2, seed: 0, device: Device::Cpu };
        let (mut actor, fused) =
            build(&ctx, NetworkSpec { hidden: &[16, 12], critic: &MlpCriticConfig {}, critics: 2, lr: 1e-2, precision: Precisions::all(Precision::F32) })
                .unwrap();
        let Some((like_actor, like_critics)) = like else {
            return (actor, fused);
        };
        actor.vs.copy(&like_actor.vs).unwrap();
        let spec = CriticSpec { obs_dim: 5, act_dim: 2, hidden: vec![16, 12], precision: Precision::F32 };
        let plugin = &MlpCriticConfig {};
        let (vs, target_vs) = (VarStore::new(Device::Cpu), VarStore::new(Device::Cpu));
        let online: Box<dyn CriticEnsemble> = Box::new(SeparateCritics::new(plugin, &vs.root(), &spec, 2));
        let target: Box<dyn CriticEnsemble> = Box::new(SeparateCritics::new(plugin, &target_vs.root(), &spec, 2));
        assert!(online.explicit().is_none(), "separate critics train through autograd");
        tch::no_grad(|| {
            for (name, mut var) in vs.variables() {
                let (member, name) = name.split_once('.').unwrap();
                let member = if member == "q1" { 0 } else { 1 };
                var.copy_(&member_of(like_critics, name, member));
            }
        });
        (actor, CriticNetworks { opt: Adam::new(&vs, 1e-2), vs, target_vs, online, target, rng: CriticRng::new(0) })
    }

    /// Member `member`'s weight or bias of the fused critics, laid out as a separate critic's.
    fn member_of(fused: &CriticNetworks, name: &str, member: i64) -> Tensor {
        let t = fused.vs.variables()[name].get(member);
        if name.ends_with("weight") {
            t.transpose(0, 1)
        } else {
            t
        }
    }

    #[test]
    fn each_network_computes_in_its_own_precision() {
        let ctx = AgentContext { obs_dim: 5, act_dim: 2, seed: 0, device: Device::Cpu };
        let build_in =
            |precision: Precisions| build(&ctx, NetworkSpec { hidden: &[64, 48], critic: &MlpCriticConfig {}, critics: 2, lr: 1e-2, precision }).unwrap();
        let reference = build_in(Precisions::all(Precision::F32));
        let (obs, action) = (Tensor::randn([32, 5], (Kind::Float, Device::Cpu)), Tensor::randn([32, 2], (Kind::Float, Device::Cpu)).tanh());
        // Each network's outputs on the same weights: equal where it is float32, off by bf16
        // rounding (not more) where it is bf16.
        let outputs = |(actor, critics): &(ActorNetworks, CriticNetworks)| {
            tch::no_grad(|| {
                [
                    actor.online.forward(&obs),
                    actor.target.forward(&obs),
                    critics.online.forward(&obs, &action, critics.pass(PassKind::Evaluation)).q,
                    critics.target.forward(&obs, &action, critics.pass(PassKind::Target)).q,
                ]
            })
        };
        let want = outputs(&reference);
        for (precision, bf16) in [
            (Precisions { actor: Precision::Bf16, critics: Precision::F32, targets: Precision::F32 }, [true, false, false, false]),
            (Precisions { actor: Precision::F32, critics: Precision::Bf16, targets: Precision::F32 }, [false, false, true, false]),
            (Precisions { actor: Precision::F32, critics: Precision::F32, targets: Precision::Bf16 }, [false, true, false, true]),
        ] {
            let mut networks = build_in(precision);
            networks.0.vs.copy(&reference.0.vs).unwrap();
            networks.0.target_vs.copy(&reference.0.target_vs).unwrap();
            networks.1.vs.copy(&reference.1.vs).unwrap();
            networks.1.target_vs.copy(&reference.1.target_vs).unwrap();
            for (((got, want), bf16), name) in outputs(&networks).iter().zip(&want).zip(bf16).zip(["actor", "target actor", "critics", "target critics"]) {
                let off = (got - want).abs().max().double_value(&[]) / want.abs().max().double_value(&[]);
                if bf16 {
                    assert!(off > 0.0 && off < 3e-2, "{precision:?}: the {name} in bf16, relative error {off}");
                } else {
                    assert_eq!(off, 0.0, "{precision:?}: the {name} in float32");
                }
            }
        }
    }

    #[test]
    fn per_network_precision_keys_default_to_precision_and_stay_out_of_float32_configs() {
        let parse = |text: &str| -> ActorCriticConfig { toml::from_str(text).unwrap() };
        let bf16 = Precision::Bf16;
        assert_eq!(parse("precision = \"bf16\"").precisions(), Precisions::all(bf16));
        let targets = parse("precision = \"bf16\"\ntarget_precision = \"f32\"").precisions();
        assert_eq!(targets, Precisions { actor: bf16, critics: bf16, targets: Precision::F32 });
        let actor = parse("precision = \"f32\"\nactor_precision = \"bf16\"").precisions();
        assert_eq!(actor, Precisions { actor: bf16, critics: Precision::F32, targets: Precision::F32 });
        // A resolved config names no per-network precision that was not set, as before these keys existed.
        let written = toml::to_string(&ActorCriticConfig::default()).unwrap();
        assert!(!written.contains("_precision"), "{written}");
    }

    #[test]
    fn auto_precisions_resolve_to_what_the_device_gets_and_are_written_resolved() {
        let mut config: ActorCriticConfig = toml::from_str("precision = \"auto\"\ncritic_precision = \"f32\"\ntarget_precision = \"auto\"").unwrap();
        let here = d2q_framework::layers::PrecisionChoice::Auto.resolve(Device::Cpu);
        assert_eq!(config.precisions(), Precisions { actor: here, critics: Precision::F32, targets: here });
        let mut on_gpu = config.clone();
        on_gpu.resolve_precisions(Device::Cuda(0));
        assert_eq!(on_gpu.precisions(), Precisions::all(Precision::F32), "float32 on a GPU");
        config.resolve_precisions(Device::Cpu);
        let written = toml::to_string(&config).unwrap();
        assert!(!written.contains("auto"), "the resolved config names the precisions used: {written}");
        let name = if here == Precision::Bf16 { "bf16" } else { "f32" };
        assert!(written.contains(&format!("precision = \"{name}\"")) && written.contains(&format!("target_precision = \"{name}\"")), "{written}");
    }

    #[test]
    fn auto_means_float32_for_an_algorithm_that_has_only_float32() {
        use d2q_framework::layers::PrecisionChoice;
        let mut reference: ActorCriticConfig = toml::from_str("actor_precision = \"bf16\"\ntarget_precision = \"auto\"").unwrap();
        reference.resolve_precisions_to_f32(Device::Cpu);
        assert_eq!(reference.precision, PrecisionChoice::F32);
        assert_eq!(reference.target_precision, Some(PrecisionChoice::F32));
        assert_eq!(reference.actor_precision, Some(PrecisionChoice::Bf16), "an explicit bf16 stays, for validate to refuse");
    }

    #[test]
    fn mse_and_mean_gradients_match_autograd() {
        let q = Tensor::from_slice(&[0.5f32, -1.0, 2.0, 0.0, 3.0, 1.5]).view([2, 3, 1]).set_requires_grad(true);
        let y = Tensor::from_slice(&[1.0f32, 0.0, -2.0]).view([3, 1]);
        let loss = q.get(0).mse_loss(&y, tch::Reduction::Mean) + q.get(1).mse_loss(&y, tch::Reduction::Mean);
        let want = Tensor::run_backward(&[&loss], &[&q], false, false).remove(0);
        // By hand: 2 (q - y) / 3 = (-1/3, -2/3, 8/3) and (-2/3, 2, 7/3).
        assert!(mse_gradient(&q, &y).allclose(&want, 1e-6, 1e-7, false));
        assert!(want.allclose(&Tensor::from_slice(&[-1.0f32 / 3.0, -2.0 / 3.0, 8.0 / 3.0, -2.0 / 3.0, 2.0, 7.0 / 3.0]).view([2, 3, 1]), 1e-6, 1e-7, false));

        let q1 = q.get(1).unsqueeze(0);
        let objective = -(q1.mean(Kind::Float) * 0.5);
        let want = Tensor::run_backward(&[&objective], &[&q], false, false).remove(0).get(1).unsqueeze(0);
        assert!(negative_mean_gradient(0.5, 3, Device::Cpu).allclose(&want, 1e-6, 1e-7, false), "-0.5 / 3 everywhere");
    }

    #[test]
    fn written_out_and_autograd_training_steps_agree() {
        let first = networks(None);
        let start: std::collections::HashMap<String, Tensor> = first.0.vs.variables().into_iter().map(|(n, t)| (n, t.detach().copy())).collect();
        let (mut actor_b, mut separate) = networks(Some(&first));
        let (mut actor_c, mut separate_by_hand) = networks(Some(&first));
        let (mut actor_a, mut fused) = first;
        let obs = Tensor::randn([8, 5], (Kind::Float, Device::Cpu));
        let action = Tensor::randn([8, 2], (Kind::Float, Device::Cpu)).tanh();
        let y = Tensor::randn([8, 1], (Kind::Float, Device::Cpu));
        // A critic loss with uneven member weights and a features term (as D2Q's), then an
        // actor loss through both critics.
        let critic_loss = |out: &CriticOutput| {
            out.q.get(0).mse_loss(&y, tch::Reduction::Mean)
                + out.q.get(1).mse_loss(&y, tch::Reduction::Mean) * 0.5
                + (out.features.get(0) * out.features.get(1)).mean(Kind::Float)
        };
        // The actor's loss by hand: dL/dq = -0.3/8 for member 1 of the first evaluation (0 for
        // member 0) and -1/8 for the second.
        let by_hand = [
            Tensor::from_slice(&[0.0f32, -0.3 / 8.0]).view([2, 1, 1]).expand([2, 8, 1], false),
            Tensor::full([1, 8, 1], -1.0 / 8.0, (Kind::Float, Device::Cpu)),
        ];
        for _ in 0..3 {
            // Fused critics and their actor stepped by hand; separate ones by autograd, and by
            // hand through autograd-tracked critics.
            for (actor, critics, hand) in [(&mut actor_a, &mut fused, true), (&mut actor_b, &mut separate, false), (&mut actor_c, &mut separate_by_hand, true)]
            {
                let pass = critics.forward_for_step(&obs, &action);
                if hand {
                    // critic_loss's gradient at the outputs: 2 (q0 - y) / 8, (q1 - y) / 8, and the
                    // other member's features over the 8 x 12 features.
                    let (q, f) = (pass.out.q.detach(), pass.out.features.detach());
                    let grad_q = Tensor::stack(&[(q.get(0) - &y) * (2.0 / 8.0), (q.get(1) - &y) / 8.0], 0);
                    let grad_features = f.flip([0]) / 96.0;
                    critics.step_with_gradients(pass, &grad_q, Some(&grad_features));
                } else {
                    let loss = critic_loss(&pass.out);
                    critics.step(pass, &loss);
                }
                let mut pass = actor.forward_for_step(&obs);
                let q = pass.critic(&*critics.online, 0..2, &critics.rng).q;
                let q1 = pass.critic(&*critics.online, 0..1, &critics.rng).q;
                if hand {
                    actor.step_with_gradients(pass, &by_hand);
                } else {
                    let loss = -(q.get(1).mean(Kind::Float) * 0.3 + q1.mean(Kind::Float));
                    actor.step(pass, &loss);
                }
            }
        }
        let theirs = separate.vs.variables();
        for name in fused.vs.variables().keys() {
            for member in 0..2 {
                let want = &theirs[&format!("q{}.{name}", member + 1)];
                assert!(member_of(&fused, name, member).allclose(want, 1e-5, 1e-6, false), "critic {name}, member {member}");
                let by_hand = &separate_by_hand.vs.variables()[&format!("q{}.{name}", member + 1)];
                assert!(by_hand.allclose(want, 1e-5, 1e-6, false), "critic {name}, member {member}, by hand through autograd");
            }
        }
        for (name, a) in actor_a.vs.variables() {
            let b = &actor_b.vs.variables()[&name];
            assert!(a.allclose(b, 1e-5, 1e-6, false), "actor {name}");
            assert!(actor_c.vs.variables()[&name].allclose(b, 1e-5, 1e-6, false), "actor {name}, by hand through autograd-tracked critics");
            assert!(!a.allclose(&start[&name], 1e-7, 1e-7, false), "actor {name} was trained");
        }
    }
}
