//! SAC: Soft Actor-Critic with automatic entropy tuning (Haarnoja et al. 2018, "Soft
//! Actor-Critic Algorithms and Applications", arXiv:1812.05905), step for step as
//! Stable-Baselines3 2.9.2's `sac.py` trains it, with SB3's defaults.
//!
//! Per update, on a batch `(s, a, r, s', d)` (`d` = terminated), with `alpha = exp(log alpha)`
//! read before this update changes it:
//!
//! ```text
//! a~, log pi(a~|s)   = tanh(mu(s) + sigma(s) eps)       reparameterised, squashed (gaussian_actor.rs)
//! L_alpha = -mean(log alpha (log pi(a~|s) + H))          temperature loss, H = target entropy = -act_dim
//! y   = r + gamma (1 - d) (min_i q_i'(s', a~') - alpha log pi(a~'|s'))   soft target, a~' ~ pi(.|s')
//! L_q = 1/2 sum_i MSE(q_i(s, a), y)                      soft Bellman residual, both critics
//! L_pi = mean(alpha log pi(a~|s) - min_i q_i(s, a~))     policy loss, on the critics just updated
//! q_i' <- tau q_i + (1 - tau) q_i'                       every update; SAC has no target actor
//! ```
//!
//! These are the paper's temperature objective (Section 5), soft Q objective and policy
//! objective with the reparameterisation trick (Section 4), with the two-critic minimum of its
//! Algorithm 1, in SB3's form: SB3 optimises `log alpha` in the temperature loss where the paper
//! writes `alpha`. The critics' MSE gradient is written out (`dL_q/dq_i = (q_i - y) / batch`); the
//! gradient of `L_pi` reaches the actor through the critics' own backward pass
//! ([`networks::critics_action_gradient`]).
//!
//! Exploration samples the policy (`a~`); evaluation takes its mean action `tanh(mu(s))`.

use std::path::Path;

use anyhow::Context;
use d2q_framework::checkpoint::State;
use d2q_framework::config::ensure;
use d2q_framework::layers::PrecisionChoice;
use d2q_framework::optimizer::Adam;
use d2q_framework::{ActMode, Agent, AgentContext, Batch, ConfigError, Metrics, PassKind, ReplaySettings, ValueEstimates};
use rand::SeedableRng;
use rand_pcg::Pcg64;
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::actor::Actor;
use crate::algorithm_plugin::algorithm_plugin;
use crate::gaussian_actor::{gaussian_actor, mean_action, squashed_sample};
use crate::hyperparameters::{ActorCriticConfig, NameOrNumber};
use crate::networks::{self, gaussian, gaussian_tensor, CriticNetworks, NetworkSpec, NOISE_SEED};

/// The entropy coefficient `alpha` (SB3's `ent_coef`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum EntCoef {
    /// Learned, starting from `init`: `"auto"` (init 1, SB3's default) or `"auto_0.1"`.
    Auto {
        /// The initial `alpha`.
        init: f64,
    },
    /// Fixed: a number.
    Fixed(f64),
}

impl Serialize for EntCoef {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        match *self {
            EntCoef::Auto { init: 1.0 } => serializer.serialize_str("auto"),
            EntCoef::Auto { init } => serializer.serialize_str(&format!("auto_{init}")),
            EntCoef::Fixed(value) => serializer.serialize_f64(value),
        }
    }
}

impl<'de> Deserialize<'de> for EntCoef {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let expected = "\"auto\", \"auto_<initial value>\" (\"auto_0.1\") or a number";
        match NameOrNumber::deserialize(deserializer, expected)? {
            NameOrNumber::Number(value) => Ok(EntCoef::Fixed(value)),
            NameOrNumber::Name(name) if name == "auto" => Ok(EntCoef::Auto { init: 1.0 }),
            NameOrNumber::Name(name) => match name.strip_prefix("auto_").map(str::parse::<f64>) {
                Some(Ok(init)) => Ok(EntCoef::Auto { init }),
                _ => Err(serde::de::Error::custom(format!("unknown ent_coef `{name}`, expected {expected}"))),
            },
        }
    }
}

/// The target entropy `H` of the temperature loss (SB3's `target_entropy`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum TargetEntropy {
    /// `-act_dim` (`"auto"`, the paper's heuristic and SB3's default).
    Auto,
    /// A number.
    Fixed(f64),
}

impl Serialize for TargetEntropy {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        match *self {
            TargetEntropy::Auto => serializer.serialize_str("auto"),
            TargetEntropy::Fixed(value) => serializer.serialize_f64(value),
        }
    }
}

impl<'de> Deserialize<'de> for TargetEntropy {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let expected = "\"auto\" (-act_dim) or a number";
        match NameOrNumber::deserialize(deserializer, expected)? {
            NameOrNumber::Number(value) => Ok(TargetEntropy::Fixed(value)),
            NameOrNumber::Name(name) if name == "auto" => Ok(TargetEntropy::Auto),
            NameOrNumber::Name(name) => Err(serde::de::Error::custom(format!("unknown target_entropy `{name}`, expected {expected}"))),
        }
    }
}

/// SAC's hyperparameters (`[agent]`), with Stable-Baselines3 2.9.2's SAC defaults.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SacConfig {
    /// The keys every actor-critic algorithm reads, with SB3's SAC defaults: `hidden = [256,
    /// 256]`, `critic = "mlp"`, `lr = 3e-4` (actor, critics and `alpha`), `batch_size = 256`,
    /// `buffer_size = 1000000`, `replay_buffer = "uniform"`, `precision = "f32"` (even if
    /// the shared default becomes `"auto"`: SAC has not had TD3's and D2Q's learning check in
    /// bf16), `gamma =
    /// 0.99`, `tau = 0.005`, and `exploration_noise = 0`: SAC explores by sampling its policy;
    /// a positive value adds Gaussian noise of that std on top, as SB3's `action_noise` does.
    #[serde(flatten)]
    pub common: ActorCriticConfig,
    /// The entropy coefficient `alpha`: `"auto"` (learned from 1, the default), `"auto_0.1"`
    /// (learned from 0.1) or a fixed number.
    pub ent_coef: EntCoef,
    /// The entropy the temperature loss aims at: `"auto"` (`-act_dim`, the default) or a number.
    pub target_entropy: TargetEntropy,
}

impl Default for SacConfig {
    fn default() -> Self {
        let common = ActorCriticConfig {
            hidden: vec![256, 256],
            lr: 3e-4,
            batch_size: 256,
            exploration_noise: 0.0,
            precision: PrecisionChoice::F32,
            ..ActorCriticConfig::default()
        };
        Self { common, ent_coef: EntCoef::Auto { init: 1.0 }, target_entropy: TargetEntropy::Auto }
    }
}

impl SacConfig {
    /// Checks ranges and plugin names.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.common.validate()?;
        match self.ent_coef {
            EntCoef::Auto { init } => {
                ensure(init.is_finite() && init > 0.0, "ent_coef", format!("`auto_{init}`: the initial value must be a positive number"))?
            }
            EntCoef::Fixed(value) => ensure(value.is_finite() && value >= 0.0, "ent_coef", format!("must be \"auto\" or a non-negative number, got {value}"))?,
        }
        if let TargetEntropy::Fixed(value) = self.target_entropy {
            ensure(value.is_finite(), "target_entropy", format!("must be \"auto\" or a finite number, got {value}"))?;
        }
        Ok(())
    }
}

/// The soft target `y = r + gamma (1 - d) (min_q_next - alpha log_prob_next)`.
pub fn soft_target(reward: &Tensor, terminated: &Tensor, min_q_next: &Tensor, log_prob_next: &Tensor, alpha: f64, gamma: f64) -> Tensor {
    reward + (1.0 - terminated) * gamma * (min_q_next - log_prob_next * alpha)
}

/// The temperature loss `-mean(log alpha (log pi + H))`, with `log pi` detached.
pub fn ent_coef_loss(log_alpha: &Tensor, log_prob: &Tensor, target_entropy: f64) -> Tensor {
    -(log_alpha * (log_prob.detach() + target_entropy)).mean(Kind::Float)
}

/// The SAC agent: the Gaussian actor, twin critics with their targets, `log alpha`, and an Adam
/// for each.
pub struct Sac {
    config: SacConfig,
    actor_vs: VarStore,
    actor: Actor,
    actor_opt: Adam,
    critics: CriticNetworks,
    /// `log alpha`, one number (frozen when `ent_coef` is fixed).
    ent_coef_vs: VarStore,
    log_alpha: Tensor,
    ent_coef_opt: Option<Adam>,
    target_entropy: f64,
    rng: Pcg64,
    updates: u64,
    act_dim: usize,
}

/// Files of [`Agent::save`]: the actor, the critics, their targets, `log alpha`.
const FILES: [&str; 4] = ["actor.safetensors", "critic.safetensors", "critic_target.safetensors", "ent_coef.safetensors"];
/// Checkpoint sections of the same four stores.
const SECTIONS: [&str; 4] = ["agent/actor", "agent/critic", "agent/critic_target", "agent/ent_coef"];

impl Sac {
    /// Builds the networks from torch's global generator (seed it first with
    /// `tch::manual_seed`), actor first and then the critics, as SB3 builds them, and copies
    /// the critics into their targets.
    pub fn new(ctx: &AgentContext, config: SacConfig) -> Result<Self, ConfigError> {
        config.validate()?;
        let c = &config.common;
        let actor_vs = VarStore::new(ctx.device);
        let actor = gaussian_actor(&actor_vs.root(), ctx.obs_dim as i64, ctx.act_dim as i64, &c.hidden, c.precisions().actor);
        let critics = networks::build_critics(ctx, NetworkSpec::new(c, 2));
        let mut ent_coef_vs = VarStore::new(ctx.device);
        let init = match config.ent_coef {
            EntCoef::Auto { init } | EntCoef::Fixed(init) => init,
        };
        let log_alpha = ent_coef_vs.root().var("log_ent_coef", &[1], tch::nn::Init::Const(init.ln()));
        let ent_coef_opt = match config.ent_coef {
            EntCoef::Auto { .. } => Some(Adam::new(&ent_coef_vs, c.lr)),
            EntCoef::Fixed(_) => {
                ent_coef_vs.freeze();
                None
            }
        };
        let target_entropy = match config.target_entropy {
            TargetEntropy::Auto => -(ctx.act_dim as f64),
            TargetEntropy::Fixed(value) => value,
        };
        Ok(Self {
            actor_opt: Adam::new(&actor_vs, c.lr),
            actor_vs,
            actor,
            critics,
            ent_coef_vs,
            log_alpha,
            ent_coef_opt,
            target_entropy,
            rng: Pcg64::seed_from_u64(ctx.seed ^ NOISE_SEED),
            updates: 0,
            act_dim: ctx.act_dim,
            config,
        })
    }

    /// The critics with their targets and optimizer.
    pub fn critics(&self) -> &CriticNetworks {
        &self.critics
    }

    /// The actor's parameters.
    pub fn actor_vs(&self) -> &VarStore {
        &self.actor_vs
    }

    /// `alpha` now.
    pub fn alpha(&self) -> f64 {
        self.log_alpha.exp().double_value(&[0])
    }

    fn stores(&self) -> [&VarStore; 4] {
        [&self.actor_vs, &self.critics.vs, &self.critics.target_vs, &self.ent_coef_vs]
    }

    fn stores_mut(&mut self) -> [&mut VarStore; 4] {
        [&mut self.actor_vs, &mut self.critics.vs, &mut self.critics.target_vs, &mut self.ent_coef_vs]
    }

    /// One SAC update, in SB3's order (see the module's formulas).
    fn train(&mut self, batch: &Batch) -> Metrics {
        let (gamma, tau) = (self.config.common.gamma, self.config.common.tau);
        let n = batch.obs.size()[0];
        let device = batch.obs.device();
        // The policy's sample at s, kept for the policy loss after the critics' step.
        let eps = gaussian_tensor(&mut self.rng, n, self.act_dim, 1.0, device);
        let (out, actor_tape) = self.actor.forward_recorded(&batch.obs);
        let out = out.set_requires_grad(true);
        let (action_pi, log_prob) = squashed_sample(&out, &eps);

        // Temperature: alpha is read before its step, and that value serves the whole update.
        let alpha = self.alpha();
        let mut metrics = vec![("ent_coef", alpha)];
        if let Some(opt) = &mut self.ent_coef_opt {
            let loss = ent_coef_loss(&self.log_alpha, &log_prob, self.target_entropy);
            opt.minimize(&loss);
            metrics.push(("ent_coef_loss", loss.double_value(&[])));
        }

        // Critics: the soft target from the target critics at a~' ~ pi(.|s').
        let eps_next = gaussian_tensor(&mut self.rng, n, self.act_dim, 1.0, device);
        let target = tch::no_grad(|| {
            let (action_next, log_prob_next) = squashed_sample(&self.actor.forward(&batch.next_obs), &eps_next);
            let q_next = self.critics.target.forward(&batch.next_obs, &action_next, self.critics.pass(PassKind::Target)).q;
            soft_target(&batch.reward, &batch.terminated, &q_next.min_dim(0, false).0, &log_prob_next, alpha, gamma)
        });
        let pass = self.critics.forward_for_step(&batch.obs, &batch.action);
        let q = pass.out.q.detach();
        let critic_loss: Tensor = tch::no_grad(|| (q.get(0).mse_loss(&target, tch::Reduction::Mean) + q.get(1).mse_loss(&target, tch::Reduction::Mean)) * 0.5);
        // dL_q/dq_i = (q_i - y) / batch: half of the MSE's gradient.
        let grad_q = networks::mse_gradient(&q, &target) * 0.5;
        self.critics.step_with_gradients(pass, &grad_q, None);

        // Policy: alpha log pi - min_i q_i at the same sample, on the critics just updated.
        let (neg_min_q, grad_action) =
            networks::critics_action_gradient(&*self.critics.online, &self.critics.rng, &batch.obs, &action_pi, |q| -q.min_dim(0, false).0.mean(Kind::Float));
        let entropy_term = (&log_prob * alpha).mean(Kind::Float);
        let surrogate = &entropy_term + (&action_pi * &grad_action).sum(Kind::Float);
        let grad_out = Tensor::run_backward(&[&surrogate], &[&out], false, false).remove(0);
        let grads = self.actor.backward(&actor_tape, &grad_out);
        self.actor_opt.step(&grads.params);
        self.critics.soft_update(tau);

        let means = tch::no_grad(|| [q.get(0).mean(Kind::Float), q.get(1).mean(Kind::Float), target.mean(Kind::Float), -log_prob.mean(Kind::Float)]);
        metrics.extend([
            ("critic_loss", critic_loss.double_value(&[])),
            ("actor_loss", entropy_term.double_value(&[]) + neg_min_q.double_value(&[])),
            ("q1_mean", means[0].double_value(&[])),
            ("q2_mean", means[1].double_value(&[])),
            ("target_mean", means[2].double_value(&[])),
            ("entropy", means[3].double_value(&[])),
        ]);
        metrics
    }
}

impl Agent for Sac {
    /// The policy's mean action `tanh(mu(s))`, or with [`ActMode::Explore`] a sample
    /// `tanh(mu + sigma eps)`, plus `exploration_noise` Gaussian noise clipped back into `[-1, 1]`
    /// when that is positive.
    fn act(&mut self, obs: &[f32], mode: ActMode) -> Vec<f32> {
        let obs = Tensor::from_slice(obs).view([1, -1]).to_device(self.actor_vs.device());
        let out = tch::no_grad(|| self.actor.forward_float32(&obs));
        let action = match mode {
            ActMode::Deterministic => mean_action(&out),
            ActMode::Explore => squashed_sample(&out, &gaussian_tensor(&mut self.rng, 1, self.act_dim, 1.0, out.device())).0,
        };
        let mut action = Vec::<f32>::try_from(action.to_device(Device::Cpu).view([-1])).expect("actor output is float32");
        let noise_std = self.config.common.exploration_noise;
        if mode == ActMode::Explore && noise_std > 0.0 {
            for (a, n) in action.iter_mut().zip(gaussian(&mut self.rng, self.act_dim, noise_std)) {
                *a = (*a + n).clamp(-1.0, 1.0);
            }
        }
        action
    }

    fn update(&mut self, batch: &Batch) -> Metrics {
        let batch = batch.to_device(self.actor_vs.device());
        self.updates += 1;
        self.train(&batch)
    }

    fn replay_settings(&self) -> ReplaySettings {
        self.config.common.replay_settings()
    }

    fn save(&self, dir: &Path) -> anyhow::Result<()> {
        for (name, vs) in FILES.iter().zip(self.stores()) {
            vs.save(dir.join(name)).with_context(|| format!("writing {}", dir.join(name).display()))?;
        }
        Ok(())
    }

    fn load(&mut self, dir: &Path) -> anyhow::Result<()> {
        for (name, vs) in FILES.iter().zip(self.stores_mut()) {
            vs.load(dir.join(name)).with_context(|| format!("reading {}", dir.join(name).display()))?;
        }
        Ok(())
    }

    /// Every network, `log alpha`, the three optimizers' moments and step counts, the noise and
    /// critic generators and the update count.
    fn checkpoint(&self, state: &mut State) -> anyhow::Result<()> {
        for (name, vs) in SECTIONS.iter().zip(self.stores()) {
            state.put_var_store(*name, vs)?;
        }
        self.actor_opt.save_state(state, "agent/actor_adam")?;
        self.critics.opt.save_state(state, "agent/critic_adam")?;
        if let Some(opt) = &self.ent_coef_opt {
            opt.save_state(state, "agent/ent_coef_adam")?;
        }
        state.put_json("agent/noise_rng", &self.rng);
        state.put_json("agent/critic_rng", &self.critics.rng);
        state.put_json("agent/updates", &self.updates);
        Ok(())
    }

    fn restore(&mut self, state: &State) -> anyhow::Result<()> {
        for (name, vs) in SECTIONS.iter().zip(self.stores_mut()) {
            state.load_var_store(name, vs)?;
        }
        self.actor_opt.load_state(state, "agent/actor_adam")?;
        self.critics.opt.load_state(state, "agent/critic_adam")?;
        if let Some(opt) = &mut self.ent_coef_opt {
            opt.load_state(state, "agent/ent_coef_adam")?;
        }
        self.rng = state.json("agent/noise_rng")?;
        networks::restore_critic_rng(state, &mut self.critics)?;
        self.updates = state.json("agent/updates")?;
        Ok(())
    }

    /// `min(q1, q2)`, the soft value the policy maximises. It counts the entropy bonus of the
    /// steps after `(s, a)` (`- alpha log pi` in the target), which the evaluated returns of the
    /// mean action lack: part of SAC's measured bias is this bonus, not an error.
    fn value_estimates(&mut self, obs: &[f32], actions: &[f32]) -> Option<ValueEstimates> {
        let device = self.actor_vs.device();
        Some(networks::value_estimates(obs, actions, self.act_dim, device, self.config.common.gamma, true, |obs, action| {
            let q = self.critics.online.forward(obs, action, self.critics.pass(PassKind::Evaluation)).q;
            (q.min_dim(0, false).0, Some([q.get(0), q.get(1)]))
        }))
    }
}

algorithm_plugin!(
    "sac",
    SacConfig,
    "SAC (Haarnoja et al. 2018) as Stable-Baselines3's: squashed Gaussian policy, twin critics, learned entropy coefficient",
    critics: 2,
    bounds: [ActorCriticConfig::BOUNDS],
    precisions: ActorCriticConfig::resolve_precisions,
    build: Sac::new,
);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{column, config, values};
    use d2q_framework::config::to_table;
    use tch::Reduction;

    #[test]
    fn soft_target_by_hand() {
        // r = (1, 0.5), d = (0, 1), min q' = (4, 9), log pi' = (-1, 2), alpha = 0.5, gamma = 0.5:
        // y = (1 + 0.5 (4 + 0.5), 0.5) = (3.25, 0.5)
        let y = soft_target(&column(&[1.0, 0.5]), &column(&[0.0, 1.0]), &column(&[4.0, 9.0]), &column(&[-1.0, 2.0]), 0.5, 0.5);
        assert_eq!(values(&y), vec![3.25, 0.5]);
    }

    #[test]
    fn ent_coef_loss_and_its_gradient_by_hand() {
        // log alpha = ln 2, log pi = (-1, 3), H = -2: L = -ln 2 * mean(-3, 1) = ln 2 = 0.693147;
        // dL/dlog alpha = -mean(log pi + H) = 1.
        let log_alpha = Tensor::from_slice(&[2.0f32.ln()]).set_requires_grad(true);
        let log_prob = column(&[-1.0, 3.0]).set_requires_grad(true);
        let loss = ent_coef_loss(&log_alpha, &log_prob, -2.0);
        assert!((loss.double_value(&[]) - 2.0f64.ln()).abs() < 1e-6);
        let grads = Tensor::run_backward(&[&loss], &[&log_alpha, &log_prob], false, true);
        assert!((grads[0].double_value(&[0]) - 1.0).abs() < 1e-6);
        assert!(!grads[1].defined() || grads[1].abs().sum(Kind::Float).double_value(&[]) == 0.0, "log pi is detached");
    }

    #[test]
    fn a_runs_agent_table_gets_sacs_defaults_not_td3s() {
        // The path of `d2q train --algo sac`: the algorithm found by name from `[agent]`.
        let resolved = |keys: &str| d2q_framework::agent::agent_table(&*d2q_framework::agent::parse_agent("sac", &toml::from_str(keys).unwrap()).unwrap());
        let table = resolved("");
        assert_eq!(table["hidden"], toml::Value::Array(vec![256.into(), 256.into()]));
        assert_eq!((table["lr"].as_float(), table["batch_size"].as_integer(), table["exploration_noise"].as_float()), (Some(3e-4), Some(256), Some(0.0)));
        let table = resolved("tau = 0.01\nhidden = [64]");
        assert_eq!((table["lr"].as_float(), table["tau"].as_float(), table["hidden"].as_array().map(Vec::len)), (Some(3e-4), Some(0.01), Some(1)));
        // TD3 keeps its own.
        let td3 = d2q_framework::agent::agent_table(&*d2q_framework::agent::parse_agent("td3", &toml::Table::new()).unwrap());
        assert_eq!((td3["lr"].as_float(), td3["batch_size"].as_integer()), (Some(1e-3), Some(100)));
    }

    #[test]
    fn defaults_are_sb3s_and_ent_coef_reads_as_sb3_writes_it() {
        let c = SacConfig::default();
        assert_eq!((c.common.hidden.clone(), c.common.lr, c.common.batch_size, c.common.buffer_size), (vec![256, 256], 3e-4, 256, 1_000_000));
        assert_eq!((c.common.gamma, c.common.tau, c.common.exploration_noise), (0.99, 0.005, 0.0));
        // The shared keys a config leaves out take SAC's defaults, not TD3's.
        let parsed: SacConfig = config("tau = 0.01");
        assert_eq!((parsed.common.lr, parsed.common.batch_size, parsed.common.tau), (3e-4, 256, 0.01));
        let parsed: SacConfig = config("ent_coef = \"auto_0.1\"\ntarget_entropy = -3");
        assert_eq!((parsed.ent_coef, parsed.target_entropy), (EntCoef::Auto { init: 0.1 }, TargetEntropy::Fixed(-3.0)));
        assert_eq!(to_table(&parsed)["ent_coef"].as_str(), Some("auto_0.1"));
        assert_eq!(to_table(&SacConfig::default())["ent_coef"].as_str(), Some("auto"));
        let fixed: SacConfig = config("ent_coef = 0.2");
        assert_eq!(fixed.ent_coef, EntCoef::Fixed(0.2));
    }

    #[test]
    fn bad_sac_keys_are_one_line_errors_naming_the_key() {
        let parse = |keys: &str| d2q_framework::config::parse_section::<SacConfig>(&toml::from_str(keys).unwrap()).and_then(|c| c.validate().map(|()| c));
        for (keys, key) in [
            ("ent_coef = \"automatic\"", "ent_coef"),
            ("ent_coef = \"auto_x\"", "ent_coef"),
            ("ent_coef = -1", "ent_coef"),
            ("ent_coef = \"auto_0\"", "ent_coef"),
            ("target_entropy = \"high\"", "target_entropy"),
            ("target_entropy = inf", "target_entropy"),
            ("policy_noise = 0.2", "policy_noise"),
        ] {
            let err = parse(keys).unwrap_err();
            assert_eq!(err.path, key, "{keys}: {err}");
            assert!(!err.to_string().contains('\n'), "{err}");
        }
    }

    fn ctx() -> AgentContext {
        AgentContext { obs_dim: 3, act_dim: 2, seed: 7, device: Device::Cpu }
    }

    fn batch(n: i64) -> Batch {
        let r = |shape: [i64; 2]| Tensor::randn(shape, (Kind::Float, Device::Cpu));
        let terminated = Tensor::from_slice(&(0..n).map(|i| f32::from(u8::from(i % 5 == 0))).collect::<Vec<_>>()).view([n, 1]);
        Batch { obs: r([n, 3]), action: r([n, 2]).tanh(), reward: r([n, 1]), next_obs: r([n, 3]), terminated }
    }

    /// One SAC update through plain autograd (torch ops on copies of `agent`'s parameters,
    /// starting from its optimizers' state), with the noise the agent will draw: the reference
    /// the written-out path is checked against. Returns, per store, each variable after the
    /// update with the gradient that moved it.
    fn reference_update(agent: &Sac, batch: &Batch) -> Vec<Vec<(String, Tensor, Option<Tensor>)>> {
        let layers = agent.config.common.hidden.len();
        let copy = |vs: &VarStore| -> Vec<(String, Tensor)> {
            let mut vars: Vec<_> = vs.variables().into_iter().map(|(n, t)| (n, t.detach().copy().set_requires_grad(true))).collect();
            vars.sort_by(|a, b| a.0.cmp(&b.0));
            vars
        };
        let var = |vars: &[(String, Tensor)], name: &str| vars.iter().find(|(n, _)| n == name).map(|(_, t)| t.shallow_clone()).unwrap();
        let actor_forward = |vars: &[(String, Tensor)], obs: &Tensor| {
            let mut h = obs.shallow_clone();
            for i in 0..layers {
                h = h.linear(&var(vars, &format!("hidden.{i}.weight")), Some(&var(vars, &format!("hidden.{i}.bias")))).relu();
            }
            h.linear(&var(vars, "out.weight"), Some(&var(vars, "out.bias")))
        };
        let critics_forward = |vars: &[(String, Tensor)], obs: &Tensor, action: &Tensor| {
            let mut h = Tensor::cat(&[obs, action], 1).unsqueeze(0);
            for i in 0..layers {
                h = (h.matmul(&var(vars, &format!("hidden.{i}.weight"))) + var(vars, &format!("hidden.{i}.bias")).unsqueeze(1)).relu();
            }
            h.matmul(&var(vars, "out.weight")) + var(vars, "out.bias").unsqueeze(1)
        };
        // Adam on the copies, from the agent's moments.
        let adam_step = |vars: &[(String, Tensor)], grads: &[Tensor], like: &Adam| -> Vec<Option<Tensor>> {
            let vs = VarStore::new(Device::Cpu);
            for (name, t) in vars {
                let (path, last) = name.rsplit_once('.').map_or((None, name.as_str()), |(p, l)| (Some(p), l));
                let path = path.into_iter().flat_map(|p| p.split('.')).fold(vs.root(), |path, part| path / part);
                let _ = path.var_copy(last, t);
            }
            let mut opt = Adam::new(&vs, agent.config.common.lr);
            let (m, v, steps) = like.state();
            opt.set_state(m, v, steps).unwrap();
            let held = vs.variables();
            let pairs: Vec<(Tensor, Tensor)> =
                vars.iter().zip(grads).filter(|(_, g)| g.defined()).map(|((n, _), g)| (held[n].shallow_clone(), g.shallow_clone())).collect();
            opt.step(&pairs);
            tch::no_grad(|| {
                for (name, t) in vars {
                    t.detach().copy_(&held[name]);
                }
            });
            grads.iter().map(|g| g.defined().then(|| g.shallow_clone())).collect()
        };

        let (actor, critic, critic_target, ent) = (copy(&agent.actor_vs), copy(&agent.critics.vs), copy(&agent.critics.target_vs), copy(&agent.ent_coef_vs));
        let mut rng = agent.rng.clone();
        let n = batch.obs.size()[0];
        let eps = gaussian_tensor(&mut rng, n, agent.act_dim, 1.0, Device::Cpu);
        let eps_next = gaussian_tensor(&mut rng, n, agent.act_dim, 1.0, Device::Cpu);
        let log_alpha = var(&ent, "log_ent_coef");
        let alpha = log_alpha.exp().double_value(&[0]);
        let grads_of = |loss: &Tensor, vars: &[(String, Tensor)]| {
            let inputs: Vec<&Tensor> = vars.iter().map(|(_, t)| t).collect();
            Tensor::run_backward(&[loss], &inputs, true, true)
        };

        let (action_pi, log_prob) = squashed_sample(&actor_forward(&actor, &batch.obs), &eps);
        let alpha_loss = -(&log_alpha * (log_prob.detach() + agent.target_entropy)).mean(Kind::Float);
        let ent_grads = adam_step(&ent, &grads_of(&alpha_loss, &ent), agent.ent_coef_opt.as_ref().unwrap());

        let y = tch::no_grad(|| {
            let (next_action, next_log_prob) = squashed_sample(&actor_forward(&actor, &batch.next_obs), &eps_next);
            let q_next = critics_forward(&critic_target, &batch.next_obs, &next_action).min_dim(0, false).0;
            &batch.reward + (1.0 - &batch.terminated) * agent.config.common.gamma * (q_next - next_log_prob * alpha)
        });
        let q = critics_forward(&critic, &batch.obs, &batch.action);
        let critic_loss = (q.get(0).mse_loss(&y, Reduction::Mean) + q.get(1).mse_loss(&y, Reduction::Mean)) * 0.5;
        let critic_grads = adam_step(&critic, &grads_of(&critic_loss, &critic), &agent.critics.opt);

        let q_pi = critics_forward(&critic, &batch.obs, &action_pi).min_dim(0, false).0;
        let actor_loss = (&log_prob * alpha - q_pi).mean(Kind::Float);
        let actor_grads = adam_step(&actor, &grads_of(&actor_loss, &actor), &agent.actor_opt);

        let tau = agent.config.common.tau;
        tch::no_grad(|| {
            for ((_, target), (_, online)) in critic_target.iter().zip(&critic) {
                target.detach().copy_(&(online * tau + target * (1.0 - tau)));
            }
        });
        let with = |vars: Vec<(String, Tensor)>, grads: Vec<Option<Tensor>>| vars.into_iter().zip(grads).map(|((n, t), g)| (n, t, g)).collect();
        let target_grads = critic_grads.iter().map(|g| g.as_ref().map(Tensor::shallow_clone)).collect();
        vec![with(actor, actor_grads), with(critic, critic_grads), with(critic_target, target_grads), with(ent, ent_grads)]
    }

    /// Every SAC update of the fast path (written-out actor and critic passes, the critics'
    /// action gradient, the chained policy gradient) equals the plain-autograd update from the
    /// same parameters, optimizer state, batch and noise: every parameter, for 8 updates, within
    /// 1e-6 (float rounding gives 3e-8; an actor gradient 10% off gives 2e-5). An
    /// element whose reference gradient is nearly zero is let off: Adam steps it by rounding.
    #[test]
    fn sac_updates_equal_autograds_update_for_update() {
        tch::manual_seed(3);
        let mut agent = Sac::new(&ctx(), config("hidden = [16, 12]\nlr = 1e-2\ntau = 0.1\nbatch_size = 32")).unwrap();
        let stores = |agent: &Sac| -> Vec<Vec<(String, Tensor)>> {
            agent
                .stores()
                .iter()
                .map(|vs| {
                    let mut vars: Vec<_> = vs.variables().into_iter().map(|(n, t)| (n, t.detach().copy())).collect();
                    vars.sort_by(|a, b| a.0.cmp(&b.0));
                    vars
                })
                .collect()
        };
        let (mut checked, mut overall) = (0usize, 0f64);
        for update in 0..8 {
            let batch = batch(32);
            let expected = reference_update(&agent, &batch);
            let before = stores(&agent);
            agent.update(&batch);
            let after = stores(&agent);
            for (store, (expected, (before, after))) in expected.iter().zip(before.iter().zip(&after)).enumerate() {
                for ((name, want, grad), ((_, old), (_, got))) in expected.iter().zip(before.iter().zip(after)) {
                    let moved = (got - old).abs().max().double_value(&[]);
                    assert!(moved > 0.0 || grad.is_none(), "update {update}: store {store} `{name}` did not move");
                    let mask = match grad {
                        Some(g) => g.abs().gt_tensor(&(g.abs().max() * 1e-3)),
                        None => Tensor::ones_like(want).to_kind(Kind::Bool),
                    };
                    let diff = (got - want).abs().masked_select(&mask);
                    let worst = if diff.numel() == 0 { 0.0 } else { diff.max().double_value(&[]) };
                    assert!(
                        worst <= 1e-6 + 1e-6 * want.abs().max().double_value(&[]),
                        "update {update}: store {store} `{name}` differs from autograd by {worst:e}"
                    );
                    checked += diff.numel();
                    overall = overall.max(worst);
                }
            }
        }
        assert!(checked > 1000, "only {checked} elements compared");
        eprintln!("sac: worst difference from autograd {overall:e} over {checked} elements");
    }

    #[test]
    fn sac_learns_the_ent_coef_toward_the_target_entropy() {
        // With a high target entropy, alpha must rise; with a very low one, fall.
        for (target, rises) in [(5.0, true), (-50.0, false)] {
            tch::manual_seed(0);
            let mut agent = Sac::new(&ctx(), config(&format!("hidden = [8]\nbatch_size = 16\ntarget_entropy = {target}"))).unwrap();
            let start = agent.alpha();
            for _ in 0..20 {
                agent.update(&batch(16));
            }
            assert_eq!(agent.alpha() > start, rises, "target {target}: alpha {start} -> {}", agent.alpha());
        }
    }

    #[test]
    fn a_fixed_ent_coef_stays_fixed_and_act_is_in_bounds() {
        tch::manual_seed(0);
        let mut agent = Sac::new(&ctx(), config("hidden = [8]\nbatch_size = 16\nent_coef = 0.05\nexploration_noise = 0.3")).unwrap();
        for _ in 0..5 {
            let metrics = agent.update(&batch(16));
            assert!(metrics.iter().all(|(name, _)| *name != "ent_coef_loss"));
        }
        assert!((agent.alpha() - 0.05).abs() < 1e-7);
        for mode in [ActMode::Explore, ActMode::Deterministic] {
            let a = agent.act(&[0.1, -0.2, 0.3], mode);
            assert!(a.len() == 2 && a.iter().all(|x| (-1.0..=1.0).contains(x)), "{a:?}");
        }
        assert_eq!(agent.act(&[0.1, -0.2, 0.3], ActMode::Deterministic), agent.act(&[0.1, -0.2, 0.3], ActMode::Deterministic));
    }

    #[test]
    fn checkpoint_and_restore_continue_exactly() {
        tch::manual_seed(1);
        let config: SacConfig = config("hidden = [8]\nbatch_size = 16");
        let mut agent = Sac::new(&ctx(), config.clone()).unwrap();
        let batches: Vec<Batch> = (0..6).map(|_| batch(16)).collect();
        for b in &batches[..3] {
            agent.update(b);
        }
        let mut state = State::new();
        agent.checkpoint(&mut state).unwrap();
        tch::manual_seed(99);
        let mut resumed = Sac::new(&ctx(), config).unwrap();
        resumed.restore(&state).unwrap();
        for b in &batches[3..] {
            assert_eq!(agent.update(b), resumed.update(b));
        }
        assert_eq!(agent.act(&[0.0, 0.5, 1.0], ActMode::Explore), resumed.act(&[0.0, 0.5, 1.0], ActMode::Explore));
    }
}
