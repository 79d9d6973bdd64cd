//! A layer-normalised MLP critic as a d2q plugin, written the way a user would write one in
//! their own crate: implement [`Critic`], submit a [`CriticPlugin`], and link the crate into a
//! binary that runs d2q's CLI (`src/main.rs`).
//!
//! Each hidden layer is `relu(layer_norm(W x + b))`; layer normalisation keeps the critic's
//! features at a fixed scale, a common remedy for value overestimation in off-policy RL.

use d2q_framework::critic::{Critic, CriticOutput, CriticPlugin, CriticSpec};
use d2q_framework::layers::{linear, linear_stack, Dense};
use d2q_framework::tch::{nn, Tensor};

/// `concat(s, a)` through `relu(layer_norm(linear(.)))` hidden layers to one linear output.
#[derive(Debug)]
pub struct LayerNormCritic {
    hidden: Vec<(Dense, nn::LayerNorm)>,
    out: Dense,
}

impl LayerNormCritic {
    /// Builds the layers under `path`.
    ///
    /// # Panics
    /// If `spec.hidden` is empty (d2q's configs reject that first).
    pub fn new(path: &nn::Path, spec: &CriticSpec) -> Self {
        let linears = linear_stack(&(path / "hidden"), spec.obs_dim + spec.act_dim, &spec.hidden, spec.precision);
        let norms = spec.hidden.iter().enumerate().map(|(i, &h)| nn::layer_norm(path / "norm" / i.to_string(), vec![h], Default::default()));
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

d2q_framework::inventory::submit! {
    CriticPlugin {
        name: "layernorm-mlp",
        description: "MLP with layer normalisation before each ReLU (example plugin crate)",
        build: |path, spec| Box::new(LayerNormCritic::new(path, spec)),
        // No fused version: twin critics are built one by one and run one after the other.
        build_ensemble: None,
    }
}

/// Makes sure this crate's registration is linked into a binary (the linker drops crates that
/// nothing references, their `inventory` submissions with them).
pub fn link() {}
