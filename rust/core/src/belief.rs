//! The LGCP belief: Laplace approximation of a log-Gaussian Cox process with a GMRF prior.
//!
//! [`Belief::step`] runs one environment step (SPEC section 2): variance predict, `n_newton`
//! Newton iterations on the log posterior (each solving `H d = g` by Jacobi-preconditioned CG or
//! by sparse Cholesky), variance update on the covered cells, visit counts and staleness. All
//! state lives over the active cells; cells outside `G` keep their prior values forever. The step
//! does not allocate: every buffer is made at construction.

use std::str::FromStr;

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::sparse::linalg::cholesky::{factorize_symbolic_cholesky, SymbolicCholesky};
use faer::sparse::SparseColMat;
use faer::{Conj, MatMut, Par, Side};

use crate::error::{check_nonneg, check_positive, check_shape, Error, Result};
use crate::gmrf::Precision;
use crate::grid::{Grid, NOT_ACTIVE};
use crate::parallel::{chunk_sum, for_chunks, n_chunks, reduce, reduce_owned, sum_partials, Exec};

/// Bound on the log-intensity: `u` is clamped to `[-U_BOUND, U_BOUND]` after every Newton
/// update, and every `exp(u)` uses the clamped value, so `u` and `exp(u)` stay finite.
pub const U_BOUND: f64 = 30.0;

#[inline(always)]
fn clamp_u(u: f64) -> f64 {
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
    Ok(lik - 0.5 * quad)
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

/// Preallocated work buffers of one step (length `n_active` unless noted).
#[derive(Debug)]
struct Scratch {
    /// Current exposure as 0/1.
    e: Vec<f64>,
    /// Current counts.
    y: Vec<f64>,
    /// Self coefficient of `H` in the branch-free row form: `w_i + tau + 4 beta`.
    hs: Vec<f64>,
    /// Jacobi preconditioner `diag(H) = w + tau + beta deg`.
    m: Vec<f64>,
    r: Vec<f64>,
    z: Vec<f64>,
    p: Vec<f64>,
    ap: Vec<f64>,
    d: Vec<f64>,
    /// Chunk partials over the active cells.
    partials: Vec<f64>,
    /// Chunk partials over the full grid (scatter loops).
    partials_cells: Vec<f64>,
}

impl Scratch {
    fn new(n: usize, n_cells: usize) -> Self {
        Self {
            e: vec![0.0; n],
            y: vec![0.0; n],
            hs: vec![0.0; n],
            m: vec![0.0; n],
            r: vec![0.0; n],
            z: vec![0.0; n],
            p: vec![0.0; n],
            ap: vec![0.0; n],
            d: vec![0.0; n],
            partials: vec![0.0; n_chunks(n)],
            partials_cells: vec![0.0; n_chunks(n_cells)],
        }
    }
}

/// The LGCP belief over a grid. See the module docs for the step.
#[derive(Debug)]
pub struct Belief {
    grid: Grid,
    q: Precision,
    params: BeliefParams,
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
        let n = grid.n_active();
        let chol = match params.solver {
            Solver::Cholesky => Some(Chol::new(&q)?),
            _ => None,
        };
        let scratch = Scratch::new(n, grid.n_cells());
        let mut b = Self {
            q,
            params,
            u: vec![0.0; n],
            var: vec![0.0; n],
            visits: vec![0.0; n],
            staleness: vec![0.0; n],
            counts: vec![0.0; n],
            exposure: vec![0.0; n],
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
        self.staleness.fill(1.0);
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
    pub fn u_active(&self) -> &[f64] {
        &self.u
    }

    /// `var` over the active cells.
    pub fn var_active(&self) -> &[f64] {
        &self.var
    }

    /// Accumulated counts `Y` over the active cells.
    pub fn counts_active(&self) -> &[f64] {
        &self.counts
    }

    /// Accumulated exposure `E` over the active cells.
    pub fn exposure_active(&self) -> &[f64] {
        &self.exposure
    }

    fn scatter(&self, x: &[f64], outside: f64) -> Vec<f64> {
        let mut out = vec![outside; self.grid.n_cells()];
        for (&k, &v) in self.grid.active().iter().zip(x) {
            if let Some(o) = out.get_mut(k) {
                *o = v;
            }
        }
        out
    }

    /// Mean log-intensity `u` on the full grid (0 outside `G`).
    pub fn u(&self) -> Vec<f64> {
        self.scatter(&self.u, 0.0)
    }

    /// Variance on the full grid (`sigma2_max` outside `G`).
    pub fn var(&self) -> Vec<f64> {
        self.scatter(&self.var, self.params.sigma2_max)
    }

    /// Visit counts on the full grid (0 outside `G`).
    pub fn visits(&self) -> Vec<f64> {
        self.scatter(&self.visits, 0.0)
    }

    /// Staleness on the full grid (0 outside `G`).
    pub fn staleness(&self) -> Vec<f64> {
        self.scatter(&self.staleness, 0.0)
    }

    /// Accumulated counts `Y` on the full grid (0 outside `G`; always 0 in the instant mode).
    pub fn counts(&self) -> Vec<f64> {
        self.scatter(&self.counts, 0.0)
    }

    /// Accumulated exposure `E` on the full grid (0 outside `G`; always 0 in the instant mode).
    pub fn exposure(&self) -> Vec<f64> {
        self.scatter(&self.exposure, 0.0)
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
        for (dst, src) in [
            (&mut self.u, u),
            (&mut self.var, var),
            (&mut self.visits, visits),
            (&mut self.staleness, staleness),
            (&mut self.counts, counts),
            (&mut self.exposure, exposure),
        ] {
            for (d, &k) in dst.iter_mut().zip(active) {
                *d = src.get(k).copied().unwrap_or(0.0);
            }
        }
        Ok(())
    }

    /// `(mean exp(u), mean var, mean visits)` over `G` (fixed-chunk reductions).
    pub fn summary(&self) -> (f64, f64, f64) {
        let n = self.n_active();
        let exec = Exec::for_len(n);
        let nf = n as f64;
        let lam = reduce_owned(&exec, n, |i| clamp_u(self.u[i]).exp());
        let var = reduce_owned(&exec, n, |i| self.var[i]);
        let vis = reduce_owned(&exec, n, |i| self.visits[i]);
        (lam / nf, var / nf, vis / nf)
    }

    fn check_obs(&self, y: &[f64], e: &[bool]) -> Result<()> {
        let (gy, gx) = self.shape();
        check_shape("y", y.len(), gy, gx)?;
        check_shape("exposure", e.len(), gy, gx)?;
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
        Ok(())
    }

    /// Log posterior at the current `u` (see [`log_posterior`]). Cumulative mode: with the stored
    /// sums `Y`, `E` (`y` and `e` are only validated); instant mode: with `y` and `e`.
    pub fn log_posterior(&self, y: &[f64], e: &[bool]) -> Result<f64> {
        self.check_obs(y, e)?;
        match self.params.likelihood {
            Likelihood::Cumulative => log_posterior(&self.q, &self.u, &self.counts, &self.exposure),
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
                log_posterior(&self.q, &self.u, &a, &b)
            }
        }
    }

    /// One environment step (SPEC section 2) with counts `y` and exposure `e` (both full grid,
    /// `gy * gx`; exposure outside `G` is ignored). Writes the predicted and the posterior
    /// variance on the full grid (outside `G` both are the stored `sigma2_max`).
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
        let n = self.n_active();
        let exec = Exec::for_len(n);
        let p = self.params.clone();
        let cumulative = p.likelihood == Likelihood::Cumulative;

        // Gather the observation, step 1 (variance predict), likelihood sums.
        {
            let active = self.grid.active();
            let Scratch {
                e: se,
                y: sy,
                partials,
                ..
            } = &mut self.scratch;
            let (var, counts, exposure) = (&mut self.var, &mut self.counts, &mut self.exposure);
            let grow = 1.0 + p.gamma_v;
            for_chunks!(
                exec,
                n,
                partials,
                (se, sy, var, counts, exposure),
                |lo: usize,
                 se: &mut [f64],
                 sy: &mut [f64],
                 var: &mut [f64],
                 counts: &mut [f64],
                 exposure: &mut [f64]| {
                    for j in 0..se.len() {
                        let k = active[lo + j];
                        let ek = if e[k] { 1.0 } else { 0.0 };
                        let yk = y[k];
                        se[j] = ek;
                        sy[j] = yk;
                        var[j] = (var[j] * grow).min(p.sigma2_max);
                        if cumulative {
                            counts[j] += ek * yk;
                            exposure[j] += ek;
                        }
                    }
                    0.0
                }
            );
        }
        self.scatter_into(var_pred_out);

        // Step 2: Newton.
        for _ in 0..p.n_newton {
            self.newton_iteration(&exec, cumulative)?;
        }

        // Steps 3 and 4: variance update on covered cells, visits, staleness.
        {
            let Scratch {
                e: se, partials, ..
            } = &mut self.scratch;
            let se = &*se;
            let u = &self.u;
            let (var, visits, staleness) = (&mut self.var, &mut self.visits, &mut self.staleness);
            for_chunks!(
                exec,
                n,
                partials,
                (var, visits, staleness),
                |lo: usize, var: &mut [f64], visits: &mut [f64], staleness: &mut [f64]| {
                    for j in 0..var.len() {
                        let i = lo + j;
                        let ei = se[i];
                        if ei > 0.0 {
                            let lam = clamp_u(u[i]).exp();
                            var[j] = (1.0 / (lam + p.tau + 4.0 * p.beta))
                                .max(p.sigma2_min)
                                .min(p.sigma2_max);
                            staleness[j] = 0.0;
                        }
                        visits[j] += ei;
                        staleness[j] += 1.0;
                    }
                    0.0
                }
            );
        }
        self.scatter_into(var_post_out);
        Ok(())
    }

    /// Writes the stored variance on the full grid into `out` (`sigma2_max` outside `G`).
    fn scatter_into(&mut self, out: &mut [f64]) {
        let n_cells = self.grid.n_cells();
        let exec = Exec::for_len(n_cells);
        let index_of = self.grid.index_of();
        let var = &self.var;
        let outside = self.params.sigma2_max;
        let partials = &mut self.scratch.partials_cells;
        for_chunks!(
            exec,
            n_cells,
            partials,
            (out),
            |lo: usize, out: &mut [f64]| {
                for (j, o) in out.iter_mut().enumerate() {
                    let idx = index_of[lo + j];
                    *o = if idx == NOT_ACTIVE { outside } else { var[idx] };
                }
                0.0
            }
        );
    }

    /// One Newton iteration: gradient and Hessian at `u`, solve `H d = g`, `u += d`, clamp.
    fn newton_iteration(&mut self, exec: &Exec, cumulative: bool) -> Result<()> {
        let n = self.n_active();
        let q = &self.q;
        let qdiag = q.diag();
        let c_self = q.c_self();
        let Scratch {
            e: se,
            y: sy,
            hs,
            m,
            r,
            z,
            p,
            ap,
            d,
            partials,
            ..
        } = &mut self.scratch;
        let (u, counts, exposure) = (&self.u, &self.counts, &self.exposure);
        let (se, sy) = (&*se, &*sy);

        // Gradient, Hessian diagonal, CG initialisation (r = g, z = r/M, p = z, d = 0).
        for_chunks!(
            exec,
            n,
            partials,
            (hs, m, r, z, p, d),
            |lo: usize,
             hs: &mut [f64],
             m: &mut [f64],
             r: &mut [f64],
             z: &mut [f64],
             p: &mut [f64],
             d: &mut [f64]| {
                let len = hs.len();
                let (m, r, z, p, d) = (
                    &mut m[..len],
                    &mut r[..len],
                    &mut z[..len],
                    &mut p[..len],
                    &mut d[..len],
                );
                chunk_sum(len, |j| {
                    let i = lo + j;
                    let lam = clamp_u(u[i]).exp();
                    let qu = q.row_dot(c_self, i, u);
                    let (w, g) = if cumulative {
                        let w = exposure[i] * lam;
                        (w, counts[i] - w - qu)
                    } else {
                        (se[i] * lam, se[i] * (sy[i] - lam) - qu)
                    };
                    hs[j] = w + c_self;
                    let mj = w + qdiag[i];
                    m[j] = mj;
                    r[j] = g;
                    let zj = g / mj;
                    z[j] = zj;
                    p[j] = zj;
                    d[j] = 0.0;
                    g * zj
                })
            }
        );
        let mut rz = sum_partials(partials);

        match self.params.solver {
            Solver::Cholesky => {
                d.copy_from_slice(r);
                match self.chol.as_mut() {
                    Some(chol) => chol.solve(q.diag_positions(), m, d)?,
                    None => return Err(Error::Solver("Cholesky state missing".into())),
                }
            }
            Solver::Pcg | Solver::PcgTol { .. } => {
                let (iters, tol) = match self.params.solver {
                    Solver::PcgTol { tol, max_iter } => (max_iter, Some(tol)),
                    _ => (self.params.n_pcg, None),
                };
                let g_norm = match tol {
                    Some(_) => reduce(exec, n, partials, |i| r[i] * r[i]).sqrt(),
                    None => 0.0,
                };
                let beta_q = q.beta();
                for _ in 0..iters {
                    if rz == 0.0 {
                        break;
                    }
                    // ap = H p, partial dot(p, ap).
                    {
                        let (p, hs) = (&*p, &*hs);
                        let nbr = q.neighbours();
                        for_chunks!(exec, n, partials, (ap), |lo: usize, ap: &mut [f64]| {
                            let len = ap.len();
                            let (pc, hc, nc) =
                                (&p[lo..lo + len], &hs[lo..lo + len], &nbr[lo..lo + len]);
                            chunk_sum(len, |j| {
                                let [n0, n1, n2, n3] = nc[j];
                                let v = hc[j] * pc[j]
                                    - beta_q
                                        * (p[n0 as usize]
                                            + p[n1 as usize]
                                            + p[n2 as usize]
                                            + p[n3 as usize]);
                                ap[j] = v;
                                pc[j] * v
                            })
                        });
                    }
                    let pap = sum_partials(partials);
                    if pap == 0.0 || !pap.is_finite() {
                        break;
                    }
                    let alpha = rz / pap;
                    // d += alpha p; r -= alpha ap; z = r / M; partial dot(r, z).
                    {
                        let (p, ap, m) = (&*p, &*ap, &*m);
                        for_chunks!(
                            exec,
                            n,
                            partials,
                            (d, r, z),
                            |lo: usize, d: &mut [f64], r: &mut [f64], z: &mut [f64]| {
                                let len = d.len();
                                let (r, z) = (&mut r[..len], &mut z[..len]);
                                let (pc, apc, mc) =
                                    (&p[lo..lo + len], &ap[lo..lo + len], &m[lo..lo + len]);
                                chunk_sum(len, |j| {
                                    d[j] += alpha * pc[j];
                                    let rj = r[j] - alpha * apc[j];
                                    r[j] = rj;
                                    let zj = rj / mc[j];
                                    z[j] = zj;
                                    rj * zj
                                })
                            }
                        );
                    }
                    let rz_new = sum_partials(partials);
                    if let Some(tol) = tol {
                        let r = &*r;
                        let r_norm = reduce(exec, n, partials, |i| r[i] * r[i]).sqrt();
                        if r_norm <= tol * g_norm {
                            break;
                        }
                    }
                    let beta_cg = rz_new / rz;
                    {
                        let z = &*z;
                        for_chunks!(exec, n, partials, (p), |lo: usize, p: &mut [f64]| {
                            for (j, pj) in p.iter_mut().enumerate() {
                                *pj = z[lo + j] + beta_cg * *pj;
                            }
                            0.0
                        });
                    }
                    rz = rz_new;
                }
            }
        }

        // u += d, clamp.
        let d = &*d;
        let u = &mut self.u;
        for_chunks!(exec, n, partials, (u), |lo: usize, u: &mut [f64]| {
            for (j, uj) in u.iter_mut().enumerate() {
                *uj = clamp_u(*uj + d[lo + j]);
            }
            0.0
        });
        Ok(())
    }
}
