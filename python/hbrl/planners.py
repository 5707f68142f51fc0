"""Phase-1 planners: PathMI (the paper's) and the Appendix A baselines UCB, lawnmower and random.

Every planner has one interface, ``reset(env)`` at the start of an episode and ``act(env)`` ->
joint action ``(2N,)`` float32 in ``[-1, 1]``, reading the unwrapped `hbrl.env.MultiUAVEnv`
(positions, subregions, belief). A new planner is one class here plus an entry in `PLANNERS`.

`pathmi_scores` is the SPEC section 6 function: PathMI scores of the 8 straight candidate paths of
every agent (eqs. candidate_path, path_coverage, pathmi_score, xi_definition), computed by the Rust
core; `pathmi_scores_reference` is the NumPy transcription it is tested against.
"""

from __future__ import annotations

import abc
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from hbrl.grid import cell_centres, footprint_cells

if TYPE_CHECKING:
    from hbrl.env import MultiUAVEnv

__all__ = [
    "DIRECTIONS",
    "PLANNERS",
    "UCB",
    "Lawnmower",
    "PathMI",
    "Planner",
    "RandomPlanner",
    "make_planner",
    "pathmi_actions",
    "pathmi_scores",
    "pathmi_scores_reference",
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


def _check_pathmi_args(var, visits, staleness, mask, positions, bounds, finite: bool = True):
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
    if isinstance(L, bool) or not isinstance(L, (int, np.integer)) or L < 1:
        raise ValueError(f"L: must be an integer >= 1, got {L!r}")
    for name, v in (("delta", delta), ("r_c", r_c), ("s_max", s_max)):
        if not np.isfinite(v) or v <= 0:
            raise ValueError(f"{name}: must be a finite number > 0, got {v!r}")
    for name, v in (("d_max", d_max), ("omega_s", omega_s)):
        if not np.isfinite(v) or v < 0:
            raise ValueError(f"{name}: must be a finite number >= 0, got {v!r}")
    args = _check_pathmi_args(var, visits, staleness, mask, positions, bounds)
    if backend == "numpy":
        return pathmi_scores_reference(*args, delta=delta, r_c=r_c, d_max=d_max, L=int(L),
                                       omega_s=omega_s, s_max=s_max)
    from hbrl import _core

    return _core.pathmi_scores(*args, float(delta), float(r_c), float(d_max), int(L),
                               float(omega_s), float(s_max))


def _waypoints(pos: NDArray[np.float64], bound: NDArray[np.float64], d_max: float,
               L: int) -> NDArray[np.float64]:
    """``(8, L, 2)`` waypoints ``clip(p + l d_max d, A_i)``, eq. (candidate_path)."""
    steps = np.arange(1, L + 1, dtype=np.float64)[None, :, None] * d_max * DIRECTIONS[:, None, :]
    w = pos[None, None, :] + steps
    w[..., 0] = np.clip(w[..., 0], bound[0], bound[1])
    w[..., 1] = np.clip(w[..., 1], bound[2], bound[3])
    return w


def pathmi_scores_reference(
    var: NDArray[np.float64], visits: NDArray[np.float64], staleness: NDArray[np.float64],
    mask: NDArray[np.bool_], positions: NDArray[np.float64], bounds: NDArray[np.float64], *,
    delta: float, r_c: float, d_max: float, L: int, omega_s: float, s_max: float,
) -> NDArray[np.float64]:
    """NumPy transcription of eqs. (candidate_path)-(xi_definition); same result as the core."""
    gy, gx = mask.shape
    cx, cy = cell_centres(gx, gy, delta)
    # per-cell weight (xi_c + omega_s min(s_c / s_max, 1)) sigma_c^2
    weight = (1.0 / (1.0 + visits) + omega_s * np.minimum(staleness / s_max, 1.0)) * var
    out = np.zeros((positions.shape[0], 8))
    for i, (pos, bound) in enumerate(zip(positions, bounds, strict=True)):
        for k, path in enumerate(_waypoints(pos, bound, d_max, L)):
            seen = np.zeros((gy, gx), dtype=bool)  # eq. (path_coverage): union, each cell once
            for wx, wy in path:
                dx, dy = cx[None, :] - wx, cy[:, None] - wy
                seen |= dx * dx + dy * dy <= r_c * r_c
            out[i, k] = weight[seen & mask].sum()
    return out


def _toward(target: NDArray[np.float64], pos: NDArray[np.float64]) -> NDArray[np.float64]:
    """Eq. (pathmi_action): unit vector toward ``target``, clipped to [-1, 1]^2."""
    dp = target - pos
    norm = np.maximum(np.linalg.norm(dp, axis=-1, keepdims=True), EPS)
    return np.clip(dp / norm, -1.0, 1.0)


def pathmi_actions(scores: NDArray[np.float64], positions: NDArray[np.float64],
                   bounds: NDArray[np.float64], d_max: float) -> NDArray[np.float64]:
    """Actions ``(N, 2)`` toward the first waypoint of each agent's best path, eqs. (best_path),
    (pathmi_action). ``np.argmax`` gives ties to the first direction."""
    best = np.argmax(scores, axis=1)
    first = positions + d_max * DIRECTIONS[best]
    first[:, 0] = np.clip(first[:, 0], bounds[:, 0], bounds[:, 1])
    first[:, 1] = np.clip(first[:, 1], bounds[:, 2], bounds[:, 3])
    return _toward(first, positions)


class Planner(abc.ABC):
    """Interface of a Phase-1 planner."""

    name: ClassVar[str] = ""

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


class UCB(Planner):
    """Greedy one-step upper confidence bound (Appendix A): for each of the 8 one-step moves, the
    sum over its footprint of ``u_c + kappa sqrt(var_c)`` (u: the posterior mode of the
    log-intensity, whose variance proxy is var); ties to the first direction."""

    name = "ucb"

    def __init__(self, kappa: float = 2.0) -> None:
        self.kappa = kappa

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

    Lanes run along y, ``lane_factor * r_c`` apart (default 1.5 r_c, so neighbouring footprints
    overlap by a quarter and no cell between lanes is missed), the first half a spacing from the
    subregion's edge. Agents fly straight at full speed to the next lane end; at the end of the
    sweep they fly it back in reverse.
    """

    name = "lawnmower"

    def __init__(self, lane_factor: float = 1.5) -> None:
        self.lane_factor = lane_factor
        self._routes: list[NDArray[np.float64]] = []
        self._next: list[int] = []

    def _route(self, rect: NDArray[np.float64], spacing: float) -> NDArray[np.float64]:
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

    def reset(self, env: MultiUAVEnv) -> None:
        spacing = self.lane_factor * env.cfg.r_c
        self._routes = [self._route(r, spacing) for r in env.grid.subregions]
        self._next = [0] * env.cfg.N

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

    def act(self, env: MultiUAVEnv) -> NDArray[np.float32]:
        theta = self.rng.uniform(0.0, 2.0 * np.pi, size=env.cfg.N)
        return np.stack([np.cos(theta), np.sin(theta)], axis=1).astype(np.float32).ravel()


PLANNERS: dict[str, type[Planner]] = {
    "pathmi": PathMI, "ucb": UCB, "lawnmower": Lawnmower, "random": RandomPlanner,
}


def make_planner(name: str, *, kappa: float = 2.0, seed: int | None = None) -> Planner:
    """Build the planner ``name`` (``pathmi``, ``ucb``, ``lawnmower``, ``random``)."""
    if name == "pathmi":
        return PathMI()
    if name == "ucb":
        return UCB(kappa)
    if name == "lawnmower":
        return Lawnmower()
    if name == "random":
        return RandomPlanner(seed)
    raise ValueError(f"planner: unknown planner {name!r} (choose from {sorted(PLANNERS)})")
