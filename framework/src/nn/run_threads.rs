//! How many threads one run's matrix products use: a run's `threads`.
//!
//! The design, and why (measured on this project's 2-core AMD EPYC machines, docs/performance.md
//! "One run on two cores"): almost all of an update's time is matrix products (a 400-300 TD3
//! update multiplies about 130 million times), and MKL splits each product over its threads
//! with a speed-up of 1.6-1.9x on two cores for the paper's sizes, the actor's products
//! included. Splitting only the twin critics' members over our own threads reached 1.2-1.3x
//! (the actor, the target actor and every one-member product stayed on one core), and
//! libtorch's intra-op threads gain nothing at these sizes and split its reductions by thread
//! count. So: libtorch's own ops run on one thread, and the products d2q calls in MKL
//! (`nn::mkl`) run on `threads` MKL threads of the training thread.
//!
//! The same bytes at any thread count: MKL's strict conditional-numerical-reproducibility mode
//! (`MKL_CBWR=AUTO,STRICT`, set here before MKL first computes) makes `?gemm` bitwise
//! reproducible whatever its thread count (oneMKL's "Reproducibility Conditions"); its
//! bfloat16 product, not on that list, gave the same bytes at 1, 2 and 3 threads for every
//! shape d2q uses (`mkl.rs`'s tests), and `tests/resume.rs` trains every algorithm in float32
//! and bfloat16 at 1 and 2 threads and compares the files.

use std::sync::OnceLock;

#[allow(non_snake_case)]
extern "C" {
    /// MKL's thread count for the calling thread only (exported by libtorch's CPU library; the
    /// C interface that `mkl_set_num_threads_local` names in MKL's headers: the lowercase symbol
    /// itself is the Fortran one, which takes a pointer).
    fn MKL_Set_Num_Threads_Local(threads: i32) -> i32;
    /// The threads MKL's next product on the calling thread may use.
    fn MKL_Get_Max_Threads() -> i32;
    /// `mkl_cbwr_set` as libtorch's CPU library exports it (its service-layer name).
    fn mkl_serv_cbwr_set(setting: i32) -> i32;
}

/// `MKL_CBWR_AUTO | MKL_CBWR_STRICT` (mkl_cbwr.h): MKL's usual choice of kernels by CPU, with
/// deterministic reductions, static scheduling and results independent of the thread count.
const CBWR_AUTO_STRICT: i32 = 2 | 0x10000;

/// What [`set_run_threads`] found of MKL's reproducibility mode.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ReproducibleMode {
    /// d2q set the strict mode: products are bitwise the same at any thread count.
    Strict,
    /// `MKL_CBWR` was set by the user: their mode is kept (without `STRICT` MKL does not promise
    /// the same bytes at another thread count).
    Users,
    /// MKL had computed already in this process (a library user's own products before the run),
    /// so its mode could not change; the default mode gave the same bytes at 1 and 2 threads on
    /// every CPU measured, but MKL does not promise it.
    TooLate,
}

/// Sets strict reproducibility once per process, before MKL's first product.
fn reproducible_mode() -> ReproducibleMode {
    static MODE: OnceLock<ReproducibleMode> = OnceLock::new();
    *MODE.get_or_init(|| {
        if std::env::var_os("MKL_CBWR").is_some() {
            return ReproducibleMode::Users;
        }
        #[allow(unsafe_code)]
        // SAFETY: sets a process-wide MKL setting; it fails (without effect) once MKL has computed.
        let status = unsafe { mkl_serv_cbwr_set(CBWR_AUTO_STRICT) };
        if status == 0 {
            ReproducibleMode::Strict
        } else {
            ReproducibleMode::TooLate
        }
    })
}

/// What a run's `threads` sets, on the thread that trains: libtorch's own ops on one thread,
/// and `threads` MKL threads (at least 1) for the products of that thread, in strict
/// reproducibility mode where it can be set. Returns the mode MKL is in.
pub fn set_run_threads(threads: usize) -> ReproducibleMode {
    let mode = reproducible_mode();
    tch::set_num_threads(1);
    // libtorch sets this thread's MKL threads to its own count (1) the first time it asks for
    // that count on a thread (`at::get_num_threads`, at its first op here): ask now, so that it
    // does so before the setting below, not after.
    let _ = tch::get_num_threads();
    let threads = threads.max(1);
    #[allow(unsafe_code)]
    // SAFETY: sets a thread-local MKL setting; no memory is involved.
    unsafe {
        MKL_Set_Num_Threads_Local(i32::try_from(threads).unwrap_or(i32::MAX))
    };
    mode
}

/// The threads MKL's products on the calling thread use now.
pub fn mkl_threads() -> usize {
    #[allow(unsafe_code)]
    // SAFETY: reads a thread-local MKL setting.
    let threads = unsafe { MKL_Get_Max_Threads() };
    usize::try_from(threads).unwrap_or(1)
}

/// The cores this process may run on (its CPU affinity and quota; 1 where unknown): the most
/// threads a run uses.
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// `requested` threads capped at [`cores`], with the warning to print when it was capped:
/// threads beyond the cores only wait for each other, and the bytes are the same either way.
pub fn capped(requested: usize) -> (usize, Option<String>) {
    let cores = cores();
    if requested <= cores {
        return (requested.max(1), None);
    }
    let plural = if cores == 1 { "" } else { "s" };
    (cores, Some(format!("threads = {requested}, but this machine gives the run {cores} core{plural}; it trains with threads = {cores} (more would only wait for each other and change no result)")))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// On a fresh thread (as a run's), libtorch's first op must not take the thread count back.
    #[test]
    fn the_products_keep_their_threads_after_libtorch_ops() {
        std::thread::spawn(|| {
            set_run_threads(2);
            // An op big enough for libtorch's parallel loop, which first asks for its thread count.
            let _ = tch::Tensor::zeros([400, 300], (tch::Kind::Float, tch::Device::Cpu)).uniform_(-1.0, 1.0);
            assert_eq!(mkl_threads(), 2);
            set_run_threads(1);
            assert_eq!(mkl_threads(), 1);
        })
        .join()
        .unwrap();
    }

    #[test]
    fn threads_beyond_the_cores_are_capped_with_a_warning() {
        let cores = cores();
        assert_eq!(capped(1), (1, None));
        assert_eq!(capped(cores), (cores, None));
        let (threads, warning) = capped(cores + 3);
        assert_eq!(threads, cores);
        let warning = warning.expect("a warning");
        assert!(warning.starts_with(&format!("threads = {}, but this machine gives the run {cores} core", cores + 3)), "{warning}");
        assert!(warning.contains(&format!("it trains with threads = {cores}")), "{warning}");
    }
}
