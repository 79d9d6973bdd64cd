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
//! Both losses are differentiated by hand at the networks' outputs (`dL_q/dq_m = 2 (q_m - y) /
//! batch`, `dL_pi/dq1 = -1 / batch`); the networks' own backward passes do the rest.
//!
//! Actions live in `[-1, 1]`: the noise scales (`exploration_noise`, `policy_noise`,
//! `noise_clip`) are fractions of the action range, exactly as the reference multiplies them by
//! `max_action`.

use d2q_framework::{AgentContext, Batch, ConfigError, Metrics, PassKind};
use serde::{Deserialize, Serialize};
use tch::{Kind, Reduction, Tensor};

use crate::actor_critic::{ActorCriticAgent, UpdateRule};
use crate::algorithm_plugin::algorithm_plugin;
use crate::hyperparameters::{ActorCriticConfig, TwinDelayedConfig};
use crate::networks::{self, gaussian_tensor};

/// TD3's hyperparameters (`[agent]`), with the D2Q paper's settings (Section 4) as defaults.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Td3Config {
    /// `hidden`, `critic`, `lr`, `batch_size`, `buffer_size`, `replay_buffer`, `precision`,
    /// `gamma`, `tau`, `exploration_noise`.
    #[serde(flatten)]
    pub common: ActorCriticConfig,
    /// `policy_noise`, `noise_clip`, `policy_delay`.
    #[serde(flatten)]
    pub twin_delayed: TwinDelayedConfig,
}

impl Td3Config {
    /// Checks ranges and plugin names.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.common.validate()?;
        self.twin_delayed.validate()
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

/// TD3's update rule and hyperparameters.
#[derive(Clone, Debug)]
pub struct Td3Update {
    config: Td3Config,
}

/// The TD3 agent: actor, twin critics and their target copies, two Adam optimizers.
pub type Td3 = ActorCriticAgent<Td3Update>;

impl Td3 {
    /// Builds the networks (initialised from torch's global generator: seed it first with
    /// `tch::manual_seed`) and copies them into the targets.
    pub fn new(ctx: &AgentContext, config: Td3Config) -> Result<Self, ConfigError> {
        config.validate()?;
        ActorCriticAgent::build(ctx, Td3Update { config }, 2)
    }
}

impl UpdateRule for Td3Update {
    fn common(&self) -> &ActorCriticConfig {
        &self.config.common
    }

    fn update(agent: &mut Td3, batch: &Batch) -> Metrics {
        let (c, td3) = (&agent.rule.config.common, &agent.rule.config.twin_delayed);

        let noise = gaussian_tensor(&mut agent.rng, batch.obs.size()[0], agent.act_dim, td3.policy_noise, batch.obs.device());
        let target = tch::no_grad(|| {
            let next_action = smoothed_target_action(&agent.actor.target.forward(&batch.next_obs), &noise, td3.noise_clip);
            // q1' and q2' in one pass of the fused twin critics: [2, batch, 1].
            let q_next = agent.critics.target.forward(&batch.next_obs, &next_action, agent.critics.pass(PassKind::Target)).q;
            clipped_double_q_target(&batch.reward, &batch.terminated, &q_next.get(0), &q_next.get(1), c.gamma)
        });

        let pass = agent.critics.forward_for_step(&batch.obs, &batch.action);
        let (q1_value, q2_value) = (pass.out.q.get(0), pass.out.q.get(1));
        let critic_loss = tch::no_grad(|| q1_value.mse_loss(&target, Reduction::Mean) + q2_value.mse_loss(&target, Reduction::Mean));
        // dL_q/dq_m = 2 (q_m - y) / batch, by hand: cheaper than autograd through two MSEs.
        let grad_q = networks::mse_gradient(&pass.out.q, &target);
        agent.critics.step_with_gradients(pass, &grad_q, None);

        let means = tch::no_grad(|| [&q1_value, &q2_value, &target].map(|t| t.mean(Kind::Float)));
        let mut metrics = networks::scalars(&[("critic_loss", &critic_loss), ("q1_mean", &means[0]), ("q2_mean", &means[1]), ("target_mean", &means[2])]);

        if agent.updates.is_multiple_of(td3.policy_delay) {
            let mut pass = agent.actor.forward_for_step(&batch.obs);
            let q1_pi = pass.critic(&*agent.critics.online, 0..1, &agent.critics.rng).q;
            let actor_loss = tch::no_grad(|| -q1_pi.mean(Kind::Float));
            // dL_pi/dq1 = -1 / batch, by hand.
            agent.actor.step_with_gradients(pass, &[networks::negative_mean_gradient(1.0, batch.obs.size()[0], batch.obs.device())]);
            agent.critics.soft_update(c.tau);
            agent.actor.soft_update(c.tau);
            metrics.push(("actor_loss", actor_loss.double_value(&[])));
        }
        metrics
    }
}

algorithm_plugin!(
    "td3",
    Td3Config,
    "TD3 (Fujimoto et al. 2018): twin critics, clipped double Q, delayed policy updates",
    critics: 2,
    bounds: [ActorCriticConfig::BOUNDS, TwinDelayedConfig::BOUNDS],
    precisions: ActorCriticConfig::resolve_precisions,
    build: Td3::new,
);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::networks::{gaussian, NOISE_SEED};
    use crate::test_support::{changed, column, config, snapshot, tiny_batch, values};
    use d2q_framework::config::parse_section;
    use d2q_framework::ActMode;
    use d2q_framework::Agent;
    use rand::SeedableRng;
    use rand_pcg::Pcg64;

    #[test]
    fn clipped_double_q_target_by_hand() {
        let y = clipped_double_q_target(
            &column(&[1.0, 0.5, -1.0, 2.0]),
            &column(&[0.0, 1.0, 0.0, 0.0]),
            &column(&[10.0, 4.0, -2.0, 3.0]),
            &column(&[8.0, 6.0, -1.0, 5.0]),
            0.5,
        );
        // 1 + 0.5 * min(10, 8) = 5;  terminal: 0.5;  -1 + 0.5 * (-2) = -2;  2 + 0.5 * 3 = 3.5
        assert_eq!(values(&y), vec![5.0, 0.5, -2.0, 3.5]);
    }

    #[test]
    fn smoothed_target_action_clips_noise_then_action() {
        let a = smoothed_target_action(&column(&[0.0, 0.9, -0.2, 0.1]), &column(&[0.7, 0.3, -0.1, -0.6]), 0.5);
        // 0 + 0.5 (noise clipped);  0.9 + 0.3 -> 1 (action clipped);  -0.3;  0.1 - 0.5 = -0.4
        let got = values(&a);
        let want = [0.5, 1.0, -0.3, -0.4];
        assert!(got.iter().zip(want).all(|(g, w)| (g - w).abs() < 1e-6), "{got:?}");
    }

    fn tiny(policy_delay: u64) -> Td3 {
        tch::manual_seed(0);
        let config = config(&format!("hidden = [8, 8]\nbatch_size = 4\nbuffer_size = 10\npolicy_delay = {policy_delay}\ntau = 0.5"));
        Td3::new(&AgentContext { obs_dim: 3, act_dim: 2, seed: 0, device: tch::Device::Cpu }, config).unwrap()
    }

    #[test]
    fn targets_start_equal_and_the_actor_waits_for_the_policy_delay() {
        let mut agent = tiny(2);
        let (actor, critic) = (snapshot(&agent.actor.vs), snapshot(&agent.critics.vs));
        let (actor_target, critic_target) = (snapshot(&agent.actor.target_vs), snapshot(&agent.critics.target_vs));
        assert!(!changed(&actor, &agent.actor.target_vs) && !changed(&critic, &agent.critics.target_vs), "targets start as copies");

        let batch = tiny_batch(3, 2);
        let first = agent.update(&batch);
        assert!(!first.iter().any(|(n, _)| *n == "actor_loss"), "update 1 of 2: critics only");
        assert!(changed(&critic, &agent.critics.vs), "critics step every update");
        assert!(!changed(&actor, &agent.actor.vs), "actor waits");
        assert!(!changed(&actor_target, &agent.actor.target_vs) && !changed(&critic_target, &agent.critics.target_vs), "targets wait");

        let target_before = snapshot(&agent.critics.target_vs);
        let second = agent.update(&batch);
        assert!(second.iter().any(|(n, _)| *n == "actor_loss"), "update 2 of 2 updates the actor");
        assert!(changed(&actor, &agent.actor.vs));
        // The targets moved by tau = 0.5 towards the critics after their second step.
        let online = agent.critics.vs.variables();
        for (name, old_target) in &target_before {
            let expected = old_target * 0.5 + &online[name] * 0.5;
            assert!(agent.critics.target_vs.variables()[name].allclose(&expected, 1e-6, 1e-6, false), "{name}");
        }
    }

    #[test]
    fn critic_loss_matches_the_definition() {
        let mut agent = tiny(1000);
        let batch = tiny_batch(3, 2);
        // Each member on its own (not the fused pass the update takes).
        let (critics, pass) = (&agent.critics.online, agent.critics.pass(PassKind::Training));
        let q1_value = critics.forward_member(0, &batch.obs, &batch.action, pass).q.detach();
        let q2_value = critics.forward_member(1, &batch.obs, &batch.action, pass).q.detach();
        // The agent's first noise draws, reproduced from its seed.
        let noise = Tensor::from_slice(&gaussian(&mut Pcg64::seed_from_u64(NOISE_SEED), 8, 0.2)).view([4, 2]);
        let next_action = smoothed_target_action(&agent.actor.target.forward(&batch.next_obs), &noise, 0.5);
        let y = clipped_double_q_target(
            &batch.reward,
            &batch.terminated,
            &agent.critics.target.forward_member(0, &batch.next_obs, &next_action, pass).q,
            &agent.critics.target.forward_member(1, &batch.next_obs, &next_action, pass).q,
            0.99,
        )
        .detach();
        let expected = (&q1_value - &y).square().mean(Kind::Float) + (&q2_value - &y).square().mean(Kind::Float);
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
        agent.update(&tiny_batch(3, 2));
        agent.save(dir.path()).unwrap();
        let mut other = tiny(1);
        other.load(dir.path()).unwrap();
        for (a, b) in [
            (&agent.actor.vs, &other.actor.vs),
            (&agent.critics.vs, &other.critics.vs),
            (&agent.actor.target_vs, &other.actor.target_vs),
            (&agent.critics.target_vs, &other.critics.target_vs),
        ] {
            assert!(!changed(&snapshot(a), b));
        }
    }

    #[test]
    fn memory_needs_by_hand() {
        use d2q_framework::AlgorithmConfig;
        let needs = Td3Config::default().memory_needs(11, 3);
        // Hopper's rows: 11 + 3 + 1 + 11 + 1 float32s, a million of them.
        assert_eq!((needs[0].key, needs[0].bytes), ("agent.buffer_size", 1_000_000 * 27 * 4));
        // Actor 11-400-300-3 and two critics 14-400-300-1, four float32 copies of each parameter.
        let (actor, critic) = (4400 + 400 + 120_000 + 300 + 900 + 3, 5600 + 400 + 120_000 + 300 + 300 + 1);
        assert_eq!((needs[1].key, needs[1].bytes), ("agent.hidden", (actor + 2 * critic) * 16));
    }

    #[test]
    fn validation_names_the_bad_key() {
        let bad = |keys: &str| config::<Td3Config>(keys).validate().unwrap_err().path;
        assert_eq!(bad("tau = 0.0"), "tau");
        assert_eq!(bad("gamma = 1.0"), "gamma");
        assert_eq!(bad("batch_size = 0"), "batch_size");
        assert_eq!(bad("buffer_size = 10\nbatch_size = 100"), "buffer_size");
        assert_eq!(bad("hidden = []"), "hidden");
        let unknown_critic = parse_section::<Td3Config>(&toml::from_str("critic = \"nope\"").unwrap()).unwrap_err();
        assert_eq!((unknown_critic.path.as_str(), unknown_critic.message.as_str()), ("critic", "unknown critic `nope`; known: mlp"));
        assert_eq!(bad("policy_delay = 0"), "policy_delay");
    }
}
