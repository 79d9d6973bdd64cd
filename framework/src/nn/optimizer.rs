//! Adam (Kingma & Ba 2015) as PyTorch's `torch.optim.Adam` computes it.
//!
//! ```text
//! m <- beta1 m + (1 - beta1) g            v <- beta2 v + (1 - beta2) g^2
//! theta <- theta - lr / (1 - beta1^t) * m / (sqrt(v) / sqrt(1 - beta2^t) + eps)
//! ```
//!
//! Why not tch's `nn::Adam`: the gradient of the loss is taken here with respect to exactly this
//! optimizer's parameters (`torch.autograd.grad`), so an actor's loss computes no critic weight
//! gradients and no `.grad` buffers need zeroing; and the state (moments, step count) is plain
//! tensors that a checkpoint can save and restore. Updates run tensor by tensor, as libtorch's
//! own Adam does: one pass over a flat buffer of all parameters measured slower here (the
//! per-tensor passes stay in cache). On the CPU each tensor's step is one fused pass in Rust
//! (`fused_step`) rather than seven libtorch ops.

use tch::nn::VarStore;
use tch::Tensor;

use crate::api::checkpoint::State;

/// One parameter's Adam step as libtorch ops (seven passes over the tensor): the path for
/// tensors [`fused_step`] does not take (on a GPU).
#[allow(clippy::too_many_arguments)]
fn aten_step(p: &mut Tensor, m: &mut Tensor, v: &mut Tensor, g: &Tensor, beta1: f64, beta2: f64, scale: f64, offset: f64) {
    let _ = m.lerp_(g, 1.0 - beta1); // beta1 m + (1 - beta1) g
    let _ = v.lerp_(&g.square(), 1.0 - beta2); // beta2 v + (1 - beta2) g^2
    let scaled_denom = v.sqrt().g_mul_scalar_(scale).g_add_scalar_(offset);
    let _ = p.addcdiv_(m, &scaled_denom);
}

/// One parameter's Adam step in a single pass over contiguous float32 CPU tensors (what
/// PyTorch's `fused=True` Adam does on a GPU); `false`, with nothing changed, for other
/// tensors. The element-wise ops are the same as [`aten_step`]'s, in float32.
#[allow(clippy::too_many_arguments)]
fn fused_step(p: &Tensor, m: &Tensor, v: &Tensor, g: &Tensor, beta1: f64, beta2: f64, scale: f64, offset: f64) -> bool {
    let (w1, w2, scale, offset) = ((1.0 - beta1) as f32, (1.0 - beta2) as f32, scale as f32, offset as f32);
    with_cpu_slices([p, m, v, g], |[p, m, v, g]| adam_kernel(p, m, v, g, w1, w2, scale, offset))
}

/// The fused step's loop, compiled for AVX-512 when the CPU has it (16 lanes; the default
/// target has 4). A function of its own, so that its slice arguments are known not to alias
/// and the loop is vectorised.
#[allow(clippy::too_many_arguments)]
#[inline(never)]
fn adam_kernel(p: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32], w1: f32, w2: f32, scale: f32, offset: f32) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has the feature the function is compiled for.
        #[allow(unsafe_code)]
        return unsafe { adam_kernel_avx512(p, m, v, g, w1, w2, scale, offset) };
    }
    adam_loop(p, m, v, g, w1, w2, scale, offset);
}

#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments, unsafe_code)]
#[target_feature(enable = "avx512f")]
unsafe fn adam_kernel_avx512(p: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32], w1: f32, w2: f32, scale: f32, offset: f32) {
    adam_loop(p, m, v, g, w1, w2, scale, offset);
}

#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn adam_loop(p: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32], w1: f32, w2: f32, scale: f32, offset: f32) {
    let n = p.len();
    let (m, v, g) = (&mut m[..n], &mut v[..n], &g[..n]);
    for i in 0..n {
        // lerp as libtorch computes it for weights below 0.5: a + w (b - a).
        let m_i = flush_subnormal(m[i] + w1 * (g[i] - m[i]));
        let v_i = flush_subnormal(v[i] + w2 * (g[i] * g[i] - v[i]));
        p[i] += m_i / (v_i.sqrt() * scale + offset);
        (m[i], v[i]) = (m_i, v_i);
    }
}

/// `x`, or 0 when `x` is subnormal. The moments of a parameter whose gradient stays 0 (a dead
/// ReLU unit) decay geometrically into subnormal floats, and arithmetic on those runs about a
/// hundred times slower on x86 CPUs: in a Hopper run, unflushed moments made this loop half of
/// all the time. A subnormal moment is below 1.2e-38, far under `eps`, so the step is unchanged.
#[inline]
fn flush_subnormal(x: f32) -> f32 {
    if x.abs() < f32::MIN_POSITIVE {
        0.0
    } else {
        x
    }
}

/// Runs `f` on the elements of `tensors` as mutable slices, when every one is a contiguous
/// float32 CPU tensor of the same length and no two share memory; otherwise returns `false`
/// without running it.
///
/// This is how the optimizer and the soft update make one pass over their tensors instead of
/// one libtorch op (and one temporary) per arithmetic step. Callers run under `no_grad` on
/// tensors no graph will use again (autograd's version counters do not see these writes).
#[allow(unsafe_code)]
pub(crate) fn with_cpu_slices<const N: usize>(tensors: [&Tensor; N], f: impl FnOnce([&mut [f32]; N])) -> bool {
    let n = tensors[0].numel();
    if tensors.iter().any(|t| t.device() != tch::Device::Cpu || t.kind() != tch::Kind::Float || !t.is_contiguous() || t.numel() != n) {
        return false;
    }
    if n == 0 {
        return true;
    }
    let starts = tensors.map(|t| t.data_ptr() as usize);
    let bytes = n * std::mem::size_of::<f32>();
    for i in 0..N {
        for j in i + 1..N {
            if starts[i] < starts[j] + bytes && starts[j] < starts[i] + bytes {
                return false;
            }
        }
    }
    // SAFETY: each start is the first of `n` initialised, contiguous, aligned f32 elements owned
    // by a tensor borrowed for the whole call (checked above: CPU, float32, contiguous, numel n);
    // the ranges are pairwise disjoint (checked above), so the slices do not alias each other;
    // and the trainer is single-threaded, so no other code reads or writes them while `f` runs.
    let slices = starts.map(|start| unsafe { std::slice::from_raw_parts_mut(start as *mut f32, n) });
    f(slices);
    true
}

/// Adam over every trainable variable of a [`VarStore`].
#[derive(Debug)]
pub struct Adam {
    /// The variables, sorted by name.
    params: Vec<Tensor>,
    exp_avg: Vec<Tensor>,
    exp_avg_sq: Vec<Tensor>,
    steps: u64,
    lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
}

impl Adam {
    /// Adam with PyTorch's defaults (betas 0.9, 0.999; eps 1e-8) and learning rate `lr`.
    pub fn new(vs: &VarStore, lr: f64) -> Self {
        let mut named: Vec<(String, Tensor)> = vs.variables().into_iter().filter(|(_, t)| t.requires_grad()).collect();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        let params: Vec<Tensor> = named.into_iter().map(|(_, t)| t).collect();
        let zeros = |params: &[Tensor]| params.iter().map(Tensor::zeros_like).collect();
        Self { exp_avg: zeros(&params), exp_avg_sq: zeros(&params), params, steps: 0, lr, beta1: 0.9, beta2: 0.999, eps: 1e-8 }
    }

    /// One Adam step on `loss`, differentiated with respect to this optimizer's parameters only.
    /// A parameter the loss does not depend on is left as it is.
    pub fn minimize(&mut self, loss: &Tensor) {
        let grads = Tensor::run_backward(&[loss], &self.params, false, false);
        let pairs: Vec<(Tensor, Tensor)> = self.params.iter().zip(grads).filter(|(_, g)| g.defined()).map(|(p, g)| (p.shallow_clone(), g)).collect();
        self.step(&pairs);
    }

    /// One Adam step with gradients already computed (by a hand-written backward pass):
    /// `(parameter, gradient)` pairs, in any order. A parameter not listed is left as it is.
    ///
    /// # Panics
    /// If a listed parameter is not one of this optimizer's (a programming error).
    pub fn step(&mut self, grads: &[(Tensor, Tensor)]) {
        self.steps += 1;
        let t = self.steps as f64;
        let bias_correction1 = 1.0 - self.beta1.powf(t);
        let bias_correction2_sqrt = (1.0 - self.beta2.powf(t)).sqrt();
        // p += m / (denom k) with denom = sqrt(v) / sqrt(1 - beta2^t) + eps and
        // k = -(1 - beta1^t) / lr, folded into two scalar operations on sqrt(v).
        let k = -bias_correction1 / self.lr;
        let (scale, offset) = (k / bias_correction2_sqrt, self.eps * k);
        tch::no_grad(|| {
            for (param, g) in grads {
                let i = self
                    .params
                    .iter()
                    .position(|p| p.data_ptr() == param.data_ptr())
                    .expect("Adam::step: a gradient for a parameter this optimizer does not hold");
                let (p, m, v) = (&mut self.params[i], &mut self.exp_avg[i], &mut self.exp_avg_sq[i]);
                // A weight used transposed gets a transposed gradient: one copy makes it fit the
                // fused pass.
                let g = if g.is_contiguous() { g.shallow_clone() } else { g.contiguous() };
                if !fused_step(p, m, v, &g, self.beta1, self.beta2, scale, offset) {
                    aten_step(p, m, v, &g, self.beta1, self.beta2, scale, offset);
                }
            }
        });
    }

    /// Steps taken.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// The state to save: first and second moments (in the parameters' name order) and the step
    /// count.
    pub fn state(&self) -> (&[Tensor], &[Tensor], u64) {
        (&self.exp_avg, &self.exp_avg_sq, self.steps)
    }

    /// Restores a state from [`Adam::state`].
    ///
    /// # Errors
    /// If the moments' count or shapes differ from this optimizer's parameters.
    pub fn set_state(&mut self, exp_avg: &[Tensor], exp_avg_sq: &[Tensor], steps: u64) -> Result<(), String> {
        let fits = |moments: &[Tensor]| moments.len() == self.params.len() && moments.iter().zip(&self.params).all(|(m, p)| m.size() == p.size());
        if !fits(exp_avg) || !fits(exp_avg_sq) {
            return Err(format!("optimizer state does not fit the networks' {} parameter tensors", self.params.len()));
        }
        tch::no_grad(|| {
            for (mine, theirs) in self.exp_avg.iter_mut().zip(exp_avg).chain(self.exp_avg_sq.iter_mut().zip(exp_avg_sq)) {
                mine.copy_(theirs);
            }
        });
        self.steps = steps;
        Ok(())
    }

    /// Stores the moments under `name` (a tensor section: `exp_avg.<i>`, `exp_avg_sq.<i>`) and
    /// the step count under `name/steps`.
    pub fn save_state(&self, state: &mut State, name: &str) -> anyhow::Result<()> {
        let names: Vec<String> = (0..self.params.len()).flat_map(|i| [format!("exp_avg.{i}"), format!("exp_avg_sq.{i}")]).collect();
        let moments = self.exp_avg.iter().zip(&self.exp_avg_sq).flat_map(|(m, v)| [m, v]);
        state.put_tensors(name, names.iter().map(String::as_str).zip(moments))?;
        state.put_json(format!("{name}/steps"), &self.steps);
        Ok(())
    }

    /// Restores what [`Adam::save_state`] stored under `name`.
    pub fn load_state(&mut self, state: &State, name: &str) -> anyhow::Result<()> {
        let tensors = state.tensors(name)?;
        let exp_avg: Vec<Tensor> = tensors.iter().step_by(2).map(|(_, t)| t.to_device(self.device())).collect();
        let exp_avg_sq: Vec<Tensor> = tensors.iter().skip(1).step_by(2).map(|(_, t)| t.to_device(self.device())).collect();
        let steps = state.json(&format!("{name}/steps"))?;
        self.set_state(&exp_avg, &exp_avg_sq, steps).map_err(|e| anyhow::anyhow!("checkpoint section `{name}`: {e}"))
    }

    fn device(&self) -> tch::Device {
        self.params.first().map_or(tch::Device::Cpu, Tensor::device)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::nn::{self, Module, OptimizerConfig};
    use tch::{Device, Kind};

    /// A tiny regression problem, optimised by this Adam and by libtorch's (PyTorch's C++) Adam
    /// from the same start: the parameters agree after every step.
    #[test]
    fn matches_libtorchs_adam_step_for_step() {
        let _turn = crate::torch_generator_turn();
        let build = |seed: i64| {
            tch::manual_seed(seed);
            let vs = VarStore::new(Device::Cpu);
            let l1 = nn::linear(vs.root() / "l1", 3, 8, Default::default());
            let l2 = nn::linear(vs.root() / "l2", 8, 1, Default::default());
            (vs, l1, l2)
        };
        let (ours_vs, o1, o2) = build(0);
        let (mut ref_vs, r1, r2) = build(1);
        // The same start (copied: other tests draw from torch's global generator meanwhile).
        ref_vs.copy(&ours_vs).unwrap();
        let mut ours = Adam::new(&ours_vs, 1e-2);
        let mut reference = nn::Adam::default().build(&ref_vs, 1e-2).unwrap();
        let x = Tensor::from_slice(&[0.5f32, -1.0, 2.0, 1.5, 0.0, -0.5]).view([2, 3]);
        let y = Tensor::from_slice(&[1.0f32, -2.0]).view([2, 1]);
        for step in 0..20 {
            ours.minimize(&x.apply(&o1).relu().apply(&o2).mse_loss(&y, tch::Reduction::Mean));
            reference.backward_step(&r2.forward(&r1.forward(&x).relu()).mse_loss(&y, tch::Reduction::Mean));
            let theirs = ref_vs.variables();
            for (name, p) in ours_vs.variables() {
                assert!(p.allclose(&theirs[&name], 1e-5, 1e-6, false), "step {step}: {name} differs");
            }
        }
        assert_eq!(ours.steps(), 20);
        assert!(!o1.ws.grad().defined(), ".grad is never filled");
    }

    #[test]
    fn the_fused_cpu_step_equals_libtorch_ops() {
        // Deterministic values without torch's global generator (other tests use it meanwhile).
        let make = || (1..=4).map(|k| (Tensor::arange(2100, (Kind::Float, Device::Cpu)) * (0.37 * k as f64)).sin().view([300, 7])).collect::<Vec<_>>();
        let (fused, ops) = (make(), make());
        let (mut p, mut m, mut v) = (ops[0].copy(), ops[1].copy(), ops[2].square() + 0.01);
        let (fp, fm, fv) = (fused[0].copy(), fused[1].copy(), fused[2].square() + 0.01);
        for _ in 0..3 {
            assert!(fused_step(&fp, &fm, &fv, &fused[3], 0.9, 0.999, -0.2, -1e-9));
            aten_step(&mut p, &mut m, &mut v, &ops[3], 0.9, 0.999, -0.2, -1e-9);
        }
        for (a, b) in [(&fp, &p), (&fm, &m), (&fv, &v)] {
            let worst = ((a - b).abs() / (b.abs() + 1e-6)).max().double_value(&[]);
            assert!(worst < 1e-5, "relative difference {worst}");
        }
        assert!(!fused_step(&fp, &fm, &fv, &fused[3].transpose(0, 1), 0.9, 0.999, -0.2, -1e-9), "a non-contiguous gradient takes the libtorch path");
        assert!(!fused_step(&fp, &fp, &fv, &fused[3], 0.9, 0.999, -0.2, -1e-9), "aliased tensors are refused");
    }

    #[test]
    fn the_moments_of_a_parameter_without_gradient_decay_to_zero_not_to_subnormals() {
        let p = Tensor::from_slice(&[0.5f32]);
        let (m, v) = (Tensor::from_slice(&[1e-36f32]), Tensor::from_slice(&[1e-36f32]));
        let g = Tensor::from_slice(&[0.0f32]);
        for _ in 0..60 {
            assert!(fused_step(&p, &m, &v, &g, 0.9, 0.999, -0.1, -1e-9));
            for x in [m.double_value(&[0]) as f32, v.double_value(&[0]) as f32] {
                assert!(!x.is_subnormal(), "{x:e} is subnormal");
            }
        }
        // 1e-36 * 0.9^60 is below f32::MIN_POSITIVE: the first moment reached 0 exactly.
        assert_eq!(m.double_value(&[0]), 0.0);
        assert!(v.double_value(&[0]) > 0.0, "0.999^60 keeps the second moment normal");
    }

    #[test]
    fn only_the_optimizers_parameters_are_differentiated_and_state_round_trips() {
        let _turn = crate::torch_generator_turn();
        let vs_a = VarStore::new(Device::Cpu);
        let a = vs_a.root().randn("a", &[4], 0.0, 1.0);
        let vs_b = VarStore::new(Device::Cpu);
        let b = vs_b.root().randn("b", &[4], 0.0, 1.0);
        let mut adam = Adam::new(&vs_a, 0.1);
        let (a_before, b_before) = (a.detach().copy(), b.detach().copy());
        adam.minimize(&(&a * &b).sum(Kind::Float));
        assert!(b.allclose(&b_before, 0.0, 0.0, false), "the other store is untouched");
        // The gradient of sum(a * b) in a is b; Adam's first step moves by lr against its sign.
        let expected = &a_before - b_before.sign() * 0.1;
        assert!(a.allclose(&expected, 1e-5, 1e-6, false), "first step: {a:?} vs {expected:?}");
        let (m, v, steps) = adam.state();
        let (m, v): (Vec<Tensor>, Vec<Tensor>) = (m.iter().map(Tensor::copy).collect(), v.iter().map(Tensor::copy).collect());
        let mut other = Adam::new(&vs_a, 0.1);
        other.set_state(&m, &v, steps).unwrap();
        assert_eq!(other.steps(), 1);
        assert!(other.set_state(&[Tensor::zeros([3], (Kind::Float, Device::Cpu))], &v, 1).is_err());
    }
}
