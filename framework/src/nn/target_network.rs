//! Target networks: slowly moving copies of the online networks (Lillicrap et al. 2015).

use tch::nn::VarStore;

/// Polyak averaging `target <- tau * online + (1 - tau) * target` for every variable.
///
/// Variables are matched by name, so `online` and `target` must be built by the same code.
///
/// # Panics
/// If a variable of `target` has no namesake in `online` (a programming error).
pub fn soft_update(target: &VarStore, online: &VarStore, tau: f64) {
    let online_vars = online.variables();
    tch::no_grad(|| {
        for (name, mut t) in target.variables() {
            let o = online_vars.get(&name).unwrap_or_else(|| panic!("soft_update: no online variable named {name}"));
            // t += tau (o - t), in place so that views holding `t` see it: one pass in Rust on
            // the CPU, libtorch's lerp elsewhere.
            let fused = crate::nn::optimizer::with_cpu_slices([&t, o], |[t, o]| polyak_kernel(t, o, tau as f32));
            if !fused {
                let _ = t.lerp_(o, tau);
            }
        }
    });
}

/// `t += tau (o - t)` element by element, compiled for AVX-512 when the CPU has it (16 lanes; the
/// default target has 4). The same arithmetic either way, so the same results.
#[inline(never)]
fn polyak_kernel(t: &mut [f32], o: &[f32], tau: f32) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has the feature the function is compiled for.
        #[allow(unsafe_code)]
        return unsafe { polyak_kernel_avx512(t, o, tau) };
    }
    polyak_loop(t, o, tau);
}

#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
#[target_feature(enable = "avx512f")]
unsafe fn polyak_kernel_avx512(t: &mut [f32], o: &[f32], tau: f32) {
    polyak_loop(t, o, tau);
}

#[inline(always)]
fn polyak_loop(t: &mut [f32], o: &[f32], tau: f32) {
    t.iter_mut().zip(o).for_each(|(t, o)| *t += tau * (o - *t));
}

/// Copies every variable of `online` into `target` (`soft_update` with tau = 1).
pub fn hard_update(target: &mut VarStore, online: &VarStore) {
    target.copy(online).expect("hard_update: target and online networks differ in structure");
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Tensor};

    fn store_with(value: &[f32]) -> VarStore {
        let vs = VarStore::new(Device::Cpu);
        let w = vs.root().zeros("w", &[value.len() as i64]);
        tch::no_grad(|| w.shallow_clone().copy_(&Tensor::from_slice(value)));
        vs
    }

    #[test]
    fn soft_update_is_polyak_averaging() {
        let online = store_with(&[1.0, 2.0]);
        let target = store_with(&[3.0, -2.0]);
        soft_update(&target, &online, 0.25);
        // 0.25 * 1 + 0.75 * 3 = 2.5;  0.25 * 2 + 0.75 * (-2) = -1.0
        let w = Vec::<f32>::try_from(&target.variables()["w"]).unwrap();
        assert_eq!(w, vec![2.5, -1.0]);
        let w_online = Vec::<f32>::try_from(&online.variables()["w"]).unwrap();
        assert_eq!(w_online, vec![1.0, 2.0], "online network is untouched");
    }

    #[test]
    fn hard_update_copies() {
        let online = store_with(&[1.0, 2.0]);
        let mut target = store_with(&[3.0, -2.0]);
        hard_update(&mut target, &online);
        let w = Vec::<f32>::try_from(&target.variables()["w"]).unwrap();
        assert_eq!(w, vec![1.0, 2.0]);
    }
}
