"""The LGCP belief of the demand field: GMRF prior, Laplace approximation, temporal variance growth.

`LGCPBelief` is the one class the rest of hbrl uses. It has two interchangeable backends:

* ``"rust"`` (default): the `hbrl._core` extension, allocation-free, GIL released while it works;
* ``"numpy"``: `NumpyBelief` (`hbrl.reference.belief`, importable from here too), a direct,
  vectorised transcription of the paper's equations, kept as the readable reference that the
  Rust core is tested against (to 1e-10).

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

from typing import Any

import numpy as np
from numpy.typing import NDArray

from hbrl.config import U_BOUND, Backend, BeliefParams, Likelihood, Solver
from hbrl.reference.belief import NumpyBelief, precision_matrix

__all__ = ["U_BOUND", "BeliefParams", "LGCPBelief", "NumpyBelief", "precision_matrix"]

STATE_KEYS = ("u", "var", "visits", "staleness", "counts", "exposure")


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
