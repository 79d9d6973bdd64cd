//! Critics: Q-networks over (observation, action) that also expose their last hidden layer,
//! and the critic plugins that build them from `agent.critic`.
//!
//! A critic plugin is one options struct that implements [`CriticConfig`] under
//! `#[typetag::serde(name = "...")]`, so that serde finds it by the `type` of `agent.critic`
//! (`critic = { type = "layernorm-mlp", eps = 1e-5 }`; a plain `critic = "mlp"` takes every
//! option's default), plus a [`CriticPlugin`] registration for `d2q list` and for messages that
//! name the wrong option ([`crate::api::plugin_config`]).

use std::fmt;
use std::ops::Range;
use std::sync::Mutex;

use rand::Rng;
use rand_pcg::Pcg64;
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use tch::{nn, Device, Tensor};

use crate::api::config_error::ConfigError;
use crate::api::plugin_config::{plugin_kind, Choice, Registration};
use crate::nn::backprop::{Gradients, Tape};
use crate::nn::layers::Precision;

/// What a critic computes for a batch of (observation, action) pairs.
pub struct CriticOutput {
    /// Q values, shape `[batch, 1]`.
    pub q: Tensor,
    /// Activations of the last hidden layer, shape `[batch, features]`. D2Q decorrelates the
    /// twin critics through these (Section 3.2 of the paper).
    pub features: Tensor,
}

impl CriticOutput {
    /// Member `i` of an ensemble's output (`q` `[members, batch, 1]` to `[batch, 1]`).
    pub fn member(&self, i: usize) -> CriticOutput {
        CriticOutput { q: self.q.select(0, i as i64), features: self.features.select(0, i as i64) }
    }
}

/// Which pass of an algorithm a critic is evaluated for. A critic that behaves differently in
/// training (dropout, noise) reads it from [`PassContext::kind`]; most critics ignore it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PassKind {
    /// The online critics at the sampled `(s, a)`: the pass whose loss an update minimises.
    Training,
    /// The target critics at `(s', a')`, for the TD target `y` (and D2Q's `E[q2]` through q2').
    Target,
    /// Critics at the actor's action `(s, pi(s))`, through which the actor's objective is
    /// differentiated.
    Actor,
    /// Outside any update: the value estimates of the estimation-bias measurement and `d2q eval`.
    Evaluation,
}

impl PassKind {
    /// Whether the pass belongs to an update (every kind but [`PassKind::Evaluation`]): where
    /// a DroQ-style critic drops units, as DroQ's reference code does in the online, target and
    /// actor passes alike.
    pub fn in_update(self) -> bool {
        self != PassKind::Evaluation
    }
}

/// What a critic is told about the pass it serves: its [`PassKind`], and the agent's generator
/// for anything random the critic draws.
#[derive(Clone, Copy, Debug)]
pub struct PassContext<'a> {
    /// Which pass this is.
    pub kind: PassKind,
    /// The agent's critic generator: saved in every checkpoint, so a run that resumes draws
    /// what the uninterrupted run draws. Never draw from torch's global generator in a pass.
    pub rng: &'a CriticRng,
}

impl<'a> PassContext<'a> {
    /// A pass of `kind` drawing from `rng`.
    pub fn new(kind: PassKind, rng: &'a CriticRng) -> Self {
        Self { kind, rng }
    }
}

/// The random generator an agent keeps for its critics' passes ([`PassContext::rng`]): a
/// PCG-64 behind a lock (passes take `&self`), serialised into checkpoints by its state. The
/// `mlp` critic never draws from it, so it changes nothing for critics without randomness.
#[derive(Debug)]
pub struct CriticRng(Mutex<Pcg64>);

impl CriticRng {
    /// A generator seeded with `seed`.
    pub fn new(seed: u64) -> Self {
        Self(Mutex::new(rand::SeedableRng::seed_from_u64(seed)))
    }

    /// Runs `draw` on the generator: for draws the helpers below do not cover.
    pub fn draw<T>(&self, draw: impl FnOnce(&mut Pcg64) -> T) -> T {
        draw(&mut self.0.lock().unwrap_or_else(|poisoned| poisoned.into_inner()))
    }

    /// A float32 tensor of `shape` on `device`, uniform in `[0, 1)`.
    pub fn uniform(&self, shape: &[i64], device: Device) -> Tensor {
        let n: i64 = shape.iter().product();
        let values: Vec<f32> = self.draw(|rng| (0..n).map(|_| rng.random::<f32>()).collect());
        Tensor::from_slice(&values).view(shape).to_device(device)
    }

    /// An inverted-dropout mask of `shape` on `device` for dropout probability `rate`: each
    /// element `0` with probability `rate`, else `1 / (1 - rate)` (what `torch.nn.Dropout`
    /// multiplies by, so the expected activation is unchanged). `rate` in `[0, 1)`.
    pub fn dropout_mask(&self, shape: &[i64], rate: f64, device: Device) -> Tensor {
        assert!((0.0..1.0).contains(&rate), "a dropout rate is in [0, 1), got {rate}");
        let keep = (1.0 / (1.0 - rate)) as f32;
        let n: i64 = shape.iter().product();
        let values: Vec<f32> = self.draw(|rng| (0..n).map(|_| if rng.random::<f64>() < rate { 0.0 } else { keep }).collect());
        Tensor::from_slice(&values).view(shape).to_device(device)
    }
}

impl Serialize for CriticRng {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        self.draw(|rng| rng.serialize(serializer))
    }
}

impl<'de> Deserialize<'de> for CriticRng {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        Pcg64::deserialize(deserializer).map(|rng| Self(Mutex::new(rng)))
    }
}

/// A Q-network `Q(s, a)`.
///
/// Implementations hold their parameters in the `nn::Path` they were built on, so the owning
/// agent's `VarStore` saves, loads, optimises and soft-updates them.
pub trait Critic: Send {
    /// Q values and last-hidden-layer features for `obs` `[batch, obs_dim]` and `action`
    /// `[batch, act_dim]`, in the pass `pass` (which one, and the generator to draw from).
    fn forward(&self, obs: &Tensor, action: &Tensor, pass: PassContext<'_>) -> CriticOutput;
}

/// Several critics over the same batch, evaluated together: the twin critics of TD3 and D2Q.
pub trait CriticEnsemble: Send {
    /// Number of critics.
    fn members(&self) -> usize;
    /// Every member's output: `q` `[members, batch, 1]`, `features` `[members, batch, f]`.
    fn forward(&self, obs: &Tensor, action: &Tensor, pass: PassContext<'_>) -> CriticOutput;
    /// Member `i` alone (TD3's actor follows `q1` only), as `[batch, ...]`.
    fn forward_member(&self, i: usize, obs: &Tensor, action: &Tensor, pass: PassContext<'_>) -> CriticOutput;
    /// This ensemble with a hand-written backward pass, if it has one: the algorithms then
    /// train it without autograd (much faster at the paper's sizes). `None` (the default) makes
    /// them differentiate [`CriticEnsemble::forward`] with autograd.
    fn explicit(&self) -> Option<&dyn ExplicitCritic> {
        None
    }
}

/// A critic ensemble that computes its own gradients (see [`crate::nn::backprop`]).
///
/// Outputs are `[members, batch, ...]` over the members asked for.
pub trait ExplicitCritic {
    /// Outputs of members `members` at `(obs, action)`, and what [`ExplicitCritic::backward`]
    /// needs. Runs without autograd.
    fn forward_recorded(&self, members: Range<usize>, obs: &Tensor, action: &Tensor, pass: PassContext<'_>) -> (CriticOutput, Tape);
    /// Given `dL/dq` and (when the loss reads them) `dL/dfeatures` of a recorded pass: the
    /// gradients of every parameter (with `weights`; the pass must cover every member) and of
    /// the action (with `action`, `[batch, act_dim]`, summed over the members).
    fn backward(&self, members: Range<usize>, tape: &Tape, grad_q: &Tensor, grad_features: Option<&Tensor>, weights: bool, action: bool) -> Gradients;
}

/// Critics built one by one under `q1/`, `q2/`, ... and evaluated one after the other: the
/// ensemble of a critic plugin that has no fused one.
pub struct SeparateCritics {
    members: Vec<Box<dyn Critic>>,
}

impl SeparateCritics {
    /// `members` critics of `config` under `path / "q1"`, `path / "q2"`, ...
    pub fn new(config: &dyn CriticConfig, path: &nn::Path, spec: &CriticSpec, members: usize) -> Self {
        Self { members: (1..=members).map(|i| config.build(&(path / format!("q{i}")), spec)).collect() }
    }
}

impl CriticEnsemble for SeparateCritics {
    fn members(&self) -> usize {
        self.members.len()
    }

    fn forward(&self, obs: &Tensor, action: &Tensor, pass: PassContext<'_>) -> CriticOutput {
        let outputs: Vec<CriticOutput> = self.members.iter().map(|c| c.forward(obs, action, pass)).collect();
        let q: Vec<&Tensor> = outputs.iter().map(|o| &o.q).collect();
        let features: Vec<&Tensor> = outputs.iter().map(|o| &o.features).collect();
        CriticOutput { q: Tensor::stack(&q, 0), features: Tensor::stack(&features, 0) }
    }

    fn forward_member(&self, i: usize, obs: &Tensor, action: &Tensor, pass: PassContext<'_>) -> CriticOutput {
        self.members[i].forward(obs, action, pass)
    }
}

/// Builds `members` critics of `config`: its fused ensemble when it has one, else
/// [`SeparateCritics`].
pub fn build_ensemble(config: &dyn CriticConfig, path: &nn::Path, spec: &CriticSpec, members: usize) -> Box<dyn CriticEnsemble> {
    config.build_ensemble(path, spec, members).unwrap_or_else(|| Box::new(SeparateCritics::new(config, path, spec, members)))
}

/// The shape of the critic an algorithm asks for.
#[derive(Clone, Debug)]
pub struct CriticSpec {
    /// Observation dimension.
    pub obs_dim: i64,
    /// Action dimension.
    pub act_dim: i64,
    /// Hidden layer widths (the paper: `[400, 300]`).
    pub hidden: Vec<i64>,
    /// What the hidden layers' products run in (`agent.precision`); output layers stay float32.
    pub precision: Precision,
}

/// A critic plugin: its options, and how it builds critics. What `agent.critic` holds.
///
/// Implement it for a struct of the plugin's options (`#[derive(Clone, Debug, Default,
/// Serialize, Deserialize)]`, `#[serde(deny_unknown_fields, default)]`, a doc comment with the
/// default on every field) under `#[typetag::serde(name = "your-name")]`, and submit
/// `CriticPlugin::of::<YourOptions>()` with `inventory::submit!`.
#[typetag::serde(tag = "type")]
pub trait CriticConfig: dyn_clone::DynClone + fmt::Debug + Send + Sync {
    /// One line shown by `d2q list`.
    fn description(&self) -> &'static str;
    /// Checks what serde cannot (ranges, relations); error paths are option names (`eps`).
    fn validate(&self) -> Result<(), ConfigError> {
        Ok(())
    }
    /// One critic, its layers under `path`.
    fn build(&self, path: &nn::Path, spec: &CriticSpec) -> Box<dyn Critic>;
    /// `members` critics as one fused network under `path`, or `None` (the default) to evaluate
    /// separately built critics one after the other ([`SeparateCritics`]). A fused ensemble
    /// must compute what the separate critics compute, from the same initial weights.
    fn build_ensemble(&self, _path: &nn::Path, _spec: &CriticSpec, _members: usize) -> Option<Box<dyn CriticEnsemble>> {
        None
    }
}

dyn_clone::clone_trait_object!(CriticConfig);

plugin_kind!(CriticConfig, "critic");

/// Registration of a critic plugin, for `d2q list` and for errors that name the wrong option;
/// submit `CriticPlugin::of::<YourOptions>()` with `inventory::submit!`.
pub type CriticPlugin = Registration<dyn CriticConfig>;

/// The value of `agent.critic`: a critic plugin with its options (see [`Choice`]). Its default,
/// `"mlp"`, is implemented beside that plugin ([`crate::plugins::mlp_critic`]).
pub type CriticChoice = Choice<dyn CriticConfig>;

#[cfg(test)]
mod tests {
    use super::*;
    use serde::{Deserialize, Serialize};
    use tch::Kind;

    /// A critic with an option, registered as a user's plugin is.
    #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields, default)]
    struct WideCritic {
        widen: i64,
    }

    impl Default for WideCritic {
        fn default() -> Self {
            Self { widen: 2 }
        }
    }

    #[typetag::serde(name = "test-wide")]
    impl CriticConfig for WideCritic {
        fn description(&self) -> &'static str {
            "test critic"
        }
        fn validate(&self) -> Result<(), ConfigError> {
            crate::api::config_error::ensure(self.widen >= 1, "widen", "must be at least 1")
        }
        fn build(&self, path: &nn::Path, spec: &CriticSpec) -> Box<dyn Critic> {
            Box::new(crate::plugins::mlp_critic::MlpCritic::new(
                path,
                &CriticSpec { hidden: spec.hidden.iter().map(|h| h * self.widen).collect(), ..spec.clone() },
            ))
        }
    }

    inventory::submit! { CriticPlugin::of::<WideCritic>() }

    #[derive(Debug, Deserialize, Serialize)]
    struct Agent {
        critic: CriticChoice,
    }

    fn parse(text: &str) -> Result<CriticChoice, ConfigError> {
        crate::api::config_error::parse_table::<Agent>(&toml::from_str(text).unwrap()).map(|a| a.critic)
    }

    #[test]
    fn a_critic_is_a_name_or_a_table_of_its_type_and_options_and_is_written_back_the_same_way() {
        let mlp = parse("critic = \"mlp\"").unwrap();
        assert_eq!((mlp.name(), &mlp), ("mlp", &CriticChoice::default()));
        assert_eq!(parse("critic = { type = \"mlp\" }").unwrap(), mlp, "the table form of a plugin without options");
        assert_eq!(toml::to_string(&Agent { critic: mlp }).unwrap().trim(), "critic = \"mlp\"", "written back as its name");

        let defaults = parse("critic = \"test-wide\"").unwrap();
        let options = parse("[critic]\nwiden = 3\ntype = \"test-wide\"").unwrap();
        assert_eq!(options.name(), "test-wide");
        assert_ne!(options, defaults);
        let written = toml::to_string(&Agent { critic: options.clone() }).unwrap();
        assert_eq!(written, "[critic]\ntype = \"test-wide\"\nwiden = 3\n", "written with its options");
        assert_eq!(parse(&written).unwrap(), options, "and read back");
        let spec = CriticSpec { obs_dim: 2, act_dim: 1, hidden: vec![4], precision: Precision::F32 };
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let _turn = crate::torch_generator_turn();
        let rng = CriticRng::new(0);
        let zeros = |n| Tensor::zeros([1, n], (Kind::Float, Device::Cpu));
        let out = options.0.build(&vs.root(), &spec).forward(&zeros(2), &zeros(1), PassContext::new(PassKind::Evaluation, &rng));
        assert_eq!(out.features.size(), vec![1, 12], "the option reached the critic");
    }

    #[test]
    fn a_bad_critic_is_one_line_that_says_what_is_wrong() {
        let message = |text: &str| {
            let err = parse(text).unwrap_err();
            assert_eq!(err.path, "critic", "{text}");
            err.message
        };
        let known = crate::api::registry::names::<CriticPlugin>().join(", ");
        assert!(known.contains("mlp") && known.contains("test-wide"), "{known}");
        assert_eq!(message("critic = \"transformer\""), format!("unknown critic `transformer`; known: {known}"));
        assert_eq!(message("critic = { widen = 3 }"), format!("a critic table needs a `type`, one of: {known}"));
        assert_eq!(message("critic = 3"), "expected a critic name or a table of its `type` and options, got integer");
        assert_eq!(message("critic = { type = \"test-wide\", wide = 3 }"), "unknown option `wide`, expected `widen`");
        assert_eq!(message("critic = { type = \"test-wide\", widen = \"x\" }"), "option `widen`: invalid type: string \"x\", expected an integer");
        assert_eq!(message("critic = { type = \"test-wide\", widen = 0 }"), "option `widen` must be at least 1");
        assert_eq!(message("critic = { type = \"mlp\", widen = 3 }"), "unknown option `widen`, this plugin has no options");
    }

    #[test]
    fn the_critic_generator_draws_dropout_masks_and_continues_from_its_saved_state() {
        let rng = CriticRng::new(3);
        let mask = Vec::<f32>::try_from(rng.dropout_mask(&[1000, 10], 0.2, Device::Cpu).flatten(0, -1)).unwrap();
        assert_eq!(mask.len(), 10_000);
        assert!(mask.iter().all(|&m| m == 0.0 || m == 1.25), "dropped, or kept and scaled by 1 / (1 - 0.2)");
        // 10,000 draws of probability 0.2: a standard deviation of 0.004.
        let dropped = mask.iter().filter(|&&m| m == 0.0).count() as f64 / 1e4;
        assert!((dropped - 0.2).abs() < 0.02, "dropped fraction {dropped}");
        assert!(Vec::<f32>::try_from(rng.dropout_mask(&[50], 0.0, Device::Cpu)).unwrap().iter().all(|&m| m == 1.0), "rate 0 keeps all");
        let uniform = Vec::<f32>::try_from(rng.uniform(&[1000], Device::Cpu)).unwrap();
        assert!(uniform.iter().all(|u| (0.0..1.0).contains(u)));
        let mean = uniform.iter().map(|&u| u as f64).sum::<f64>() / 1000.0;
        assert!((mean - 0.5).abs() < 0.05, "mean {mean}");

        // A checkpoint stores the state: the restored generator draws what this one draws next.
        let restored: CriticRng = serde_json::from_str(&serde_json::to_string(&rng).unwrap()).unwrap();
        let (ours, theirs) = (rng.uniform(&[8], Device::Cpu), restored.uniform(&[8], Device::Cpu));
        assert!(ours.equal(&theirs));
        assert!(!ours.equal(&CriticRng::new(3).uniform(&[8], Device::Cpu)), "and not what a fresh one draws first");
    }

    #[test]
    fn the_listing_shows_each_critics_options_with_their_defaults() {
        let listing = crate::api::listing::listing();
        let at = listing.find("  test-wide").expect("listed");
        let next: Vec<&str> = listing[at..].lines().take(2).collect();
        assert!(next[0].ends_with("test critic") && next[1].trim() == "options: widen = 2", "{next:?}");
    }
}
