"""Phase-1 planners: PathMI (the paper's), its service-aware variant and the Appendix A baselines
UCB, lawnmower and random (the oracle lives in `hbrl.oracle` and registers lazily).

Every planner has one interface, ``reset(env)`` at the start of an episode and ``act(env)`` ->
joint action ``(2N,)`` float32 in ``[-1, 1]``, reading the unwrapped `hbrl.env.MultiUAVEnv`
(positions, subregions, belief). A new planner is one class plus an entry in `PLANNERS` (or
`LAZY_PLANNERS` for a class of another module); `make_planner` builds every one through it.

`pathmi_scores` is the SPEC section 6 function: PathMI scores of the 8 straight candidate paths of
every agent (eqs. candidate_path, path_coverage, pathmi_score, xi_definition), computed by the Rust
core; `pathmi_scores_reference` is the NumPy transcription it is tested against.

The module is longer than the others (about 570 lines) because each core function has its NumPy
reference and its argument checks beside it, where a reader compares them.
"""

from __future__ import annotations

import abc
import importlib
import importlib.util
import math
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from hbrl.grid import cell_centres, footprint_cells

if TYPE_CHECKING:
    from hbrl.config import ExploreConfig
    from hbrl.env import MultiUAVEnv

__all__ = [
    "DIRECTIONS",
    "HOVER",
    "LAZY_PLANNERS",
    "PLANNERS",
    "UCB",
    "Lawnmower",
    "PathMI",
    "PathMIService",
    "Planner",
    "RandomPlanner",
    "make_planner",
    "pathmi_actions",
    "pathmi_scores",
    "pathmi_scores_reference",
    "pathmi_service_scores",
    "pathmi_service_scores_reference",
    "planner_class",
    "planner_names",
]

#: The 8 candidate directions, in this order; ties go to the first (SPEC section 5).
DIRECTIONS = np.array(
    [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)], dtype=np.float64
)
EPS = 1e-6  #: epsilon of eq. (pathmi_action)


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


def _check_scalars(*, delta: float, r_c: float, d_max: float, L: int, omega_s: float,
                   s_max: float) -> None:
    if isinstance(L, bool) or not isinstance(L, (int, np.integer)) or L < 1:
        raise ValueError(f"L: must be an integer >= 1, got {L!r}")
    for name, v in (("delta", delta), ("r_c", r_c), ("s_max", s_max)):
        if not np.isfinite(v) or v <= 0:
            raise ValueError(f"{name}: must be a finite number > 0, got {v!r}")
    for name, v in (("d_max", d_max), ("omega_s", omega_s)):
        if not np.isfinite(v) or v < 0:
            raise ValueError(f"{name}: must be a finite number >= 0, got {v!r}")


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
    _check_scalars(delta=delta, r_c=r_c, d_max=d_max, L=L, omega_s=omega_s, s_max=s_max)
    args = _check_pathmi_args(var, visits, staleness, mask, positions, bounds)
    if backend == "numpy":
        return pathmi_scores_reference(*args, delta=delta, r_c=r_c, d_max=d_max, L=int(L),
                                       omega_s=omega_s, s_max=s_max)
    from hbrl import _core

    return _core.pathmi_scores(*args, float(delta), float(r_c), float(d_max), int(L),
                               float(omega_s), float(s_max))


def _waypoints(pos: NDArray[np.float64], bound: NDArray[np.float64], d_max: float, L: int,
               dirs: NDArray[np.float64] = DIRECTIONS) -> NDArray[np.float64]:
    """``(K, L, 2)`` waypoints ``clip(p + l d_max d, A_i)`` of the K directions ``dirs``, eq.
    (candidate_path)."""
    steps = np.arange(1, L + 1, dtype=np.float64)[None, :, None] * d_max * dirs[:, None, :]
    w = pos[None, None, :] + steps
    w[..., 0] = np.clip(w[..., 0], bound[0], bound[1])
    w[..., 1] = np.clip(w[..., 1], bound[2], bound[3])
    return w


def _union_scores(var, visits, staleness, mask, positions, bounds, dirs, *, delta, r_c, d_max, L,
                  omega_s, s_max) -> NDArray[np.float64]:
    """Eq. (pathmi_score) of the paths along ``dirs``: ``(N, len(dirs))``."""
    gy, gx = mask.shape
    cx, cy = cell_centres(gx, gy, delta)
    # per-cell weight (xi_c + omega_s min(s_c / s_max, 1)) sigma_c^2
    weight = (1.0 / (1.0 + visits) + omega_s * np.minimum(staleness / s_max, 1.0)) * var
    out = np.zeros((positions.shape[0], len(dirs)))
    for i, (pos, bound) in enumerate(zip(positions, bounds, strict=True)):
        for k, path in enumerate(_waypoints(pos, bound, d_max, L, dirs)):
            seen = np.zeros((gy, gx), dtype=bool)  # eq. (path_coverage): union, each cell once
            for wx, wy in path:
                dx, dy = cx[None, :] - wx, cy[:, None] - wy
                seen |= dx * dx + dy * dy <= r_c * r_c
            out[i, k] = weight[seen & mask].sum()
    return out


def pathmi_scores_reference(
    var: NDArray[np.float64], visits: NDArray[np.float64], staleness: NDArray[np.float64],
    mask: NDArray[np.bool_], positions: NDArray[np.float64], bounds: NDArray[np.float64], *,
    delta: float, r_c: float, d_max: float, L: int, omega_s: float, s_max: float,
) -> NDArray[np.float64]:
    """NumPy transcription of eqs. (candidate_path)-(xi_definition); same result as the core."""
    return _union_scores(var, visits, staleness, mask, positions, bounds, DIRECTIONS, delta=delta,
                         r_c=r_c, d_max=d_max, L=L, omega_s=omega_s, s_max=s_max)


#: The hover candidate's direction (zero motion): its waypoints all sit at the agent's position.
HOVER = np.zeros(2)


def _check_service_args(u: Any, shape: tuple[int, int], service_weight: float, w1: float,
                        n_s: float, pi_req: float, finite: bool = True) -> NDArray[np.float64]:
    for name, v in (("service_weight", service_weight), ("w1", w1), ("n_s", n_s),
                    ("pi_req", pi_req)):
        if isinstance(v, bool) or not np.isfinite(v) or v < 0:
            raise ValueError(f"{name}: must be a finite number >= 0, got {v!r}")
    return _as_f64("u", u, shape, finite)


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
    _check_scalars(delta=delta, r_c=r_c, d_max=d_max, L=L, omega_s=omega_s, s_max=s_max)
    va, vi, st, ma, po, bo = _check_pathmi_args(var, visits, staleness, mask, positions, bounds)
    uu = _check_service_args(u, (va.shape[0], va.shape[1]), service_weight, w1, n_s, pi_req)
    if backend == "numpy":
        return pathmi_service_scores_reference(
            va, vi, st, uu, ma, po, bo, delta=delta, r_c=r_c, d_max=d_max, L=int(L),
            omega_s=omega_s, s_max=s_max, service_weight=float(service_weight), w1=float(w1),
            n_s=float(n_s), pi_req=float(pi_req), hover=bool(hover))
    from hbrl import _core

    return _core.pathmi_service_scores(va, vi, st, uu, ma, po, bo, float(delta), float(r_c),
                                       float(d_max), int(L), float(omega_s), float(s_max),
                                       float(service_weight), float(w1), float(n_s),
                                       float(pi_req), bool(hover))


def pathmi_service_scores_reference(
    var: NDArray[np.float64], visits: NDArray[np.float64], staleness: NDArray[np.float64],
    u: NDArray[np.float64], mask: NDArray[np.bool_], positions: NDArray[np.float64],
    bounds: NDArray[np.float64], *, delta: float, r_c: float, d_max: float, L: int,
    omega_s: float, s_max: float, service_weight: float, w1: float, n_s: float, pi_req: float,
    hover: bool = True,
) -> NDArray[np.float64]:
    """NumPy transcription of `pathmi_service_scores`; same result as the core (to 1e-10)."""
    from hbrl.belief import U_BOUND

    kw = dict(delta=delta, r_c=r_c, d_max=d_max, L=L, omega_s=omega_s, s_max=s_max)
    dirs = np.vstack([DIRECTIONS, HOVER]) if hover else DIRECTIONS
    pm = _union_scores(var, visits, staleness, mask, positions, bounds, dirs, **kw)
    if service_weight == 0:
        return pm
    gy, gx = mask.shape
    cx, cy = cell_centres(gx, gy, delta)
    erho = np.where(mask, np.exp(np.clip(u + var / 2.0, -U_BOUND, U_BOUND)), 0.0)
    coef = service_weight * w1 * n_s * pi_req
    out = pm.copy()
    for i, (pos, bound) in enumerate(zip(positions, bounds, strict=True)):
        for k, path in enumerate(_waypoints(pos, bound, d_max, L, dirs)):
            total = 0.0
            for wx, wy in path:  # per waypoint: the reward is earned at every step
                dx, dy = cx[None, :] - wx, cy[:, None] - wy
                total += float(erho[(dx * dx + dy * dy <= r_c * r_c) & mask].sum())
            out[i, k] = pm[i, k] + coef * total
    return out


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


class Planner(abc.ABC):
    """Interface of a Phase-1 planner.

    A planner builds itself from keyword settings (`from_settings`: the ``explore`` section's
    fields, e.g. ``kappa``, ``service_weight``, ``hover``, and the run's ``seed``; it takes what it
    needs and ignores the rest), so `make_planner` needs nothing but the `PLANNERS` entry.
    """

    name: ClassVar[str] = ""

    @classmethod
    def from_settings(cls, *, seed: int | None = None, **settings: Any) -> Planner:
        """The planner for these settings (default: no settings)."""
        return cls()

    @classmethod
    def from_config(cls, explore_cfg: ExploreConfig, seed: int | None = None) -> Planner:
        """The planner for an ``explore`` config section."""
        return cls.from_settings(seed=seed, **explore_cfg.to_dict())

    def reset(self, env: MultiUAVEnv) -> None:  # noqa: B027 - optional hook, default no-op
        """Called after ``env.reset``."""

    @abc.abstractmethod
    def act(self, env: MultiUAVEnv) -> NDArray[np.float32]:
        """Joint action ``(2N,)`` float32 in [-1, 1] for the current state of ``env``."""


class PathMI(Planner):
    """The paper's planner: 8 straight paths of L waypoints, best PathMI score (SPEC section 5)."""

    name = "pathmi"

    def act(self, env: MultiUAVEnv) -> NDArray[np.float32]:
        cfg, b = env.cfg, env.belief
        bounds = env.grid.subregions
        if cfg.backend == "rust":  # scores, argmax and eq. (pathmi_action) in one core call
            from hbrl import _core

            # the belief's arrays are finite by its invariants, and the core checks the cells
            # its paths read: no second pass over the grid here
            args = _check_pathmi_args(b.var, b.visits, b.staleness, env.grid.mask,
                                      env.positions, bounds, finite=False)
            acts = _core.pathmi_actions(*args, float(cfg.delta), float(cfg.r_c),
                                        float(cfg.d_max), int(cfg.L), float(cfg.omega_s),
                                        float(cfg.staleness_max))
            return acts.astype(np.float32).ravel()
        scores = pathmi_scores(
            b.var, b.visits, b.staleness, env.grid.mask, env.positions, bounds,
            delta=cfg.delta, r_c=cfg.r_c, d_max=cfg.d_max, L=cfg.L, omega_s=cfg.omega_s,
            s_max=cfg.staleness_max, backend=cfg.backend,
        )
        return pathmi_actions(scores, env.positions, bounds, cfg.d_max).astype(np.float32).ravel()


class PathMIService(PathMI):
    """PathMI plus the expected service along each path, and a hover candidate (docs/model.md,
    "Service-aware PathMI"; `pathmi_service_scores`). Settings: ``service_weight`` (>= 0, default
    1) and ``hover`` (default on); weight 0 without hover flies exactly as `PathMI`."""

    name = "pathmi_service"

    def __init__(self, service_weight: float = 1.0, hover: bool = True) -> None:
        if isinstance(service_weight, bool) or not (np.isfinite(service_weight)
                                                    and service_weight >= 0):
            raise ValueError(f"service_weight: must be a finite number >= 0, got {service_weight!r}")
        self.service_weight, self.hover = float(service_weight), bool(hover)

    @classmethod
    def from_settings(cls, *, seed: int | None = None, **settings: Any) -> Planner:
        return cls(settings.get("service_weight", 1.0), settings.get("hover", True))

    def act(self, env: MultiUAVEnv) -> NDArray[np.float32]:
        cfg, b = env.cfg, env.belief
        bounds = env.grid.subregions
        w, w1, n_s, pi_req = (float(self.service_weight), float(cfg.w1), float(cfg.n_s),
                              float(cfg.pi_req))
        if cfg.backend == "rust":  # scores, argmax and eq. (pathmi_action) in one core call
            from hbrl import _core

            var, visits, stale, mask, pos, bnd = _check_pathmi_args(
                b.var, b.visits, b.staleness, env.grid.mask, env.positions, bounds, finite=False)
            u = _check_service_args(b.u, (var.shape[0], var.shape[1]), w, w1, n_s, pi_req,
                                    finite=False)
            acts = _core.pathmi_service_actions(
                var, visits, stale, u, mask, pos, bnd, float(cfg.delta), float(cfg.r_c),
                float(cfg.d_max), int(cfg.L), float(cfg.omega_s), float(cfg.staleness_max),
                w, w1, n_s, pi_req, bool(self.hover))
            return acts.astype(np.float32).ravel()
        scores = pathmi_service_scores(
            b.var, b.visits, b.staleness, b.u, env.grid.mask, env.positions, bounds,
            delta=cfg.delta, r_c=cfg.r_c, d_max=cfg.d_max, L=cfg.L, omega_s=cfg.omega_s,
            s_max=cfg.staleness_max, backend="numpy", service_weight=w, w1=w1, n_s=n_s,
            pi_req=pi_req, hover=bool(self.hover),
        )
        return pathmi_actions(scores, env.positions, bounds, cfg.d_max).astype(np.float32).ravel()


class UCB(Planner):
    """Greedy one-step upper confidence bound (Appendix A): for each of the 8 one-step moves, the
    sum over its footprint of ``u_c + kappa sqrt(var_c)`` (u: the posterior mode of the
    log-intensity, whose variance proxy is var); ties to the first direction."""

    name = "ucb"

    def __init__(self, kappa: float = 2.0) -> None:
        self.kappa = kappa

    @classmethod
    def from_settings(cls, *, seed: int | None = None, **settings: Any) -> Planner:
        return cls(float(settings.get("kappa", 2.0)))

    def act(self, env: MultiUAVEnv) -> NDArray[np.float32]:
        cfg, b = env.cfg, env.belief
        bounds = env.grid.subregions
        N = cfg.N
        cand = _waypoints_all(env.positions, bounds, cfg.d_max)  # (N, 8, 2)
        score_map = (b.u + self.kappa * np.sqrt(b.var)).ravel()
        fps = footprint_cells(env.grid.mask, cand.reshape(-1, 2), cfg.delta, cfg.r_c, cfg.backend)
        scores = np.array([score_map[f].sum() for f in fps]).reshape(N, 8)
        best = np.argmax(scores, axis=1)
        target = cand[np.arange(N), best]
        return _toward(target, env.positions).astype(np.float32).ravel()


def _waypoints_all(positions: NDArray[np.float64], bounds: NDArray[np.float64],
                   d_max: float) -> NDArray[np.float64]:
    """First waypoints of the 8 directions for all agents, ``(N, 8, 2)``."""
    return np.stack([_waypoints(p, b, d_max, 1)[:, 0] for p, b in zip(positions, bounds,
                                                                        strict=True)])


class Lawnmower(Planner):
    """Boustrophedon sweep of each agent's subregion (Appendix A).

    Lanes run along y, equally spaced ``s = W / n`` apart across the subregion's width W, the first
    and last half a spacing from its edges, the lane ends half a spacing from its y edges. Agents
    fly straight at full speed (``d_max`` on the larger axis) to the next lane end; at the end of
    the sweep they fly it back in reverse.

    **Spacing rule** (`lane_count`): ``n_cover = ceil(W / (2 r_c))`` lanes are the fewest whose
    footprints meet (``s <= 2 r_c``), so a sweep of them covers the whole subregion; if the sweep
    of ``n > n_cover`` lanes still fits in T steps (from the start position, with
    ``ceil(distance / d_max)`` steps per leg), the most such lanes are flown (denser, at most one
    lane per cell column); if not even ``n_cover`` lanes fit in T, the geometry does not allow a
    full sweep and ``n_cover`` lanes are flown anyway (the most new area per metre while the
    footprints still meet). ``lane_factor`` (option) instead fixes ``s = lane_factor * r_c``.
    """

    name = "lawnmower"

    def __init__(self, lane_factor: float | None = None) -> None:
        if lane_factor is not None and not (np.isfinite(lane_factor) and lane_factor > 0):
            raise ValueError(f"lane_factor: must be a finite number > 0, got {lane_factor!r}")
        self.lane_factor = lane_factor
        self._routes: list[NDArray[np.float64]] = []
        self._next: list[int] = []

    @staticmethod
    def _route(rect: NDArray[np.float64], spacing: float) -> NDArray[np.float64]:
        x0, x1, y0, y1 = rect
        half = min(spacing / 2, (x1 - x0) / 2)
        lanes = np.arange(x0 + half, x1 - half + 1e-9, spacing)
        if lanes.size == 0:
            lanes = np.array([(x0 + x1) / 2])
        ylo, yhi = y0 + min(spacing / 2, (y1 - y0) / 2), y1 - min(spacing / 2, (y1 - y0) / 2)
        pts = []
        for k, x in enumerate(lanes):
            ends = (ylo, yhi) if k % 2 == 0 else (yhi, ylo)
            pts += [(x, ends[0]), (x, ends[1])]
        route = np.array(pts)
        return np.concatenate([route, route[::-1][1:-1]]) if len(route) > 2 else route

    @staticmethod
    def sweep_steps(route: NDArray[np.float64], start: NDArray[np.float64], d_max: float) -> int:
        """Steps to fly ``start`` -> every point of ``route`` once (the forward half), at
        ``d_max`` per step on the larger axis."""
        n_fwd = (len(route) + 2) // 2 if len(route) > 2 else len(route)
        pts = np.vstack([start[None, :], route[:n_fwd]])
        legs = np.abs(np.diff(pts, axis=0)).max(axis=1)
        return int(np.ceil(legs / max(d_max, 1e-12) - 1e-9).sum())

    @classmethod
    def lane_count(cls, rect: NDArray[np.float64], start: NDArray[np.float64], r_c: float,
                   d_max: float, T: int, delta: float) -> int:
        """Number of lanes of the spacing rule (class docstring) for subregion ``rect``."""
        width = float(rect[1] - rect[0])
        n_cover = max(1, math.ceil(width / (2.0 * r_c) - 1e-9))
        n_max = max(n_cover, math.floor(width / delta))
        best = n_cover
        for n in range(n_cover + 1, n_max + 1):
            if cls.sweep_steps(cls._route(rect, width / n), start, d_max) > T:
                break
            best = n
        return best

    def reset(self, env: MultiUAVEnv) -> None:
        cfg = env.cfg
        self._routes = []
        for rect, start in zip(env.grid.subregions, env.positions, strict=True):
            if self.lane_factor is not None:
                spacing = self.lane_factor * cfg.r_c
            else:
                n = self.lane_count(rect, start, cfg.r_c, cfg.d_max, cfg.T, cfg.delta)
                spacing = float(rect[1] - rect[0]) / n
            self._routes.append(self._route(rect, spacing))
        self._next = [0] * cfg.N

    def act(self, env: MultiUAVEnv) -> NDArray[np.float32]:
        if not self._routes:
            self.reset(env)
        d_max = env.cfg.d_max
        out = np.zeros((env.cfg.N, 2))
        for i, pos in enumerate(env.positions):
            route = self._routes[i]
            target = route[self._next[i]]
            while np.abs(target - pos).max() < 1e-9:
                self._next[i] = (self._next[i] + 1) % len(route)
                target = route[self._next[i]]
                if len(route) == 1:
                    break
            dp = target - pos
            # straight line at full speed: the largest axis moves d_max (or reaches the target)
            out[i] = dp / max(float(np.abs(dp).max()), d_max)
        return out.astype(np.float32).ravel()


class RandomPlanner(Planner):
    """A uniform random direction per agent and step (Appendix A), from its own generator."""

    name = "random"

    def __init__(self, seed: int | None = None) -> None:
        self.rng = np.random.default_rng([0 if seed is None else seed, 0xAB])

    @classmethod
    def from_settings(cls, *, seed: int | None = None, **settings: Any) -> Planner:
        return cls(seed)

    def act(self, env: MultiUAVEnv) -> NDArray[np.float32]:
        theta = self.rng.uniform(0.0, 2.0 * np.pi, size=env.cfg.N)
        return np.stack([np.cos(theta), np.sin(theta)], axis=1).astype(np.float32).ravel()


#: The planners by name. A new planner is one class plus an entry here (or in `LAZY_PLANNERS`).
PLANNERS: dict[str, type[Planner]] = {
    "pathmi": PathMI, "pathmi_service": PathMIService, "ucb": UCB, "lawnmower": Lawnmower,
    "random": RandomPlanner,
}

#: Planners of other modules, registered on first use (``name: "module:Class"``), so that
#: importing this module does not import theirs (and a module that is absent is simply not
#: offered).
LAZY_PLANNERS: dict[str, str] = {"oracle": "hbrl.oracle:OraclePlanner"}


def planner_names() -> tuple[str, ...]:
    """Every planner that `make_planner` can build: `PLANNERS` and the lazy entries whose module
    is installed (found without importing it)."""
    lazy = [n for n, target in LAZY_PLANNERS.items()
            if n not in PLANNERS and importlib.util.find_spec(target.split(":")[0]) is not None]
    return tuple(PLANNERS) + tuple(lazy)


def planner_class(name: str) -> type[Planner]:
    """The class registered as ``name`` (importing a lazy entry's module on first use)."""
    if name not in PLANNERS and name in LAZY_PLANNERS:
        module, cls_name = LAZY_PLANNERS[name].split(":")
        try:
            cls = getattr(importlib.import_module(module), cls_name)
        except (ImportError, AttributeError):
            cls = None
        if isinstance(cls, type) and issubclass(cls, Planner):
            PLANNERS[name] = cls
    if name not in PLANNERS:
        raise ValueError(f"planner: unknown planner {name!r} (choose from "
                         f"{', '.join(planner_names())})")
    return PLANNERS[name]


def make_planner(name: str, *, seed: int | None = None, config: ExploreConfig | None = None,
                 **settings: Any) -> Planner:
    """Build the planner ``name`` of `planner_names` from the ``explore`` section ``config``
    (if given) and keyword ``settings`` on top of it (``kappa``, ``service_weight``, ``hover``)."""
    if config is not None:
        settings = {**config.to_dict(), **settings}
    return planner_class(name).from_settings(seed=seed, **settings)
