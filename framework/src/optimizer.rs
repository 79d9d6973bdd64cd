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
//! per-tensor passes stay in cache).

use tch::nn::VarStore;
use tch::Tensor;

use crate::checkpoint::State;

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
        self.steps += 1;
        let t = self.steps as f64;
        let bias_correction1 = 1.0 - self.beta1.powf(t);
        let bias_correction2_sqrt = (1.0 - self.beta2.powf(t)).sqrt();
        // p += m / (denom k) with denom = sqrt(v) / sqrt(1 - beta2^t) + eps and
        // k = -(1 - beta1^t) / lr, folded into two scalar operations on sqrt(v).
        let k = -bias_correction1 / self.lr;
        tch::no_grad(|| {
            for (((p, m), v), g) in self.params.iter_mut().zip(&mut self.exp_avg).zip(&mut self.exp_avg_sq).zip(&grads) {
                if !g.defined() {
                    continue;
                }
                let _ = m.lerp_(g, 1.0 - self.beta1); // beta1 m + (1 - beta1) g
                let _ = v.lerp_(&g.square(), 1.0 - self.beta2); // beta2 v + (1 - beta2) g^2
                let scaled_denom = v.sqrt().g_mul_scalar_(k / bias_correction2_sqrt).g_add_scalar_(self.eps * k);
                let _ = p.addcdiv_(m, &scaled_denom);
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
        let (m, v): (Vec<Tensor>, Vec<Tensor>) = (m.iter().map(Tensor::copy).collect(), v.iter().map(Tensor::copy).collect());
        let mut other = Adam::new(&vs_a, 0.1);
        other.set_state(&m, &v, steps).unwrap();
        assert_eq!(other.steps(), 1);
        assert!(other.set_state(&[Tensor::zeros([3], (Kind::Float, Device::Cpu))], &v, 1).is_err());
    }
}
