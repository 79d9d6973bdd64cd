//! Hand-written forward and backward passes of ReLU MLPs: the actors' and the `mlp` critics'.
//!
//! Why: at the paper's sizes (batch 100, 400-300 layers) libtorch's autograd costs about as much
//! as the matrix products themselves (graph nodes, saved tensors, a dispatch per elementwise op,
//! casts around every bfloat16 product). Written out, a layer is one product forward and two
//! backward, plus a mask and a sum. The tests check every gradient against autograd's.
//!
//! Every layer is `z = h w + b` over a leading member dimension (twin critics are two members,
//! an actor is one): `h` `[members, batch, in]`, `w` `[members, in, out]`, `b` `[members, 1, out]`.
//!
//! ```text
//! forward:  z_l = h_{l-1} w_l + b_l;   h_l = relu(z_l) (hidden layers);   y = act(z_L) (output)
//! backward: dz_L = dy * act'(z_L)
//!           dw_l = h_{l-1}^T dz_l;   db_l = sum over the batch of dz_l;   dh_{l-1} = dz_l w_l^T
//!           dz_{l-1} = dh_{l-1} * [h_{l-1} > 0]   (+ the loss's own gradient at the features)
//! ```
//!
//! Layers with [`Precision::Bf16`] take bfloat16 inputs and weights and give bfloat16 outputs
//! (products accumulate in float32); the output layer stays float32, and so do every parameter,
//! every gradient handed to the optimizer, the outputs and the features.

use std::ops::Range;

use tch::{Kind, Tensor};

use crate::layers::{Dense, EnsembleDense, Precision};

/// The activation after the output layer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutputActivation {
    /// `y = z` (critics).
    Linear,
    /// `y = tanh(z)` (actors: actions in `[-1, 1]`).
    Tanh,
}

/// One layer's parameters as the passes use them: views of the stored tensors, so optimizer
/// steps, soft updates and loads (all in place) are seen without rebuilding.
#[derive(Debug)]
struct Layer {
    /// `[members, in, out]`, the product's right operand.
    weight: Tensor,
    /// `[members, 1, out]`.
    bias: Tensor,
    /// The stored weight and bias, whose shapes the gradients take.
    stored: (Tensor, Tensor),
    /// The stored weight is `[out, in]` (a [`Dense`] layer) rather than `[members, in, out]`:
    /// its gradient is `dz^T h`, which comes out in that layout.
    transposed: bool,
    /// The kind the product runs in.
    kind: Kind,
    /// The stored members this layer's pass covers.
    members: Range<usize>,
}

impl Layer {
    fn kind(precision: Precision) -> Kind {
        match precision {
            Precision::F32 => Kind::Float,
            Precision::Bf16 => Kind::BFloat16,
        }
    }

    fn dense(layer: &Dense) -> Self {
        let out = layer.bs.size()[0];
        Self {
            weight: layer.ws.transpose(0, 1).unsqueeze(0),
            bias: layer.bs.view([1, 1, out]),
            stored: (layer.ws.shallow_clone(), layer.bs.shallow_clone()),
            transposed: true,
            kind: Self::kind(layer.precision),
            members: 0..1,
        }
    }

    fn ensemble(layer: &EnsembleDense, members: &Range<usize>) -> Self {
        let (start, len) = (members.start as i64, members.len() as i64);
        Self {
            weight: layer.ws.narrow(0, start, len),
            bias: layer.bs.narrow(0, start, len).unsqueeze(1),
            stored: (layer.ws.shallow_clone(), layer.bs.shallow_clone()),
            transposed: false,
            kind: Self::kind(layer.precision),
            members: members.clone(),
        }
    }

    /// The weight and bias in the product's kind. A bfloat16 weight is cast from the stored
    /// (contiguous) tensor and then viewed as `[members, in, out]`: casting the transposed view
    /// instead is a strided copy, ten times slower.
    fn operands(&self) -> (Tensor, Tensor) {
        if self.kind == Kind::Float {
            return (self.weight.shallow_clone(), self.bias.shallow_clone());
        }
        let (weight, bias) = (self.stored.0.to_kind(self.kind), self.stored.1.to_kind(self.kind));
        if self.transposed {
            let out = bias.size()[0];
            (weight.transpose(0, 1).unsqueeze(0), bias.view([1, 1, out]))
        } else {
            let (start, len) = (self.members.start as i64, self.members.len() as i64);
            (weight.narrow(0, start, len), bias.narrow(0, start, len).unsqueeze(1))
        }
    }
}

/// A ReLU MLP (hidden layers, then an output layer and its activation) over members
/// `members` of its parameters.
#[derive(Debug)]
pub struct Mlp {
    layers: Vec<Layer>,
    activation: OutputActivation,
    members: Range<usize>,
    /// How many members the stored parameters hold: weight gradients need all of them.
    stored_members: usize,
}

/// What a recorded forward pass keeps for the backward pass.
#[derive(Debug)]
pub struct Tape {
    /// Each layer's input, in the kind its product runs in (the ReLU masks are read from them).
    inputs: Vec<Tensor>,
    /// Each layer's weight in that kind (bfloat16 weights are cast once per pass).
    weights: Vec<Tensor>,
    /// `y`, after the output activation.
    output: Tensor,
}

/// What a forward pass gives.
#[derive(Debug)]
pub struct MlpOutput {
    /// `y`, `[members, batch, out]`, float32.
    pub y: Tensor,
    /// The last hidden layer's activations, `[members, batch, features]`, float32.
    pub features: Tensor,
}

/// What a backward pass gives.
#[derive(Debug, Default)]
pub struct Gradients {
    /// `(parameter, dL/dparameter)` for every stored weight and bias, when asked for.
    pub params: Vec<(Tensor, Tensor)>,
    /// `dL/dx`, `[members, batch, in]` float32, when asked for.
    pub input: Option<Tensor>,
}

impl Mlp {
    /// An MLP over [`Dense`] layers (one member): `hidden`, then `out`.
    pub fn dense(hidden: &[Dense], out: &Dense, activation: OutputActivation) -> Self {
        let layers = hidden.iter().chain([out]).map(Layer::dense).collect();
        Self { layers, activation, members: 0..1, stored_members: 1 }
    }

    /// An MLP over members `members` of [`EnsembleDense`] layers: `hidden`, then `out`.
    pub fn ensemble(hidden: &[EnsembleDense], out: &EnsembleDense, activation: OutputActivation, members: Range<usize>) -> Self {
        let stored_members = out.bs.size()[0] as usize;
        assert!(members.end <= stored_members && !members.is_empty(), "members {members:?} of an ensemble of {stored_members}");
        let layers = hidden.iter().chain([out]).map(|layer| Layer::ensemble(layer, &members)).collect();
        Self { layers, activation, members, stored_members }
    }

    /// Number of members this MLP evaluates.
    pub fn members(&self) -> usize {
        self.members.len()
    }

    /// `y` and the features for `x` `[members, batch, in]` (or `[1, batch, in]`, shared by all
    /// members), float32. With `record`, also what [`Mlp::backward`] needs; run that under
    /// `no_grad`. Without it, the ops are libtorch's and autograd can differentiate them.
    pub fn forward(&self, x: &Tensor, record: bool) -> (MlpOutput, Option<Tape>) {
        let members = self.members() as i64;
        let size = x.size();
        let last = self.layers.len() - 1;
        let mut h = x.shallow_clone();
        let mut tape = Tape { inputs: Vec::with_capacity(self.layers.len()), weights: Vec::with_capacity(self.layers.len()), output: Tensor::new() };
        for (l, layer) in self.layers.iter().enumerate() {
            let mut input = h.to_kind(layer.kind);
            if l == 0 && size[0] != members {
                input = input.expand([members, size[1], size[2]], false);
            }
            let (weight, bias) = layer.operands();
            let mut z = bias.baddbmm(&input, &weight, 1, 1);
            if l < last {
                let _ = z.relu_();
            }
            if record {
                tape.inputs.push(input);
                tape.weights.push(weight);
            } else {
                tape.inputs.push(if l == last { input } else { Tensor::new() });
            }
            h = z;
        }
        let y = match self.activation {
            OutputActivation::Linear => h,
            OutputActivation::Tanh => h.tanh(),
        };
        // The output layer is float32, so its input is the float32 features.
        let features = tape.inputs.last().expect("an output layer").to_kind(Kind::Float);
        if !record {
            return (MlpOutput { y, features }, None);
        }
        tape.output = y.shallow_clone();
        (MlpOutput { y, features }, Some(tape))
    }

    /// `dL/dparameters` (with `weights`; needs every stored member) and `dL/dx` (with
    /// `input`), given `dy = dL/dy` and, when the loss also reads the features, `dfeatures`.
    pub fn backward(&self, tape: &Tape, dy: &Tensor, dfeatures: Option<&Tensor>, weights: bool, input: bool) -> Gradients {
        assert!(!weights || self.members.len() == self.stored_members, "weight gradients need every member of the ensemble");
        let mut dz = match self.activation {
            OutputActivation::Linear => dy.shallow_clone(),
            OutputActivation::Tanh => dy * (1.0 - tape.output.square()),
        };
        let mut grads = Gradients::default();
        for (l, layer) in self.layers.iter().enumerate().rev() {
            let h = &tape.inputs[l];
            if weights {
                let dw = if layer.transposed { dz.transpose(1, 2).bmm(h) } else { h.transpose(1, 2).bmm(&dz) };
                let db = dz.sum_dim_intlist(1, false, Kind::Float);
                let (w, b) = &layer.stored;
                grads.params.push((w.shallow_clone(), dw.to_kind(Kind::Float).view(w.size().as_slice())));
                grads.params.push((b.shallow_clone(), db.view(b.size().as_slice())));
            }
            if l == 0 && !input {
                break;
            }
            let mut dh = dz.bmm(&tape.weights[l].transpose(1, 2));
            if l == 0 {
                grads.input = Some(dh.to_kind(Kind::Float));
                break;
            }
            if l == self.layers.len() - 1 {
                if let Some(df) = dfeatures {
                    dh = dh + df;
                }
            }
            let below = &self.layers[l - 1];
            // tch's receiver is the ReLU's output, the argument the incoming gradient.
            dz = h.threshold_backward(&dh, 0.0).to_kind(below.kind);
        }
        grads
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layers::{linear_stack, pytorch_init, EnsembleDense};
    use tch::nn::{Module, VarStore};
    use tch::Device;

    fn close(ours: &Tensor, autograd: &Tensor, tolerance: f64, what: &str) {
        assert_eq!(ours.size(), autograd.size(), "{what}: shape");
        let scale = autograd.abs().max().double_value(&[]).max(1e-6);
        let worst = (ours - autograd).abs().max().double_value(&[]) / scale;
        assert!(worst < tolerance, "{what}: relative difference {worst}");
        assert!(autograd.abs().sum(Kind::Float).double_value(&[]) > 0.0, "{what} is not all zero");
    }

    /// A loss that weighs outputs and features unevenly, so every gradient term matters.
    fn loss(y: &Tensor, features: &Tensor) -> Tensor {
        (y - 0.3).square().sum(Kind::Float) * 0.7 + (features * features.sin()).mean(Kind::Float)
    }

    /// Gradients of `loss` by hand and by autograd (through the same ops) agree within `tolerance`.
    fn check(mlp: &Mlp, params: &[Tensor], x: &Tensor, tolerance: f64) {
        let x_leaf = x.detach().set_requires_grad(true);
        let (out, _) = mlp.forward(&x_leaf, false);
        let mut wanted: Vec<Tensor> = params.iter().map(Tensor::shallow_clone).collect();
        wanted.push(x_leaf.shallow_clone());
        let autograd = Tensor::run_backward(&[loss(&out.y, &out.features)], &wanted, false, false);

        let (y, features, tape) = tch::no_grad(|| {
            let (out, tape) = mlp.forward(x, true);
            (out.y, out.features, tape.expect("a recorded pass"))
        });
        let (y_leaf, f_leaf) = (y.set_requires_grad(true), features.set_requires_grad(true));
        let heads = Tensor::run_backward(&[loss(&y_leaf, &f_leaf)], &[&y_leaf, &f_leaf], false, false);
        let ours = tch::no_grad(|| mlp.backward(&tape, &heads[0], Some(&heads[1]), true, true));
        for (param, want) in params.iter().zip(&autograd) {
            let got = ours.params.iter().find(|(p, _)| p.data_ptr() == param.data_ptr()).expect("a gradient for every parameter");
            close(&got.1, want, tolerance, &format!("parameter {:?}", param.size()));
        }
        let input = ours.input.unwrap();
        let input = if x.size()[0] == 1 && mlp.members() > 1 { input.sum_dim_intlist(0, true, Kind::Float) } else { input };
        close(&input, autograd.last().unwrap(), tolerance, "input");
    }

    #[test]
    fn dense_tanh_mlp_gradients_equal_autograds() {
        tch::manual_seed(3);
        let vs = VarStore::new(Device::Cpu);
        let hidden = linear_stack(&(vs.root() / "h"), 5, &[16, 12], Precision::F32);
        let out = crate::layers::linear(&(vs.root() / "o"), 12, 3);
        let mlp = Mlp::dense(&hidden, &out, OutputActivation::Tanh);
        let x = Tensor::randn([1, 20, 5], (Kind::Float, Device::Cpu));
        // The pass equals the layers applied one by one.
        let mut reference = x.squeeze_dim(0);
        for layer in &hidden {
            reference = layer.forward(&reference).relu();
        }
        let reference = out.forward(&reference).tanh();
        let y = tch::no_grad(|| mlp.forward(&x, false).0.y);
        assert!(y.squeeze_dim(0).allclose(&reference, 1e-5, 1e-6, false));
        let params: Vec<Tensor> = hidden.iter().chain([&out]).flat_map(|l| [l.ws.shallow_clone(), l.bs.shallow_clone()]).collect();
        check(&mlp, &params, &x, 1e-5);
    }

    /// Twin critics' shapes: 6 inputs, hidden 16 and 10 in `precision`, one float32 output.
    fn ensemble(vs: &VarStore, precision: Precision) -> (Mlp, Vec<Tensor>) {
        let layer = |name: &str, i: i64, o: i64, precision| {
            let members: Vec<(Tensor, Tensor)> = (0..2).map(|_| pytorch_init(i, o, Device::Cpu)).collect();
            EnsembleDense::from_members(&(vs.root() / name), &members, precision)
        };
        let hidden = vec![layer("h0", 6, 16, precision), layer("h1", 16, 10, precision)];
        let out = layer("o", 10, 1, Precision::F32);
        let params = hidden.iter().chain([&out]).flat_map(|l| [l.ws.shallow_clone(), l.bs.shallow_clone()]).collect();
        (Mlp::ensemble(&hidden, &out, OutputActivation::Linear, 0..2), params)
    }

    #[test]
    fn ensemble_mlp_gradients_equal_autograds_with_shared_and_own_inputs() {
        tch::manual_seed(4);
        let vs = VarStore::new(Device::Cpu);
        let (mlp, params) = ensemble(&vs, Precision::F32);
        check(&mlp, &params, &Tensor::randn([1, 30, 6], (Kind::Float, Device::Cpu)), 1e-5);
        check(&mlp, &params, &Tensor::randn([2, 30, 6], (Kind::Float, Device::Cpu)), 1e-5);
    }

    #[test]
    fn bf16_gradients_equal_autograds_up_to_bfloat16_rounding() {
        tch::manual_seed(5);
        let vs = VarStore::new(Device::Cpu);
        let (mlp, params) = ensemble(&vs, Precision::Bf16);
        check(&mlp, &params, &Tensor::randn([1, 30, 6], (Kind::Float, Device::Cpu)), 3e-2);
    }
}
