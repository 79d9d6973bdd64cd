//! Network building blocks shared by actors and critics.

use tch::nn;

/// A linear layer initialised exactly as PyTorch's `nn.Linear` (and so as the TD3 reference
/// code): weights and biases uniform in `±1/sqrt(fan_in)`.
///
/// tch's default linear init uses the ReLU Kaiming gain, whose bound is `sqrt(6/fan_in)`, about
/// 2.4 times wider; matching PyTorch keeps learning curves comparable with the reference.
pub fn linear(path: &nn::Path, in_dim: i64, out_dim: i64) -> nn::Linear {
    let bound = 1.0 / (in_dim as f64).sqrt();
    let init = nn::Init::Uniform { lo: -bound, up: bound };
    nn::linear(path, in_dim, out_dim, nn::LinearConfig { ws_init: init, bs_init: Some(init), bias: true })
}

/// A stack of linear layers `in_dim -> hidden[0] -> ... -> hidden[n-1]`, named `0`, `1`, ...
/// under `path`. The caller applies the activations.
pub fn linear_stack(path: &nn::Path, in_dim: i64, hidden: &[i64]) -> Vec<nn::Linear> {
    let mut layers = Vec::with_capacity(hidden.len());
    let mut width = in_dim;
    for (i, &h) in hidden.iter().enumerate() {
        layers.push(linear(&(path / i.to_string()), width, h));
        width = h;
    }
    layers
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{nn::VarStore, Device};

    #[test]
    fn linear_init_matches_pytorch_bounds() {
        tch::manual_seed(0);
        let vs = VarStore::new(Device::Cpu);
        let layer = linear(&vs.root(), 16, 300);
        let bound = 0.25; // 1/sqrt(16)
        let w_max = layer.ws.abs().max().double_value(&[]);
        let b_max = layer.bs.as_ref().unwrap().abs().max().double_value(&[]);
        assert!(w_max <= bound && w_max > 0.9 * bound, "weights span ±1/sqrt(fan_in), got max |w| = {w_max}");
        assert!(b_max <= bound && b_max > 0.8 * bound, "biases span ±1/sqrt(fan_in), got max |b| = {b_max}");
    }
}
