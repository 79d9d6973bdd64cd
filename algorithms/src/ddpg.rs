//! DDPG: Deep Deterministic Policy Gradient (Lillicrap et al. 2015, "Continuous control with
//! deep reinforcement learning") in the TD3 paper's "our DDPG" form (`OurDDPG.py` of the TD3
//! reference code): one critic over `concat(s, a)`, no target policy smoothing, the actor and
//! the targets updated every step; defaults from the D2Q paper's Section 4.
//!
//! Per update, on a batch `(s, a, r, s', d)` (`d` = terminated):
//!
//! ```text
//! y    = r + gamma (1 - d) q'(s', pi'(s'))       one-step TD target from the target networks
//! L_q  = MSE(q(s, a), y)
//! L_pi = -mean(q(s, pi(s)))                      deterministic policy gradient (Silver et al. 2014)
//! theta' <- tau theta + (1 - tau) theta'         actor and critic, every update
//! ```

use d2q_framework::layers::PrecisionChoice;
use d2q_framework::{AgentContext, Batch, ConfigError, Metrics, PassKind};
use serde::{Deserialize, Serialize};
use tch::{Kind, Reduction, Tensor};

use crate::actor_critic::{ActorCriticAgent, UpdateRule};
use crate::algorithm_plugin::algorithm_plugin;
use crate::hyperparameters::ActorCriticConfig;
use crate::networks;

/// DDPG's hyperparameters (`[agent]`), with the D2Q paper's settings as defaults.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DdpgConfig {
    /// `hidden`, `critic`, `lr`, `batch_size`, `buffer_size`, `replay_buffer`, `precision`,
    /// `gamma`, `tau`, `exploration_noise` (Gaussian, as the TD3 paper's DDPG). `precision`
    /// defaults to `"f32"` even if the shared default becomes `"auto"`: DDPG has not had TD3's
    /// and D2Q's learning check in bf16 (docs/results.md).
    #[serde(flatten)]
    pub common: ActorCriticConfig,
}

impl Default for DdpgConfig {
    fn default() -> Self {
        Self { common: ActorCriticConfig { precision: PrecisionChoice::F32, ..ActorCriticConfig::default() } }
    }
}

impl DdpgConfig {
    /// Checks ranges and plugin names: DDPG has no keys beyond the shared ones.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.common.validate()
    }
}

/// The one-step TD target `y = r + gamma (1 - terminated) q'(s', pi'(s'))`.
pub fn td_target(reward: &Tensor, terminated: &Tensor, q_next: &Tensor, gamma: f64) -> Tensor {
    reward + (1.0 - terminated) * gamma * q_next
}

/// DDPG's update rule and hyperparameters.
#[derive(Clone, Debug)]
pub struct DdpgUpdate {
    config: DdpgConfig,
}

/// The DDPG agent: actor, one critic, their targets, two Adam optimizers.
pub type Ddpg = ActorCriticAgent<DdpgUpdate>;

impl Ddpg {
    /// Builds the networks (initialised from torch's global generator: seed it first with
    /// `tch::manual_seed`) and copies them into the targets.
    pub fn new(ctx: &AgentContext, config: DdpgConfig) -> Result<Self, ConfigError> {
        config.validate()?;
        ActorCriticAgent::build(ctx, DdpgUpdate { config }, 1)
    }
}

impl UpdateRule for DdpgUpdate {
    fn common(&self) -> &ActorCriticConfig {
        &self.config.common
    }

    fn update(agent: &mut Ddpg, batch: &Batch) -> Metrics {
        let c = &agent.rule.config.common;
        // One critic: member 0 of a one-member ensemble.
        let target = tch::no_grad(|| {
            let next_action = agent.actor.target.forward(&batch.next_obs);
            let q_next = agent.critics.target.forward_member(0, &batch.next_obs, &next_action, agent.critics.pass(PassKind::Target)).q;
            td_target(&batch.reward, &batch.terminated, &q_next, c.gamma)
        });
        let pass = agent.critics.forward_for_step(&batch.obs, &batch.action);
        let q_value = pass.out.q.get(0);
        let critic_loss = tch::no_grad(|| q_value.mse_loss(&target, Reduction::Mean));
        // dL_q/dq = 2 (q - y) / batch and dL_pi/dq = -1 / batch, by hand (cheaper than autograd).
        let grad_q = networks::mse_gradient(&pass.out.q, &target);
        agent.critics.step_with_gradients(pass, &grad_q, None);

        let mut pass = agent.actor.forward_for_step(&batch.obs);
        let q_pi = pass.critic(&*agent.critics.online, 0..1, &agent.critics.rng).q;
        let actor_loss = tch::no_grad(|| -q_pi.mean(Kind::Float));
        agent.actor.step_with_gradients(pass, &[networks::negative_mean_gradient(1.0, batch.obs.size()[0], batch.obs.device())]);
        agent.critics.soft_update(c.tau);
        agent.actor.soft_update(c.tau);

        vec![
            ("critic_loss", critic_loss.double_value(&[])),
            ("actor_loss", actor_loss.double_value(&[])),
            ("q_mean", q_value.mean(Kind::Float).double_value(&[])),
            ("target_mean", target.mean(Kind::Float).double_value(&[])),
        ]
    }
}

algorithm_plugin!(
    "ddpg",
    DdpgConfig,
    "DDPG (Lillicrap et al. 2015) as the TD3 paper's \"our DDPG\": one critic, actor updated every step",
    critics: 1,
    bounds: [ActorCriticConfig::BOUNDS],
    precisions: ActorCriticConfig::resolve_precisions,
    build: Ddpg::new,
);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{changed, column, config, snapshot, tiny_batch, values};
    use d2q_framework::config::parse_section;
    use d2q_framework::Agent;

    #[test]
    fn td_target_by_hand() {
        // r = (1, 0.5, -1), d = (0, 1, 0), q' = (4, 9, -2), gamma = 0.5: y = (3, 0.5, -2)
        let y = td_target(&column(&[1.0, 0.5, -1.0]), &column(&[0.0, 1.0, 0.0]), &column(&[4.0, 9.0, -2.0]), 0.5);
        assert_eq!(values(&y), vec![3.0, 0.5, -2.0]);
    }

    fn tiny() -> Ddpg {
        let config = config("hidden = [8, 8]\nbatch_size = 4\nbuffer_size = 10\ntau = 0.5");
        Ddpg::new(&AgentContext { obs_dim: 3, act_dim: 2, seed: 0, device: tch::Device::Cpu }, config).unwrap()
    }

    #[test]
    fn one_critic_and_every_network_steps_every_update() {
        let mut agent = tiny();
        assert_eq!(agent.critics.online.members(), 1);
        let batch = tiny_batch(3, 2);
        let pass = agent.critics.pass(PassKind::Training);
        let q_value = agent.critics.online.forward_member(0, &batch.obs, &batch.action, pass).q.detach();
        let next_action = agent.actor.target.forward(&batch.next_obs);
        let y = td_target(&batch.reward, &batch.terminated, &agent.critics.target.forward_member(0, &batch.next_obs, &next_action, pass).q, 0.99).detach();
        let expected_loss = (&q_value - &y).square().mean(Kind::Float).double_value(&[]);
        let before = [&agent.actor.vs, &agent.critics.vs, &agent.actor.target_vs, &agent.critics.target_vs].map(snapshot);

        let metrics = agent.update(&batch);
        let loss = metrics.iter().find(|(n, _)| *n == "critic_loss").unwrap().1;
        assert!((loss - expected_loss).abs() < 1e-5, "{loss} vs {expected_loss}");
        assert!(metrics.iter().any(|(n, _)| *n == "actor_loss"), "no policy delay");
        let after = [&agent.actor.vs, &agent.critics.vs, &agent.actor.target_vs, &agent.critics.target_vs];
        for (b, a) in before.iter().zip(after) {
            assert!(changed(b, a), "every network moves on the first update");
        }
    }

    #[test]
    fn validation_names_the_bad_key() {
        let err = config::<DdpgConfig>("tau = 1.5").validate().unwrap_err();
        assert_eq!(err.path, "tau");
        let err = parse_section::<DdpgConfig>(&toml::from_str("policy_delay = 2").unwrap()).unwrap_err();
        assert_eq!(err.path, "policy_delay", "DDPG has no policy delay");
    }
}
