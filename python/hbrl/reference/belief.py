"""The NumPy reference of the LGCP belief: `NumpyBelief`, a direct, vectorised transcription of the
paper's equations (SPEC section 2; `hbrl.model.belief.LGCPBelief` with ``backend="numpy"``), and the
GMRF precision matrix it builds; the Rust core is tested against them (to 1e-10).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from hbrl.config import U_BOUND, BeliefParams

if TYPE_CHECKING:  # SciPy is imported where the NumPy reference needs it: the Rust backend and
    import scipy.sparse as sp  # the CLI start without it (about 0.15 s)

__all__ = ["NumpyBelief", "precision_matrix"]


def precision_matrix(mask: NDArray[np.bool_], tau: float, beta: float) -> sp.csr_matrix:
    """GMRF precision ``Q = tau I + beta L_G`` over the cells of G, eq. (precision_matrix).

    ``L_G`` is the 4-neighbour graph Laplacian restricted to G (both cells in G, diagonal = degree
    within G). Rows and columns follow the cells of G in ascending flat (row-major) index.
    Returns an ``(n_G, n_G)`` CSR matrix.
    """
    import scipy.sparse as sp

    gy, gx = mask.shape
    index = -np.ones(gy * gx, dtype=np.int64)
    active = np.flatnonzero(mask.ravel())
    index[active] = np.arange(active.size)
    idx = index.reshape(gy, gx)
    rows: list[NDArray[np.int64]] = []
    cols: list[NDArray[np.int64]] = []
    # horizontal and vertical edges between two cells of G
    for a, b in ((idx[:, :-1], idx[:, 1:]), (idx[:-1, :], idx[1:, :])):
        both = (a >= 0) & (b >= 0)
        rows += [a[both], b[both]]
        cols += [b[both], a[both]]
    r = np.concatenate(rows) if rows else np.zeros(0, np.int64)
    c = np.concatenate(cols) if cols else np.zeros(0, np.int64)
    n = active.size
    adj = sp.csr_matrix((np.ones(r.size), (r, c)), shape=(n, n))
    degree = np.asarray(adj.sum(axis=1)).ravel()
    lap = sp.diags(degree) - adj
    return sp.csr_matrix(tau * sp.identity(n) + beta * lap)


class NumpyBelief:
    """NumPy/SciPy reference implementation of one LGCP belief (same interface as the Rust core).

    ``params`` are validated already (`BeliefParams`); ``mask`` is a non-empty ``(Gy, Gx)`` bool.

    State is stored over the cells of G only (vectors of length ``n_active``); the properties
    scatter it to ``(Gy, Gx)`` arrays with the prior values outside G.
    """

    def __init__(self, mask: NDArray[np.bool_], params: BeliefParams) -> None:
        self._mask = np.ascontiguousarray(mask, dtype=bool)
        self.shape: tuple[int, int] = (int(mask.shape[0]), int(mask.shape[1]))
        self._active = np.flatnonzero(self._mask.ravel())
        self.n_active = int(self._active.size)
        self.params = params
        self.tau, self.beta = params.tau, params.beta
        self.n_newton, self.n_pcg = params.n_newton, params.n_pcg
        self.gamma_v = params.gamma_v
        self.sigma2_min, self.sigma2_max = params.sigma2_min, params.sigma2_max
        self.likelihood, self.solver = params.likelihood, params.solver
        self.pcg_tol, self.pcg_max_iter = params.pcg_tol, params.pcg_max_iter
        self._Q = precision_matrix(self._mask, self.tau, self.beta)
        self._Qdiag = self._Q.diagonal()
        self.reset()

    # -- state -------------------------------------------------------------------------------
    def reset(self) -> None:
        """Back to the prior B0: u = 0, var = sigma2_max, no visits, staleness 1 on G."""
        n = self.n_active
        self._u = np.zeros(n)
        self._var = np.full(n, self.sigma2_max)
        self._visits = np.zeros(n)
        self._stale = np.ones(n)
        self._Y = np.zeros(n)
        self._E = np.zeros(n)

    def _full(self, v: NDArray[np.float64], outside: float) -> NDArray[np.float64]:
        out = np.full(self.shape[0] * self.shape[1], outside)
        out[self._active] = v
        return out.reshape(self.shape)

    @property
    def u(self) -> NDArray[np.float64]:
        return self._full(self._u, 0.0)

    @property
    def var(self) -> NDArray[np.float64]:
        return self._full(self._var, self.sigma2_max)

    @property
    def visits(self) -> NDArray[np.float64]:
        return self._full(self._visits, 0.0)

    @property
    def staleness(self) -> NDArray[np.float64]:
        return self._full(self._stale, 0.0)

    @property
    def counts(self) -> NDArray[np.float64]:
        return self._full(self._Y, 0.0)

    @property
    def exposure(self) -> NDArray[np.float64]:
        return self._full(self._E, 0.0)

    def set_state(self, u, var, visits, staleness, counts, exposure) -> None:
        a = self._active
        self._u = np.asarray(u, float).ravel()[a].copy()
        self._var = np.asarray(var, float).ravel()[a].copy()
        self._visits = np.asarray(visits, float).ravel()[a].copy()
        self._stale = np.asarray(staleness, float).ravel()[a].copy()
        self._Y = np.asarray(counts, float).ravel()[a].copy()
        self._E = np.asarray(exposure, float).ravel()[a].copy()

    def summary(self) -> tuple[float, float, float]:
        """Means over G of exp(u), var and visits: the paper's phi of eq. (state_space)."""
        lam = np.exp(np.clip(self._u, -U_BOUND, U_BOUND))
        return float(lam.mean()), float(self._var.mean()), float(self._visits.mean())

    # -- numerics ----------------------------------------------------------------------------
    def _gradient_hessian_diag(
        self, u: NDArray[np.float64], y: NDArray[np.float64], e: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        lam = np.exp(np.clip(u, -U_BOUND, U_BOUND))
        if self.likelihood == "cumulative":
            w = self._E * lam
            g = self._Y - w - self._Q @ u
        else:
            w = e * lam  # eq. (gradient), (hessian): current step only
            g = e * (y - lam) - self._Q @ u
        return g, w

    def log_posterior(self, y: NDArray[np.float64], exposure: NDArray[np.bool_]) -> float:
        """Log posterior (up to a constant) at the current u, eq. (log_posterior)."""
        a = self._active
        yv = np.asarray(y, float).ravel()[a]
        ev = np.asarray(exposure, bool).ravel()[a].astype(float)
        u = self._u
        lam = np.exp(np.clip(u, -U_BOUND, U_BOUND))
        with np.errstate(over="ignore", invalid="ignore"):  # checked below
            if self.likelihood == "cumulative":
                ll = float(np.sum(self._Y * u - self._E * lam))
            else:
                ll = float(np.sum(ev * (yv * u - lam)))
            value = ll - 0.5 * float(u @ (self._Q @ u))
        if not np.isfinite(value):  # as the core: a numerical failure, not bad input
            raise RuntimeError(f"log_posterior: the computed result is not finite ({value}; the "
                               "counts or exposure sums overflow)")
        return value

    def _solve(self, w: NDArray[np.float64], g: NDArray[np.float64]) -> NDArray[np.float64]:
        """Solve ``(diag(w) + Q) d = g``."""
        if self.solver == "cholesky":
            import scipy.sparse as sp
            import scipy.sparse.linalg as spla

            H = (self._Q + sp.diags(w)).tocsc()
            return np.asarray(spla.spsolve(H, g), dtype=float)
        Q = self._Q
        m = w + self._Qdiag  # Jacobi preconditioner, eq. (hessian_diagonal)
        d = np.zeros_like(g)
        r = g.copy()
        z = r / m
        p = z.copy()
        rz = float(r @ z)
        if self.solver == "pcg":
            n_iter, tol2 = self.n_pcg, -1.0
        else:
            n_iter, tol2 = self.pcg_max_iter, (self.pcg_tol**2) * float(g @ g)
        for _ in range(n_iter):
            if rz == 0.0 or (tol2 >= 0.0 and float(r @ r) <= tol2):
                break
            Ap = w * p + Q @ p
            pAp = float(p @ Ap)
            if pAp == 0.0:
                break
            alpha = rz / pAp
            d += alpha * p
            r -= alpha * Ap
            z = r / m
            rz_new = float(r @ z)
            p = z + (rz_new / rz) * p
            rz = rz_new
        return d

    def step(
        self, y: NDArray[np.float64], exposure: NDArray[np.bool_]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        a = self._active
        yv = np.asarray(y, float).ravel()[a]
        e = np.asarray(exposure, bool).ravel()[a]
        ef = e.astype(float)
        # 1. variance predict, eq. (variance_predict)
        var_pred = np.minimum(self._var * (1.0 + self.gamma_v), self.sigma2_max)
        # 2. Laplace approximation by Newton iterations, eqs. (gradient)-(newton_update)
        if self.likelihood == "cumulative":
            self._Y += ef * yv
            self._E += ef
        for _ in range(self.n_newton):
            g, w = self._gradient_hessian_diag(self._u, yv, ef)
            d = self._solve(w, g)
            self._u = np.clip(self._u + d, -U_BOUND, U_BOUND)
        # 3. variance update, eq. (variance_update), with the paper's constant 4*beta
        lam = np.exp(np.clip(self._u, -U_BOUND, U_BOUND))
        post = np.clip(1.0 / (lam + self.tau + 4.0 * self.beta), self.sigma2_min, self.sigma2_max)
        self._var = np.where(e, post, var_pred)
        # 4. visit counts and staleness (Algorithm 1)
        self._visits += ef
        self._stale = np.where(e, 0.0, self._stale) + 1.0
        return self._full(var_pred, self.sigma2_max), self._full(self._var, self.sigma2_max)
