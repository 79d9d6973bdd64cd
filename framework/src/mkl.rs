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

use tch::{Device, Kind, Tensor};

#[allow(non_snake_case)]
extern "C" {
    /// MKL's (Fortran-interface) float32 product, column-major.
    fn sgemm_(
        transa: *const u8, transb: *const u8, m: *const i32, n: *const i32, k: *const i32, alpha: *const f32, a: *const f32, lda: *const i32,
        b: *const f32, ldb: *const i32, beta: *const f32, c: *mut f32, ldc: *const i32,
    );
    /// MKL's bfloat16 product with a float32 result (CBLAS interface).
    fn cblas_gemm_bf16bf16f32(
        layout: i32, transa: i32, transb: i32, m: i32, n: i32, k: i32, alpha: f32, a: *const u16, lda: i32, b: *const u16, ldb: i32, beta: f32,
        c: *mut f32, ldc: i32,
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
        assert_eq!(self.beta, 0.0, "a new buffer has nothing to add to");
        let len = self.m * self.n;
        let mut c: Vec<f32> = Vec::with_capacity(count * len);
        for i in 0..count {
            let (a, b) = operands(i);
            self.check(a.len(), b.len(), len);
            // SAFETY: the buffer has capacity for `count * len` floats; product i writes the
            // `len` of them from offset `i * len` (beta 0: nothing is read there).
            unsafe { T::product(self, a, b, c.as_mut_ptr().add(i * len)) };
        }
        // SAFETY: products 0..count wrote every element.
        unsafe { c.set_len(count * len) };
        c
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
        unsafe { cblas_gemm_bf16bf16f32(CBLAS_ROW_MAJOR, flag(self.transpose_a), flag(self.transpose_b), m, n, k, 1.0, a.as_ptr(), lda, b.as_ptr(), ldb, self.beta, c, ldc) }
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
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512bw") {
        // SAFETY: the CPU has the features the function is compiled for.
        return unsafe { convert_to_bf16_avx512(src, dst) };
    }
    convert_to_bf16_portable(src, dst);
}

/// The loop of [`convert_to_bf16`], compiled for AVX-512 (16 lanes; the default target has 4).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn convert_to_bf16_avx512(src: &[f32], dst: &mut [u16]) {
    convert_to_bf16_portable(src, dst);
}

#[inline(always)]
fn convert_to_bf16_portable(src: &[f32], dst: &mut [u16]) {
    for (d, s) in dst.iter_mut().zip(src) {
        *d = to_bf16(*s);
    }
}

/// `src` rounded to bfloat16.
pub fn bf16_vec(src: &[f32]) -> Vec<u16> {
    let mut dst = vec![0; src.len()];
    convert_to_bf16(src, &mut dst);
    dst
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
    let t = Tensor::empty(shape, (Kind::Float, Device::Cpu));
    let n = t.numel();
    if n > 0 {
        // SAFETY: a fresh, contiguous float32 CPU tensor of n elements that nothing else refers to.
        fill(unsafe { std::slice::from_raw_parts_mut(t.data_ptr() as *mut f32, n) });
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(g: &Gemm, a: &[f32], b: &[f32]) -> Vec<f32> {
        let at = |i: usize, p: usize| if g.transpose_a { a[p * g.m + i] } else { a[i * g.k + p] };
        let bt = |p: usize, j: usize| if g.transpose_b { b[j * g.k + p] } else { b[p * g.n + j] };
        (0..g.m * g.n).map(|ij| (0..g.k).map(|p| at(ij / g.n, p) * bt(p, ij % g.n)).sum()).collect()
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
            let round = |v: &[f32]| v.iter().map(|&x| f32::from_bits((to_bf16(x) as u32) << 16)).collect::<Vec<f32>>();
            let want = naive(&g, &round(&a), &round(&b));
            let mut c = vec![1.0; m * n];
            Gemm { beta: 1.0, ..g }.bf16(&bf16_vec(&a), &bf16_vec(&b), &mut c);
            assert!(c.iter().zip(&want).all(|(x, y)| (x - 1.0 - y).abs() < 1e-5), "bf16 {transpose_a} {transpose_b}, beta 1: {c:?} vs {want:?}");
        }
    }

    #[test]
    fn bf16_rounding_matches_libtorchs_cast() {
        let x = Tensor::from_slice(&[1.0f32, -2.5, 1.00390625, 1.01171875, 3.0e38, 1e-40, f32::INFINITY, 0.1, -0.3]);
        let theirs = x.to_kind(Kind::BFloat16).to_kind(Kind::Float);
        let theirs = Vec::<f32>::try_from(&theirs).unwrap();
        let ours: Vec<f32> = Vec::<f32>::try_from(&x).unwrap().iter().map(|&v| f32::from_bits((to_bf16(v) as u32) << 16)).collect();
        assert_eq!(ours, theirs);
    }
}
