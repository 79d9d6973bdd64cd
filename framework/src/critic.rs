//! Critics: Q-networks over (observation, action) that also expose their last hidden layer.

use tch::{nn, Tensor};

use crate::layers::{linear, linear_stack, Dense, Precision};

/// What a critic computes for a batch of (observation, action) pairs.
pub struct CriticOutput {
    /// Q values, shape `[batch, 1]`.
    pub q: Tensor,
    /// Activations of the last hidden layer, shape `[batch, features]`. D2Q decorrelates the
    /// twin critics through these (Section 3.2 of the paper).
    pub features: Tensor,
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

/// Registration of a critic architecture under a name; submit one with `inventory::submit!`.
#[derive(Debug)]
pub struct CriticPlugin {
    /// The name a config uses (`agent.critic = "mlp"`).
    pub name: &'static str,
    /// One line shown by `d2q list`.
    pub description: &'static str,
    /// Builds the critic's layers under `path`.
    pub build: fn(path: &nn::Path, spec: &CriticSpec) -> Box<dyn Critic>,
}

inventory::collect!(CriticPlugin);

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

inventory::submit! {
    CriticPlugin {
        name: "mlp",
        description: "MLP over concat(obs, action) with ReLU hidden layers (the TD3 paper's critic)",
        build: |path, spec| Box::new(MlpCritic::new(path, spec)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{nn::VarStore, Device, Kind};

    #[test]
    fn mlp_critic_shapes_and_features_are_the_last_relu_layer() {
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
}
