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
//! Two implementations compute the same passes:
//! - on the CPU, products called directly in MKL ([`crate::nn::mkl`]) and Rust loops for bias, ReLU
//!   and masks: what training runs, and what acting and target networks run;
//! - in libtorch ops (on a GPU; and wherever autograd must track the pass, as in tests and for
//!   callers that differentiate [`Mlp::forward`] themselves).
//!
//! Layers with [`Precision::Bf16`] multiply bfloat16 inputs and weights with float32
//! accumulation (on the CPU the results stay float32; libtorch's ops round them to bfloat16).
//! The output layer stays float32, and so do every parameter, every gradient handed to the
//! optimizer, the outputs and the features.

use std::ops::Range;

use tch::{Kind, Tensor};

use crate::nn::layers::{Dense, EnsembleDense, Precision};
use crate::nn::mkl::{self, Gemm};

/// The activation after the output layer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutputActivation {
    /// `y = z` (critics).
    Linear,
    /// `y = tanh(z)` (actors: actions in `[-1, 1]`).
    Tanh,
}

/// One layer's parameters as the passes use them: the stored tensors themselves, so optimizer
/// steps, soft updates and loads (all in place) are seen without rebuilding.
#[derive(Debug)]
struct Layer {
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
        Self { stored: (layer.ws.shallow_clone(), layer.bs.shallow_clone()), transposed: true, kind: Self::kind(layer.precision), members: 0..1 }
    }

    fn ensemble(layer: &EnsembleDense, members: &Range<usize>) -> Self {
        Self { stored: (layer.ws.shallow_clone(), layer.bs.shallow_clone()), transposed: false, kind: Self::kind(layer.precision), members: members.clone() }
    }

    /// `(in, out)`.
    fn dims(&self) -> (usize, usize) {
        let size = self.stored.0.size();
        let (inputs, outputs) = if self.transposed { (size[1], size[0]) } else { (size[1], size[2]) };
        (inputs as usize, outputs as usize)
    }

    /// The weight as `[members, in, out]` and the bias as `[members, 1, out]`, in `kind`. The
    /// stored (contiguous) tensors are cast first and viewed after: casting a transposed view
    /// instead is a strided copy, ten times slower. In float32 these are views, no copies.
    fn operands(&self, kind: Kind) -> (Tensor, Tensor) {
        let (weight, bias) = (self.stored.0.to_kind(kind), self.stored.1.to_kind(kind));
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
pub struct Tape(Saved);

#[derive(Debug)]
enum Saved {
    /// From the pass in libtorch ops.
    Ops(OpsTape),
    /// From the pass on the CPU in MKL products and Rust loops.
    Cpu(CpuTape),
}

#[derive(Debug)]
struct OpsTape {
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
        self.pass(x, record, false)
    }

    /// `y` for `x` as [`Mlp::forward`] gives it, but with every product in float32: for one
    /// observation (acting) the casts to bfloat16 cost far more than the products save.
    pub fn forward_float32(&self, x: &Tensor) -> Tensor {
        self.pass(x, false, true).0.y
    }

    fn pass(&self, x: &Tensor, record: bool, float32: bool) -> (MlpOutput, Option<Tape>) {
        // Without autograd (a recorded pass, acting, or frozen target networks), the CPU pass.
        let untracked = record || float32 || (!x.requires_grad() && self.layers.iter().all(|l| !l.stored.0.requires_grad()));
        if untracked && self.on_cpu() && x.device() == tch::Device::Cpu {
            let (out, tape) = self.cpu_pass(&x.to_kind(Kind::Float).contiguous(), record, float32);
            return (out, tape.map(|t| Tape(Saved::Cpu(t))));
        }
        let (out, tape) = self.ops_pass(x, record, float32);
        (out, tape.map(|t| Tape(Saved::Ops(t))))
    }

    /// Whether every parameter is a contiguous float32 CPU tensor (the CPU pass reads them in
    /// place).
    fn on_cpu(&self) -> bool {
        self.layers.iter().all(|l| mkl::f32_slice(&l.stored.0).is_some() && mkl::f32_slice(&l.stored.1).is_some())
    }

    fn ops_pass(&self, x: &Tensor, record: bool, float32: bool) -> (MlpOutput, Option<OpsTape>) {
        let members = self.members() as i64;
        let size = x.size();
        let last = self.layers.len() - 1;
        let mut h = x.shallow_clone();
        let mut tape = OpsTape { inputs: Vec::with_capacity(self.layers.len()), weights: Vec::with_capacity(self.layers.len()), output: Tensor::new() };
        for (l, layer) in self.layers.iter().enumerate() {
            let kind = if float32 { Kind::Float } else { layer.kind };
            let mut input = h.to_kind(kind);
            if l == 0 && size[0] != members {
                input = input.expand([members, size[1], size[2]], false);
            }
            let (weight, bias) = layer.operands(kind);
            let mut z = add_product(&bias, &input, &weight);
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
        match &tape.0 {
            Saved::Ops(tape) => self.ops_backward(tape, dy, dfeatures, weights, input),
            Saved::Cpu(tape) => {
                let dy = dy.to_kind(Kind::Float).contiguous();
                let dfeatures = dfeatures.map(|df| df.to_kind(Kind::Float).contiguous());
                self.cpu_backward(tape, &dy, dfeatures.as_ref(), weights, input)
            }
        }
    }

    fn ops_backward(&self, tape: &OpsTape, dy: &Tensor, dfeatures: Option<&Tensor>, weights: bool, input: bool) -> Gradients {
        let mut dz = match self.activation {
            OutputActivation::Linear => dy.shallow_clone(),
            OutputActivation::Tanh => dy * (1.0 - tape.output.square()),
        };
        let mut grads = Gradients::default();
        for (l, layer) in self.layers.iter().enumerate().rev() {
            let h = &tape.inputs[l];
            if weights {
                let dw = if layer.transposed { product(&dz.transpose(1, 2), h) } else { product(&h.transpose(1, 2), &dz) };
                let db = dz.sum_dim_intlist(1, false, Kind::Float);
                let (w, b) = &layer.stored;
                grads.params.push((w.shallow_clone(), dw.to_kind(Kind::Float).view(w.size().as_slice())));
                grads.params.push((b.shallow_clone(), db.view(b.size().as_slice())));
            }
            if l == 0 && !input {
                break;
            }
            let mut dh = product(&dz, &tape.weights[l].transpose(1, 2));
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

/// What the CPU pass keeps, `[members, batch, width]` row-major. The float32 activations are
/// the tensors the pass returns (features, `y`) and the caller's input itself, not copies.
#[derive(Debug)]
struct CpuTape {
    batch: usize,
    /// Each layer's input, contiguous float32 (the first layer's may be one member shared by all).
    inputs: Vec<Tensor>,
    /// The same in bfloat16, for bfloat16 layers (else empty).
    inputs_bf16: Vec<Vec<u16>>,
    /// Each bfloat16 layer's weights (the members passed) in bfloat16 (else empty).
    weights_bf16: Vec<Vec<u16>>,
    /// `y`, after the output activation.
    output: Tensor,
}

/// The elements of a tensor the CPU pass made or checked (contiguous float32 on the CPU).
fn slice(t: &Tensor) -> &[f32] {
    mkl::f32_slice(t).expect("a contiguous float32 CPU tensor")
}

/// One layer of the CPU pass: sizes and the parameters read in place.
struct CpuLayer<'a> {
    inputs: usize,
    outputs: usize,
    /// Every stored member's weight, float32.
    weight: &'a [f32],
    /// Every stored member's bias, float32.
    bias: &'a [f32],
    transposed: bool,
    bf16: bool,
}

impl CpuLayer<'_> {
    fn weight_len(&self) -> usize {
        self.inputs * self.outputs
    }

    /// The float32 weights of members `members`, back to back.
    fn weights(&self, members: &Range<usize>) -> &[f32] {
        &self.weight[members.start * self.weight_len()..members.end * self.weight_len()]
    }

    /// `h w` of one member: `h` `[batch, in]`, its weight stored `[in, out]` or (transposed)
    /// `[out, in]`.
    fn forward_product(&self, batch: usize) -> Gemm {
        Gemm { transpose_a: false, transpose_b: self.transposed, m: batch, n: self.outputs, k: self.inputs, beta: 0.0 }
    }

    /// `dz w^T`, `[batch, in]`.
    fn input_product(&self, batch: usize) -> Gemm {
        Gemm { transpose_a: false, transpose_b: !self.transposed, m: batch, n: self.inputs, k: self.outputs, beta: 0.0 }
    }

    /// `h^T dz` (`[in, out]`) or, for a transposed weight, `dz^T h` (`[out, in]`).
    fn weight_product(&self, batch: usize) -> Gemm {
        let (m, n) = if self.transposed { (self.outputs, self.inputs) } else { (self.inputs, self.outputs) };
        Gemm { transpose_a: true, transpose_b: false, m, n, k: batch, beta: 0.0 }
    }
}

/// Rows `member` of a `[members, rows, width]` buffer; a one-member buffer is shared.
fn member<T>(buffer: &[T], member: usize, rows: usize, width: usize) -> &[T] {
    let len = rows * width;
    if buffer.len() == len {
        buffer
    } else {
        &buffer[member * len..(member + 1) * len]
    }
}

impl Mlp {
    fn cpu_layers(&self, float32: bool) -> Vec<CpuLayer<'_>> {
        self.layers
            .iter()
            .map(|layer| {
                let (inputs, outputs) = layer.dims();
                CpuLayer {
                    inputs,
                    outputs,
                    weight: mkl::f32_slice(&layer.stored.0).expect("checked by on_cpu"),
                    bias: mkl::f32_slice(&layer.stored.1).expect("checked by on_cpu"),
                    transposed: layer.transposed,
                    bf16: layer.kind == Kind::BFloat16 && !float32,
                }
            })
            .collect()
    }

    /// [`Mlp::forward`] on the CPU: MKL products, bias and ReLU in one Rust loop, nothing
    /// allocated but the activations. Its loops are compiled for AVX-512 too (16 lanes; the
    /// default target has 4) and that version runs where the CPU has it.
    fn cpu_pass(&self, x: &Tensor, record: bool, float32: bool) -> (MlpOutput, Option<CpuTape>) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx512bw") {
            // SAFETY: the CPU has the features the function is compiled for.
            #[allow(unsafe_code)]
            return unsafe { self.cpu_pass_avx512(x, record, float32) };
        }
        self.cpu_pass_loops(x, record, float32)
    }

    #[cfg(target_arch = "x86_64")]
    #[allow(unsafe_code)]
    #[target_feature(enable = "avx512f,avx512bw")]
    unsafe fn cpu_pass_avx512(&self, x: &Tensor, record: bool, float32: bool) -> (MlpOutput, Option<CpuTape>) {
        self.cpu_pass_loops(x, record, float32)
    }

    #[inline(always)]
    fn cpu_pass_loops(&self, x: &Tensor, record: bool, float32: bool) -> (MlpOutput, Option<CpuTape>) {
        let (members, first) = (self.members(), self.members.start);
        let size = x.size();
        let batch = size[1] as usize;
        let layers = self.cpu_layers(float32);
        let last = layers.len() - 1;
        let mut tape = CpuTape { batch, inputs: Vec::new(), inputs_bf16: Vec::new(), weights_bf16: Vec::new(), output: Tensor::new() };
        // Each layer's output is written straight into a new tensor: the features and `y` the
        // pass returns need no copy.
        let mut h = x.shallow_clone();
        for (l, layer) in layers.iter().enumerate() {
            let weights = layer.weights(&self.members);
            let (h_bf16, w_bf16) = if layer.bf16 { (mkl::bf16_vec(slice(&h)), mkl::bf16_vec(weights)) } else { (Vec::new(), Vec::new()) };
            let product = layer.forward_product(batch);
            let mut z = mkl::FreshTensor::new(&[members as i64, batch as i64, layer.outputs as i64]);
            let out = z.elements();
            if layer.bf16 {
                product.many_into(members, |m| (member(&h_bf16, m, batch, layer.inputs), member(&w_bf16, m, layer.inputs, layer.outputs)), out);
            } else {
                let h = slice(&h);
                product.many_into(members, |m| (member(h, m, batch, layer.inputs), member(weights, m, layer.inputs, layer.outputs)), out);
            }
            for m in 0..members {
                let out = &mut out[m * batch * layer.outputs..(m + 1) * batch * layer.outputs];
                let bias = &layer.bias[(first + m) * layer.outputs..(first + m + 1) * layer.outputs];
                for row in out.chunks_exact_mut(layer.outputs) {
                    for (v, b) in row.iter_mut().zip(bias) {
                        *v += b;
                        if l < last {
                            *v = v.max(0.0);
                        }
                    }
                }
            }
            if l == last && self.activation == OutputActivation::Tanh {
                out.iter_mut().for_each(|v| *v = v.tanh());
            }
            let z = z.into_tensor();
            if record || l == last {
                tape.inputs.push(h);
                tape.inputs_bf16.push(h_bf16);
                tape.weights_bf16.push(w_bf16);
            }
            h = z;
        }
        let features = tape.inputs.last().expect("an output layer");
        let feature_width = layers[last].inputs as i64;
        let output = MlpOutput {
            y: h.shallow_clone(),
            features: features.view([features.numel() as i64 / (batch as i64 * feature_width), batch as i64, feature_width]),
        };
        tape.output = h;
        (output, record.then_some(tape))
    }

    /// [`Mlp::backward`] of a [`Mlp::cpu_pass`] (with AVX-512 loops where the CPU has it).
    fn cpu_backward(&self, tape: &CpuTape, dy: &Tensor, dfeatures: Option<&Tensor>, weights: bool, input: bool) -> Gradients {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx512bw") {
            // SAFETY: the CPU has the features the function is compiled for.
            #[allow(unsafe_code)]
            return unsafe { self.cpu_backward_avx512(tape, dy, dfeatures, weights, input) };
        }
        self.cpu_backward_loops(tape, dy, dfeatures, weights, input)
    }

    #[cfg(target_arch = "x86_64")]
    #[allow(unsafe_code)]
    #[target_feature(enable = "avx512f,avx512bw")]
    unsafe fn cpu_backward_avx512(&self, tape: &CpuTape, dy: &Tensor, dfeatures: Option<&Tensor>, weights: bool, input: bool) -> Gradients {
        self.cpu_backward_loops(tape, dy, dfeatures, weights, input)
    }

    #[inline(always)]
    fn cpu_backward_loops(&self, tape: &CpuTape, dy: &Tensor, dfeatures: Option<&Tensor>, weights: bool, input: bool) -> Gradients {
        let (members, batch) = (self.members(), tape.batch);
        let layers = self.cpu_layers(false);
        let last = layers.len() - 1;
        let mut dz = mkl::f32_slice(dy).expect("a contiguous float32 gradient").to_vec();
        if self.activation == OutputActivation::Tanh {
            dz.iter_mut().zip(slice(&tape.output)).for_each(|(d, y)| *d *= 1.0 - y * y);
        }
        let mut grads = Gradients::default();
        for (l, layer) in layers.iter().enumerate().rev() {
            let (h, h_bf16, w_bf16) = (slice(&tape.inputs[l]), &tape.inputs_bf16[l], &tape.weights_bf16[l]);
            let dz_bf16 = if layer.bf16 { mkl::bf16_vec(&dz) } else { Vec::new() };
            let rows = |m: usize| m * batch * layer.outputs..(m + 1) * batch * layer.outputs;
            if weights {
                let (w, b) = &self.layers[l].stored;
                let product = layer.weight_product(batch);
                let (first, second) = if layer.transposed { (0, 1) } else { (1, 0) };
                // Member m's weight gradient into the m-th `weight_len` floats of `dw`.
                let dw = mkl::tensor_from(&w.size(), |dw| {
                    if layer.bf16 {
                        let operands = |m| [&dz_bf16[rows(m)], member(h_bf16, m, batch, layer.inputs)];
                        product.many_into(members, |m| (operands(m)[first], operands(m)[second]), dw);
                    } else {
                        let operands = |m| [&dz[rows(m)], member(h, m, batch, layer.inputs)];
                        product.many_into(members, |m| (operands(m)[first], operands(m)[second]), dw);
                    }
                });
                // Not through `tensor_from`'s closure: this loop must be compiled here, for AVX-512.
                let mut db = mkl::FreshTensor::new(&b.size());
                let sums = db.elements();
                sums.fill(0.0);
                for (m, sums) in sums.chunks_exact_mut(layer.outputs).enumerate() {
                    for row in dz[rows(m)].chunks_exact(layer.outputs) {
                        sums.iter_mut().zip(row).for_each(|(d, g)| *d += g);
                    }
                }
                let db = db.into_tensor();
                grads.params.push((w.shallow_clone(), dw));
                grads.params.push((b.shallow_clone(), db));
            }
            if l == 0 && !input {
                break;
            }
            let product = layer.input_product(batch);
            let mut dh = if layer.bf16 {
                product.many(members, |m| (&dz_bf16[rows(m)], member(w_bf16, m, layer.inputs, layer.outputs)))
            } else {
                let weights = layer.weights(&self.members);
                product.many(members, |m| (&dz[rows(m)], member(weights, m, layer.inputs, layer.outputs)))
            };
            if l == 0 {
                let shape = [members as i64, batch as i64, layer.inputs as i64];
                grads.input = Some(Tensor::from_slice(&dh).view(shape));
                break;
            }
            if l == last {
                if let Some(df) = dfeatures {
                    let df = mkl::f32_slice(df).expect("a contiguous float32 gradient");
                    dh.iter_mut().zip(df).for_each(|(d, g)| *d += g);
                }
            }
            // Through the ReLU below: its output is this layer's input.
            // A select rather than a branch, so that the loop vectorises.
            dh.iter_mut().zip(h).for_each(|(d, &h)| *d = if h > 0.0 { *d } else { 0.0 });
            dz = dh;
        }
        grads
    }
}

/// `a b` for `[members, m, k]` by `[members, k, n]`. With one member, a 2-D product: oneDNN's
/// batched bfloat16 product is about twice as slow on a transposed operand, the 2-D one is not.
fn product(a: &Tensor, b: &Tensor) -> Tensor {
    if a.size()[0] == 1 {
        a.squeeze_dim(0).mm(&b.squeeze_dim(0)).unsqueeze(0)
    } else {
        a.bmm(b)
    }
}

/// `bias + a b`, with `bias` `[members, 1, n]` (see [`product`]).
fn add_product(bias: &Tensor, a: &Tensor, b: &Tensor) -> Tensor {
    if a.size()[0] == 1 {
        bias.squeeze_dim(0).addmm(&a.squeeze_dim(0), &b.squeeze_dim(0)).unsqueeze(0)
    } else {
        bias.baddbmm(a, b, 1, 1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::layers::{linear_stack, pytorch_init, EnsembleDense};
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
        // The pass in libtorch ops (what runs on a GPU), recorded and written-out too.
        let ops = tch::no_grad(|| {
            let (_, tape) = mlp.ops_pass(x, true, false);
            mlp.ops_backward(&tape.expect("a recorded pass"), &heads[0], Some(&heads[1]), true, true)
        });
        for (path, ours) in [("CPU", ours), ("libtorch ops", ops)] {
            for (param, want) in params.iter().zip(&autograd) {
                let got = ours.params.iter().find(|(p, _)| p.data_ptr() == param.data_ptr()).expect("a gradient for every parameter");
                close(&got.1, want, tolerance, &format!("{path} pass, parameter {:?}", param.size()));
            }
            let input = ours.input.unwrap();
            let input = if x.size()[0] == 1 && mlp.members() > 1 { input.sum_dim_intlist(0, true, Kind::Float) } else { input };
            close(&input, autograd.last().unwrap(), tolerance, &format!("{path} pass, input"));
        }
    }

    #[test]
    fn dense_tanh_mlp_gradients_equal_autograds() {
        let _turn = crate::torch_generator_turn();
        tch::manual_seed(3);
        let vs = VarStore::new(Device::Cpu);
        let hidden = linear_stack(&(vs.root() / "h"), 5, &[16, 12], Precision::F32);
        let out = crate::nn::layers::linear(&(vs.root() / "o"), 12, 3);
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

    /// Twin critics' layers: 6 inputs, hidden 16 and 10 in `precision`, one float32 output.
    fn ensemble_layers(vs: &VarStore, precision: Precision) -> (Vec<EnsembleDense>, EnsembleDense) {
        let layer = |name: &str, i: i64, o: i64, precision| {
            let members: Vec<(Tensor, Tensor)> = (0..2).map(|_| pytorch_init(i, o, Device::Cpu)).collect();
            EnsembleDense::from_members(&(vs.root() / name), &members, precision)
        };
        (vec![layer("h0", 6, 16, precision), layer("h1", 16, 10, precision)], layer("o", 10, 1, Precision::F32))
    }

    /// The MLP of both [`ensemble_layers`] members, and its parameters.
    fn ensemble(vs: &VarStore, precision: Precision) -> (Mlp, Vec<Tensor>) {
        let (hidden, out) = ensemble_layers(vs, precision);
        let params = hidden.iter().chain([&out]).flat_map(|l| [l.ws.shallow_clone(), l.bs.shallow_clone()]).collect();
        (Mlp::ensemble(&hidden, &out, OutputActivation::Linear, 0..2), params)
    }

    #[test]
    fn ensemble_mlp_gradients_equal_autograds_with_shared_and_own_inputs() {
        let _turn = crate::torch_generator_turn();
        tch::manual_seed(4);
        let vs = VarStore::new(Device::Cpu);
        let (mlp, params) = ensemble(&vs, Precision::F32);
        check(&mlp, &params, &Tensor::randn([1, 30, 6], (Kind::Float, Device::Cpu)), 1e-5);
        check(&mlp, &params, &Tensor::randn([2, 30, 6], (Kind::Float, Device::Cpu)), 1e-5);
    }

    /// One member of twin critics (TD3's actor objective reads q1 alone, D2Q's also q2'): the CPU
    /// pass gives that member's rows of the full pass, and its input gradient is autograd's
    /// through that member's parameters, in both precisions.
    #[test]
    fn one_member_of_an_ensemble_passes_and_differentiates_its_own_parameters() {
        let _turn = crate::torch_generator_turn();
        tch::manual_seed(6);
        for (precision, tolerance) in [(Precision::F32, 1e-5), (Precision::Bf16, 3e-2)] {
            let vs = VarStore::new(Device::Cpu);
            let (hidden, out) = ensemble_layers(&vs, precision);
            let x = Tensor::randn([1, 30, 6], (Kind::Float, Device::Cpu));
            // Recorded passes, so that both run on the CPU (an unrecorded one over trainable
            // parameters runs in libtorch ops, which round bfloat16 products' results).
            let both = tch::no_grad(|| Mlp::ensemble(&hidden, &out, OutputActivation::Linear, 0..2).forward(&x, true).0);
            for member in 0..2 {
                let mlp = Mlp::ensemble(&hidden, &out, OutputActivation::Linear, member..member + 1);
                let (ours, tape) = tch::no_grad(|| mlp.forward(&x, true));
                let what = format!("{precision:?}, member {member}");
                assert!(ours.y.allclose(&both.y.narrow(0, member as i64, 1), 1e-6, 1e-6, false), "{what}: y");
                assert!(ours.features.allclose(&both.features.narrow(0, member as i64, 1), 1e-6, 1e-6, false), "{what}: features");

                let x_leaf = x.detach().set_requires_grad(true);
                let tracked = mlp.forward(&x_leaf, false).0;
                let want = Tensor::run_backward(&[loss(&tracked.y, &tracked.features)], &[&x_leaf], false, false).remove(0);
                let (y_leaf, f_leaf) = (ours.y.set_requires_grad(true), ours.features.set_requires_grad(true));
                let heads = Tensor::run_backward(&[loss(&y_leaf, &f_leaf)], &[&y_leaf, &f_leaf], false, false);
                let grads = tch::no_grad(|| mlp.backward(&tape.expect("a recorded pass"), &heads[0], Some(&heads[1]), false, true));
                close(&grads.input.expect("an input gradient"), &want, tolerance, &format!("{what}: input gradient"));
            }
        }
    }

    #[test]
    fn bf16_gradients_equal_autograds_up_to_bfloat16_rounding() {
        let _turn = crate::torch_generator_turn();
        tch::manual_seed(5);
        let vs = VarStore::new(Device::Cpu);
        let (mlp, params) = ensemble(&vs, Precision::Bf16);
        check(&mlp, &params, &Tensor::randn([1, 30, 6], (Kind::Float, Device::Cpu)), 3e-2);
    }
}
