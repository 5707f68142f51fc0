"""The LGCP belief of the demand field: GMRF prior, Laplace approximation, temporal variance growth.

`LGCPBelief` is the one class the rest of hbrl uses. It has two interchangeable backends:

* ``"rust"`` (default): the `hbrl._core` extension, allocation-free, GIL released while it works;
* ``"numpy"``: `NumpyBelief` below, a direct, vectorised transcription of the paper's equations,
  kept as the readable reference that the Rust core is tested against (to 1e-10).

One call of `LGCPBelief.step` is one environment step of the paper's Algorithm 1, in this order
(see SPEC section 2 and ``docs/model.md``):

1. variance predict, eq. (variance_predict):  ``var~ = min(var * (1 + gamma_v), sigma2_max)`` on G;
2. ``n_newton`` Newton iterations, eqs. (gradient), (hessian), (newton_update), each solving
   ``H d = g`` by ``n_pcg`` Jacobi-preconditioned CG iterations from ``d = 0`` (eq.
   hessian_diagonal gives the preconditioner), warm-started from the previous mode;
3. variance update, eq. (variance_update): ``max(1 / (exp(u) + tau + 4 beta), sigma2_min)`` on the
   covered cells, ``var~`` elsewhere;
4. visit counts ``n += e`` and staleness (covered cells to 0, then +1 on G).

Arrays are ``(Gy, Gx)`` float64 in C order; cells outside the operational grid G (the mask) take no
part and keep their prior values.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:  # SciPy is imported where the NumPy reference needs it: the Rust backend and
    import scipy.sparse as sp  # the CLI start without it (about 0.15 s)

__all__ = ["U_BOUND", "BeliefParams", "LGCPBelief", "NumpyBelief", "precision_matrix"]

#: Bound on the log-intensity: exponent arguments and ``u`` itself are clamped to
#: ``[-U_BOUND, U_BOUND]`` so that ``exp(u)`` stays finite for any count (documented deviation; it
#: never binds for counts below ~1e13).
U_BOUND = 30.0

from hbrl.config import Backend, BeliefParams, Likelihood, Solver  # noqa: E402 - after U_BOUND

STATE_KEYS = ("u", "var", "visits", "staleness", "counts", "exposure")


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


def _check_grid(name: str, arr: Any, shape: tuple[int, int], kind: str) -> NDArray[Any]:
    """Validate a (Gy, Gx) array argument; returns a C-contiguous copy of the right dtype."""
    a = np.asarray(arr)
    if a.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {a.shape}")
    if kind == "bool":
        if a.dtype != np.bool_:
            if a.dtype.kind not in "biuf" or not np.isin(a, (0, 1)).all():
                raise ValueError(f"{name}: expected a boolean array, got dtype {a.dtype}")
        return np.ascontiguousarray(a, dtype=bool)
    if a.dtype.kind not in "biuf":
        raise ValueError(f"{name}: expected a numeric array, got dtype {a.dtype}")
    a = np.ascontiguousarray(a, dtype=np.float64)
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: values must be finite")
    return a


class LGCPBelief:
    """Online LGCP belief over the operational grid G (SPEC section 2, paper Algorithm 1).

    Built from a `BeliefParams` (``LGCPBelief(mask, cfg.belief_params())``) or by keyword
    (``LGCPBelief(mask, tau=1.0, beta=0.2, backend="numpy")``); keywords given with ``params``
    override its fields. Omitted keywords take the `BeliefParams` defaults (the paper's Table).

    Args:
        mask: ``(Gy, Gx)`` bool, the operational grid G (union of the agents' subregions).
        params: all of the parameters below at once.
        tau: prior precision (> 0). beta: spatial smoothness (>= 0).
        n_newton: Newton iterations per step (>= 1). n_pcg: PCG iterations per Newton step (>= 1).
        gamma_v: variance growth rate per step (>= 0; 0 switches temporal decay off).
        sigma2_min, sigma2_max: variance floor and ceiling, ``0 < sigma2_min <= sigma2_max``.
        backend: ``"rust"`` (the compiled core) or ``"numpy"`` (the reference).
        likelihood: ``"cumulative"`` (exposure-weighted counts over the episode, default) or
            ``"instant"`` (eq. log_posterior literally: the current step's counts only).
        solver: ``"pcg"`` (exactly ``n_pcg`` iterations, the paper), ``"pcg_tol"`` (until the
            relative residual is below ``pcg_tol``, at most ``pcg_max_iter``) or ``"cholesky"``
            (exact sparse Cholesky solve).

    Attributes ``u``, ``var``, ``visits``, ``staleness`` (and ``counts``, ``exposure``: the sums Y
    and E of the cumulative likelihood) are fresh ``(Gy, Gx)`` float64 arrays.
    """

    def __init__(
        self,
        mask: NDArray[np.bool_],
        params: BeliefParams | None = None,
        *,
        tau: float | None = None,
        beta: float | None = None,
        n_newton: int | None = None,
        n_pcg: int | None = None,
        gamma_v: float | None = None,
        sigma2_min: float | None = None,
        sigma2_max: float | None = None,
        backend: Backend | None = None,
        likelihood: Likelihood | None = None,
        solver: Solver | None = None,
        pcg_tol: float | None = None,
        pcg_max_iter: int | None = None,
    ) -> None:
        given: dict[str, Any] = {k: v for k, v in (
            ("tau", tau), ("beta", beta), ("n_newton", n_newton), ("n_pcg", n_pcg),
            ("gamma_v", gamma_v), ("sigma2_min", sigma2_min), ("sigma2_max", sigma2_max),
            ("backend", backend), ("likelihood", likelihood), ("solver", solver),
            ("pcg_tol", pcg_tol), ("pcg_max_iter", pcg_max_iter)) if v is not None}
        if params is None:
            params = BeliefParams(**given)
        elif not isinstance(params, BeliefParams):
            raise ValueError(f"params: expected a BeliefParams, got {type(params).__name__}")
        elif given:
            params = params.replace(**given)
        m = np.asarray(mask)
        if m.ndim != 2 or m.shape[0] < 1 or m.shape[1] < 1:
            raise ValueError(f"mask: expected a 2-D (Gy, Gx) array, got shape {m.shape}")
        m = _check_grid("mask", m, (int(m.shape[0]), int(m.shape[1])), "bool")
        if not m.any():
            raise ValueError("mask: the operational grid is empty (no True cell)")
        if params.backend == "rust":
            from hbrl import _core

            self._impl: Any = _core.Belief(m, params)  # type: ignore[arg-type]  # frozen fields are read-only, the Protocol's settable
        else:
            self._impl = NumpyBelief(m, params)
        self.params = params
        self.mask = m
        self.shape: tuple[int, int] = (int(m.shape[0]), int(m.shape[1]))
        self.backend = params.backend
        self.likelihood = params.likelihood
        self.sigma2_min, self.sigma2_max = params.sigma2_min, params.sigma2_max

    def step(
        self, y: NDArray[np.float64], exposure: NDArray[np.bool_]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """One belief step. ``y``: ``(Gy, Gx)`` non-negative counts (0 off the footprint);
        ``exposure``: ``(Gy, Gx)`` bool, the covered cells C(t) (outside G it is ignored).

        Returns ``(var_pred, var_post)``: the predicted variance before and the posterior variance
        after this step's observations, both ``(Gy, Gx)`` float64.
        """
        yv = _check_grid("y", y, self.shape, "float")
        if (yv < 0).any():
            raise ValueError("y: counts must be >= 0")
        ev = _check_grid("exposure", exposure, self.shape, "bool")
        return self._impl.step(yv, ev)

    @property
    def u(self) -> NDArray[np.float64]:
        """Posterior mode of the log-intensity, ``(Gy, Gx)``."""
        return self._impl.u

    @property
    def var(self) -> NDArray[np.float64]:
        """Posterior variance proxy sigma^2(t+), ``(Gy, Gx)``, within [sigma2_min, sigma2_max]."""
        return self._impl.var

    @property
    def visits(self) -> NDArray[np.float64]:
        """Visit counts n_c since the last reset, ``(Gy, Gx)``."""
        return self._impl.visits

    @property
    def staleness(self) -> NDArray[np.float64]:
        """Steps since the last observation s_c as the planner sees it, ``(Gy, Gx)``."""
        return self._impl.staleness

    @property
    def counts(self) -> NDArray[np.float64]:
        """Sum of observed counts Y over the episode (cumulative likelihood), ``(Gy, Gx)``."""
        return self._impl.counts

    @property
    def exposure(self) -> NDArray[np.float64]:
        """Sum of exposures E over the episode (cumulative likelihood), ``(Gy, Gx)``."""
        return self._impl.exposure

    def summary(self) -> tuple[float, float, float]:
        """``(mean exp(u), mean var, mean visits)`` over G: phi of eq. (state_space)."""
        return self._impl.summary()

    def log_posterior(self, y: NDArray[np.float64], exposure: NDArray[np.bool_]) -> float:
        """Log posterior up to a constant at the current mode (for diagnostics and tests)."""
        yv = _check_grid("y", y, self.shape, "float")
        ev = _check_grid("exposure", exposure, self.shape, "bool")
        return float(self._impl.log_posterior(yv, ev))

    def reset(self) -> None:
        """Reset to the prior B0 = {u = 0, var = sigma2_max}, visits 0, staleness 1 on G."""
        self._impl.reset()

    def get_state(self) -> dict[str, NDArray[np.float64]]:
        """The whole posterior: ``u, var, visits, staleness, counts, exposure`` (each (Gy, Gx))."""
        return {k: getattr(self._impl, k) for k in STATE_KEYS}

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore a state from `get_state` exactly (missing ``counts``/``exposure``: zeros)."""
        if not isinstance(state, dict):
            raise ValueError("state: expected a dict from get_state()")
        unknown = set(state) - set(STATE_KEYS)
        if unknown:
            raise ValueError(f"state: unknown keys {sorted(unknown)}")
        arrays = {}
        for k in STATE_KEYS:
            if k not in state:
                if k in ("u", "var"):
                    raise ValueError(f"state: missing key {k!r}")
                arrays[k] = np.zeros(self.shape)
                if k == "staleness":
                    arrays[k] = self.mask.astype(float)
                continue
            arrays[k] = _check_grid(f"state[{k!r}]", state[k], self.shape, "float")
        on = self.mask
        v = arrays["var"][on]
        if (v < self.sigma2_min).any() or (v > self.sigma2_max).any():
            raise ValueError(
                f"state['var']: values on G must lie in [{self.sigma2_min}, {self.sigma2_max}]"
            )
        for k in ("visits", "staleness", "counts", "exposure"):
            if (arrays[k][on] < 0).any():
                raise ValueError(f"state[{k!r}]: values must be >= 0")
        self._impl.set_state(*(arrays[k] for k in STATE_KEYS))
