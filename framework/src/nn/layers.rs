//! Network building blocks shared by actors and critics.

use serde::{Deserialize, Serialize};
use tch::{nn, Kind, Tensor};

/// The number format a layer's matrix product runs in.
///
/// Weights, biases, their gradients, the optimizer state and every layer's output stay float32
/// in both cases; only the products of hidden layers change.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Precision {
    /// float32 products (the reference's).
    #[default]
    #[serde(rename = "f32")]
    F32,
    /// bfloat16 products with float32 accumulation: on CPUs with AMX (or AVX-512 BF16) libtorch
    /// multiplies these shapes several times faster (see docs/performance.md).
    #[serde(rename = "bf16")]
    Bf16,
}

/// A precision as configs give it: one of the two, or `"auto"`, which [`PrecisionChoice::resolve`]
/// settles for the machine before a run's config is recorded (a run's `config.toml` names the
/// precision it used, never `"auto"`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum PrecisionChoice {
    /// bfloat16 products on a CPU with bfloat16 instructions (AMX-BF16 or AVX512-BF16), where
    /// they are faster; float32 on other CPUs and on GPUs.
    #[serde(rename = "auto")]
    Auto,
    /// float32 products.
    #[serde(rename = "f32")]
    F32,
    /// bfloat16 products.
    #[serde(rename = "bf16")]
    Bf16,
}

impl From<Precision> for PrecisionChoice {
    fn from(precision: Precision) -> Self {
        match precision {
            Precision::F32 => PrecisionChoice::F32,
            Precision::Bf16 => PrecisionChoice::Bf16,
        }
    }
}

impl PrecisionChoice {
    /// The precision this stands for when networks run on `device`.
    pub fn resolve(self, device: tch::Device) -> Precision {
        match self {
            PrecisionChoice::F32 => Precision::F32,
            PrecisionChoice::Bf16 => Precision::Bf16,
            PrecisionChoice::Auto => auto_precision(device == tch::Device::Cpu && cpu_has_bf16_products()),
        }
    }
}

/// What `"auto"` gives: bf16 where the networks run on a CPU with bfloat16 instructions.
fn auto_precision(cpu_with_bf16: bool) -> Precision {
    if cpu_with_bf16 {
        Precision::Bf16
    } else {
        Precision::F32
    }
}

/// Whether this CPU multiplies bfloat16 matrices in hardware (AMX-BF16 or AVX512-BF16), as the
/// kernel reports it in `/proc/cpuinfo` (which also says the kernel lets programs use AMX); on
/// other systems, what the CPU reports for AVX512-BF16.
pub fn cpu_has_bf16_products() -> bool {
    static DETECTED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *DETECTED.get_or_init(|| match std::fs::read_to_string("/proc/cpuinfo") {
        Ok(cpuinfo) => cpuinfo_has_bf16_products(&cpuinfo),
        Err(_) => {
            #[cfg(target_arch = "x86_64")]
            {
                std::arch::is_x86_feature_detected!("avx512bf16")
            }
            #[cfg(not(target_arch = "x86_64"))]
            {
                false
            }
        }
    })
}

/// Whether the first `flags` line of a `/proc/cpuinfo` text lists `amx_bf16` or `avx512_bf16`.
pub fn cpuinfo_has_bf16_products(cpuinfo: &str) -> bool {
    cpuinfo_field(cpuinfo, "flags").is_some_and(|flags| flags.split_whitespace().any(|flag| flag == "amx_bf16" || flag == "avx512_bf16"))
}

/// The value of the first `key : value` line of a `/proc/cpuinfo` text (the first CPU's), trimmed.
pub fn cpuinfo_field<'a>(cpuinfo: &'a str, key: &str) -> Option<&'a str> {
    cpuinfo.lines().find_map(|line| line.split_once(':').filter(|(k, _)| k.trim() == key).map(|(_, value)| value.trim()))
}

/// A linear layer `y = x W^T + b`, initialised exactly as PyTorch's `nn.Linear` (and so as the
/// TD3 reference code): weights and biases uniform in `±1/sqrt(fan_in)`.
///
/// tch's default linear init uses the ReLU Kaiming gain, whose bound is `sqrt(6/fan_in)`, about
/// 2.4 times wider; matching PyTorch keeps learning curves comparable with the reference.
#[derive(Debug)]
pub struct Dense {
    /// `[out, in]`, float32.
    pub ws: Tensor,
    /// `[out]`, float32.
    pub bs: Tensor,
    /// What the product runs in.
    pub precision: Precision,
}

impl Dense {
    /// Creates `weight` and `bias` under `path`, initialised as PyTorch's `nn.Linear`
    /// ([`pytorch_uniform`] for both).
    pub fn new(path: &nn::Path, in_dim: i64, out_dim: i64, precision: Precision) -> Self {
        let init = pytorch_uniform(in_dim);
        Self::with_init(path, in_dim, out_dim, precision, init, init)
    }

    /// Creates `weight` `[out_dim, in_dim]` and `bias` `[out_dim]` under `path` drawn from your
    /// own initialisers: any of tch's `nn::Init` (`Uniform`, `Randn`, `Const`, `Orthogonal {
    /// gain }`, `Kaiming { .. }`), for example `nn::Init::Orthogonal { gain: 2f64.sqrt() }` and
    /// `nn::Init::Const(0.0)`. They draw from torch's global generator, which the trainer seeds
    /// from the run's seed before the networks are built, so a seed still fixes them.
    pub fn with_init(path: &nn::Path, in_dim: i64, out_dim: i64, precision: Precision, weight: nn::Init, bias: nn::Init) -> Self {
        let ws = path.var("weight", &[out_dim, in_dim], weight);
        let bs = path.var("bias", &[out_dim], bias);
        Self { ws, bs, precision }
    }

    /// Input width: the `in_dim` the layer was built with.
    pub fn in_features(&self) -> i64 {
        self.ws.size()[1]
    }

    /// Output width: the `out_dim` the layer was built with.
    pub fn out_features(&self) -> i64 {
        self.ws.size()[0]
    }
}

/// PyTorch's `nn.Linear` initialiser for a layer with `in_dim` inputs: uniform in
/// `±1/sqrt(in_dim)`, for weights and biases alike.
pub fn pytorch_uniform(in_dim: i64) -> nn::Init {
    let bound = 1.0 / (in_dim as f64).sqrt();
    nn::Init::Uniform { lo: -bound, up: bound }
}

impl nn::Module for Dense {
    fn forward(&self, x: &Tensor) -> Tensor {
        match self.precision {
            Precision::F32 => x.linear(&self.ws, Some(&self.bs)),
            // The casts are differentiable: gradients reach the float32 weights as float32.
            Precision::Bf16 => x.to_kind(Kind::BFloat16).linear(&self.ws.to_kind(Kind::BFloat16), Some(&self.bs.to_kind(Kind::BFloat16))).to_kind(Kind::Float),
        }
    }
}

/// A float32 [`Dense`] layer (output layers keep full precision: Q values and actions).
pub fn linear(path: &nn::Path, in_dim: i64, out_dim: i64) -> Dense {
    Dense::new(path, in_dim, out_dim, Precision::F32)
}

/// A stack of [`Dense`] layers `in_dim -> hidden[0] -> ... -> hidden[n-1]`, named `0`, `1`, ...
/// under `path`, computing in `precision`. The caller applies the activations.
pub fn linear_stack(path: &nn::Path, in_dim: i64, hidden: &[i64], precision: Precision) -> Vec<Dense> {
    let mut layers = Vec::with_capacity(hidden.len());
    let mut width = in_dim;
    for (i, &h) in hidden.iter().enumerate() {
        layers.push(Dense::new(&(path / i.to_string()), width, h, precision));
        width = h;
    }
    layers
}

/// `members` linear layers of the same shape applied together: `y_i = x_i W_i^T + b_i`, one
/// batched matrix product (`baddbmm`) for all of them. Twin critics are an ensemble of two; the
/// same layers could carry several seeds at once.
#[derive(Debug)]
pub struct EnsembleDense {
    /// `[members, in, out]`, float32: each member's [`Dense`] weight transposed, so that the
    /// batched product and its weight gradient need no transposes.
    pub ws: Tensor,
    /// `[members, out]`, float32.
    pub bs: Tensor,
    /// What the product runs in.
    pub precision: Precision,
}

/// One member's initial weight and bias, drawn as [`Dense::new`] draws them.
pub fn pytorch_init(in_dim: i64, out_dim: i64, device: tch::Device) -> (Tensor, Tensor) {
    let bound = 1.0 / (in_dim as f64).sqrt();
    let draw = |shape: &[i64]| Tensor::zeros(shape, (Kind::Float, device)).uniform_(-bound, bound);
    (draw(&[out_dim, in_dim]), draw(&[out_dim]))
}

impl EnsembleDense {
    /// Creates `weight` and `bias` under `path` from each member's initial weight and bias
    /// (see [`pytorch_init`]).
    pub fn from_members(path: &nn::Path, members: &[(Tensor, Tensor)], precision: Precision) -> Self {
        let (ws, bs): (Vec<Tensor>, Vec<&Tensor>) = members.iter().map(|(w, b)| (w.transpose(0, 1), b)).unzip();
        let ws = path.var_copy("weight", &Tensor::stack(&ws, 0));
        let bs = path.var_copy("bias", &Tensor::stack(&bs, 0));
        Self { ws, bs, precision }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{nn::VarStore, Device};

    #[test]
    fn linear_init_matches_pytorch_bounds() {
        let _turn = crate::torch_generator_turn();
        tch::manual_seed(0);
        let vs = VarStore::new(Device::Cpu);
        let layer = linear(&vs.root(), 16, 300);
        let bound = 0.25; // 1/sqrt(16)
        let w_max = layer.ws.abs().max().double_value(&[]);
        let b_max = layer.bs.abs().max().double_value(&[]);
        assert!(w_max <= bound && w_max > 0.9 * bound, "weights span ±1/sqrt(fan_in), got max |w| = {w_max}");
        assert!(b_max <= bound && b_max > 0.8 * bound, "biases span ±1/sqrt(fan_in), got max |b| = {b_max}");
    }

    #[test]
    fn a_layer_reports_its_widths_and_takes_the_initialisers_it_is_given() {
        let _turn = crate::torch_generator_turn();
        let vs = VarStore::new(Device::Cpu);
        let layer = Dense::with_init(&vs.root(), 5, 3, Precision::F32, nn::Init::Const(0.25), nn::Init::Const(-1.0));
        assert_eq!((layer.in_features(), layer.out_features()), (5, 3));
        assert_eq!(layer.ws.size(), [3, 5]);
        let y = nn::Module::forward(&layer, &Tensor::ones([2, 5], (Kind::Float, Device::Cpu)));
        // 5 inputs of 1 times 0.25, minus 1: 0.25 everywhere.
        assert_eq!(Vec::<f32>::try_from(y.flatten(0, -1)).unwrap(), vec![0.25; 6]);
        let orthogonal = Dense::with_init(&vs.root().sub("o"), 4, 4, Precision::F32, nn::Init::Orthogonal { gain: 1.0 }, nn::Init::Const(0.0));
        let gram = orthogonal.ws.matmul(&orthogonal.ws.transpose(0, 1));
        assert!(gram.allclose(&Tensor::eye(4, (Kind::Float, Device::Cpu)), 1e-5, 1e-5, false), "an orthogonal weight: W W^T = I");
        let default = linear(&vs.root().sub("d"), 16, 2);
        assert_eq!((default.in_features(), default.out_features()), (16, 2));
    }

    #[test]
    fn auto_precision_is_bf16_only_on_a_cpu_with_bfloat16_instructions() {
        let epyc = "processor\t: 0\nflags\t\t: fpu sse avx2 avx512f avx512bw\nbugs\t\t: sysret_ss_attrs\n";
        let sapphire_rapids = "processor\t: 0\nflags\t\t: fpu avx512f avx512_bf16 amx_bf16 amx_tile amx_int8\n";
        let cooper_lake = "flags\t\t: fpu avx512f avx512_bf16\n";
        assert!(!cpuinfo_has_bf16_products(epyc));
        assert!(cpuinfo_has_bf16_products(sapphire_rapids) && cpuinfo_has_bf16_products(cooper_lake));
        assert!(!cpuinfo_has_bf16_products("flags\t\t: fpu amx_bf16x\n"), "whole flags only");
        assert!(!cpuinfo_has_bf16_products(""));
        assert_eq!((auto_precision(true), auto_precision(false)), (Precision::Bf16, Precision::F32));
        // A GPU gets float32 whatever the CPU; the fixed choices ignore the machine.
        assert_eq!(PrecisionChoice::Auto.resolve(tch::Device::Cuda(0)), Precision::F32);
        assert_eq!(PrecisionChoice::Bf16.resolve(tch::Device::Cuda(0)), Precision::Bf16);
        assert_eq!(PrecisionChoice::F32.resolve(tch::Device::Cpu), Precision::F32);
        let here = std::fs::read_to_string("/proc/cpuinfo").map(|c| cpuinfo_has_bf16_products(&c)).unwrap_or(false);
        assert_eq!(PrecisionChoice::Auto.resolve(tch::Device::Cpu), auto_precision(here));
        let parsed: std::collections::BTreeMap<String, PrecisionChoice> = toml::from_str("a = \"auto\"\nb = \"bf16\"").unwrap();
        assert_eq!(parsed.values().copied().collect::<Vec<_>>(), [PrecisionChoice::Auto, PrecisionChoice::Bf16]);
    }

    #[test]
    fn bf16_products_stay_close_to_f32_and_give_float32_gradients() {
        let _turn = crate::torch_generator_turn();
        use tch::nn::Module;
        let vs = VarStore::new(Device::Cpu);
        let mut layer = Dense::new(&vs.root(), 64, 32, Precision::F32);
        let x = Tensor::randn([100, 64], (Kind::Float, Device::Cpu));
        let exact = layer.forward(&x);
        layer.precision = Precision::Bf16;
        let approx = layer.forward(&x);
        assert_eq!(approx.kind(), Kind::Float);
        let rel = ((&approx - &exact).abs().max() / exact.abs().max()).double_value(&[]);
        assert!(rel > 0.0 && rel < 2e-2, "bfloat16 rounding only: relative error {rel}");
        approx.sum(Kind::Float).backward();
        assert_eq!(layer.ws.grad().kind(), Kind::Float);
        assert!(layer.ws.grad().abs().sum(Kind::Float).double_value(&[]) > 0.0);
    }
}
