//! A layer-normalised MLP critic as a d2q plugin, written the way a user would write one in
//! their own crate: implement [`Critic`]; write its options as a struct that implements
//! [`CriticConfig`] under `#[typetag::serde]`; submit a [`CriticPlugin`]; and link the crate
//! into a binary that runs d2q's CLI (`src/main.rs`). A config then selects it by name
//! (`agent.critic = "layernorm-mlp"`) or with options
//! (`agent.critic = { type = "layernorm-mlp", eps = 1e-3 }`).
//!
//! Each hidden layer is `relu(layer_norm(W x + b))`; layer normalisation keeps the critic's
//! features at a fixed scale, a common remedy for value overestimation in off-policy RL.

use d2q_framework::config::{ensure, ConfigError};
use d2q_framework::critic::{Critic, CriticConfig, CriticOutput, CriticPlugin, CriticSpec};
use d2q_framework::layers::{linear, linear_stack, Dense};
use d2q_framework::tch::{nn, Tensor};
use serde::{Deserialize, Serialize};

/// `concat(s, a)` through `relu(layer_norm(linear(.)))` hidden layers to one linear output.
#[derive(Debug)]
pub struct LayerNormCritic {
    hidden: Vec<(Dense, nn::LayerNorm)>,
    out: Dense,
}

impl LayerNormCritic {
    /// Builds the layers under `path`, each layer norm adding `eps` to the variance.
    ///
    /// # Panics
    /// If `spec.hidden` is empty (d2q's configs reject that first).
    pub fn new(path: &nn::Path, spec: &CriticSpec, eps: f64) -> Self {
        let linears = linear_stack(&(path / "hidden"), spec.obs_dim + spec.act_dim, &spec.hidden, spec.precision);
        let norm = nn::LayerNormConfig { eps, ..Default::default() };
        let norms = spec.hidden.iter().enumerate().map(|(i, &h)| nn::layer_norm(path / "norm" / i.to_string(), vec![h], norm));
        let last = *spec.hidden.last().expect("a critic needs at least one hidden layer");
        Self { hidden: linears.into_iter().zip(norms).collect(), out: linear(&(path / "out"), last, 1) }
    }
}

impl Critic for LayerNormCritic {
    fn forward(&self, obs: &Tensor, action: &Tensor) -> CriticOutput {
        let mut x = Tensor::cat(&[obs, action], 1);
        for (layer, norm) in &self.hidden {
            x = x.apply(layer).apply(norm).relu();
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
        Box::new(LayerNormCritic::new(path, spec, self.eps))
    }
}

d2q_framework::inventory::submit! { CriticPlugin::of::<LayerNormMlp>() }

/// Makes sure this crate's registration is linked into a binary (the linker drops crates that
/// nothing references, their `inventory` submissions with them).
pub fn link() {}

#[cfg(test)]
mod tests {
    use super::*;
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
            let out = critic.forward(&Tensor::from_slice(&[3f32]).view([1, 1]), &Tensor::from_slice(&[1f32]).view([1, 1]));
            // h = (3, -1): mean 1, variance 4, so the normalised values are (+-2) / sqrt(4 + eps).
            let expected = 2.0 / (4.0 + eps).sqrt();
            let features = Vec::<f32>::try_from(out.features.view([-1])).unwrap();
            assert!((features[0] as f64 - expected).abs() < 1e-5 && features[1] == 0.0, "eps {eps}: {features:?} against {expected}");
        }
    }
}
