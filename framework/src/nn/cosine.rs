//! The batch mean of the cosine similarity of two sets of features and its gradient, written
//! out: D2Q's `corr` (its derivation is at `correlation_with_gradient` in `algorithms/src/d2q.rs`).

use tch::{Kind, Tensor};

use crate::nn::mkl::{f32_slice, tensor_from};

/// `(corr, dcorr/dfeatures)` for `features` `[2, batch, f]`: `corr` the batch mean of the cosine
/// similarity of `features[0]` and `features[1]` (a norm below `eps` counts as `eps`), the
/// gradient shaped as `features`. One Rust pass on the CPU, libtorch ops elsewhere.
pub fn mean_cosine_with_gradient(features: &Tensor, eps: f64) -> (Tensor, Tensor) {
    match f32_slice(features) {
        Some(values) => mean_cosine_on_cpu(values, &features.size(), eps),
        None => mean_cosine_in_ops(features, eps),
    }
}

/// The batch mean of the cosine similarity of `features[0]` and `features[1]` (`[2, batch, f]`)
/// and its gradient, in libtorch ops (any device).
fn mean_cosine_in_ops(features: &Tensor, eps: f64) -> (Tensor, Tensor) {
    tch::no_grad(|| {
        let batch = features.size()[1] as f64;
        let norms = features.norm_scalaropt_dim(2, [2], true).clamp_min(eps);
        let unit = features / &norms;
        let cos = (unit.get(0) * unit.get(1)).sum_dim_intlist(1, true, Kind::Float);
        // flip: member 1's unit features against member 0's and the other way round.
        let grad = (unit.flip([0]) - &unit * cos.unsqueeze(0)) / (norms * batch);
        (cos.mean(Kind::Float), grad)
    })
}

/// [`mean_cosine_in_ops`] in one Rust pass over CPU features `[2, batch, f]` (a dozen libtorch
/// ops over the features cost several times the arithmetic).
fn mean_cosine_on_cpu(features: &[f32], size: &[i64], eps: f64) -> (Tensor, Tensor) {
    let (batch, width) = (size[1] as usize, size[2] as usize);
    let (first, second) = features.split_at(batch * width);
    let mut sum = 0f64;
    // Written into the tensor itself (every element below): a buffer copied after costs more
    // than the arithmetic.
    let grad = tensor_from(size, |grad| {
        let (grad_first, grad_second) = grad.split_at_mut(batch * width);
        let rows = first.chunks_exact(width).zip(second.chunks_exact(width)).zip(grad_first.chunks_exact_mut(width).zip(grad_second.chunks_exact_mut(width)));
        for ((f1, f2), (g1, g2)) in rows {
            let [dot, sq1, sq2] = dot_and_squares(f1, f2);
            let (n1, n2) = (sq1.sqrt().max(eps as f32), sq2.sqrt().max(eps as f32));
            let cos = dot / (n1 * n2);
            sum += f64::from(cos);
            // dcos/df1 = (f2 / n2 - cos f1 / n1) / n1, and symmetrically; each over the batch.
            let b = batch as f32;
            let (w, k1, k2) = (1.0 / (n1 * n2 * b), cos / (n1 * n1 * b), cos / (n2 * n2 * b));
            for (((g1, g2), &x1), &x2) in g1.iter_mut().zip(g2.iter_mut()).zip(f1).zip(f2) {
                *g1 = x2 * w - x1 * k1;
                *g2 = x1 * w - x2 * k2;
            }
        }
    });
    (Tensor::from((sum / batch as f64) as f32), grad)
}

/// `[f1 . f2, f1 . f1, f2 . f2]`, summed in 16 lanes so that the loop vectorises.
fn dot_and_squares(f1: &[f32], f2: &[f32]) -> [f32; 3] {
    const LANES: usize = 16;
    let mut lanes = [[0f32; LANES]; 3];
    let (chunks1, chunks2) = (f1.chunks_exact(LANES), f2.chunks_exact(LANES));
    let tail = chunks1.remainder().iter().zip(chunks2.remainder());
    for (a, b) in chunks1.zip(chunks2) {
        for i in 0..LANES {
            lanes[0][i] += a[i] * b[i];
            lanes[1][i] += a[i] * a[i];
            lanes[2][i] += b[i] * b[i];
        }
    }
    let mut sums = lanes.map(|lane| lane.iter().sum::<f32>());
    for (a, b) in tail {
        sums[0] += a * b;
        sums[1] += a * a;
        sums[2] += b * b;
    }
    sums
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    /// Both paths give autograd's value and gradient of the mean cosine similarity, also for a
    /// row whose norm is below `eps`.
    #[test]
    fn both_paths_equal_autograd() {
        let _turn = crate::torch_generator_turn();
        tch::manual_seed(3);
        let features = Tensor::randn([2, 7, 19], (Kind::Float, Device::Cpu));
        let _ = features.get(0).get(4).fill_(0.0);
        let leaf = features.detach().set_requires_grad(true);
        let corr = Tensor::cosine_similarity(&leaf.get(0), &leaf.get(1), 1, 1e-8).mean(Kind::Float);
        let grad = Tensor::run_backward(&[&corr], &[&leaf], false, false).remove(0);
        for (path, (c, g)) in [("cpu", mean_cosine_with_gradient(&features, 1e-8)), ("ops", mean_cosine_in_ops(&features, 1e-8))] {
            assert!((c.double_value(&[]) - corr.double_value(&[])).abs() < 1e-6, "{path}: corr");
            assert!(g.allclose(&grad, 1e-5, 1e-6, false), "{path}: gradient");
        }
    }
}
