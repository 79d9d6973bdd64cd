//! The `mlp` critic plugin: the TD3 paper's critic, `concat(s, a)` through ReLU hidden layers to
//! one linear output, and its twin critics fused into one network with written-out passes.

use std::ops::Range;

use serde::{Deserialize, Serialize};
use tch::{nn, Tensor};

use crate::api::critic::{Critic, CriticChoice, CriticConfig, CriticEnsemble, CriticOutput, CriticPlugin, CriticSpec, ExplicitCritic, PassContext};
use crate::nn::backprop::{Gradients, Mlp, OutputActivation, Tape};
use crate::nn::layers::{linear, linear_stack, pytorch_init, Dense, EnsembleDense, Precision};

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
    fn forward(&self, obs: &Tensor, action: &Tensor, _pass: PassContext<'_>) -> CriticOutput {
        let mut x = Tensor::cat(&[obs, action], 1);
        for layer in &self.hidden {
            x = x.apply(layer).relu();
        }
        CriticOutput { q: x.apply(&self.out), features: x }
    }
}

/// `members` [`MlpCritic`]s fused: every layer is one batched product over a leading member
/// dimension, so twin critics cost one op sequence; forward and backward are written out
/// ([`crate::nn::backprop`]), so training them needs no autograd.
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

    fn forward(&self, obs: &Tensor, action: &Tensor, _pass: PassContext<'_>) -> CriticOutput {
        let (out, _) = self.all.forward(&Self::input(obs, action), false);
        CriticOutput { q: out.y, features: out.features }
    }

    fn forward_member(&self, i: usize, obs: &Tensor, action: &Tensor, _pass: PassContext<'_>) -> CriticOutput {
        let (out, _) = self.each[i].forward(&Self::input(obs, action), false);
        CriticOutput { q: out.y.squeeze_dim(0), features: out.features.squeeze_dim(0) }
    }

    fn explicit(&self) -> Option<&dyn ExplicitCritic> {
        Some(self)
    }
}

impl ExplicitCritic for MlpEnsemble {
    fn forward_recorded(&self, members: Range<usize>, obs: &Tensor, action: &Tensor, _pass: PassContext<'_>) -> (CriticOutput, Tape) {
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

impl Default for CriticChoice {
    /// The TD3 paper's critic, `"mlp"`.
    fn default() -> Self {
        Self(Box::new(MlpCriticConfig {}))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::api::critic::{CriticRng, PassKind, SeparateCritics};
    use tch::{nn::VarStore, Device, Kind};

    #[test]
    fn mlp_critic_shapes_and_features_are_the_last_relu_layer() {
        let _turn = crate::torch_generator_turn();
        let rng = CriticRng::new(0);
        let pass = PassContext::new(PassKind::Training, &rng);
        let vs = VarStore::new(Device::Cpu);
        let spec = CriticSpec { obs_dim: 3, act_dim: 2, hidden: vec![8, 6], precision: Precision::F32 };
        let critic = MlpCritic::new(&vs.root(), &spec);
        let obs = Tensor::randn([5, 3], (Kind::Float, Device::Cpu));
        let act = Tensor::randn([5, 2], (Kind::Float, Device::Cpu));
        let out = critic.forward(&obs, &act, pass);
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
        let rng = CriticRng::new(0);
        let pass = PassContext::new(PassKind::Training, &rng);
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

        let (a, b) = (separate.forward(&obs, &act, pass), fused.forward(&obs, &act, pass));
        assert_eq!(b.q.size(), [2, 64, 1]);
        assert_eq!(b.features.size(), [2, 64, 30]);
        assert!(a.q.allclose(&b.q, 1e-5, 1e-6, false) && a.features.allclose(&b.features, 1e-5, 1e-6, false));
        for member in 0..2 {
            assert!(fused.forward_member(member, &obs, &act, pass).q.allclose(&b.member(member).q, 1e-5, 1e-6, false), "member {member} alone");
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
        let rng = CriticRng::new(0);
        let pass = PassContext::new(PassKind::Training, &rng);
        let (_, separate, _, fused, obs, act) = separate_and_fused(Precision::Bf16);
        let exact = separate.forward(&obs, &act, pass).q;
        let (_, _, _, fused_f32, _, _) = separate_and_fused(Precision::F32);
        let reference = fused_f32.forward(&obs, &act, pass).q;
        let approx = fused.forward(&obs, &act, pass).q;
        let scale = reference.abs().max().double_value(&[]);
        let rel = (&approx - &reference).abs().max().double_value(&[]) / scale;
        assert!(rel > 0.0 && rel < 3e-2, "bfloat16 rounding only: {rel}");
        assert!(exact.allclose(&approx, 3e-2 * scale, 3e-2 * scale, false));
    }
}
