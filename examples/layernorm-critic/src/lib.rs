//! Two critics as d2q plugins, written the way a user would write one in their own crate:
//! implement [`Critic`]; write its options as a struct that implements [`CriticConfig`] under
//! `#[typetag::serde]`; submit a [`CriticPlugin`]; and link the crate into a binary that runs
//! d2q's CLI (`src/main.rs`). A config then selects one by name
//! (`agent.critic = "layernorm-mlp"`) or with options
//! (`agent.critic = { type = "droq-mlp", dropout = 0.01 }`).
//!
//! - `layernorm-mlp`: each hidden layer is `relu(layer_norm(W x + b))`; layer normalisation
//!   keeps the critic's features at a fixed scale, a common remedy for value overestimation.
//! - `droq-mlp`: DroQ's critic (Hiraoka et al., "Dropout Q-Functions for Doubly Efficient
//!   Reinforcement Learning", ICLR 2022): `relu(layer_norm(dropout(W x + b)))`. Units drop in
//!   the passes of an update (online, target and actor's, as DroQ's code and SBX's `DroQ` do)
//!   and never in evaluation; the masks come from the agent's critic generator
//!   ([`PassContext::rng`]), so runs are reproducible and resume exactly.

use d2q_framework::config::{ensure, ConfigError};
use d2q_framework::critic::{Critic, CriticConfig, CriticOutput, CriticPlugin, CriticSpec, PassContext};
use d2q_framework::layers::{linear, linear_stack, Dense};
use d2q_framework::tch::{nn, Tensor};
use serde::{Deserialize, Serialize};

/// `concat(s, a)` through `relu(layer_norm(dropout(linear(.))))` hidden layers to one linear
/// output; with a dropout rate of 0, `relu(layer_norm(linear(.)))`.
#[derive(Debug)]
pub struct LayerNormCritic {
    hidden: Vec<(Dense, nn::LayerNorm)>,
    out: Dense,
    dropout: f64,
}

impl LayerNormCritic {
    /// Builds the layers under `path`, each layer norm adding `eps` to the variance, units
    /// dropped with probability `dropout` in the passes of an update.
    ///
    /// # Panics
    /// If `spec.hidden` is empty (d2q's configs reject that first).
    pub fn new(path: &nn::Path, spec: &CriticSpec, eps: f64, dropout: f64) -> Self {
        let linears = linear_stack(&(path / "hidden"), spec.obs_dim + spec.act_dim, &spec.hidden, spec.precision);
        let norm = nn::LayerNormConfig { eps, ..Default::default() };
        let norms = spec.hidden.iter().enumerate().map(|(i, &h)| nn::layer_norm(path / "norm" / i.to_string(), vec![h], norm));
        let last = linears.last().expect("a critic needs at least one hidden layer").out_features();
        Self { hidden: linears.into_iter().zip(norms).collect(), out: linear(&(path / "out"), last, 1), dropout }
    }
}

impl Critic for LayerNormCritic {
    fn forward(&self, obs: &Tensor, action: &Tensor, pass: PassContext<'_>) -> CriticOutput {
        let drop = self.dropout > 0.0 && pass.kind.in_update();
        let mut x = Tensor::cat(&[obs, action], 1);
        for (layer, norm) in &self.hidden {
            x = x.apply(layer);
            if drop {
                x = &x * pass.rng.dropout_mask(&x.size(), self.dropout, x.device());
            }
            x = x.apply(norm).relu();
        }
        CriticOutput { q: x.apply(&self.out), features: x }
    }
}

/// The plugin's options: `agent.critic = { type = "layernorm-mlp", eps = 1e-5 }`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LayerNormMlp {
    /// Added to the variance in every layer norm, for numerical stability. Default 1e-5
    /// (PyTorch's `nn.LayerNorm`).
    pub eps: f64,
}

impl Default for LayerNormMlp {
    fn default() -> Self {
        Self { eps: 1e-5 }
    }
}

#[typetag::serde(name = "layernorm-mlp")]
impl CriticConfig for LayerNormMlp {
    fn description(&self) -> &'static str {
        "MLP with layer normalisation before each ReLU (example plugin crate)"
    }

    fn validate(&self) -> Result<(), ConfigError> {
        ensure(self.eps > 0.0 && self.eps.is_finite(), "eps", format!("must be a positive number, got {}", self.eps))
    }

    // No fused version (`build_ensemble`): twin critics are built one by one and run one after
    // the other, trained through autograd.
    fn build(&self, path: &nn::Path, spec: &CriticSpec) -> Box<dyn Critic> {
        Box::new(LayerNormCritic::new(path, spec, self.eps, 0.0))
    }
}

d2q_framework::inventory::submit! { CriticPlugin::of::<LayerNormMlp>() }

/// DroQ's critic: `agent.critic = { type = "droq-mlp", dropout = 0.01, eps = 1e-5 }`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DroqMlp {
    /// Probability that a hidden unit is dropped in a pass of an update. Default 0.01 (DroQ's
    /// and SBX's default).
    pub dropout: f64,
    /// Added to the variance in every layer norm. Default 1e-5 (PyTorch's `nn.LayerNorm`).
    pub eps: f64,
}

impl Default for DroqMlp {
    fn default() -> Self {
        Self { dropout: 0.01, eps: 1e-5 }
    }
}

#[typetag::serde(name = "droq-mlp")]
impl CriticConfig for DroqMlp {
    fn description(&self) -> &'static str {
        "DroQ's critic: dropout then layer normalisation before each ReLU, dropout in updates only (example plugin crate)"
    }

    fn validate(&self) -> Result<(), ConfigError> {
        ensure((0.0..1.0).contains(&self.dropout), "dropout", format!("must be at least 0 and below 1, got {}", self.dropout))?;
        ensure(self.eps > 0.0 && self.eps.is_finite(), "eps", format!("must be a positive number, got {}", self.eps))
    }

    fn build(&self, path: &nn::Path, spec: &CriticSpec) -> Box<dyn Critic> {
        Box::new(LayerNormCritic::new(path, spec, self.eps, self.dropout))
    }
}

d2q_framework::inventory::submit! { CriticPlugin::of::<DroqMlp>() }

/// Makes sure this crate's registration is linked into a binary (the linker drops crates that
/// nothing references, their `inventory` submissions with them).
pub fn link() {}

#[cfg(test)]
mod tests {
    use super::*;
    use d2q_framework::critic::{CriticRng, PassKind};
    use d2q_framework::layers::Precision;
    use d2q_framework::tch::{nn::VarStore, Device, Kind};

    /// The option reaches the layer: with the weights set by hand, the features are
    /// `relu((h - mean) / sqrt(var + eps))` of the hidden pre-activations `h`.
    #[test]
    fn eps_is_the_layer_norms_eps() {
        let spec = CriticSpec { obs_dim: 1, act_dim: 1, hidden: vec![2], precision: Precision::F32 };
        for eps in [1e-5, 0.5] {
            let vs = VarStore::new(Device::Cpu);
            let critic = LayerNormMlp { eps }.build(&vs.root(), &spec);
            d2q_framework::tch::no_grad(|| {
                for (name, mut var) in vs.variables() {
                    // hidden.0: h = (x0, -x1); the norm's weight 1 and bias 0 are its defaults.
                    match name.as_str() {
                        "hidden.0.weight" => var.copy_(&Tensor::from_slice(&[1f32, 0.0, 0.0, -1.0]).view([2, 2])),
                        "hidden.0.bias" => var.copy_(&Tensor::zeros([2], (Kind::Float, Device::Cpu))),
                        _ => {}
                    }
                }
            });
            let rng = CriticRng::new(0);
            let pass = PassContext::new(PassKind::Evaluation, &rng);
            let out = critic.forward(&Tensor::from_slice(&[3f32]).view([1, 1]), &Tensor::from_slice(&[1f32]).view([1, 1]), pass);
            // h = (3, -1): mean 1, variance 4, so the normalised values are (+-2) / sqrt(4 + eps).
            let expected = 2.0 / (4.0 + eps).sqrt();
            let features = Vec::<f32>::try_from(out.features.view([-1])).unwrap();
            assert!((features[0] as f64 - expected).abs() < 1e-5 && features[1] == 0.0, "eps {eps}: {features:?} against {expected}");
        }
    }

    /// Dropout acts in the passes of an update only, draws its masks from the pass's generator
    /// (so equal generators give equal passes), and by hand: with every weight 1 and the layer
    /// norm's defaults, the two pre-activations `(x, x)` normalise to 0 unless one is dropped.
    #[test]
    fn droq_drops_units_in_updates_only_and_from_the_agents_generator() {
        let spec = CriticSpec { obs_dim: 3, act_dim: 2, hidden: vec![64, 64], precision: Precision::F32 };
        let vs = VarStore::new(Device::Cpu);
        let critic = DroqMlp { dropout: 0.2, eps: 1e-5 }.build(&vs.root(), &spec);
        let (obs, action) = (Tensor::randn([16, 3], (Kind::Float, Device::Cpu)), Tensor::randn([16, 2], (Kind::Float, Device::Cpu)));
        let q = |kind, rng: &CriticRng| critic.forward(&obs, &action, PassContext::new(kind, rng)).q;
        let rng = CriticRng::new(1);
        let evaluation = q(PassKind::Evaluation, &rng);
        assert!(evaluation.equal(&q(PassKind::Evaluation, &rng)), "no dropout in evaluation: the same values twice");
        for kind in [PassKind::Training, PassKind::Target, PassKind::Actor] {
            let (a, b) = (q(kind, &CriticRng::new(7)), q(kind, &CriticRng::new(7)));
            assert!(a.equal(&b), "{kind:?}: the same generator state gives the same masks");
            assert!(!a.equal(&evaluation) && !a.equal(&q(kind, &rng)), "{kind:?}: units drop, anew at each pass");
        }

        let hand = VarStore::new(Device::Cpu);
        let spec = CriticSpec { obs_dim: 1, act_dim: 1, hidden: vec![2], precision: Precision::F32 };
        let critic = DroqMlp { dropout: 0.5, eps: 1e-5 }.build(&hand.root(), &spec);
        d2q_framework::tch::no_grad(|| {
            for (name, mut var) in hand.variables() {
                match name.as_str() {
                    "hidden.0.weight" => var.copy_(&Tensor::ones([2, 2], (Kind::Float, Device::Cpu))),
                    "hidden.0.bias" => var.copy_(&Tensor::zeros([2], (Kind::Float, Device::Cpu))),
                    _ => {}
                }
            }
        });
        let rng = CriticRng::new(3);
        let features = |kind| {
            let one = Tensor::ones([200, 1], (Kind::Float, Device::Cpu));
            Vec::<f32>::try_from(critic.forward(&one, &one, PassContext::new(kind, &rng)).features.view([-1])).unwrap()
        };
        // h = (2, 2): equal units normalise to (0, 0). Kept units are scaled to 4; one of two
        // dropped gives (4, 0) or (0, 4), normalised to (+-1, -+1) before the ReLU: a 1.
        assert!(features(PassKind::Evaluation).iter().all(|&f| f == 0.0));
        let trained = features(PassKind::Training);
        assert!(trained.iter().all(|&f| f == 0.0 || (f - 1.0).abs() < 1e-4), "{trained:?}");
        // P(exactly one of two dropped) = 0.5: about 100 of the 200 rows have a 1.
        let ones = trained.iter().filter(|&&f| f > 0.5).count();
        assert!((70..=130).contains(&ones), "{ones} of 200 rows with one unit dropped");
    }
}
