//! Matrix products called directly in the Intel MKL that libtorch's CPU library ships (and
//! exports), and the float32/bfloat16 conversions around them.
//!
//! Why: at batch 100 a libtorch product costs its dispatch, a oneDNN primitive look-up and an
//! output allocation on top of the arithmetic, and libtorch's bfloat16 products return
//! bfloat16, which then needs casting. MKL's `gemm_bf16bf16f32` multiplies bfloat16 matrices
//! (on AMX where the CPU has it) into a float32 result, in place.
//!
//! All matrices are row-major; `op(a)` is `m x k`, `op(b)` is `k x n`, `c` is `m x n`.

#![allow(unsafe_code)]

use std::mem::MaybeUninit;

use tch::{Device, Kind, Tensor};

#[allow(non_snake_case)]
extern "C" {
    /// MKL's (Fortran-interface) float32 product, column-major.
    fn sgemm_(
        transa: *const u8,
        transb: *const u8,
        m: *const i32,
        n: *const i32,
        k: *const i32,
        alpha: *const f32,
        a: *const f32,
        lda: *const i32,
        b: *const f32,
        ldb: *const i32,
        beta: *const f32,
        c: *mut f32,
        ldc: *const i32,
    );
    /// MKL's bfloat16 product with a float32 result (CBLAS interface).
    fn cblas_gemm_bf16bf16f32(
        layout: i32,
        transa: i32,
        transb: i32,
        m: i32,
        n: i32,
        k: i32,
        alpha: f32,
        a: *const u16,
        lda: i32,
        b: *const u16,
        ldb: i32,
        beta: f32,
        c: *mut f32,
        ldc: i32,
    );
}

const CBLAS_ROW_MAJOR: i32 = 101;
const CBLAS_NO_TRANS: i32 = 111;
const CBLAS_TRANS: i32 = 112;

/// The shape of one product: `c (m x n) = op(a) (m x k) op(b) (k x n) + beta c`.
#[derive(Clone, Copy, Debug)]
pub struct Gemm {
    /// `a` is stored `k x m` and used transposed.
    pub transpose_a: bool,
    /// `b` is stored `n x k` and used transposed.
    pub transpose_b: bool,
    /// Rows of `c`.
    pub m: usize,
    /// Columns of `c`.
    pub n: usize,
    /// The shared dimension.
    pub k: usize,
    /// 0 overwrites `c`, 1 adds to it.
    pub beta: f32,
}

impl Gemm {
    fn check(&self, a: usize, b: usize, c: usize) -> (i32, i32, i32) {
        assert!(a >= self.m * self.k && b >= self.k * self.n && c >= self.m * self.n, "gemm operands too short for {self:?}");
        // libtorch's MKL takes 32-bit sizes (LP64).
        assert!([self.m, self.n, self.k].iter().all(|&d| i32::try_from(d).is_ok()), "gemm sizes beyond 32 bits: {self:?}");
        let lda = if self.transpose_a { self.m } else { self.k };
        let ldb = if self.transpose_b { self.k } else { self.n };
        (lda as i32, ldb as i32, self.n as i32)
    }

    /// `c = op(a) op(b) + beta c` in float32.
    pub fn f32(&self, a: &[f32], b: &[f32], c: &mut [f32]) {
        self.check(a.len(), b.len(), c.len());
        // SAFETY: `c` holds the m x n entries written.
        unsafe { self.f32_raw(a, b, c.as_mut_ptr()) }
    }

    /// `c = op(a) op(b) + beta c` with bfloat16 `a` and `b` (as raw bits) and float32 `c`.
    pub fn bf16(&self, a: &[u16], b: &[u16], c: &mut [f32]) {
        self.check(a.len(), b.len(), c.len());
        // SAFETY: `c` holds the m x n entries written.
        unsafe { self.bf16_raw(a, b, c.as_mut_ptr()) }
    }

    /// `count` products `op(a_i) op(b_i)` (float32, or bfloat16 operands with `bf16`), back to
    /// back in one new buffer, which is not zeroed first: every element is written (`beta` must
    /// be 0). `operands(i)` gives the i-th pair.
    pub fn many<'a, T: Operand + 'a>(&self, count: usize, operands: impl Fn(usize) -> (&'a [T], &'a [T])) -> Vec<f32> {
        let mut c: Vec<f32> = Vec::with_capacity(count * self.m * self.n);
        // SAFETY: the buffer has capacity for `count * m * n` floats.
        unsafe { self.many_raw(count, operands, c.as_mut_ptr()) };
        // SAFETY: products 0..count wrote every element.
        unsafe { c.set_len(count * self.m * self.n) };
        c
    }

    /// [`Gemm::many`] into `c` (`count * m * n` floats, whatever they hold: every one is
    /// overwritten), such as a [`FreshTensor`]'s elements.
    pub fn many_into<'a, T: Operand + 'a>(&self, count: usize, operands: impl Fn(usize) -> (&'a [T], &'a [T]), c: &mut [f32]) {
        assert_eq!(c.len(), count * self.m * self.n, "many_into: the output holds {} floats, not {count} x {} x {}", c.len(), self.m, self.n);
        // SAFETY: `c` holds `count * m * n` writable floats.
        unsafe { self.many_raw(count, operands, c.as_mut_ptr()) }
    }

    /// # Safety
    /// `c` must point to `count * m * n` writable floats.
    unsafe fn many_raw<'a, T: Operand + 'a>(&self, count: usize, operands: impl Fn(usize) -> (&'a [T], &'a [T]), c: *mut f32) {
        assert_eq!(self.beta, 0.0, "a new buffer has nothing to add to");
        let len = self.m * self.n;
        for i in 0..count {
            let (a, b) = operands(i);
            self.check(a.len(), b.len(), len);
            // SAFETY: product i writes the `len` floats from offset `i * len` of the `count *
            // len` the caller guarantees (beta 0: nothing is read there).
            unsafe { T::product(self, a, b, c.add(i * len)) };
        }
    }

    /// # Safety
    /// `c` must point to `m * n` writable floats (readable too unless `beta` is 0); the operand
    /// lengths must have passed `check`.
    unsafe fn f32_raw(&self, a: &[f32], b: &[f32], c: *mut f32) {
        let (lda, ldb, ldc) = self.check(a.len(), b.len(), self.m * self.n);
        if self.m == 0 || self.n == 0 {
            return;
        }
        // Row-major c = op(a) op(b) is column-major c^T = op(b)^T op(a)^T.
        let flag = |t: bool| if t { b"T".as_ptr() } else { b"N".as_ptr() };
        let (m, n, k) = (self.n as i32, self.m as i32, self.k as i32);
        // SAFETY: the lengths were checked against the shape; MKL reads a and b and writes the
        // m x n entries at c (the caller's guarantee).
        unsafe { sgemm_(flag(self.transpose_b), flag(self.transpose_a), &m, &n, &k, &1.0, b.as_ptr(), &ldb, a.as_ptr(), &lda, &self.beta, c, &ldc) }
    }

    /// # Safety
    /// As [`Gemm::f32_raw`].
    unsafe fn bf16_raw(&self, a: &[u16], b: &[u16], c: *mut f32) {
        let (lda, ldb, ldc) = self.check(a.len(), b.len(), self.m * self.n);
        if self.m == 0 || self.n == 0 {
            return;
        }
        let flag = |t: bool| if t { CBLAS_TRANS } else { CBLAS_NO_TRANS };
        let (m, n, k) = (self.m as i32, self.n as i32, self.k as i32);
        // SAFETY: as in `f32_raw`.
        unsafe {
            cblas_gemm_bf16bf16f32(
                CBLAS_ROW_MAJOR,
                flag(self.transpose_a),
                flag(self.transpose_b),
                m,
                n,
                k,
                1.0,
                a.as_ptr(),
                lda,
                b.as_ptr(),
                ldb,
                self.beta,
                c,
                ldc,
            )
        }
    }
}

/// An operand type of [`Gemm::many`]: `f32`, or `u16` for bfloat16 bits.
pub trait Operand: Sized {
    /// `c = op(a) op(b) + beta c` into raw memory.
    ///
    /// # Safety
    /// `c` must point to `m * n` writable floats (readable too unless `beta` is 0), and `a`, `b`
    /// must be long enough for the shape.
    unsafe fn product(gemm: &Gemm, a: &[Self], b: &[Self], c: *mut f32);
}

impl Operand for f32 {
    unsafe fn product(gemm: &Gemm, a: &[f32], b: &[f32], c: *mut f32) {
        // SAFETY: the caller's guarantee.
        unsafe { gemm.f32_raw(a, b, c) }
    }
}

impl Operand for u16 {
    unsafe fn product(gemm: &Gemm, a: &[u16], b: &[u16], c: *mut f32) {
        // SAFETY: the caller's guarantee.
        unsafe { gemm.bf16_raw(a, b, c) }
    }
}

/// `x` rounded to the nearest bfloat16 (ties to even), as its bits: what libtorch's cast does.
#[inline]
pub fn to_bf16(x: f32) -> u16 {
    let bits = x.to_bits();
    let rounded = (bits.wrapping_add(0x7fff + ((bits >> 16) & 1)) >> 16) as u16;
    let quiet_nan = ((bits >> 16) | 0x40) as u16;
    // Selects rather than an early return, so that loops over slices vectorise.
    if x.is_nan() {
        quiet_nan
    } else {
        rounded
    }
}

/// `src` rounded to bfloat16 into `dst`.
pub fn convert_to_bf16(src: &[f32], dst: &mut [u16]) {
    // SAFETY: u16 and MaybeUninit<u16> have the same layout, and only initialised u16 values are
    // written through the cast slice.
    let dst = unsafe { &mut *(dst as *mut [u16] as *mut [MaybeUninit<u16>]) };
    convert_into(src, dst);
}

/// `src` rounded to bfloat16, in a new buffer (not zeroed first: every element is written).
pub fn bf16_vec(src: &[f32]) -> Vec<u16> {
    let mut dst = Vec::with_capacity(src.len());
    convert_into(src, &mut dst.spare_capacity_mut()[..src.len()]);
    // SAFETY: `convert_into` wrote all `src.len()` elements.
    unsafe { dst.set_len(src.len()) };
    dst
}

/// Writes `to_bf16` of each element of `src` into `dst`, with the CPU's conversion instruction
/// where it has one (AVX512-BF16: 16 floats per instruction, about twice as fast as the
/// vectorised loop), else a loop compiled for AVX-512 or AVX2 where the CPU has it, else a plain
/// loop (SSE2's 4 lanes).
fn convert_into(src: &[f32], dst: &mut [MaybeUninit<u16>]) {
    assert_eq!(src.len(), dst.len(), "convert_to_bf16: source and destination lengths differ");
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512bf16") && std::arch::is_x86_feature_detected!("avx512vl") {
            // SAFETY: the CPU has the features the function is compiled for.
            return unsafe { convert_with_vcvtneps2bf16(src, dst) };
        }
        if std::arch::is_x86_feature_detected!("avx512bw") {
            // SAFETY: as above.
            return unsafe { convert_avx512(src, dst) };
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: as above.
            return unsafe { convert_avx2(src, dst) };
        }
    }
    convert_portable(src, dst);
}

/// AVX512-BF16's `vcvtneps2bf16`, 16 floats at a time. It rounds as [`to_bf16`] does (to
/// nearest, ties to even; NaNs made quiet) except that it flushes subnormal inputs to zero, so
/// a chunk holding a subnormal goes through [`to_bf16`] instead.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16,avx512vl")]
unsafe fn convert_with_vcvtneps2bf16(src: &[f32], dst: &mut [MaybeUninit<u16>]) {
    use std::arch::x86_64::*;
    const EXPONENT: i32 = 0x7f80_0000;
    const MANTISSA: i32 = 0x007f_ffff;
    let chunks = src.len() / 16;
    for c in 0..chunks {
        let (src, dst) = (&src[c * 16..(c + 1) * 16], &mut dst[c * 16..(c + 1) * 16]);
        // SAFETY: `src` holds 16 floats (unaligned loads are allowed).
        let x = unsafe { _mm512_loadu_ps(src.as_ptr()) };
        let bits = _mm512_castps_si512(x);
        // Lanes whose exponent is zero (zeros and subnormals), then those of them with a
        // mantissa: the subnormals.
        let zero_exponent = !_mm512_test_epi32_mask(bits, _mm512_set1_epi32(EXPONENT));
        if _mm512_mask_test_epi32_mask(zero_exponent, bits, _mm512_set1_epi32(MANTISSA)) != 0 {
            convert_portable(src, dst);
            continue;
        }
        let rounded: __m256i = unsafe { std::mem::transmute(_mm512_cvtneps_pbh(x)) };
        // SAFETY: `dst` has room for 16 u16 (unaligned stores are allowed).
        unsafe { _mm256_storeu_si256(dst.as_mut_ptr() as *mut __m256i, rounded) };
    }
    convert_portable(&src[chunks * 16..], &mut dst[chunks * 16..]);
}

/// The loop of [`convert_portable`], compiled for AVX-512 (16 lanes; the default target has 4).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn convert_avx512(src: &[f32], dst: &mut [MaybeUninit<u16>]) {
    convert_portable(src, dst);
}

/// The loop of [`convert_portable`], compiled for AVX2 (8 lanes): CPUs without AVX-512 (AMD
/// before Zen 4, for one), where bf16 runs spent 8% of their time converting with 4 lanes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn convert_avx2(src: &[f32], dst: &mut [MaybeUninit<u16>]) {
    convert_portable(src, dst);
}

#[inline(always)]
fn convert_portable(src: &[f32], dst: &mut [MaybeUninit<u16>]) {
    for (d, s) in dst.iter_mut().zip(src) {
        d.write(to_bf16(*s));
    }
}

/// The elements of a contiguous float32 CPU tensor, or `None` for any other tensor.
///
/// The slice borrows the tensor; callers run single-threaded, so nothing writes the tensor
/// while it is read.
pub fn f32_slice(t: &Tensor) -> Option<&[f32]> {
    if t.device() != Device::Cpu || t.kind() != Kind::Float || !t.is_contiguous() {
        return None;
    }
    let n = t.numel();
    if n == 0 {
        return Some(&[]);
    }
    // SAFETY: a contiguous float32 CPU tensor holds `n` initialised, aligned f32 values from
    // its data pointer, kept alive by the borrowed tensor.
    Some(unsafe { std::slice::from_raw_parts(t.data_ptr() as *const f32, n) })
}

/// A new float32 CPU tensor of `shape` whose every element `fill` writes. Its memory is not
/// zeroed first: the values `fill` sees are arbitrary floats until it writes them.
pub fn tensor_from(shape: &[i64], fill: impl FnOnce(&mut [f32])) -> Tensor {
    let mut fresh = FreshTensor::new(shape);
    fill(fresh.elements());
    fresh.into_tensor()
}

/// A new float32 CPU tensor that nothing else refers to until [`FreshTensor::into_tensor`], so
/// its elements can be written as a plain slice: [`tensor_from`] without a closure, for loops
/// that must be compiled in their caller (a closure is compiled on its own, without the
/// caller's AVX-512).
pub struct FreshTensor(Tensor);

impl FreshTensor {
    /// Of `shape`, not zeroed: its elements are arbitrary floats until written.
    pub fn new(shape: &[i64]) -> Self {
        Self(Tensor::empty(shape, (Kind::Float, Device::Cpu)))
    }

    /// The elements, row-major.
    pub fn elements(&mut self) -> &mut [f32] {
        let n = self.0.numel();
        if n == 0 {
            return &mut [];
        }
        // SAFETY: a fresh, contiguous float32 CPU tensor of n elements, which no other handle
        // refers to (it leaves only through `into_tensor`, which ends this borrow).
        unsafe { std::slice::from_raw_parts_mut(self.0.data_ptr() as *mut f32, n) }
    }

    /// The tensor, once written.
    pub fn into_tensor(self) -> Tensor {
        self.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::run_threads;

    /// Every product shape of a 400-300 update (forward, weight gradient, input gradient; batch
    /// 100 and SAC's 256) gives the same bytes on one, two and three MKL threads, in float32 and
    /// bfloat16 (`run_threads`: MKL's strict reproducibility covers `?gemm`, not its bfloat16
    /// product), and each member of `many` is the product it would be alone.
    #[test]
    fn products_give_the_same_bytes_on_any_number_of_threads() {
        let fill =
            |n: usize, seed: u32| (0..n).map(|i| ((i as u32).wrapping_mul(2_654_435_761).wrapping_add(seed) % 1000) as f32 / 500.0 - 1.0).collect::<Vec<f32>>();
        let shapes = [
            (100, 300, 400, false, true),
            (400, 300, 100, true, false),
            (100, 400, 300, false, false),
            (256, 256, 256, true, false),
            (100, 3, 300, false, true),
        ];
        for (m, n, k, transpose_a, transpose_b) in shapes {
            let g = Gemm { transpose_a, transpose_b, m, n, k, beta: 0.0 };
            let (a_all, b_all) = (fill(2 * m * k, 1), fill(2 * k * n, 2));
            let pair = |i: usize| (&a_all[i * m * k..(i + 1) * m * k], &b_all[i * k * n..(i + 1) * k * n]);
            let (a16, b16) = (bf16_vec(&a_all), bf16_vec(&b_all));
            let pair16 = |i: usize| (&a16[i * m * k..(i + 1) * m * k], &b16[i * k * n..(i + 1) * k * n]);
            let at = |threads: usize| {
                run_threads::set_run_threads(threads);
                let out = (g.many(2, pair), g.many(2, pair16));
                run_threads::set_run_threads(1);
                out
            };
            let one = at(1);
            assert!(at(2) == one && at(3) == one, "{g:?}");
            for i in 0..2 {
                let mut alone = vec![0f32; m * n];
                g.f32(pair(i).0, pair(i).1, &mut alone);
                assert_eq!(&one.0[i * m * n..(i + 1) * m * n], &alone[..], "member {i} of {g:?}");
            }
        }
    }

    /// The `k` float32 products that entry `ij` (row-major in `c`) of `g`'s product sums.
    fn products<'a>(g: &'a Gemm, a: &'a [f32], b: &'a [f32], ij: usize) -> impl Iterator<Item = f32> + 'a {
        let (i, j) = (ij / g.n, ij % g.n);
        let at = move |p: usize| if g.transpose_a { a[p * g.m + i] } else { a[i * g.k + p] };
        let bt = move |p: usize| if g.transpose_b { b[j * g.k + p] } else { b[p * g.n + j] };
        (0..g.k).map(move |p| at(p) * bt(p))
    }

    fn naive(g: &Gemm, a: &[f32], b: &[f32]) -> Vec<f32> {
        (0..g.m * g.n).map(|ij| products(g, a, b, ij).sum()).collect()
    }

    /// Each value rounded to bfloat16 and widened back to float32.
    fn rounded(v: &[f32]) -> Vec<f32> {
        v.iter().map(|&x| f32::from_bits((to_bf16(x) as u32) << 16)).collect()
    }

    #[test]
    fn products_equal_the_definition_in_every_transposition() {
        let (m, n, k) = (5, 7, 3);
        let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.7).sin()).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.3).cos()).collect();
        for (transpose_a, transpose_b) in [(false, false), (true, false), (false, true), (true, true)] {
            let g = Gemm { transpose_a, transpose_b, m, n, k, beta: 0.0 };
            let want = naive(&g, &a, &b);
            let mut c = vec![0.0; m * n];
            g.f32(&a, &b, &mut c);
            assert!(c.iter().zip(&want).all(|(x, y)| (x - y).abs() < 1e-5), "f32 {transpose_a} {transpose_b}: {c:?} vs {want:?}");
            // bfloat16 operands: the same up to their rounding.
            let want = naive(&g, &rounded(&a), &rounded(&b));
            let mut c = vec![1.0; m * n];
            Gemm { beta: 1.0, ..g }.bf16(&bf16_vec(&a), &bf16_vec(&b), &mut c);
            assert!(c.iter().zip(&want).all(|(x, y)| (x - 1.0 - y).abs() < 1e-5), "bf16 {transpose_a} {transpose_b}, beta 1: {c:?} vs {want:?}");
        }
    }

    /// `many` and `many_into` write product i at offset `i m n`, into a new buffer or into a
    /// fresh tensor's elements, whatever those held.
    #[test]
    fn many_products_land_back_to_back() {
        let (m, n, k) = (3, 4, 5);
        let g = Gemm { transpose_a: false, transpose_b: true, m, n, k, beta: 0.0 };
        let a: Vec<f32> = (0..2 * m * k).map(|i| (i as f32 * 0.7).sin()).collect();
        let b: Vec<f32> = (0..2 * n * k).map(|i| (i as f32 * 0.3).cos()).collect();
        let pair = |i: usize| (&a[i * m * k..(i + 1) * m * k], &b[i * n * k..(i + 1) * n * k]);
        let want: Vec<f32> = (0..2).flat_map(|i| naive(&g, pair(i).0, pair(i).1)).collect();
        let close = |got: &[f32]| got.len() == want.len() && got.iter().zip(&want).all(|(x, y)| (x - y).abs() < 1e-5);
        assert!(close(&g.many(2, pair)), "many");
        let mut fresh = FreshTensor::new(&[2, m as i64, n as i64]);
        fresh.elements().fill(f32::NAN);
        g.many_into(2, pair, fresh.elements());
        let t = fresh.into_tensor();
        assert_eq!(t.size(), [2, m as i64, n as i64]);
        assert!(close(f32_slice(&t).unwrap()), "many_into a fresh tensor");
    }

    /// At every shape a Hopper-v5 run multiplies, where MKL picks other kernels than at toy sizes
    /// and by CPU (the narrow output layers and one-row passes among them): MKL's bf16 product
    /// is the float32 sum of the exact products of the rounded operands, to float32 summation
    /// error (an output rounded to bfloat16 is 300 times further off: 3e-3 of the sum of
    /// |products|).
    #[test]
    fn bf16_products_at_the_networks_shapes_are_exact_products_summed_in_float32() {
        // The critic (obs + act 14 -> 400 -> 300 -> 1) and the actor (obs 11 -> 400 -> 300 ->
        // act 3), each layer's forward product, its input gradient and its weight gradient, over
        // a batch of 100 (updates) and of 1 (acting).
        let layers = [(14, 400), (400, 300), (300, 1), (11, 400), (300, 3)];
        let shapes = layers.iter().flat_map(|&(inputs, outputs)| {
            [100, 1].into_iter().flat_map(move |batch| [(batch, outputs, inputs), (batch, inputs, outputs), (outputs, inputs, batch)])
        });
        for (m, n, k) in shapes {
            let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin() * 1.3).collect();
            let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.11 + 1.0).cos() * 0.05).collect();
            let (ra, rb) = (rounded(&a), rounded(&b));
            for (transpose_a, transpose_b) in [(false, false), (true, false), (false, true)] {
                let g = Gemm { transpose_a, transpose_b, m, n, k, beta: 0.0 };
                let mut c = vec![0.0; m * n];
                g.bf16(&bf16_vec(&a), &bf16_vec(&b), &mut c);
                // Products of bfloat16 values are exact in float32; their sums here, in float64.
                let worst = (0..m * n)
                    .map(|ij| {
                        let exact: f64 = products(&g, &ra, &rb, ij).map(f64::from).sum();
                        let scale: f64 = products(&g, &ra, &rb, ij).map(|x| f64::from(x).abs()).sum();
                        (f64::from(c[ij]) - exact).abs() / scale
                    })
                    .fold(0.0, f64::max);
                assert!(worst < 1e-5, "{m}x{n}x{k} {transpose_a} {transpose_b}: error {worst:e} of the sum of |products|");
            }
        }
    }

    #[test]
    // The exact decimal values of bfloat16 ties, spelled out.
    #[allow(clippy::excessive_precision)]
    fn bf16_rounding_matches_libtorchs_cast() {
        let x = Tensor::from_slice(&[1.0f32, -2.5, 1.00390625, 1.01171875, 3.0e38, 1e-40, f32::INFINITY, 0.1, -0.3]);
        let theirs = x.to_kind(Kind::BFloat16).to_kind(Kind::Float);
        let theirs = Vec::<f32>::try_from(&theirs).unwrap();
        let ours: Vec<f32> = Vec::<f32>::try_from(&x).unwrap().iter().map(|&v| f32::from_bits((to_bf16(v) as u32) << 16)).collect();
        assert_eq!(ours, theirs);
    }

    /// libtorch's bfloat16 cast of `x`, as bits, with every NaN written as Rust's quiet NaN:
    /// libtorch's vectorised cast writes 0xffff, its scalar one 0x7fc0; both are NaN.
    fn libtorch_bf16_bits(x: &[f32]) -> Vec<u16> {
        let cast = Tensor::from_slice(x).to_kind(Kind::BFloat16).view_dtype(Kind::Int16);
        let is_nan = |b: u16| b & 0x7f80 == 0x7f80 && b & 0x7f != 0;
        Vec::<i16>::try_from(&cast).unwrap().into_iter().map(|b| if is_nan(b as u16) { 0x7fc0 } else { b as u16 }).collect()
    }

    #[test]
    // The exact decimal values of bfloat16 ties, spelled out.
    #[allow(clippy::excessive_precision)]
    fn every_conversion_path_matches_libtorchs_cast_bit_for_bit() {
        // Five 16-float chunks and a 7-float tail: spread-out values with rounding ties both
        // ways, a chunk holding a subnormal (which the conversion instruction would flush), one
        // holding a NaN and the infinities, and zeros of both signs.
        let mut x: Vec<f32> = (0..87).map(|i| ((i as f32) * 0.37).sin() * 10f32.powi(i % 7 - 3)).collect();
        x[3] = 1.00390625; // a tie, rounded down to even
        x[4] = 1.01171875; // a tie, rounded up to even
        x[20] = 1e-40;
        x[21] = -3e-39;
        x[40] = f32::NAN;
        x[41] = f32::INFINITY;
        x[42] = f32::NEG_INFINITY;
        x[60] = 0.0;
        x[61] = -0.0;
        x[85] = 1e-41;
        let theirs = libtorch_bf16_bits(&x);
        assert_eq!(bf16_vec(&x), theirs, "bf16_vec");
        let mut dst = vec![0u16; x.len()];
        convert_to_bf16(&x, &mut dst);
        assert_eq!(dst, theirs, "convert_to_bf16");
        type Conversion<'a> = &'a dyn Fn(&[f32], &mut [MaybeUninit<u16>]);
        let run = |convert: Conversion| -> Vec<u16> {
            let mut out = vec![MaybeUninit::uninit(); x.len()];
            convert(&x, &mut out);
            // SAFETY: every conversion writes every element.
            out.into_iter().map(|b| unsafe { b.assume_init() }).collect()
        };
        assert_eq!(run(&convert_portable), theirs, "the portable loop");
        // Each compiled variant this CPU can run, whichever `convert_to_bf16` picked.
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU has AVX2.
                assert_eq!(run(&|s, d| unsafe { convert_avx2(s, d) }), theirs, "the AVX2 loop");
            }
            if std::arch::is_x86_feature_detected!("avx512bw") {
                // SAFETY: the CPU has AVX-512 BW.
                assert_eq!(run(&|s, d| unsafe { convert_avx512(s, d) }), theirs, "the AVX-512 loop");
            }
            if std::arch::is_x86_feature_detected!("avx512bf16") && std::arch::is_x86_feature_detected!("avx512vl") {
                // SAFETY: the CPU has AVX512-BF16.
                assert_eq!(run(&|s, d| unsafe { convert_with_vcvtneps2bf16(s, d) }), theirs, "vcvtneps2bf16");
            }
        }
    }
}
