//! Critics: Q-networks over (observation, action) that also expose their last hidden layer,
//! and the critic plugins that build them from `agent.critic`.
//!
//! A critic plugin is one options struct that implements [`CriticConfig`] under
//! `#[typetag::serde(name = "...")]`, so that serde finds it by the `type` of `agent.critic`
//! (`critic = { type = "layernorm-mlp", eps = 1e-5 }`; a plain `critic = "mlp"` takes every
//! option's default), plus a [`CriticPlugin`] registration for `d2q list` and for messages that
//! name the wrong option ([`crate::plugin_config`]).

use std::fmt;
use std::ops::Range;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use tch::{nn, Tensor};

use crate::backprop::{Gradients, Mlp, OutputActivation, Tape};
use crate::config::ConfigError;
use crate::layers::{linear, linear_stack, pytorch_init, Dense, EnsembleDense, Precision};
use crate::plugin_config::{parse_options, Choice, PluginConfig, Registration};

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

/// A Q-network `Q(s, a)`.
///
/// Implementations hold their parameters in the `nn::Path` they were built on, so the owning
/// agent's `VarStore` saves, loads, optimises and soft-updates them.
pub trait Critic: Send {
    /// Q values and last-hidden-layer features for `obs` `[batch, obs_dim]` and `action`
    /// `[batch, act_dim]`.
    fn forward(&self, obs: &Tensor, action: &Tensor) -> CriticOutput;
}

/// Several critics over the same batch, evaluated together: the twin critics of TD3 and D2Q.
pub trait CriticEnsemble: Send {
    /// Number of critics.
    fn members(&self) -> usize;
    /// Every member's output: `q` `[members, batch, 1]`, `features` `[members, batch, f]`.
    fn forward(&self, obs: &Tensor, action: &Tensor) -> CriticOutput;
    /// Member `i` alone (TD3's actor follows `q1` only), as `[batch, ...]`.
    fn forward_member(&self, i: usize, obs: &Tensor, action: &Tensor) -> CriticOutput;
    /// This ensemble with a hand-written backward pass, if it has one: the algorithms then
    /// train it without autograd (much faster at the paper's sizes). `None` (the default) makes
    /// them differentiate [`CriticEnsemble::forward`] with autograd.
    fn explicit(&self) -> Option<&dyn ExplicitCritic> {
        None
    }
}

/// A critic ensemble that computes its own gradients (see [`crate::backprop`]).
///
/// Outputs are `[members, batch, ...]` over the members asked for.
pub trait ExplicitCritic {
    /// Outputs of members `members` at `(obs, action)`, and what [`ExplicitCritic::backward`]
    /// needs. Runs without autograd.
    fn forward_recorded(&self, members: Range<usize>, obs: &Tensor, action: &Tensor) -> (CriticOutput, Tape);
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

    fn forward(&self, obs: &Tensor, action: &Tensor) -> CriticOutput {
        let outputs: Vec<CriticOutput> = self.members.iter().map(|c| c.forward(obs, action)).collect();
        let q: Vec<&Tensor> = outputs.iter().map(|o| &o.q).collect();
        let features: Vec<&Tensor> = outputs.iter().map(|o| &o.features).collect();
        CriticOutput { q: Tensor::stack(&q, 0), features: Tensor::stack(&features, 0) }
    }

    fn forward_member(&self, i: usize, obs: &Tensor, action: &Tensor) -> CriticOutput {
        self.members[i].forward(obs, action)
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

impl PluginConfig for dyn CriticConfig {
    const KIND: &'static str = "critic";
    fn name(&self) -> &'static str {
        self.typetag_name()
    }
    fn description(&self) -> &'static str {
        CriticConfig::description(self)
    }
    fn validate(&self) -> Result<(), ConfigError> {
        CriticConfig::validate(self)
    }
}

/// Registration of a critic plugin, for `d2q list` and for errors that name the wrong option;
/// submit `CriticPlugin::of::<YourOptions>()` with `inventory::submit!`.
pub type CriticPlugin = Registration<dyn CriticConfig>;

impl CriticPlugin {
    /// The registration of the critic plugin whose options are `C`.
    pub const fn of<C: CriticConfig + Default + DeserializeOwned + 'static>() -> Self {
        Self { defaults: || Box::new(C::default()), parse: |options| parse_options(options, |c: C| Box::new(c)) }
    }
}

inventory::collect!(CriticPlugin);

/// The value of `agent.critic`: a critic plugin with its options (see [`Choice`]).
pub type CriticChoice = Choice<dyn CriticConfig>;

impl Default for CriticChoice {
    /// The TD3 paper's critic, `"mlp"`.
    fn default() -> Self {
        Self(Box::new(MlpCriticConfig {}))
    }
}

/// The TD3 paper's critic: `concat(s, a)` through ReLU hidden layers to one linear output.
#[derive(Debug)]
pub struct MlpCritic {
    hidden: Vec<Dense>,
    out: Dense,
}

impl MlpCritic {
    /// Builds the layers under `path` (`hidden/0`, `hidden/1`, ..., `out`).
    pub fn new(path: &nn::Path, spec: &CriticSpec) -> Self {
        let hidden = linear_stack(&(path / "hidden"), spec.obs_dim + spec.act_dim, &spec.hidden, spec.precision);
        let last = *spec.hidden.last().expect("a critic needs at least one hidden layer");
        Self { hidden, out: linear(&(path / "out"), last, 1) }
    }
}

impl Critic for MlpCritic {
    fn forward(&self, obs: &Tensor, action: &Tensor) -> CriticOutput {
        let mut x = Tensor::cat(&[obs, action], 1);
        for layer in &self.hidden {
            x = x.apply(layer).relu();
        }
        CriticOutput { q: x.apply(&self.out), features: x }
    }
}

/// `members` [`MlpCritic`]s fused: every layer is one batched product over a leading member
/// dimension, so twin critics cost one op sequence; forward and backward are written out
/// ([`crate::backprop`]), so training them needs no autograd.
#[derive(Debug)]
pub struct MlpEnsemble {
    /// The passes over every member, and over each member alone.
    all: Mlp,
    each: Vec<Mlp>,
    obs_dim: i64,
}

impl MlpEnsemble {
    /// Builds the layers under `path` (`hidden/0`, ..., `out`, each with a leading member
    /// dimension). The initial weights are drawn member by member in the order `members`
    /// separate [`MlpCritic`]s would draw them, so equal seeds give equal critics either way.
    pub fn new(path: &nn::Path, spec: &CriticSpec, members: usize) -> Self {
        let mut widths = vec![spec.obs_dim + spec.act_dim];
        widths.extend(&spec.hidden);
        widths.push(1);
        let layers = widths.len() - 1;
        let mut drawn: Vec<Vec<(Tensor, Tensor)>> = (0..layers).map(|_| Vec::with_capacity(members)).collect();
        for _ in 0..members {
            for (layer, pair) in widths.windows(2).enumerate() {
                drawn[layer].push(pytorch_init(pair[0], pair[1], path.device()));
            }
        }
        let out_members = drawn.pop().expect("an output layer");
        let hidden: Vec<EnsembleDense> =
            drawn.iter().enumerate().map(|(i, members)| EnsembleDense::from_members(&(path / "hidden" / i.to_string()), members, spec.precision)).collect();
        let out = EnsembleDense::from_members(&(path / "out"), &out_members, Precision::F32);
        let mlp = |members: Range<usize>| Mlp::ensemble(&hidden, &out, OutputActivation::Linear, members);
        let (all, each) = (mlp(0..members), (0..members).map(|i| mlp(i..i + 1)).collect());
        Self { all, each, obs_dim: spec.obs_dim }
    }

    /// The pass over `members`.
    fn mlp(&self, members: &Range<usize>) -> &Mlp {
        if members.len() == self.all.members() {
            &self.all
        } else {
            assert_eq!(members.len(), 1, "an ensemble evaluates all its members or one");
            &self.each[members.start]
        }
    }

    /// `[1, batch, obs + act]`: the input every member shares.
    fn input(obs: &Tensor, action: &Tensor) -> Tensor {
        Tensor::cat(&[obs, action], 1).unsqueeze(0)
    }
}

impl CriticEnsemble for MlpEnsemble {
    fn members(&self) -> usize {
        self.all.members()
    }

    fn forward(&self, obs: &Tensor, action: &Tensor) -> CriticOutput {
        let (out, _) = self.all.forward(&Self::input(obs, action), false);
        CriticOutput { q: out.y, features: out.features }
    }

    fn forward_member(&self, i: usize, obs: &Tensor, action: &Tensor) -> CriticOutput {
        let (out, _) = self.each[i].forward(&Self::input(obs, action), false);
        CriticOutput { q: out.y.squeeze_dim(0), features: out.features.squeeze_dim(0) }
    }

    fn explicit(&self) -> Option<&dyn ExplicitCritic> {
        Some(self)
    }
}

impl ExplicitCritic for MlpEnsemble {
    fn forward_recorded(&self, members: Range<usize>, obs: &Tensor, action: &Tensor) -> (CriticOutput, Tape) {
        let (out, tape) = tch::no_grad(|| self.mlp(&members).forward(&Self::input(obs, action), true));
        (CriticOutput { q: out.y, features: out.features }, tape.expect("a recorded pass"))
    }

    fn backward(&self, members: Range<usize>, tape: &Tape, grad_q: &Tensor, grad_features: Option<&Tensor>, weights: bool, action: bool) -> Gradients {
        tch::no_grad(|| {
            let mut grads = self.mlp(&members).backward(tape, grad_q, grad_features, weights, action);
            grads.input = grads.input.map(|input| {
                let width = input.size()[2];
                input.sum_dim_intlist(0, false, tch::Kind::Float).narrow(1, self.obs_dim, width - self.obs_dim)
            });
            grads
        })
    }
}

/// The `mlp` critic plugin: [`MlpCritic`], twin critics fused as [`MlpEnsemble`]. It has no
/// options of its own: its widths and precision are the agent's (`agent.hidden`,
/// `agent.precision`), shared with the actor.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MlpCriticConfig {}

#[typetag::serde(name = "mlp")]
impl CriticConfig for MlpCriticConfig {
    fn description(&self) -> &'static str {
        "MLP over concat(obs, action) with ReLU hidden layers (the TD3 paper's critic); twin critics fused"
    }

    fn build(&self, path: &nn::Path, spec: &CriticSpec) -> Box<dyn Critic> {
        Box::new(MlpCritic::new(path, spec))
    }

    fn build_ensemble(&self, path: &nn::Path, spec: &CriticSpec, members: usize) -> Option<Box<dyn CriticEnsemble>> {
        Some(Box::new(MlpEnsemble::new(path, spec, members)))
    }
}

inventory::submit! { CriticPlugin::of::<MlpCriticConfig>() }

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{nn::VarStore, Device, Kind};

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
            crate::config::ensure(self.widen >= 1, "widen", "must be at least 1")
        }
        fn build(&self, path: &nn::Path, spec: &CriticSpec) -> Box<dyn Critic> {
            Box::new(MlpCritic::new(path, &CriticSpec { hidden: spec.hidden.iter().map(|h| h * self.widen).collect(), ..spec.clone() }))
        }
    }

    inventory::submit! { CriticPlugin::of::<WideCritic>() }

    #[derive(Debug, Deserialize, Serialize)]
    struct Agent {
        critic: CriticChoice,
    }

    fn parse(text: &str) -> Result<CriticChoice, ConfigError> {
        crate::config::parse_table::<Agent>(&toml::from_str(text).unwrap()).map(|a| a.critic)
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
        let out = options.0.build(&vs.root(), &spec).forward(&Tensor::zeros([1, 2], (Kind::Float, Device::Cpu)), &Tensor::zeros([1, 1], (Kind::Float, Device::Cpu)));
        assert_eq!(out.features.size(), vec![1, 12], "the option reached the critic");
    }

    #[test]
    fn a_bad_critic_is_one_line_that_says_what_is_wrong() {
        let message = |text: &str| {
            let err = parse(text).unwrap_err();
            assert_eq!(err.path, "critic", "{text}");
            err.message
        };
        let known = crate::registry::names::<CriticPlugin>().join(", ");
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
    fn the_listing_shows_each_critics_options_with_their_defaults() {
        let listing = crate::registry::listing();
        let at = listing.find("  test-wide").expect("listed");
        let next: Vec<&str> = listing[at..].lines().take(2).collect();
        assert!(next[0].ends_with("test critic") && next[1].trim() == "options: widen = 2", "{next:?}");
    }

    #[test]
    fn mlp_critic_shapes_and_features_are_the_last_relu_layer() {
        let _turn = crate::torch_generator_turn();
        let vs = VarStore::new(Device::Cpu);
        let spec = CriticSpec { obs_dim: 3, act_dim: 2, hidden: vec![8, 6], precision: Precision::F32 };
        let critic = MlpCritic::new(&vs.root(), &spec);
        let obs = Tensor::randn([5, 3], (Kind::Float, Device::Cpu));
        let act = Tensor::randn([5, 2], (Kind::Float, Device::Cpu));
        let out = critic.forward(&obs, &act);
        assert_eq!(out.q.size(), vec![5, 1]);
        assert_eq!(out.features.size(), vec![5, 6]);
        assert!(out.features.min().double_value(&[]) >= 0.0, "features are post-ReLU");
        // q is the output layer applied to the features.
        let q = out.features.apply(&critic.out);
        assert!(q.allclose(&out.q, 1e-6, 1e-6, false));
    }

    /// Two separate MLP critics and the fused ensemble, built from the same seed, on one batch.
    fn separate_and_fused(precision: Precision) -> (VarStore, SeparateCritics, VarStore, MlpEnsemble, Tensor, Tensor) {
        let spec = CriticSpec { obs_dim: 11, act_dim: 3, hidden: vec![40, 30], precision };
        tch::manual_seed(7);
        let separate_vs = VarStore::new(Device::Cpu);
        let separate = SeparateCritics::new(&MlpCriticConfig {}, &separate_vs.root(), &spec, 2);
        tch::manual_seed(7);
        let fused_vs = VarStore::new(Device::Cpu);
        let fused = MlpEnsemble::new(&fused_vs.root(), &spec, 2);
        let obs = Tensor::randn([64, 11], (Kind::Float, Device::Cpu));
        let act = Tensor::randn([64, 3], (Kind::Float, Device::Cpu)).tanh();
        (separate_vs, separate, fused_vs, fused, obs, act)
    }

    #[test]
    fn the_fused_ensemble_equals_two_separate_critics_in_weights_outputs_and_gradients() {
        let _turn = crate::torch_generator_turn();
        let (separate_vs, separate, fused_vs, fused, obs, act) = separate_and_fused(Precision::F32);
        let theirs = separate_vs.variables();
        let ours = fused_vs.variables();
        assert_eq!(ours.len(), 6);
        for (name, fused_var) in &ours {
            for member in 0..2 {
                let separate_var = &theirs[&format!("q{}.{name}", member + 1)];
                let fused_member = fused_var.get(member as i64);
                // Fused weights are stored transposed, `[in, out]`.
                let fused_member = if name.ends_with("weight") { fused_member.transpose(0, 1) } else { fused_member };
                assert!(fused_member.equal(separate_var), "{name} of member {member}: same initial values");
            }
        }

        let (a, b) = (separate.forward(&obs, &act), fused.forward(&obs, &act));
        assert_eq!(b.q.size(), [2, 64, 1]);
        assert_eq!(b.features.size(), [2, 64, 30]);
        assert!(a.q.allclose(&b.q, 1e-5, 1e-6, false) && a.features.allclose(&b.features, 1e-5, 1e-6, false));
        for member in 0..2 {
            assert!(fused.forward_member(member, &obs, &act).q.allclose(&b.member(member).q, 1e-5, 1e-6, false), "member {member} alone");
        }

        // A loss that weighs the members differently and uses the features (as D2Q's does).
        let loss = |out: &CriticOutput| {
            (out.q.select(0, 0) - 1.0).square().mean(Kind::Float)
                + out.q.select(0, 1).square().mean(Kind::Float) * 3.0
                + (out.features.select(0, 0) * out.features.select(0, 1)).mean(Kind::Float)
        };
        loss(&a).backward();
        loss(&b).backward();
        for (name, fused_var) in &ours {
            for member in 0..2 {
                let separate_grad = theirs[&format!("q{}.{name}", member + 1)].grad();
                let fused_grad = fused_var.grad().get(member as i64);
                let fused_grad = if name.ends_with("weight") { fused_grad.transpose(0, 1) } else { fused_grad };
                assert!(fused_grad.allclose(&separate_grad, 1e-4, 1e-6, false), "gradient of {name}, member {member}");
                assert!(separate_grad.abs().sum(Kind::Float).double_value(&[]) > 0.0, "{name} gets a gradient");
            }
        }
    }

    #[test]
    fn the_fused_ensemble_in_bf16_stays_close_to_float32() {
        let _turn = crate::torch_generator_turn();
        let (_, separate, _, fused, obs, act) = separate_and_fused(Precision::Bf16);
        let exact = separate.forward(&obs, &act).q;
        let (_, _, _, fused_f32, _, _) = separate_and_fused(Precision::F32);
        let reference = fused_f32.forward(&obs, &act).q;
        let approx = fused.forward(&obs, &act).q;
        let scale = reference.abs().max().double_value(&[]);
        let rel = (&approx - &reference).abs().max().double_value(&[]) / scale;
        assert!(rel > 0.0 && rel < 3e-2, "bfloat16 rounding only: {rel}");
        assert!(exact.allclose(&approx, 3e-2 * scale, 3e-2 * scale, false));
    }
}
