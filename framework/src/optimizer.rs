//! Adam (Kingma & Ba 2015) as PyTorch's `torch.optim.Adam` computes it, over parameters packed
//! into one contiguous buffer.
//!
//! ```text
//! m <- beta1 m + (1 - beta1) g            v <- beta2 v + (1 - beta2) g^2
//! theta <- theta - lr / (1 - beta1^t) * m / (sqrt(v) / sqrt(1 - beta2^t) + eps)
//! ```
//!
//! Why not tch's `nn::Adam`: it runs about eight small operations per parameter tensor and fills
//! every `.grad`; here the variables of a `VarStore` are re-pointed into one flat buffer, the
//! gradient of the loss is taken with respect to exactly these parameters (so an actor's loss
//! computes no critic weight gradients), and one step is a handful of operations on the flat
//! buffers. The state (moments and step count) is plain tensors, so it can be saved and restored.

use tch::nn::VarStore;
use tch::{Kind, Tensor};

/// Adam over every trainable variable of a [`VarStore`].
#[derive(Debug)]
pub struct Adam {
    /// The variables, sorted by name; their data live in `flat`.
    params: Vec<Tensor>,
    flat: Tensor,
    exp_avg: Tensor,
    exp_avg_sq: Tensor,
    steps: u64,
    lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
}

impl Adam {
    /// Adam with PyTorch's defaults (betas 0.9, 0.999; eps 1e-8) and learning rate `lr`.
    ///
    /// Re-points the store's trainable variables into one buffer (their values are kept), so
    /// build the optimizer after the networks and before anything copies the variables.
    pub fn new(vs: &VarStore, lr: f64) -> Self {
        let mut named: Vec<(String, Tensor)> = vs.variables().into_iter().filter(|(_, t)| t.requires_grad()).collect();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        let total: i64 = named.iter().map(|(_, t)| t.numel() as i64).sum();
        let options = (Kind::Float, vs.device());
        let flat = Tensor::zeros([total], options);
        let mut offset = 0;
        let params = tch::no_grad(|| {
            named
                .into_iter()
                .map(|(_, mut t)| {
                    let n = t.numel() as i64;
                    let slot = flat.narrow(0, offset, n).view(t.size().as_slice());
                    slot.shallow_clone().copy_(&t);
                    t.set_data(&slot);
                    offset += n;
                    t
                })
                .collect()
        });
        Self { params, exp_avg: Tensor::zeros([total], options), exp_avg_sq: Tensor::zeros([total], options), flat, steps: 0, lr, beta1: 0.9, beta2: 0.999, eps: 1e-8 }
    }

    /// One Adam step on `loss`, differentiated with respect to this optimizer's parameters only.
    /// A parameter the loss does not depend on gets a zero gradient.
    pub fn minimize(&mut self, loss: &Tensor) {
        let grads = Tensor::run_backward(&[loss], &self.params, false, false);
        let grads: Vec<Tensor> = grads.iter().zip(&self.params).map(|(g, p)| if g.defined() { g.view([-1]) } else { p.zeros_like().view([-1]) }).collect();
        let grad = Tensor::cat(&grads, 0);
        self.steps += 1;
        let t = self.steps as f64;
        let bias_correction1 = 1.0 - self.beta1.powf(t);
        let bias_correction2 = 1.0 - self.beta2.powf(t);
        tch::no_grad(|| {
            let _ = self.exp_avg.lerp_(&grad, 1.0 - self.beta1);
            let _ = self.exp_avg_sq.g_mul_scalar_(self.beta2).addcmul_(&grad, &grad.g_mul_scalar(1.0 - self.beta2));
            let mut denom = self.exp_avg_sq.sqrt().g_div_scalar_(bias_correction2.sqrt()).g_add_scalar_(self.eps);
            let _ = self.flat.addcdiv_(&self.exp_avg, &denom.g_mul_scalar_(-bias_correction1 / self.lr));
        });
    }

    /// Steps taken.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// The state to save: first and second moments (flat, in the parameters' name order) and the
    /// step count.
    pub fn state(&self) -> (&Tensor, &Tensor, u64) {
        (&self.exp_avg, &self.exp_avg_sq, self.steps)
    }

    /// Restores a state from [`Adam::state`].
    ///
    /// # Errors
    /// If the moments' sizes differ from this optimizer's parameter count.
    pub fn set_state(&mut self, exp_avg: &Tensor, exp_avg_sq: &Tensor, steps: u64) -> Result<(), String> {
        let n = self.flat.numel();
        if exp_avg.numel() != n || exp_avg_sq.numel() != n {
            return Err(format!("optimizer state holds {} values, the networks have {n} parameters", exp_avg.numel()));
        }
        tch::no_grad(|| {
            self.exp_avg.copy_(exp_avg);
            self.exp_avg_sq.copy_(exp_avg_sq);
        });
        self.steps = steps;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::nn::{self, Module, OptimizerConfig};
    use tch::Device;

    /// A tiny regression problem, optimised by this Adam and by libtorch's (PyTorch's C++) Adam
    /// from the same start: the parameters agree after every step.
    #[test]
    fn matches_libtorchs_adam_step_for_step() {
        let build = |seed: i64| {
            tch::manual_seed(seed);
            let vs = VarStore::new(Device::Cpu);
            let l1 = nn::linear(vs.root() / "l1", 3, 8, Default::default());
            let l2 = nn::linear(vs.root() / "l2", 8, 1, Default::default());
            (vs, l1, l2)
        };
        let (ours_vs, o1, o2) = build(0);
        let (ref_vs, r1, r2) = build(0);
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
    fn only_the_optimizers_parameters_are_differentiated_and_state_round_trips() {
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
        let (m, v) = (m.copy(), v.copy());
        let mut other = Adam::new(&vs_a, 0.1);
        other.set_state(&m, &v, steps).unwrap();
        assert_eq!(other.steps(), 1);
        assert!(other.set_state(&Tensor::zeros([3], (Kind::Float, Device::Cpu)), &v, 1).is_err());
    }
}
