//! The agent every actor-critic algorithm is: [`ActorCriticAgent`] holds the actor, the critics,
//! their targets and optimizers, the noise generator and the update count, and gives them the
//! [`Agent`] surface (act, save, load, checkpoint, restore) once for all. An algorithm adds only
//! its [`UpdateRule`]: its hyperparameters, its update and any state of its own.

use std::path::Path;

use d2q_framework::checkpoint::State;
use d2q_framework::{ActMode, Agent, AgentContext, Batch, ConfigError, Metrics, PassKind, ReplaySettings, ValueEstimates};
use rand::SeedableRng;
use rand_pcg::Pcg64;
use tch::Tensor;

use crate::hyperparameters::ActorCriticConfig;
use crate::networks::{self, ActorNetworks, CriticNetworks, NetworkSpec, NOISE_SEED};

/// What one actor-critic algorithm adds to [`ActorCriticAgent`].
pub trait UpdateRule: Sized {
    /// The hyperparameters every actor-critic algorithm reads.
    fn common(&self) -> &ActorCriticConfig;
    /// One update from a sampled batch: the algorithm itself, in its file.
    fn update(agent: &mut ActorCriticAgent<Self>, batch: &Batch) -> Metrics;
    /// The algorithm's value estimate `[n, 1]` of the pairs `(obs, action)`, the one its actor
    /// maximises, and with twin critics both critics' values (for [`Agent::value_estimates`]).
    /// Default: the first critic, what DDPG's and TD3's actors maximise.
    fn values(agent: &ActorCriticAgent<Self>, obs: &Tensor, action: &Tensor) -> (Tensor, Option<[Tensor; 2]>) {
        let q = agent.critics.online.forward(obs, action, agent.critics.pass(PassKind::Evaluation)).q;
        let twins = (q.size()[0] == 2).then(|| [q.get(0), q.get(1)]);
        (q.get(0), twins)
    }
    /// Stores the rule's own state for exact resumption (sections `agent/...`); none by default.
    fn checkpoint(&self, _state: &mut State) {}
    /// Restores what [`UpdateRule::checkpoint`] stored.
    fn restore(&mut self, _state: &State) -> anyhow::Result<()> {
        Ok(())
    }
}

/// An actor-critic agent running the update rule `R`.
pub struct ActorCriticAgent<R> {
    /// The algorithm's hyperparameters and own state.
    pub rule: R,
    /// The actor with its target and optimizer.
    pub actor: ActorNetworks,
    /// The critics with their targets and optimizer.
    pub critics: CriticNetworks,
    /// Exploration and target-smoothing noise.
    pub rng: Pcg64,
    /// Updates so far (the policy delay counts them).
    pub updates: u64,
    /// Action dimension.
    pub act_dim: usize,
}

impl<R: UpdateRule> ActorCriticAgent<R> {
    /// Builds the networks of `rule`'s hyperparameters with `critics` critics (initialised from
    /// torch's global generator: seed it first with `tch::manual_seed`) and copies them into
    /// the targets.
    pub fn build(ctx: &AgentContext, rule: R, critics: usize) -> Result<Self, ConfigError> {
        let (actor, critics) = networks::build(ctx, NetworkSpec::new(rule.common(), critics))?;
        Ok(Self { rule, actor, critics, rng: Pcg64::seed_from_u64(ctx.seed ^ NOISE_SEED), updates: 0, act_dim: ctx.act_dim })
    }

    /// The actor with its target and optimizer.
    pub fn actor(&self) -> &ActorNetworks {
        &self.actor
    }

    /// The critics with their targets and optimizer.
    pub fn critics(&self) -> &CriticNetworks {
        &self.critics
    }
}

impl<R: UpdateRule> Agent for ActorCriticAgent<R> {
    fn act(&mut self, obs: &[f32], mode: ActMode) -> Vec<f32> {
        self.actor.act(obs, mode, self.rule.common().exploration_noise, &mut self.rng)
    }

    fn update(&mut self, batch: &Batch) -> Metrics {
        let batch = batch.to_device(self.actor.vs.device());
        self.updates += 1;
        R::update(self, &batch)
    }

    fn replay_settings(&self) -> ReplaySettings {
        self.rule.common().replay_settings()
    }

    fn save(&self, dir: &Path) -> anyhow::Result<()> {
        networks::save_stores(dir, [&self.actor.vs, &self.critics.vs, &self.actor.target_vs, &self.critics.target_vs])
    }

    fn load(&mut self, dir: &Path) -> anyhow::Result<()> {
        networks::load_stores(dir, [&mut self.actor.vs, &mut self.critics.vs, &mut self.actor.target_vs, &mut self.critics.target_vs])
    }

    /// Every network, both optimizers' moments and step counts, the noise and critic
    /// generators, the update count and the rule's own state.
    fn checkpoint(&self, state: &mut State) -> anyhow::Result<()> {
        networks::put_stores(state, [&self.actor.vs, &self.critics.vs, &self.actor.target_vs, &self.critics.target_vs])?;
        self.actor.opt.save_state(state, "agent/actor_adam")?;
        self.critics.opt.save_state(state, "agent/critic_adam")?;
        state.put_json("agent/noise_rng", &self.rng);
        state.put_json("agent/critic_rng", &self.critics.rng);
        state.put_json("agent/updates", &self.updates);
        self.rule.checkpoint(state);
        Ok(())
    }

    fn restore(&mut self, state: &State) -> anyhow::Result<()> {
        let stores = [&mut self.actor.vs, &mut self.critics.vs, &mut self.actor.target_vs, &mut self.critics.target_vs];
        for (name, vs) in networks::STATE_SECTIONS.iter().zip(stores) {
            state.load_var_store(name, vs)?;
        }
        self.actor.opt.load_state(state, "agent/actor_adam")?;
        self.critics.opt.load_state(state, "agent/critic_adam")?;
        self.rng = state.json("agent/noise_rng")?;
        networks::restore_critic_rng(state, &mut self.critics)?;
        // DDPG's checkpoints before the shared agent did not count updates (nothing reads them).
        self.updates = if state.contains("agent/updates") { state.json("agent/updates")? } else { 0 };
        self.rule.restore(state)
    }

    fn value_estimates(&mut self, obs: &[f32], actions: &[f32]) -> Option<ValueEstimates> {
        let (gamma, twins) = (self.rule.common().gamma, self.critics.online.members() == 2);
        Some(networks::value_estimates(obs, actions, self.act_dim, self.actor.vs.device(), gamma, twins, |obs, action| R::values(self, obs, action)))
    }
}
