"""PathMI scoring (the paper's section "PathMI Information Score Planning"; SPEC section 5): the
scores of every agent's straight candidate paths, eqs. (candidate_path), (path_coverage),
(pathmi_score) and (xi_definition), the service-aware variant of docs/model.md, and the action
toward the best path's first waypoint, eqs. (best_path) and (pathmi_action).

The numerics run in the Rust core through ONE entry point, `hbrl._core.pathmi`, which takes the
arrays and a `PathMIParams` (with `ServiceTerms` for the service-aware planner); `pathmi_scores`
is the SPEC section 6 function over it. The NumPy transcriptions the core is tested against live
apart, in `hbrl.reference.pathmi`. The planners that fly these scores are in `hbrl.planners`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from hbrl.config import EnvConfig

__all__ = ["DIRECTIONS", "EPS", "HOVER", "PathMIParams", "ServiceTerms", "core_pathmi",
           "pathmi_actions", "pathmi_scores", "pathmi_service_scores"]

#: The 8 candidate directions, in this order; ties go to the first (SPEC section 5).
DIRECTIONS = np.array(
    [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)], dtype=np.float64
)
EPS = 1e-6  #: epsilon of eq. (pathmi_action)
#: The hover candidate's direction (zero motion): its waypoints all sit at the agent's position.
HOVER = np.zeros(2)


@dataclass(frozen=True)
class ServiceTerms:
    """The service-aware part of PathMI (docs/model.md, "Service-aware PathMI"): ``weight`` of the
    expected service along a path, the reward's ``w1``, ``n_s`` and ``pi_req``, and ``hover``
    (the ninth candidate that stays in place)."""

    weight: float
    w1: float
    n_s: float
    pi_req: float
    hover: bool = True

    def __post_init__(self) -> None:
        for name in ("weight", "w1", "n_s", "pi_req"):
            v = getattr(self, name)
            label = "service_weight" if name == "weight" else name
            if isinstance(v, bool) or not np.isfinite(v) or v < 0:
                raise ValueError(f"{label}: must be a finite number >= 0, got {v!r}")


@dataclass(frozen=True)
class PathMIParams:
    """The parameters of one PathMI call: ``delta`` (cell size, m), ``r_c`` (footprint radius,
    m), ``d_max`` (step length, m), ``L`` (waypoints per path), ``omega_s`` (staleness weight),
    ``s_max`` (staleness normaliser: the paper's T), and ``service`` (None: the paper's PathMI)."""

    delta: float
    r_c: float
    d_max: float
    L: int
    omega_s: float
    s_max: float
    service: ServiceTerms | None = None

    def __post_init__(self) -> None:
        L = self.L
        if isinstance(L, bool) or not isinstance(L, (int, np.integer)) or L < 1:
            raise ValueError(f"L: must be an integer >= 1, got {L!r}")
        for name in ("delta", "r_c", "s_max"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"{name}: must be a finite number > 0, got {v!r}")
        for name in ("d_max", "omega_s"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"{name}: must be a finite number >= 0, got {v!r}")

    @classmethod
    def of(cls, cfg: EnvConfig, service: ServiceTerms | None = None) -> PathMIParams:
        """The parameters of an env config (its ``delta``, ``r_c``, ``d_max``, ``L``,
        ``omega_s`` and ``s_max``, 0 meaning T)."""
        return cls(float(cfg.delta), float(cfg.r_c), float(cfg.d_max), int(cfg.L),
                   float(cfg.omega_s), float(cfg.staleness_max), service)


def _as_f64(name: str, a: Any, shape: tuple[int, ...] | None = None, finite: bool = True
            ) -> NDArray[np.float64]:
    arr = np.ascontiguousarray(a, dtype=np.float64)
    if shape is not None and arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
    if finite and not np.isfinite(arr).all():
        raise ValueError(f"{name}: values must be finite")
    return arr


_PathArgs = tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_],
                  NDArray[np.float64], NDArray[np.float64]]


def _check_pathmi_args(var: Any, visits: Any, staleness: Any, mask: Any, positions: Any,
                       bounds: Any, finite: bool = True) -> _PathArgs:
    """Shapes, dtypes and bounds of the PathMI inputs; with ``finite``, also that every value is
    finite (the core checks the cells its paths read either way)."""
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"mask: expected a (Gy, Gx) array, got shape {m.shape}")
    shape = (int(m.shape[0]), int(m.shape[1]))
    m = np.ascontiguousarray(m, dtype=bool)
    var = _as_f64("var", var, shape, finite)
    visits = _as_f64("visits", visits, shape, finite)
    staleness = _as_f64("staleness", staleness, shape, finite)
    pos = _as_f64("positions", positions)
    if pos.ndim != 2 or pos.shape[1] != 2:
        raise ValueError(f"positions: expected shape (N, 2), got {pos.shape}")
    b = _as_f64("bounds", bounds, (pos.shape[0], 4))
    if (b[:, 0] > b[:, 1]).any() or (b[:, 2] > b[:, 3]).any():
        raise ValueError("bounds: each row must be xmin <= xmax, ymin <= ymax")
    return var, visits, staleness, m, pos, b


def core_pathmi(var: Any, visits: Any, staleness: Any, mask: Any, positions: Any, bounds: Any,
                params: PathMIParams, u: Any = None, *, actions: bool = False,
                finite: bool = True) -> NDArray[np.float64]:
    """The core's one PathMI call on checked arrays: scores, or with ``actions`` the actions.
    ``finite=False`` skips the check of every grid value (the belief's arrays are finite by its
    invariants, and the core checks the cells its paths read)."""
    from hbrl import _core

    args = _check_pathmi_args(var, visits, staleness, mask, positions, bounds, finite)
    uu = None if params.service is None else _as_f64("u", u, args[0].shape, finite)
    return _core.pathmi(*args, params, uu, actions)


def pathmi_scores(
    var: NDArray[np.float64],
    visits: NDArray[np.float64],
    staleness: NDArray[np.float64],
    mask: NDArray[np.bool_],
    positions: NDArray[np.float64],
    bounds: NDArray[np.float64],
    *,
    delta: float,
    r_c: float,
    d_max: float,
    L: int,
    omega_s: float,
    s_max: float,
    backend: str = "rust",
) -> NDArray[np.float64]:
    """PathMI score of each agent's 8 candidate paths, eq. (pathmi_score).

    Args:
        var, visits, staleness: ``(Gy, Gx)`` belief arrays (sigma^2, n, s).
        mask: ``(Gy, Gx)`` bool operational grid G.
        positions: ``(N, 2)`` agent positions (m). bounds: ``(N, 4)`` subregions
            ``xmin, xmax, ymin, ymax`` (m) that clip the waypoints.
        delta: cell size (m); r_c: footprint radius (m); d_max: step length (m); L: horizon;
        omega_s: staleness weight; s_max: staleness normaliser (the paper: T).

    Returns:
        ``(N, 8)`` float64, directions in `DIRECTIONS` order.
    """
    params = PathMIParams(float(delta), float(r_c), float(d_max), L, float(omega_s), float(s_max))
    if backend == "numpy":
        from hbrl.reference.pathmi import pathmi_scores_reference

        args = _check_pathmi_args(var, visits, staleness, mask, positions, bounds)
        return pathmi_scores_reference(*args, delta=delta, r_c=r_c, d_max=d_max, L=int(L),
                                       omega_s=omega_s, s_max=s_max)
    return core_pathmi(var, visits, staleness, mask, positions, bounds, params)


def pathmi_service_scores(
    var: NDArray[np.float64], visits: NDArray[np.float64], staleness: NDArray[np.float64],
    u: NDArray[np.float64], mask: NDArray[np.bool_], positions: NDArray[np.float64],
    bounds: NDArray[np.float64], *, delta: float, r_c: float, d_max: float, L: int,
    omega_s: float, s_max: float, service_weight: float, w1: float, n_s: float, pi_req: float,
    hover: bool = True, backend: str = "rust",
) -> NDArray[np.float64]:
    """Service-aware PathMI scores: PathMI's score (eq. pathmi_score) plus the expected service
    along the path under the current posterior (docs/model.md, "Service-aware PathMI"):

        ``score_k = pathmi_k + service_weight * w1 * n_s * pi_req
                    * sum_{l=1..L} sum_{c in footprint(waypoint l)} E[rho_c]``,

    ``E[rho_c] = exp(clip(u_c + var_c / 2, -U_BOUND, U_BOUND))`` over the cells of G (the
    log-normal mean, with the belief's exponent clamp). The sum is per waypoint, since the
    service reward is earned at every step. With ``hover`` a ninth candidate stays in place (all
    its waypoints at ``clip(p, A_i)``). ``service_weight = 0`` without ``hover`` gives
    `pathmi_scores` bit for bit.

    Arguments as `pathmi_scores`, and ``u`` ``(Gy, Gx)`` the posterior mean of the log-intensity;
        ``service_weight, w1, n_s, pi_req`` finite and ``>= 0``.

    Returns:
        ``(N, 8)`` float64, or ``(N, 9)`` with ``hover`` (the hover candidate last).
    """
    terms = ServiceTerms(service_weight, w1, n_s, pi_req, bool(hover))
    params = PathMIParams(float(delta), float(r_c), float(d_max), L, float(omega_s), float(s_max),
                          terms)
    if backend == "numpy":
        from hbrl.reference.pathmi import pathmi_service_scores_reference

        va, vi, st, ma, po, bo = _check_pathmi_args(var, visits, staleness, mask, positions,
                                                    bounds)
        uu = _as_f64("u", u, va.shape)
        return pathmi_service_scores_reference(
            va, vi, st, uu, ma, po, bo, delta=delta, r_c=r_c, d_max=d_max, L=int(L),
            omega_s=omega_s, s_max=s_max, service_weight=float(service_weight), w1=float(w1),
            n_s=float(n_s), pi_req=float(pi_req), hover=bool(hover))
    return core_pathmi(var, visits, staleness, mask, positions, bounds, params, u)


def _toward(target: NDArray[np.float64], pos: NDArray[np.float64]) -> NDArray[np.float64]:
    """Eq. (pathmi_action): unit vector toward ``target``, clipped to [-1, 1]^2."""
    dp = target - pos
    norm = np.maximum(np.linalg.norm(dp, axis=-1, keepdims=True), EPS)
    return np.clip(dp / norm, -1.0, 1.0)


def pathmi_actions(scores: NDArray[np.float64], positions: NDArray[np.float64],
                   bounds: NDArray[np.float64], d_max: float) -> NDArray[np.float64]:
    """Actions ``(N, 2)`` toward the first waypoint of each agent's best path, eqs. (best_path),
    (pathmi_action). ``np.argmax`` gives ties to the first direction. ``scores`` ``(N, 8)``, or
    ``(N, 9)`` with the hover candidate last (its action is the zero vector)."""
    dirs = np.vstack([DIRECTIONS, HOVER]) if scores.shape[1] == 9 else DIRECTIONS
    best = np.argmax(scores, axis=1)
    first = positions + d_max * dirs[best]
    first[:, 0] = np.clip(first[:, 0], bounds[:, 0], bounds[:, 1])
    first[:, 1] = np.clip(first[:, 1], bounds[:, 2], bounds[:, 3])
    return _toward(first, positions)


