//! The crate-local rayon thread pool and the fixed-chunk reduction rule.
//!
//! **Thread-count independence.** Every reduction (dot products, sums, means) is computed the same
//! way whatever the number of threads: the vector is cut into chunks of [`CHUNK`] elements, each
//! chunk's partial sum is accumulated in element order into `LANES` lanes (element `j` of the
//! chunk into lane `j % LANES`, so LLVM can vectorise), the lanes are added in lane order, and
//! the chunk partials are then added sequentially in chunk order. Elementwise loops and the matvec write each output element
//! independently. So results are bit-identical for every thread count, serial or parallel.
//!
//! **Pool.** The pool is never rayon's global pool. It is built lazily on first use with
//! `HBRL_NUM_THREADS` threads; when that variable is unset, empty, not a positive integer, or
//! larger than 1024, the default `std::thread::available_parallelism()` is used instead.
//! [`set_num_threads`] replaces the pool. With one thread no pool exists and everything runs
//! serially on the caller's thread. Work is split only above [`PAR_THRESHOLD`] elements.

use std::sync::{Arc, Mutex, MutexGuard};

use rayon::{ThreadPool, ThreadPoolBuilder};

use crate::error::{Error, Result};

/// Size of the fixed chunks of every reduction and parallel loop.
pub const CHUNK: usize = 4096;

/// Vectors shorter than this run serially (parallel overhead would dominate).
pub const PAR_THRESHOLD: usize = 32768;

/// Name of the environment variable that sizes the pool on first use.
pub const ENV_VAR: &str = "HBRL_NUM_THREADS";

const MAX_THREADS: usize = 1024;

struct PoolState {
    n: usize,
    pool: Option<Arc<ThreadPool>>,
}

static STATE: Mutex<Option<PoolState>> = Mutex::new(None);

fn lock() -> MutexGuard<'static, Option<PoolState>> {
    STATE.lock().unwrap_or_else(|e| e.into_inner())
}

fn default_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

fn env_threads() -> usize {
    std::env::var(ENV_VAR)
        .ok()
        .and_then(|s| s.trim().parse::<usize>().ok())
        .filter(|&n| (1..=MAX_THREADS).contains(&n))
        .unwrap_or_else(default_threads)
}

fn build(n: usize) -> PoolState {
    if n <= 1 {
        return PoolState { n: 1, pool: None };
    }
    match ThreadPoolBuilder::new()
        .num_threads(n)
        .thread_name(|i| format!("hbrl-{i}"))
        .build()
    {
        Ok(pool) => PoolState {
            n,
            pool: Some(Arc::new(pool)),
        },
        // Could not spawn threads: run serially rather than fail.
        Err(_) => PoolState { n: 1, pool: None },
    }
}

fn with_state<R>(f: impl FnOnce(&PoolState) -> R) -> R {
    let mut guard = lock();
    let state = guard.get_or_insert_with(|| build(env_threads()));
    f(state)
}

/// Number of threads the core uses (1 = serial).
pub fn num_threads() -> usize {
    with_state(|s| s.n)
}

/// Replaces the pool by one with `n` threads (`n >= 1`; 1 = serial). Results do not depend on it.
pub fn set_num_threads(n: usize) -> Result<()> {
    if n == 0 || n > MAX_THREADS {
        return Err(Error::param(
            "n",
            &format!("must be in [1, {MAX_THREADS}]"),
            n as f64,
        ));
    }
    let state = build(n);
    *lock() = Some(state);
    Ok(())
}

/// How a loop of `len` elements runs: `Some(pool)` to split it, `None` for serial.
#[derive(Clone)]
pub(crate) struct Exec {
    pool: Option<Arc<ThreadPool>>,
}

impl Exec {
    /// The execution mode for vectors of length `len`.
    pub(crate) fn for_len(len: usize) -> Self {
        if len < PAR_THRESHOLD {
            return Self { pool: None };
        }
        Self {
            pool: with_state(|s| s.pool.clone()),
        }
    }

    pub(crate) fn pool(&self) -> Option<&ThreadPool> {
        self.pool.as_deref()
    }
}

/// Number of chunks of a vector of length `len`.
pub(crate) fn n_chunks(len: usize) -> usize {
    len.div_ceil(CHUNK)
}

/// Adds chunk partials in chunk order.
#[inline]
pub(crate) fn sum_partials(partials: &[f64]) -> f64 {
    partials.iter().fold(0.0, |acc, &p| acc + p)
}

/// Runs `kernel(offset, chunks...)` over the fixed chunks of equally long mutable buffers, storing
/// each chunk's return value in `partials[chunk]`; serial or on the pool as `exec` says.
/// `kernel` receives the chunk's start offset and the chunk of each buffer, in order.
macro_rules! for_chunks {
    ($exec:expr, $len:expr, $partials:expr, ($($buf:ident),+), $kernel:expr) => {{
        let kernel = $kernel;
        let len: usize = $len;
        let partials = $partials;
        match $exec.pool() {
            None => {
                for (ci, part) in partials.iter_mut().enumerate() {
                    let lo = ci * $crate::parallel::CHUNK;
                    let hi = usize::min(lo + $crate::parallel::CHUNK, len);
                    *part = kernel(lo, $(&mut $buf[lo..hi]),+);
                }
            }
            Some(pool) => {
                use rayon::prelude::*;
                pool.install(|| {
                    ($($buf.par_chunks_mut($crate::parallel::CHUNK)),+, partials.par_iter_mut())
                        .into_par_iter()
                        .enumerate()
                        .for_each(|(ci, ($($buf),+, part))| {
                            *part = kernel(ci * $crate::parallel::CHUNK, $($buf),+);
                        });
                });
            }
        }
    }};
}
pub(crate) use for_chunks;

/// Fixed-chunk reduction of `f(i)` over `0..len` (read-only), serial or on the pool.
/// `partials` must have [`n_chunks`]`(len)` elements; its contents are overwritten.
pub(crate) fn reduce(
    exec: &Exec,
    len: usize,
    partials: &mut [f64],
    f: impl Fn(usize) -> f64 + Sync,
) -> f64 {
    let kernel = |ci: usize| {
        let lo = ci * CHUNK;
        let hi = usize::min(lo + CHUNK, len);
        chunk_sum(hi - lo, |j| f(lo + j))
    };
    match exec.pool() {
        None => {
            for (ci, part) in partials.iter_mut().enumerate() {
                *part = kernel(ci);
            }
        }
        Some(pool) => {
            use rayon::prelude::*;
            pool.install(|| {
                partials
                    .par_iter_mut()
                    .enumerate()
                    .for_each(|(ci, part)| *part = kernel(ci));
            });
        }
    }
    sum_partials(partials)
}

/// [`reduce`] with its own partials buffer (for code off the hot path).
pub(crate) fn reduce_owned(exec: &Exec, len: usize, f: impl Fn(usize) -> f64 + Sync) -> f64 {
    let mut partials = vec![0.0; n_chunks(len)];
    reduce(exec, len, &mut partials, f)
}

/// Number of accumulator lanes inside a chunk (element `j` of a chunk goes to lane `j % LANES`).
pub(crate) const LANES: usize = 4;

/// Adds the lanes in lane order (fixed, so results do not depend on anything but the data).
#[inline(always)]
pub(crate) fn combine(acc: &[f64; LANES]) -> f64 {
    acc.iter().fold(0.0, |s, &a| s + a)
}

/// The partial sum of one chunk: `f(j)` for `j` in `0..len` in increasing `j`, accumulated into
/// [`LANES`] lanes (`j % LANES`) that are then added in lane order. Fixed for a given chunk, so
/// still independent of the thread count, and the lanes let LLVM vectorise the loop.
#[inline(always)]
pub(crate) fn chunk_sum(len: usize, mut f: impl FnMut(usize) -> f64) -> f64 {
    let mut acc = [0.0; LANES];
    let mut base = 0;
    while base + LANES <= len {
        for (l, a) in acc.iter_mut().enumerate() {
            *a += f(base + l);
        }
        base += LANES;
    }
    for (a, j) in acc.iter_mut().zip(base..len) {
        *a += f(j);
    }
    combine(&acc)
}

/// Adds two-component chunk partials in chunk order.
#[inline]
pub(crate) fn sum_partials2(partials: &[[f64; 2]]) -> [f64; 2] {
    partials
        .iter()
        .fold([0.0, 0.0], |acc, p| [acc[0] + p[0], acc[1] + p[1]])
}

/// Runs `kernel(row, rows...)` over the rows (`row_len` elements each) of equally long mutable
/// buffers, serially or on the pool as `exec` says. For elementwise loops only (no reduction).
macro_rules! for_rows {
    ($exec:expr, $row_len:expr, ($($buf:ident),+), $kernel:expr) => {{
        let kernel = $kernel;
        let row_len: usize = $row_len;
        #[allow(unused_parens)]
        let () = match $exec.pool() {
            None => {
                for (iy, ($($buf),+)) in
                    $crate::parallel::multizip!($($buf.chunks_exact_mut(row_len)),+).enumerate()
                {
                    kernel(iy, $($buf),+);
                }
            }
            Some(pool) => {
                use rayon::prelude::*;
                pool.install(|| {
                    ($($buf.par_chunks_exact_mut(row_len)),+)
                        .into_par_iter()
                        .with_min_len(4)
                        .enumerate()
                        .for_each(|(iy, ($($buf),+))| kernel(iy, $($buf),+));
                });
            }
        };
    }};
}
pub(crate) use for_rows;

/// Zips serial iterators into tuples `(a, b, c, ...)` (flat, like rayon's multizip).
macro_rules! multizip {
    ($a:expr) => {
        $a
    };
    ($a:expr, $b:expr) => {
        $a.zip($b)
    };
    ($a:expr, $b:expr, $c:expr) => {
        $a.zip($b).zip($c).map(|((a, b), c)| (a, b, c))
    };
    ($a:expr, $b:expr, $c:expr, $d:expr) => {
        $a.zip($b)
            .zip($c)
            .zip($d)
            .map(|(((a, b), c), d)| (a, b, c, d))
    };
    ($a:expr, $b:expr, $c:expr, $d:expr, $e:expr) => {
        $a.zip($b)
            .zip($c)
            .zip($d)
            .zip($e)
            .map(|((((a, b), c), d), e)| (a, b, c, d, e))
    };
}
pub(crate) use multizip;
