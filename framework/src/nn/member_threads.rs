//! How many threads the members of a fused product run on: a run's `threads`.
//!
//! Why here: at the paper's sizes libtorch's own intra-op threads gain nothing (Hopper-v5, D2Q:
//! 168-171 env-steps/s at 1 thread, 165-174 at 2), and its reductions split by thread count, so
//! they would change a run's sums. The twin critics' products are independent member by member
//! (`Gemm::many`): each member's product stays one single-threaded MKL call whichever thread
//! makes it, so a run computes the same bytes at any thread count. libtorch stays at one thread.
//!
//! Threads are scoped to each fused product (spawned and joined there); products smaller than
//! [`PARALLEL_MIN_FMAS`] run on the calling thread, where a thread would cost more than it saves.

use std::sync::atomic::{AtomicUsize, Ordering};

/// Threads for the members of one product (1: all on the calling thread).
static THREADS: AtomicUsize = AtomicUsize::new(1);

/// Multiply-adds per member below which a product's members run on the calling thread: a
/// thread's start and join (tens of microseconds) would cost more than half such a product.
/// The first layer of a 400-300 critic (batch 100, 14 inputs: 0.56M) stays on one thread, its
/// 400 x 300 layer (12M) splits.
pub const PARALLEL_MIN_FMAS: usize = 2_000_000;

/// Sets the threads the members of a fused product use (at least 1).
pub fn set_threads(threads: usize) {
    THREADS.store(threads.max(1), Ordering::Relaxed);
}

/// What a run's `threads` sets: libtorch's own ops on one thread, and `threads` threads for the
/// members of the critics' products.
pub fn set_run_threads(threads: usize) {
    tch::set_num_threads(1);
    set_threads(threads);
}

/// The threads the members of a fused product use.
pub fn threads() -> usize {
    THREADS.load(Ordering::Relaxed)
}

extern "C" {
    /// MKL's thread count for the calling thread only (exported by libtorch's CPU library; the
    /// C interface that `mkl_set_num_threads_local` names in MKL's headers: the lowercase symbol
    /// itself is the Fortran one, which takes a pointer).
    #[allow(non_snake_case)]
    fn MKL_Set_Num_Threads_Local(threads: i32) -> i32;
}

/// Runs `job(i)` for every `i` in `0..count`, spread over [`threads`] threads (the calling
/// thread takes the first share) when each job is a product of `fmas` multiply-adds of at least
/// [`PARALLEL_MIN_FMAS`]; else one after the other here. The jobs must be independent.
pub fn for_each_member(count: usize, fmas: usize, job: &(dyn Fn(usize) + Sync)) {
    let threads = threads().min(count);
    if threads <= 1 || fmas < PARALLEL_MIN_FMAS {
        return (0..count).for_each(job);
    }
    // Members i, i + threads, i + 2 threads, ... on thread i: which thread makes a product
    // changes nothing in it.
    let share = |first: usize| (first..count).step_by(threads).for_each(job);
    std::thread::scope(|scope| {
        for first in 1..threads {
            scope.spawn(move || {
                // MKL's and OpenMP's thread counts are per thread: a new thread starts with one
                // per core, and MKL would split this product once more.
                #[allow(unsafe_code)]
                // SAFETY: sets a thread-local MKL setting; no memory is involved.
                unsafe {
                    MKL_Set_Num_Threads_Local(1)
                };
                share(first);
            });
        }
        share(0);
    });
}
