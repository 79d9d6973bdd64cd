//! Helpers shared by the algorithms' unit tests.

use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use d2q_framework::Batch;

/// An algorithm's config parsed from `[agent]` keys in TOML (`"tau = 0.5\nhidden = [8]"`),
/// every other key at its default: how the tests set hyperparameters, as a user would. One
/// exception: `precision` is `"f32"` unless the keys set it, so that the numbers the tests
/// compute by hand in float32 hold on machines where the default `"auto"` means bf16.
pub fn config<T: serde::de::DeserializeOwned + serde::Serialize + Default>(keys: &str) -> T {
    let mut table: toml::Table = toml::from_str(keys).expect("TOML keys");
    let has_precision = toml::Table::try_from(T::default()).expect("a config serialises to a table").contains_key("precision");
    if has_precision && !table.contains_key("precision") {
        table.insert("precision".into(), "f32".into());
    }
    d2q_framework::config::parse_section(&table).expect("a valid config")
}

/// A `[n, 1]` float tensor.
pub fn column(values: &[f32]) -> Tensor {
    Tensor::from_slice(values).view([-1, 1])
}

/// Every element of a tensor, flattened.
pub fn values(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.flatten(0, -1)).unwrap()
}

/// A random batch of 4 transitions, none terminal.
pub fn tiny_batch(obs_dim: i64, act_dim: i64) -> Batch {
    let r = |shape: [i64; 2]| Tensor::randn(shape, (Kind::Float, Device::Cpu));
    Batch {
        obs: r([4, obs_dim]),
        action: r([4, act_dim]).tanh(),
        reward: r([4, 1]),
        next_obs: r([4, obs_dim]),
        terminated: Tensor::zeros([4, 1], (Kind::Float, Device::Cpu)),
    }
}

/// Copies of every variable, sorted by name.
pub fn snapshot(vs: &VarStore) -> Vec<(String, Tensor)> {
    let mut vars: Vec<_> = vs.variables().into_iter().map(|(n, t)| (n, t.detach().copy())).collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    vars
}

/// Whether any variable of `vs` differs from its value in `before`.
pub fn changed(before: &[(String, Tensor)], vs: &VarStore) -> bool {
    let now = vs.variables();
    before.iter().any(|(n, t)| !now[n].allclose(t, 0.0, 0.0, false))
}
