//! The LGCP belief: Laplace approximation of a log-Gaussian Cox process with a GMRF prior.
//!
//! [`Belief::step`] runs one environment step (SPEC section 2): variance predict, `n_newton`
//! Newton iterations on the log posterior (each solving `H d = g` by Jacobi-preconditioned CG or
//! by sparse Cholesky), variance update on the covered cells, visit counts and staleness. State
//! and solver vectors use a padded full-grid layout (see `Pad`) so the stencil loops run over
//! contiguous memory; cells outside `G` keep their prior values forever and take no part in the
//! solve. The step does not allocate: every buffer is made at construction.

use std::str::FromStr;

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::sparse::linalg::cholesky::{factorize_symbolic_cholesky, SymbolicCholesky};
use faer::sparse::SparseColMat;
use faer::{Conj, MatMut, Par, Side};

use crate::error::{check_nonneg, check_positive, check_shape, Error, Result};
use crate::gmrf::Precision;
use crate::grid::Grid;
use crate::parallel::{
    combine, for_chunks, for_rows, n_chunks, reduce_owned, sum_partials, sum_partials2, Exec, LANES,
};
use crate::simd::multiversion;

/// Bound on the log-intensity: `u` is clamped to `[-U_BOUND, U_BOUND]` after every Newton
/// update, and every `exp(u)` uses the clamped value, so `u` and `exp(u)` stay finite.
pub const U_BOUND: f64 = 30.0;

/// `u` clamped to `[-U_BOUND, U_BOUND]`: every exponent argument goes through it.
#[inline(always)]
pub(crate) fn clamp_u(u: f64) -> f64 {
    u.clamp(-U_BOUND, U_BOUND)
}

/// Which likelihood the Newton iterations maximise (SPEC section 2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Likelihood {
    /// Counts and exposure accumulate over the episode: `g = Y - E lam - Q u`.
    #[default]
    Cumulative,
    /// The current step's counts only: `g = e (y - lam) - Q u`.
    Instant,
}

impl FromStr for Likelihood {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s {
            "cumulative" => Ok(Self::Cumulative),
            "instant" => Ok(Self::Instant),
            other => Err(Error::invalid(
                "likelihood",
                format!("must be one of 'cumulative', 'instant' (got '{other}')"),
            )),
        }
    }
}

/// How each Newton system `H d = g` is solved.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum Solver {
    /// Exactly `n_pcg` Jacobi-preconditioned CG iterations from `d = 0` (the paper's default).
    #[default]
    Pcg,
    /// Jacobi-preconditioned CG until `||r|| <= tol ||g||` or `max_iter` iterations.
    PcgTol { tol: f64, max_iter: usize },
    /// Exact sparse Cholesky (faer); symbolic factorisation once, numeric every iteration.
    Cholesky,
}

impl Solver {
    /// The solver named `name` (`"pcg"`, `"pcg_tol"` or `"cholesky"`); `tol` and `max_iter` are
    /// used by `"pcg_tol"` only.
    pub fn from_name(name: &str, tol: f64, max_iter: usize) -> Result<Self> {
        match name {
            "pcg" => Ok(Self::Pcg),
            "pcg_tol" => Ok(Self::PcgTol { tol, max_iter }),
            "cholesky" => Ok(Self::Cholesky),
            other => Err(Error::invalid(
                "solver",
                format!("must be one of 'pcg', 'pcg_tol', 'cholesky' (got '{other}')"),
            )),
        }
    }
}

/// Parameters of the belief (paper symbols; defaults are the paper's Table).
#[derive(Debug, Clone, PartialEq)]
pub struct BeliefParams {
    /// Prior precision per cell, `tau > 0`.
    pub tau: f64,
    /// Smoothness weight of the Laplacian, `beta >= 0`.
    pub beta: f64,
    /// Newton iterations per step, `>= 1`.
    pub n_newton: usize,
    /// CG iterations per Newton iteration (solver `Pcg`), `>= 1`.
    pub n_pcg: usize,
    /// Temporal variance inflation per step, `>= 0` (0 switches decay off).
    pub gamma_v: f64,
    /// Lower variance bound, `0 < sigma2_min <= sigma2_max`.
    pub sigma2_min: f64,
    /// Upper variance bound (and the prior variance).
    pub sigma2_max: f64,
    /// Likelihood mode.
    pub likelihood: Likelihood,
    /// Linear solver.
    pub solver: Solver,
}

impl Default for BeliefParams {
    fn default() -> Self {
        Self {
            tau: 1.0,
            beta: 0.2,
            n_newton: 3,
            n_pcg: 8,
            gamma_v: 0.002,
            sigma2_min: 0.01,
            sigma2_max: 1.0,
            likelihood: Likelihood::Cumulative,
            solver: Solver::Pcg,
        }
    }
}

impl BeliefParams {
    /// Checks every range; the error names the parameter.
    pub fn validate(&self) -> Result<()> {
        check_positive("tau", self.tau)?;
        check_nonneg("beta", self.beta)?;
        if self.n_newton < 1 {
            return Err(Error::param(
                "n_newton",
                "must be >= 1",
                self.n_newton as f64,
            ));
        }
        if self.n_pcg < 1 {
            return Err(Error::param("n_pcg", "must be >= 1", self.n_pcg as f64));
        }
        check_nonneg("gamma_v", self.gamma_v)?;
        check_positive("sigma2_min", self.sigma2_min)?;
        check_positive("sigma2_max", self.sigma2_max)?;
        if self.sigma2_min > self.sigma2_max {
            return Err(Error::param(
                "sigma2_min",
                &format!("must be <= sigma2_max = {}", self.sigma2_max),
                self.sigma2_min,
            ));
        }
        if let Solver::PcgTol { tol, max_iter } = self.solver {
            check_nonneg("pcg_tol", tol)?;
            if max_iter < 1 {
                return Err(Error::param(
                    "pcg_max_iter",
                    "must be >= 1",
                    max_iter as f64,
                ));
            }
        }
        Ok(())
    }
}

/// Log posterior (up to a constant) `sum_i (a_i u_i - b_i exp(u_i)) - u^T Q u / 2` over the
/// active cells, with `exp` of the clamped `u`. Cumulative mode: `a = Y`, `b = E`; instant mode:
/// `a = e * y`, `b = e`. All slices have length `q.n()`.
pub fn log_posterior(q: &Precision, u: &[f64], a: &[f64], b: &[f64]) -> Result<f64> {
    check_active_len(q, "u", u)?;
    check_active_len(q, "a", a)?;
    check_active_len(q, "b", b)?;
    let n = q.n();
    let exec = Exec::for_len(n);
    let c = q.c_self();
    let lik = reduce_owned(&exec, n, |i| a[i] * u[i] - b[i] * clamp_u(u[i]).exp());
    let quad = reduce_owned(&exec, n, |i| u[i] * q.row_dot(c, i, u));
    let value = lik - 0.5 * quad;
    if value.is_finite() {
        Ok(value)
    } else {
        Err(Error::NonFinite {
            name: "log_posterior".into(),
            what: format!("{value}; the counts or exposure sums overflow"),
        })
    }
}

/// Gradient of [`log_posterior`]: `out_i = a_i - b_i exp(clamp(u_i)) - (Q u)_i`.
pub fn log_posterior_gradient(
    q: &Precision,
    u: &[f64],
    a: &[f64],
    b: &[f64],
    out: &mut [f64],
) -> Result<()> {
    check_active_len(q, "u", u)?;
    check_active_len(q, "a", a)?;
    check_active_len(q, "b", b)?;
    check_active_len(q, "out", out)?;
    let c = q.c_self();
    for (i, o) in out.iter_mut().enumerate() {
        *o = a[i] - b[i] * clamp_u(u[i]).exp() - q.row_dot(c, i, u);
    }
    Ok(())
}

fn check_active_len(q: &Precision, name: &str, x: &[f64]) -> Result<()> {
    if x.len() == q.n() {
        Ok(())
    } else {
        Err(Error::Length {
            name: name.to_owned(),
            expected: q.n(),
            got: x.len(),
        })
    }
}

/// One validation rule of `set_state`: name, values, rule text, predicate.
type StateCheck<'a> = (&'a str, &'a [f64], &'a str, &'a dyn Fn(f64) -> bool);

/// Cholesky state: symbolic factor (once per mask), `H` with `Q`'s pattern, numeric values and
/// the workspace, all reused.
struct Chol {
    symbolic: SymbolicCholesky<usize>,
    h: SparseColMat<usize, f64>,
    l_values: Vec<f64>,
    mem: MemBuffer,
}

impl Chol {
    fn new(q: &Precision) -> Result<Self> {
        let symbolic = factorize_symbolic_cholesky(
            q.matrix().symbolic(),
            Side::Lower,
            Default::default(),
            Default::default(),
        )
        .map_err(|e| Error::Solver(format!("symbolic Cholesky failed: {e:?}")))?;
        let req = symbolic
            .factorize_numeric_llt_scratch::<f64>(Par::Seq, Default::default())
            .or(symbolic.solve_in_place_scratch::<f64>(1, Par::Seq));
        let mem = MemBuffer::try_new(req)
            .map_err(|_| Error::Solver("out of memory for the Cholesky workspace".into()))?;
        let l_values = vec![0.0; symbolic.len_val()];
        Ok(Self {
            symbolic,
            h: q.sparse().clone(),
            l_values,
            mem,
        })
    }

    /// Solves `H x = rhs` in place, where `H = Q` with its diagonal replaced by `h_diag`.
    fn solve(&mut self, diag_pos: &[usize], h_diag: &[f64], x: &mut [f64]) -> Result<()> {
        let vals = self.h.val_mut();
        for (&pos, &v) in diag_pos.iter().zip(h_diag) {
            if let Some(slot) = vals.get_mut(pos) {
                *slot = v;
            }
        }
        let n = x.len();
        let llt = self
            .symbolic
            .factorize_numeric_llt::<f64>(
                &mut self.l_values,
                self.h.as_ref(),
                Side::Lower,
                Default::default(),
                Par::Seq,
                MemStack::new(&mut self.mem),
                Default::default(),
            )
            .map_err(|e| Error::Solver(format!("numeric Cholesky failed: {e:?}")))?;
        llt.solve_in_place_with_conj(
            Conj::No,
            MatMut::from_column_major_slice_mut(x, n, 1),
            Par::Seq,
            MemStack::new(&mut self.mem),
        );
        Ok(())
    }
}

impl std::fmt::Debug for Chol {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Chol")
            .field("len_val", &self.l_values.len())
            .finish()
    }
}

/// The padded layout of the belief's vectors. Cell `(iy, ix)` of the grid sits at
/// `(iy + 1) * w + ix + 1` with `w = gx + 2`: a ring of cells around the grid, so that the four
/// neighbours of every grid cell are at the fixed offsets `-w, -1, +1, +w` in contiguous memory
/// (the stencil loops vectorise). Cells outside `G` (the ring included) keep `u = 0`,
/// `var = sigma2_max` and zero everywhere else; in the solver vectors they stay exactly 0.
/// The step works on the `gy` interior rows `[w, w + gy * w)`, so every stencil access is in
/// bounds.
#[derive(Debug, Clone)]
struct Pad {
    gx: usize,
    gy: usize,
    w: usize,
    np: usize,
    /// Padded index of each active cell, in [`Grid::active`] order.
    of_active: Vec<usize>,
}

impl Pad {
    fn new(grid: &Grid) -> Self {
        let (gy, gx) = grid.shape();
        let w = gx + 2;
        let of_active = grid
            .active()
            .iter()
            .map(|&k| (k / gx + 1) * w + k % gx + 1)
            .collect();
        Self {
            gx,
            gy,
            w,
            np: (gy + 2) * w,
            of_active,
        }
    }

    /// Length of the interior rows, `gy * w` (they start at `w`).
    fn len(&self) -> usize {
        self.gy * self.w
    }

    /// `x` over the active cells, in [`Grid::active`] order.
    fn gather(&self, x: &[f64]) -> Vec<f64> {
        self.of_active
            .iter()
            .map(|&i| x.get(i).copied().unwrap_or(0.0))
            .collect()
    }

    /// Copies the grid cells of the padded `x` into the full-grid `out` (`gy * gx`), row by row.
    #[inline(always)]
    fn copy_out(&self, exec: &Exec, x: &[f64], out: &mut [f64]) {
        let (gx, w) = (self.gx, self.w);
        if gx == 0 {
            return;
        }
        for_rows!(exec, gx, (out), |iy: usize, row: &mut [f64]| {
            let lo = (iy + 1) * w + 1;
            if let Some(src) = x.get(lo..lo + gx) {
                row.copy_from_slice(src);
            }
        });
    }
}

/// Preallocated work buffers of one step: padded vectors of length `np` unless noted.
#[derive(Debug)]
struct Scratch {
    /// Current exposure as 0/1 (0 outside `G`).
    e: Vec<f64>,
    /// Current `e * y`.
    ey: Vec<f64>,
    /// Diagonal of `H`, `w + tau + beta deg` on `G` (the Jacobi preconditioner), 0 outside.
    hd: Vec<f64>,
    /// `1 / hd` on `G`, 0 outside.
    mi: Vec<f64>,
    r: Vec<f64>,
    p: Vec<f64>,
    ap: Vec<f64>,
    d: Vec<f64>,
    /// Chunk partials over the interior rows.
    partials: Vec<f64>,
    partials2: Vec<[f64; 2]>,
    /// Right-hand side / solution and diagonal of `H` in active order (Cholesky only).
    cx: Vec<f64>,
    cm: Vec<f64>,
}

impl Scratch {
    fn new(np: usize, n_interior: usize, n_chol: usize) -> Self {
        Self {
            e: vec![0.0; np],
            ey: vec![0.0; np],
            hd: vec![0.0; np],
            mi: vec![0.0; np],
            r: vec![0.0; np],
            p: vec![0.0; np],
            ap: vec![0.0; np],
            d: vec![0.0; np],
            partials: vec![0.0; n_chunks(n_interior)],
            partials2: vec![[0.0; 2]; n_chunks(n_interior)],
            cx: vec![0.0; n_chol],
            cm: vec![0.0; n_chol],
        }
    }
}

/// `x[at..at + LANES]` as an array (`None` past the end).
#[inline(always)]
fn blk(x: &[f64], at: usize) -> Option<&[f64; LANES]> {
    x.get(at..at + LANES)?.try_into().ok()
}

/// `x[at..at + LANES]` as a mutable array (`None` past the end).
#[inline(always)]
fn blk_mut(x: &mut [f64], at: usize) -> Option<&mut [f64; LANES]> {
    x.get_mut(at..at + LANES)?.try_into().ok()
}

/// Newton start on one chunk of `n` interior cells: `w = b exp(u)` (exp only where `b > 0`),
/// `g = a - w - Q u`, `hd = w + diag(Q)`, `mi = 1 / hd`, `r = g`, `p = mi g`. `uw` is `u` from
/// one row before the chunk to one row after it (`n + 2 w` values). Returns `[r.z, g.g]` (the
/// second only when `TOL`), accumulated in lanes as [`crate::parallel::chunk_sum`] does.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn init_chunk<const TOL: bool>(
    w: usize,
    beta: f64,
    uw: &[f64],
    a: &[f64],
    b: &[f64],
    qd: &[f64],
    hd: &mut [f64],
    mi: &mut [f64],
    r: &mut [f64],
    p: &mut [f64],
) -> [f64; 2] {
    let n = hd.len();
    let (mi, r, p) = (&mut mi[..n], &mut r[..n], &mut p[..n]);
    let (a, b, qd) = (&a[..n], &b[..n], &qd[..n]);
    let up = &uw[..n];
    let left = &uw[w - 1..w - 1 + n];
    let mid = &uw[w..w + n];
    let right = &uw[w + 1..w + 1 + n];
    let down = &uw[2 * w..2 * w + n];
    // exp only where it is used (cumulative: E > 0; instant: covered cells).
    for ((h, &bj), &uj) in hd.iter_mut().zip(b).zip(mid) {
        *h = if bj > 0.0 {
            bj * clamp_u(uj).exp()
        } else {
            0.0
        };
    }
    // (w, a, q, u, neighbour sum) -> (hd, mi, g, z)
    let f = |wj: f64, aj: f64, q: f64, uj: f64, nb: f64| {
        let bm = if q > 0.0 { beta } else { 0.0 };
        let qu = q * uj - bm * nb;
        let g = aj - wj - qu;
        let m = wj + q;
        let inv = if q > 0.0 { 1.0 / m } else { 0.0 };
        (m, inv, g, g * inv)
    };
    let mut acc0 = [0.0; LANES];
    let mut acc1 = [0.0; LANES];
    let mut at = 0;
    while at + LANES <= n {
        if let (Some(hd), Some(mi), Some(r), Some(p)) = (
            blk_mut(hd, at),
            blk_mut(mi, at),
            blk_mut(r, at),
            blk_mut(p, at),
        ) {
            if let (Some(a), Some(qd), Some(up), Some(le), Some(mid), Some(ri), Some(dn)) = (
                blk(a, at),
                blk(qd, at),
                blk(up, at),
                blk(left, at),
                blk(mid, at),
                blk(right, at),
                blk(down, at),
            ) {
                for l in 0..LANES {
                    let (m, inv, g, z) =
                        f(hd[l], a[l], qd[l], mid[l], up[l] + le[l] + ri[l] + dn[l]);
                    hd[l] = m;
                    mi[l] = inv;
                    r[l] = g;
                    p[l] = z;
                    acc0[l] += g * z;
                    if TOL {
                        acc1[l] += g * g;
                    }
                }
            }
        }
        at += LANES;
    }
    for (l, j) in (at..n).enumerate() {
        let (m, inv, g, z) = f(
            hd[j],
            a[j],
            qd[j],
            mid[j],
            up[j] + left[j] + right[j] + down[j],
        );
        hd[j] = m;
        mi[j] = inv;
        r[j] = g;
        p[j] = z;
        acc0[l] += g * z;
        if TOL {
            acc1[l] += g * g;
        }
    }
    [combine(&acc0), combine(&acc1)]
}

/// `ap = H p` on one chunk (0 outside `G`, where `hd = 0`); returns the partial `p.ap`. `pw` is
/// `p` from one row before the chunk to one row after it.
#[inline(always)]
fn matvec_chunk(w: usize, beta: f64, pw: &[f64], hd: &[f64], ap: &mut [f64]) -> f64 {
    let n = ap.len();
    let hd = &hd[..n];
    let up = &pw[..n];
    let left = &pw[w - 1..w - 1 + n];
    let mid = &pw[w..w + n];
    let right = &pw[w + 1..w + 1 + n];
    let down = &pw[2 * w..2 * w + n];
    let f = |h: f64, pj: f64, nb: f64| {
        let v = h * pj - beta * nb;
        if h > 0.0 {
            v
        } else {
            0.0
        }
    };
    let mut acc = [0.0; LANES];
    let mut at = 0;
    while at + LANES <= n {
        if let (Some(ap), Some(hd), Some(up), Some(le), Some(mid), Some(ri), Some(dn)) = (
            blk_mut(ap, at),
            blk(hd, at),
            blk(up, at),
            blk(left, at),
            blk(mid, at),
            blk(right, at),
            blk(down, at),
        ) {
            for l in 0..LANES {
                let v = f(hd[l], mid[l], up[l] + le[l] + ri[l] + dn[l]);
                ap[l] = v;
                acc[l] += mid[l] * v;
            }
        }
        at += LANES;
    }
    for (l, j) in (at..n).enumerate() {
        let v = f(hd[j], mid[j], up[j] + left[j] + right[j] + down[j]);
        ap[j] = v;
        acc[l] += mid[j] * v;
    }
    combine(&acc)
}

/// `d += alpha p` (`d = alpha p` when `FIRST`), `r -= alpha ap`, on one chunk; returns
/// `[r.z, r.r]` with `z = mi r` (the second only when `TOL`).
#[inline(always)]
fn update_chunk<const FIRST: bool, const TOL: bool>(
    alpha: f64,
    p: &[f64],
    ap: &[f64],
    mi: &[f64],
    d: &mut [f64],
    r: &mut [f64],
) -> [f64; 2] {
    let n = d.len();
    let (p, ap, mi, r) = (&p[..n], &ap[..n], &mi[..n], &mut r[..n]);
    let fd = |dj: f64, pj: f64| if FIRST { alpha * pj } else { dj + alpha * pj };
    let mut acc0 = [0.0; LANES];
    let mut acc1 = [0.0; LANES];
    let mut at = 0;
    while at + LANES <= n {
        if let (Some(d), Some(r), Some(p), Some(ap), Some(mi)) = (
            blk_mut(d, at),
            blk_mut(r, at),
            blk(p, at),
            blk(ap, at),
            blk(mi, at),
        ) {
            for l in 0..LANES {
                d[l] = fd(d[l], p[l]);
                let rj = r[l] - alpha * ap[l];
                r[l] = rj;
                acc0[l] += rj * (rj * mi[l]);
                if TOL {
                    acc1[l] += rj * rj;
                }
            }
        }
        at += LANES;
    }
    for (l, j) in (at..n).enumerate() {
        d[j] = fd(d[j], p[j]);
        let rj = r[j] - alpha * ap[j];
        r[j] = rj;
        acc0[l] += rj * (rj * mi[j]);
        if TOL {
            acc1[l] += rj * rj;
        }
    }
    [combine(&acc0), combine(&acc1)]
}

multiversion! {
    /// [`init_chunk`] on the instruction set of [`crate::simd::level`].
    #[allow(clippy::too_many_arguments)]
    fn init_kernel(
        tol: bool,
        w: usize,
        beta: f64,
        uw: &[f64],
        a: &[f64],
        b: &[f64],
        qd: &[f64],
        hd: &mut [f64],
        mi: &mut [f64],
        r: &mut [f64],
        p: &mut [f64],
    ) -> [f64; 2] {
        if tol {
            init_chunk::<true>(w, beta, uw, a, b, qd, hd, mi, r, p)
        } else {
            init_chunk::<false>(w, beta, uw, a, b, qd, hd, mi, r, p)
        }
    }
}

multiversion! {
    /// [`matvec_chunk`] on the instruction set of [`crate::simd::level`].
    fn matvec_kernel(w: usize, beta: f64, pw: &[f64], hd: &[f64], ap: &mut [f64]) -> f64 {
        matvec_chunk(w, beta, pw, hd, ap)
    }
}

multiversion! {
    /// [`update_chunk`] on the instruction set of [`crate::simd::level`].
    #[allow(clippy::too_many_arguments)]
    fn update_kernel(
        first: bool,
        tol: bool,
        alpha: f64,
        p: &[f64],
        ap: &[f64],
        mi: &[f64],
        d: &mut [f64],
        r: &mut [f64],
    ) -> [f64; 2] {
        match (first, tol) {
            (true, true) => update_chunk::<true, true>(alpha, p, ap, mi, d, r),
            (true, false) => update_chunk::<true, false>(alpha, p, ap, mi, d, r),
            (false, true) => update_chunk::<false, true>(alpha, p, ap, mi, d, r),
            (false, false) => update_chunk::<false, false>(alpha, p, ap, mi, d, r),
        }
    }
}

multiversion! {
    /// `p = M^-1 r + beta_cg p` on one chunk, on the instruction set of [`crate::simd::level`].
    fn p_update_kernel(beta_cg: f64, r: &[f64], mi: &[f64], p: &mut [f64]) -> () {
        for ((pj, &rj), &mj) in p.iter_mut().zip(r).zip(mi) {
            *pj = rj * mj + beta_cg * *pj;
        }
    }
}

multiversion! {
    /// `u = clamp(u + d)` on one chunk, on the instruction set of [`crate::simd::level`].
    fn u_update_kernel(d: &[f64], u: &mut [f64]) -> () {
        for (uj, &dj) in u.iter_mut().zip(d) {
            *uj = clamp_u(*uj + dj);
        }
    }
}

/// The LGCP belief over a grid. See the module docs for the step.
#[derive(Debug)]
pub struct Belief {
    grid: Grid,
    q: Precision,
    params: BeliefParams,
    pad: Pad,
    /// `diag(Q) = tau + beta deg` on `G`, 0 outside (padded); `> 0` exactly on `G`.
    qd: Vec<f64>,
    u: Vec<f64>,
    var: Vec<f64>,
    visits: Vec<f64>,
    staleness: Vec<f64>,
    counts: Vec<f64>,
    exposure: Vec<f64>,
    scratch: Scratch,
    chol: Option<Chol>,
}

impl Belief {
    /// A belief at its prior over `grid`'s operational grid.
    pub fn new(grid: Grid, params: BeliefParams) -> Result<Self> {
        params.validate()?;
        let q = Precision::new(&grid, params.tau, params.beta)?;
        let chol = match params.solver {
            Solver::Cholesky => Some(Chol::new(&q)?),
            _ => None,
        };
        let pad = Pad::new(&grid);
        let mut qd = vec![0.0; pad.np];
        for (&i, &v) in pad.of_active.iter().zip(q.diag()) {
            if let Some(slot) = qd.get_mut(i) {
                *slot = v;
            }
        }
        let n_chol = if chol.is_some() { grid.n_active() } else { 0 };
        let scratch = Scratch::new(pad.np, pad.len(), n_chol);
        let np = pad.np;
        let mut b = Self {
            q,
            params,
            pad,
            qd,
            u: vec![0.0; np],
            var: vec![0.0; np],
            visits: vec![0.0; np],
            staleness: vec![0.0; np],
            counts: vec![0.0; np],
            exposure: vec![0.0; np],
            scratch,
            chol,
            grid,
        };
        b.reset();
        Ok(b)
    }

    /// Back to the prior: `u = 0`, `var = sigma2_max`, `visits = 0`, `staleness = 1`, `Y = E = 0`.
    pub fn reset(&mut self) {
        self.u.fill(0.0);
        self.var.fill(self.params.sigma2_max);
        self.visits.fill(0.0);
        for (s, &q) in self.staleness.iter_mut().zip(&self.qd) {
            *s = if q > 0.0 { 1.0 } else { 0.0 };
        }
        self.counts.fill(0.0);
        self.exposure.fill(0.0);
    }

    /// The grid.
    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// `(gy, gx)`.
    pub fn shape(&self) -> (usize, usize) {
        self.grid.shape()
    }

    /// Number of cells of `G`.
    pub fn n_active(&self) -> usize {
        self.grid.n_active()
    }

    /// The parameters.
    pub fn params(&self) -> &BeliefParams {
        &self.params
    }

    /// The precision matrix `Q`.
    pub fn precision(&self) -> &Precision {
        &self.q
    }

    /// `u` over the active cells (in [`Grid::active`] order).
    pub fn u_active(&self) -> Vec<f64> {
        self.pad.gather(&self.u)
    }

    /// `var` over the active cells.
    pub fn var_active(&self) -> Vec<f64> {
        self.pad.gather(&self.var)
    }

    /// Accumulated counts `Y` over the active cells.
    pub fn counts_active(&self) -> Vec<f64> {
        self.pad.gather(&self.counts)
    }

    /// Accumulated exposure `E` over the active cells.
    pub fn exposure_active(&self) -> Vec<f64> {
        self.pad.gather(&self.exposure)
    }

    fn full(&self, x: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; self.grid.n_cells()];
        self.pad
            .copy_out(&Exec::for_len(self.pad.len()), x, &mut out);
        out
    }

    /// Mean log-intensity `u` on the full grid (0 outside `G`).
    pub fn u(&self) -> Vec<f64> {
        self.full(&self.u)
    }

    /// Variance on the full grid (`sigma2_max` outside `G`).
    pub fn var(&self) -> Vec<f64> {
        self.full(&self.var)
    }

    /// Visit counts on the full grid (0 outside `G`).
    pub fn visits(&self) -> Vec<f64> {
        self.full(&self.visits)
    }

    /// Staleness on the full grid (0 outside `G`).
    pub fn staleness(&self) -> Vec<f64> {
        self.full(&self.staleness)
    }

    /// Accumulated counts `Y` on the full grid (0 outside `G`; always 0 in the instant mode).
    pub fn counts(&self) -> Vec<f64> {
        self.full(&self.counts)
    }

    /// Accumulated exposure `E` on the full grid (0 outside `G`; always 0 in the instant mode).
    pub fn exposure(&self) -> Vec<f64> {
        self.full(&self.exposure)
    }

    /// Restores a whole state (full-grid slices; values outside `G` are ignored). Checked on `G`:
    /// `u` finite with `|u| <= U_BOUND`, `var` in `[sigma2_min, sigma2_max]`, the others finite
    /// and `>= 0`. Nothing changes unless all six are valid.
    pub fn set_state(
        &mut self,
        u: &[f64],
        var: &[f64],
        visits: &[f64],
        staleness: &[f64],
        counts: &[f64],
        exposure: &[f64],
    ) -> Result<()> {
        let (s2min, s2max) = (self.params.sigma2_min, self.params.sigma2_max);
        let u_rule = format!("must be finite with |u| <= {U_BOUND}");
        let var_rule = format!("must be in [sigma2_min, sigma2_max] = [{s2min}, {s2max}]");
        let nonneg = "must be finite and >= 0";
        let checks: [StateCheck<'_>; 6] = [
            ("u", u, &u_rule, &|v: f64| {
                v.is_finite() && v.abs() <= U_BOUND
            }),
            ("var", var, &var_rule, &|v: f64| v >= s2min && v <= s2max),
            ("visits", visits, nonneg, &|v: f64| {
                v.is_finite() && v >= 0.0
            }),
            ("staleness", staleness, nonneg, &|v: f64| {
                v.is_finite() && v >= 0.0
            }),
            ("counts", counts, nonneg, &|v: f64| {
                v.is_finite() && v >= 0.0
            }),
            ("exposure", exposure, nonneg, &|v: f64| {
                v.is_finite() && v >= 0.0
            }),
        ];
        let (gy, gx) = self.shape();
        for (name, x, rule, ok) in checks.iter() {
            check_shape(name, x.len(), gy, gx)?;
            for &k in self.grid.active() {
                let v = x.get(k).copied().unwrap_or(f64::NAN);
                if !ok(v) {
                    return Err(Error::bad_value(name, rule, k, v));
                }
            }
        }
        let active = self.grid.active();
        let of_active = &self.pad.of_active;
        for (dst, src) in [
            (&mut self.u, u),
            (&mut self.var, var),
            (&mut self.visits, visits),
            (&mut self.staleness, staleness),
            (&mut self.counts, counts),
            (&mut self.exposure, exposure),
        ] {
            for (&i, &k) in of_active.iter().zip(active) {
                if let Some(d) = dst.get_mut(i) {
                    *d = src.get(k).copied().unwrap_or(0.0);
                }
            }
        }
        Ok(())
    }

    /// `(mean exp(u), mean var, mean visits)` over `G` (fixed-chunk reductions).
    pub fn summary(&self) -> (f64, f64, f64) {
        let len = self.pad.len();
        let base = self.pad.w;
        let exec = Exec::for_len(len);
        let nf = self.n_active() as f64;
        let (u, qd) = (&self.u[base..base + len], &self.qd[base..base + len]);
        let (var, visits) = (&self.var[base..base + len], &self.visits[base..base + len]);
        let lam = reduce_owned(&exec, len, |i| {
            if qd[i] > 0.0 {
                clamp_u(u[i]).exp()
            } else {
                0.0
            }
        });
        let var = reduce_owned(&exec, len, |i| if qd[i] > 0.0 { var[i] } else { 0.0 });
        let vis = reduce_owned(&exec, len, |i| visits[i]);
        (lam / nf, var / nf, vis / nf)
    }

    fn check_obs(&self, y: &[f64], e: &[bool]) -> Result<()> {
        let (gy, gx) = self.shape();
        check_shape("y", y.len(), gy, gx)?;
        check_shape("exposure", e.len(), gy, gx)?;
        // Branch-free scan first, then locate the offending cell.
        let ok = y
            .iter()
            .fold(true, |ok, &v| ok & (0.0..f64::INFINITY).contains(&v));
        if !ok {
            for (k, &v) in y.iter().enumerate() {
                if !(v.is_finite() && v >= 0.0) {
                    return Err(Error::bad_value(
                        "y",
                        "counts must be finite and >= 0",
                        k,
                        v,
                    ));
                }
            }
        }
        Ok(())
    }

    /// Log posterior at the current `u` (see [`log_posterior`]). Cumulative mode: with the stored
    /// sums `Y`, `E` (`y` and `e` are only validated); instant mode: with `y` and `e`.
    pub fn log_posterior(&self, y: &[f64], e: &[bool]) -> Result<f64> {
        self.check_obs(y, e)?;
        let u = self.u_active();
        match self.params.likelihood {
            Likelihood::Cumulative => {
                log_posterior(&self.q, &u, &self.counts_active(), &self.exposure_active())
            }
            Likelihood::Instant => {
                let (a, b): (Vec<f64>, Vec<f64>) = self
                    .grid
                    .active()
                    .iter()
                    .map(|&k| {
                        let ek = if e.get(k).copied().unwrap_or(false) {
                            1.0
                        } else {
                            0.0
                        };
                        (ek * y.get(k).copied().unwrap_or(0.0), ek)
                    })
                    .unzip();
                log_posterior(&self.q, &u, &a, &b)
            }
        }
    }

    /// One environment step (SPEC section 2) with counts `y` and exposure `e` (both full grid,
    /// `gy * gx`; exposure outside `G` is ignored). Writes the predicted and the posterior
    /// variance on the full grid (outside `G` both are the stored `sigma2_max`).
    ///
    /// The PCG kernels run on the widest instruction set of the CPU ([`crate::simd`]); the
    /// result does not depend on it.
    pub fn step(
        &mut self,
        y: &[f64],
        e: &[bool],
        var_pred_out: &mut [f64],
        var_post_out: &mut [f64],
    ) -> Result<()> {
        self.check_obs(y, e)?;
        let (gy, gx) = self.shape();
        check_shape("var_pred_out", var_pred_out.len(), gy, gx)?;
        check_shape("var_post_out", var_post_out.len(), gy, gx)?;
        let (w, len) = (self.pad.w, self.pad.len());
        let exec = Exec::for_len(len);
        let p = self.params.clone();
        let cumulative = p.likelihood == Likelihood::Cumulative;

        // Gather the observation, step 1 (variance predict), likelihood sums; row by row, the
        // ring columns keep their constant values.
        {
            let mask = self.grid.mask();
            let Scratch { e: se, ey, .. } = &mut self.scratch;
            let se = &mut se[w..w + len];
            let ey = &mut ey[w..w + len];
            let var = &mut self.var[w..w + len];
            let counts = &mut self.counts[w..w + len];
            let exposure = &mut self.exposure[w..w + len];
            let grow = 1.0 + p.gamma_v;
            let s2max = p.sigma2_max;
            for_rows!(
                exec,
                w,
                (se, ey, var, counts, exposure),
                |iy: usize,
                 se: &mut [f64],
                 ey: &mut [f64],
                 var: &mut [f64],
                 counts: &mut [f64],
                 exposure: &mut [f64]| {
                    let lo = iy * gx;
                    let (Some(er), Some(yr), Some(mr)) = (
                        e.get(lo..lo + gx),
                        y.get(lo..lo + gx),
                        mask.get(lo..lo + gx),
                    ) else {
                        return;
                    };
                    let cells = 1..gx + 1;
                    let (se, ey, var) = (
                        &mut se[cells.clone()],
                        &mut ey[cells.clone()],
                        &mut var[cells.clone()],
                    );
                    let (counts, exposure) = (&mut counts[cells.clone()], &mut exposure[cells]);
                    for ix in 0..gx {
                        let ek = if er[ix] & mr[ix] { 1.0 } else { 0.0 };
                        let eyk = ek * yr[ix];
                        se[ix] = ek;
                        ey[ix] = eyk;
                        var[ix] = (var[ix] * grow).min(s2max);
                        if cumulative {
                            counts[ix] += eyk;
                            exposure[ix] += ek;
                        }
                    }
                }
            );
        }
        self.pad.copy_out(&exec, &self.var, var_pred_out);

        // Step 2: Newton.
        for _ in 0..p.n_newton {
            self.newton_iteration(&exec, cumulative)?;
        }

        // Steps 3 and 4: variance update on covered cells, visits, staleness.
        {
            let Scratch {
                e: se, partials, ..
            } = &mut self.scratch;
            let se = &se[w..w + len];
            let u = &self.u[w..w + len];
            let qd = &self.qd[w..w + len];
            let var = &mut self.var[w..w + len];
            let visits = &mut self.visits[w..w + len];
            let staleness = &mut self.staleness[w..w + len];
            for_chunks!(
                exec,
                len,
                &mut partials[..],
                (var, visits, staleness),
                |lo: usize, var: &mut [f64], visits: &mut [f64], staleness: &mut [f64]| {
                    let n = var.len();
                    let (visits, staleness) = (&mut visits[..n], &mut staleness[..n]);
                    let (se, u, qd) = (&se[lo..lo + n], &u[lo..lo + n], &qd[lo..lo + n]);
                    for j in 0..n {
                        let ei = se[j];
                        if ei > 0.0 {
                            let lam = clamp_u(u[j]).exp();
                            var[j] = (1.0 / (lam + p.tau + 4.0 * p.beta))
                                .max(p.sigma2_min)
                                .min(p.sigma2_max);
                            staleness[j] = 0.0;
                        }
                        visits[j] += ei;
                        staleness[j] += if qd[j] > 0.0 { 1.0 } else { 0.0 };
                    }
                    0.0
                }
            );
        }
        self.pad.copy_out(&exec, &self.var, var_post_out);
        Ok(())
    }

    /// One Newton iteration: gradient and Hessian at `u`, solve `H d = g`, `u += d`, clamp.
    #[inline(always)]
    fn newton_iteration(&mut self, exec: &Exec, cumulative: bool) -> Result<()> {
        let (w, len) = (self.pad.w, self.pad.len());
        let beta = self.params.beta;
        let tol = match self.params.solver {
            Solver::PcgTol { tol, .. } => Some(tol),
            _ => None,
        };
        let Scratch {
            e: se,
            ey,
            hd,
            mi,
            r,
            p,
            ap,
            d,
            partials,
            partials2,
            cx,
            cm,
        } = &mut self.scratch;
        let (a, b) = if cumulative {
            (&self.counts, &self.exposure)
        } else {
            (&*ey, &*se)
        };
        let (a, b, qd) = (&a[w..w + len], &b[w..w + len], &self.qd[w..w + len]);
        let u_all = &self.u[..];

        // Gradient, Hessian diagonal, CG initialisation (r = g, p = z = r / M).
        let [mut rz, gg] = {
            let (hd, mi, r, p) = (
                &mut hd[w..w + len],
                &mut mi[w..w + len],
                &mut r[w..w + len],
                &mut p[w..w + len],
            );
            macro_rules! init {
                ($tol:expr) => {
                    for_chunks!(
                        exec,
                        len,
                        &mut partials2[..],
                        (hd, mi, r, p),
                        |lo: usize,
                         hd: &mut [f64],
                         mi: &mut [f64],
                         r: &mut [f64],
                         p: &mut [f64]| {
                            let n = hd.len();
                            init_kernel(
                                $tol,
                                w,
                                beta,
                                &u_all[lo..lo + n + 2 * w],
                                &a[lo..lo + n],
                                &b[lo..lo + n],
                                &qd[lo..lo + n],
                                hd,
                                mi,
                                r,
                                p,
                            )
                        }
                    )
                };
            }
            if tol.is_some() {
                init!(true);
            } else {
                init!(false);
            }
            sum_partials2(partials2)
        };

        let mut d_valid = false;
        match self.params.solver {
            Solver::Cholesky => {
                for (i, &k) in self.pad.of_active.iter().enumerate() {
                    if let (Some(x), Some(m)) = (cx.get_mut(i), cm.get_mut(i)) {
                        *x = r.get(k).copied().unwrap_or(0.0);
                        *m = hd.get(k).copied().unwrap_or(0.0);
                    }
                }
                match self.chol.as_mut() {
                    Some(chol) => chol.solve(self.q.diag_positions(), cm, cx)?,
                    None => return Err(Error::Solver("Cholesky state missing".into())),
                }
                for (&k, &x) in self.pad.of_active.iter().zip(cx.iter()) {
                    if let Some(dk) = d.get_mut(k) {
                        *dk = x;
                    }
                }
                d_valid = true;
            }
            Solver::Pcg | Solver::PcgTol { .. } => {
                let iters = match self.params.solver {
                    Solver::PcgTol { max_iter, .. } => max_iter,
                    _ => self.params.n_pcg,
                };
                let g_norm = gg.sqrt();
                let (hd, mi) = (&hd[w..w + len], &mi[w..w + len]);
                for k in 0..iters {
                    if rz == 0.0 {
                        break;
                    }
                    // ap = H p, partial dot(p, ap).
                    {
                        let p_all = &p[..];
                        let ap = &mut ap[w..w + len];
                        for_chunks!(
                            exec,
                            len,
                            &mut partials[..],
                            (ap),
                            |lo: usize, ap: &mut [f64]| {
                                let n = ap.len();
                                matvec_kernel(
                                    w,
                                    beta,
                                    &p_all[lo..lo + n + 2 * w],
                                    &hd[lo..lo + n],
                                    ap,
                                )
                            }
                        );
                    }
                    let pap = sum_partials(partials);
                    if pap == 0.0 || !pap.is_finite() {
                        break;
                    }
                    let alpha = rz / pap;
                    // d += alpha p; r -= alpha ap; partial dot(r, M^-1 r) (and dot(r, r)).
                    {
                        let (pc, apc) = (&p[w..w + len], &ap[w..w + len]);
                        let (d, r) = (&mut d[w..w + len], &mut r[w..w + len]);
                        macro_rules! update {
                            ($first:expr, $tol:expr) => {
                                for_chunks!(
                                    exec,
                                    len,
                                    &mut partials2[..],
                                    (d, r),
                                    |lo: usize, d: &mut [f64], r: &mut [f64]| {
                                        let n = d.len();
                                        update_kernel(
                                            $first,
                                            $tol,
                                            alpha,
                                            &pc[lo..lo + n],
                                            &apc[lo..lo + n],
                                            &mi[lo..lo + n],
                                            d,
                                            r,
                                        )
                                    }
                                )
                            };
                        }
                        match (k == 0, tol.is_some()) {
                            (true, true) => update!(true, true),
                            (true, false) => update!(true, false),
                            (false, true) => update!(false, true),
                            (false, false) => update!(false, false),
                        }
                    }
                    d_valid = true;
                    let [rz_new, rr] = sum_partials2(partials2);
                    if let Some(tol) = tol {
                        if rr.sqrt() <= tol * g_norm {
                            break;
                        }
                    }
                    if k + 1 == iters {
                        break; // p is not needed any more
                    }
                    let beta_cg = rz_new / rz;
                    {
                        let rc = &r[w..w + len];
                        let pm = &mut p[w..w + len];
                        for_chunks!(
                            exec,
                            len,
                            &mut partials[..],
                            (pm),
                            |lo: usize, pm: &mut [f64]| {
                                let n = pm.len();
                                p_update_kernel(beta_cg, &rc[lo..lo + n], &mi[lo..lo + n], pm);
                                0.0
                            }
                        );
                    }
                    rz = rz_new;
                }
            }
        }

        // u += d, clamp (nothing to do when no update of d ran: d = 0).
        if d_valid {
            let d = &d[w..w + len];
            let u = &mut self.u[w..w + len];
            for_chunks!(
                exec,
                len,
                &mut partials[..],
                (u),
                |lo: usize, u: &mut [f64]| {
                    let n = u.len();
                    u_update_kernel(&d[lo..lo + n], u);
                    0.0
                }
            );
        }
        Ok(())
    }
}
