"""Phase-1 planners: PathMI (the paper's), its service-aware variant and the Appendix A baselines
UCB, lawnmower and random (the oracle lives in `hbrl.planners.oracle` and registers lazily).

Every planner has one interface, ``reset(env)`` at the start of an episode and ``act(env)`` ->
joint action ``(2N,)`` float32 in ``[-1, 1]``, reading the unwrapped `hbrl.envs.env.MultiUAVEnv`
(positions, subregions, belief). A new planner is one class plus an entry in `PLANNERS` (or
`LAZY_PLANNERS` for a class of another module); `make_planner` builds every one through it.

PathMI's scoring is `hbrl.planners.pathmi` (`pathmi_scores` is the SPEC section 6 function, importable from
here too); its NumPy references are in `hbrl.reference.pathmi`.
"""

from __future__ import annotations

import abc
import importlib
import importlib.util
import math
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from hbrl.model.grid import footprint_cells
from hbrl.planners.pathmi import (
    DIRECTIONS,
    HOVER,
    PathMIParams,
    ServiceTerms,
    _toward,
    core_pathmi,
    pathmi_actions,
    pathmi_scores,
    pathmi_service_scores,
)

if TYPE_CHECKING:
    from hbrl.config import ExploreConfig
    from hbrl.envs.env import MultiUAVEnv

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
    "pathmi_service_scores",
    "planner_class",
    "planner_names",
]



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
            # the belief's arrays are finite by its invariants, and the core checks the cells
            # its paths read: no second pass over the grid here
            acts = core_pathmi(b.var, b.visits, b.staleness, env.grid.mask, env.positions,
                               bounds, PathMIParams.of(cfg), actions=True, finite=False)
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
            params = PathMIParams.of(cfg, ServiceTerms(w, w1, n_s, pi_req, bool(self.hover)))
            acts = core_pathmi(b.var, b.visits, b.staleness, env.grid.mask, env.positions,
                               bounds, params, b.u, actions=True, finite=False)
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
    """First waypoints of the 8 directions for all agents, ``(N, 8, 2)``: ``clip(p + d_max d,
    A_i)``, eq. (candidate_path) with l = 1."""
    w = positions[:, None, :] + d_max * DIRECTIONS[None, :, :]
    w[..., 0] = np.clip(w[..., 0], bounds[:, None, 0], bounds[:, None, 1])
    w[..., 1] = np.clip(w[..., 1], bounds[:, None, 2], bounds[:, None, 3])
    return w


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
LAZY_PLANNERS: dict[str, str] = {"oracle": "hbrl.planners.oracle:OraclePlanner"}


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
