"""The oracle planner and the reference rewards of the normalised score.

`OraclePlanner` is an upper reference, not a method: it reads the true cell intensities
``rho_bar`` that the agents never see, and flies the same kinematics (``d_max`` per step and axis,
clipped to its subregion A_i), subregions and horizon T as every other planner to maximise the
paper's reward, eqs. (reward)-(overlap_penalty). It never reads the belief.

Why hovering over the expected-service optimum is (nearly) all of the reward: a covered cell
earns ``w1 n_s pi_req rho_bar`` in expectation (eqs. observation_model, service_reward; 25 rho_bar
with the paper's Table), counted once however many agents cover it, while the exploration reward
of a fresh cell is at most ``w2 (sigma2_max - sigma2_post) < w2`` and the travel cost
``w3 delta_t d_max`` per step (0.15 with the Table): one cell at ``rho_bar = 0.02`` is worth as
much as any exploration. So the oracle plans on the expected service and the overlap penalty only.

`reference_rewards` gives the mean episode return of the random planner and of the oracle on one
seed and scenario, with the env seeded as Phase 1 and the planner-only baseline seed it; the
normalised score of a run is then ``(R - R_random) / (R_oracle - R_random)``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray
from scipy import fft

from hbrl.model.grid import footprint_cells
from hbrl.planners.catalog import Planner, RandomPlanner

if TYPE_CHECKING:
    from hbrl.config import Config, EnvConfig
    from hbrl.envs.env import MultiUAVEnv

__all__ = ["OraclePlanner", "planner_returns", "reference_rewards"]

#: Sub-cell offsets (fractions of delta, per axis) tried around the chosen target cell centre.
REFINE_OFFSETS = (-0.5, -0.25, 0.0, 0.25, 0.5)


def disc_kernel(delta: float, r_c: float) -> NDArray[np.float64]:
    """``(2R+1, 2R+1)`` indicator of the cell offsets whose centres lie within ``r_c`` of a cell
    centre (R = floor(r_c / delta)): the footprint of eq. (coverage_footprint) seen from a cell
    centre, tested on the same squared distances in metres."""
    R = math.floor(r_c / delta)
    off = np.arange(-R, R + 1) * delta
    return ((off[None, :] ** 2 + off[:, None] ** 2) <= r_c * r_c).astype(np.float64)


class _DiscSum:
    """Sums of a field over disc footprints by real FFT convolution with the disc kernel (its
    transform computed once): over a whole ``(Gy, Gx)`` grid (``__call__``, the value at every
    cell centre) or from a ``(2R+1, 2R+1)`` window (`local`, the ``(4R+1, 4R+1)`` full result)."""

    def __init__(self, shape: tuple[int, int], kernel: NDArray[np.float64]) -> None:
        self.shape, self.R = shape, kernel.shape[0] // 2
        self.full = (fft.next_fast_len(shape[0] + 2 * self.R, real=True),
                     fft.next_fast_len(shape[1] + 2 * self.R, real=True))
        self.kf = fft.rfft2(kernel, self.full)
        n = fft.next_fast_len(4 * self.R + 1, real=True)
        self.small = (n, n)
        self.kf_small = fft.rfft2(kernel, self.small)

    def __call__(self, field: NDArray[np.float64]) -> NDArray[np.float64]:
        out = fft.irfft2(fft.rfft2(field, self.full) * self.kf, self.full)
        R, (gy, gx) = self.R, self.shape
        return out[R:R + gy, R:R + gx]

    def local(self, window: NDArray[np.float64]) -> NDArray[np.float64]:
        m = 4 * self.R + 1
        return fft.irfft2(fft.rfft2(window, self.small) * self.kf_small, self.small)[:m, :m]


class OraclePlanner(Planner):
    """Knows the true intensities and goes to, then hovers over, the best place of its subregion.

    Each step, with ``g = w1 n_s pi_req rho_bar`` on G (the expected service of a cell, eq.
    observation_model; the current ``rho_bar``, so re-targeting follows the drift of eq.
    hotspot_drift), ``S(q)`` = the sum of ``g`` over the footprint of the cell centre ``q``. Agent
    ``i``'s value of hovering at ``q`` in A_i for the rest of the episode is

        ``V_i(q) = (H - k_i(q)) * (S(q) - O_i(q)) - w3 delta_t |q - p_i|``

    with ``H = T - t`` steps left, ``k_i(q) = ceil(max(|dx|, |dy|) / d_max)`` the steps to get
    there (``d_max`` per axis and step, eq. position_update) and ``O_i(q)`` the footprint's cells
    the other agents' targets already cover, each costing its service (counted once, eq.
    total_requests) plus ``w3`` (the overlap penalty's upper bound, eq. overlap_penalty; 0 when
    ``env.overlap_penalty = "none"``). The targets are best responses, every agent given all the
    others, for at most ``rounds`` passes or until none moves, started from the previous step's
    targets; at the first step (and every ``restart_every`` steps, 0: never) also from the greedy
    choices in index order and in reverse (each agent given those before it), the start of the
    highest joint value winning. Near its target an agent then tries sub-cell offsets
    (`REFINE_OFFSETS`) with the exact footprint and keeps the best. The action is the straight line
    to the target at full speed (the larger axis moves ``d_max``, or exactly reaches the target).

    Reads of the env: ``cfg``, ``grid`` (mask, subregions, region masks), ``positions``, ``t`` and
    ``rho_bar`` (the `hbrl.model.demand.Demand` field at the current step); never ``belief``.
    Deterministic: no random numbers, ties to the first cell in C order.
    """

    name = "oracle"

    def __init__(self, rounds: int = 3, refine: bool = True, restart_every: int = 0) -> None:
        if rounds < 1:
            raise ValueError(f"rounds: must be >= 1, got {rounds!r}")
        if restart_every < 0:
            raise ValueError(f"restart_every: must be >= 0, got {restart_every!r}")
        self.rounds, self.refine = int(rounds), bool(refine)
        self.restart_every = int(restart_every)
        self._key: tuple[Any, ...] | None = None
        self.targets: NDArray[np.float64] | None = None  #: (N, 2) last targets (m)

    # -- geometry, computed once per env configuration ----------------------------------------
    def reset(self, env: MultiUAVEnv) -> None:
        cfg, grid = env.cfg, env.grid
        key = (id(grid), cfg.delta, cfg.r_c)
        if self._key != key:
            self._key = key
            self._kernel = disc_kernel(cfg.delta, cfg.r_c)
            self._conv = _DiscSum(grid.shape, self._kernel)
            cx, cy = grid.centres
            self._cand = [np.flatnonzero(m.ravel()) for m in grid.region_masks]  # cells of A_i
            self._cand_xy = [(cx[c % grid.gx], cy[c // grid.gx]) for c in self._cand]
            # cells whose footprint can meet the footprint of a position in A_i: the only
            # targets of other agents that change agent i's values
            reach = 2.0 * cfg.r_c + cfg.delta
            self._near = [((cx[None, :] >= r[0] - reach) & (cx[None, :] <= r[1] + reach)
                           & (cy[:, None] >= r[2] - reach) & (cy[:, None] <= r[3] + reach)).ravel()
                          for r in grid.subregions]
        self._gain_w = cfg.w1 * cfg.n_s * cfg.pi_req
        self._pen = 0.0 if cfg.overlap_penalty == "none" else cfg.w3
        self._cells: list[int] | None = None
        self.targets = None

    def act(self, env: MultiUAVEnv) -> NDArray[np.float32]:
        if self._key is None or self._key[0] != id(env.grid):
            self.reset(env)
        cfg, grid = env.cfg, env.grid
        gain = self._gain_w * np.where(grid.mask, env.rho_bar, 0.0)  # expected service per cell
        self._step_terms(env)
        cells = self._best_responses(gain, self._conv(gain), grid.mask, env.t)
        self._cells = cells
        targets = env.positions.copy()
        for i, c in enumerate(cells):
            if c >= 0:
                k = int(np.searchsorted(self._cand[i], c))
                targets[i] = (self._cand_xy[i][0][k], self._cand_xy[i][1][k])
        if self.refine:
            targets = self._refine(env, gain, targets)
        self.targets = targets
        dp = targets - env.positions
        a = dp / np.maximum(np.abs(dp).max(axis=1, keepdims=True), max(cfg.d_max, 1e-12))
        return np.clip(a, -1.0, 1.0).astype(np.float32).ravel()

    # -- target choice ------------------------------------------------------------------------
    def _step_terms(self, env: MultiUAVEnv) -> None:
        """Per agent and candidate cell: the hover steps left ``max(H - k_i(q), 0)`` and the
        travel cost ``w3 delta_t |q - p_i|`` of `V_i`."""
        cfg = env.cfg
        H = cfg.T - env.t
        self._fac, self._trav = [], []
        for xy, p in zip(self._cand_xy, env.positions, strict=True):
            dx, dy = xy[0] - p[0], xy[1] - p[1]
            cheb = np.maximum(np.abs(dx), np.abs(dy))
            k = np.ceil(cheb / cfg.d_max - 1e-9) if cfg.d_max > 0 else np.where(cheb > 0, H, 0)
            self._fac.append(np.maximum(H - k, 0.0))
            self._trav.append(cfg.w3 * cfg.delta_t * np.hypot(dx, dy))

    def _overlap_cost(self, weight_pad: NDArray[np.float64], cells: list[int]
                      ) -> NDArray[np.float64]:
        """``O(q)`` at every cell centre q, ``(Gy, Gx)``: the sum over the footprint of q of the
        weight ``gain + pen`` (on G) of the cells that the footprints of ``cells`` cover, their
        union (each cell once). ``weight_pad`` is the weight zero-padded by 2R on every side."""
        R = self._conv.R
        gy, gx = self._conv.shape
        out = np.zeros_like(weight_pad)
        claimed = np.zeros(weight_pad.shape, dtype=bool)
        disc = self._kernel > 0
        for c in cells:
            iy, ix = divmod(c, gx)
            win = np.s_[iy + R:iy + 3 * R + 1, ix + R:ix + 3 * R + 1]  # footprint of c, padded
            own = disc & ~claimed[win]
            claimed[win] |= own
            out[iy:iy + 4 * R + 1, ix:ix + 4 * R + 1] += self._conv.local(
                np.where(own, weight_pad[win], 0.0))
        return out[2 * R:2 * R + gy, 2 * R:2 * R + gx]

    def _best_response(self, i: int, S: NDArray[np.float64], weight_pad: NDArray[np.float64],
                       others: list[int]) -> int:
        """Agent ``i``'s best target cell given the other agents' targets ``others``."""
        cand = self._cand[i]
        if cand.size == 0:  # no cell centre in A_i: stay (-1)
            return -1
        s = S.ravel()[cand]
        others = [c for c in others if c >= 0 and self._near[i][c]]
        if others:
            s = s - self._overlap_cost(weight_pad, others).ravel()[cand]
        return int(cand[np.argmax(self._fac[i] * s - self._trav[i])])

    def _value(self, i: int, c: int, S: NDArray[np.float64], weight_pad: NDArray[np.float64],
               others: list[int]) -> float:
        """``V_i`` of the target cell ``c`` given the targets ``others``."""
        if c < 0:
            return 0.0
        k = int(np.searchsorted(self._cand[i], c))
        o = [x for x in others if x >= 0 and self._near[i][x]]
        cost = self._overlap_cost(weight_pad, o).ravel()[c] if o else 0.0
        return float(self._fac[i][k] * (S.ravel()[c] - cost) - self._trav[i][k])

    def _joint_value(self, cells: list[int], order: list[int], S: NDArray[np.float64],
                     weight_pad: NDArray[np.float64]) -> float:
        """Sum of the agents' values, each given the agents before it in ``order`` (the service
        of the union counted once)."""
        return sum(self._value(i, cells[i], S, weight_pad, [cells[j] for j in order[:n]])
                   for n, i in enumerate(order))

    def _ascend(self, cells: list[int], S: NDArray[np.float64],
                weight_pad: NDArray[np.float64]) -> list[int]:
        """Best responses, every agent given all the others, until none moves or ``rounds``."""
        cells = list(cells)
        for _ in range(self.rounds if len(cells) > 1 else 0):
            moved = False
            for i in range(len(cells)):
                best = self._best_response(i, S, weight_pad, cells[:i] + cells[i + 1:])
                moved |= best != cells[i]
                cells[i] = best
            if not moved:
                break
        return cells

    def _greedy(self, order: list[int], S: NDArray[np.float64],
                weight_pad: NDArray[np.float64]) -> list[int]:
        """Agents in ``order``, each given the targets of those before it."""
        cells = [-1] * len(order)
        for n, i in enumerate(order):
            cells[i] = self._best_response(i, S, weight_pad, [cells[j] for j in order[:n]])
        return cells

    def _best_responses(self, gain: NDArray[np.float64], S: NDArray[np.float64],
                        mask: NDArray[np.bool_], t: int) -> list[int]:
        """Targets (flat cell indices). Starts: the previous step's targets and, at the first step
        and every ``restart_every`` steps, the greedy choices in index order and in reverse; each
        improved by best responses; the start of the highest joint value wins (ties: first)."""
        N = len(self._cand)
        R = self._conv.R
        weight_pad = np.pad(gain + self._pen * mask, 2 * R)
        fwd = list(range(N))
        starts = [] if self._cells is None or len(self._cells) != N else [self._cells]
        if not starts or (N > 1 and self.restart_every and t % self.restart_every == 0):
            starts += [self._greedy(fwd, S, weight_pad)]
            if N > 1:
                starts += [self._greedy(fwd[::-1], S, weight_pad)]
        results = [self._ascend(c, S, weight_pad) for c in starts]
        if len(results) == 1:
            return results[0]
        vals = [self._joint_value(c, fwd, S, weight_pad) for c in results]
        return results[int(np.argmax(vals))]

    def _refine(self, env: MultiUAVEnv, gain: NDArray[np.float64],
                targets: NDArray[np.float64]) -> NDArray[np.float64]:
        """Near its target (within one step), an agent picks the sub-cell offset of the target
        whose exact footprint (eq. coverage_footprint, the env's own function) earns most, the
        cells of the other agents' footprints there counted as in ``O_i``."""
        cfg, grid = env.cfg, env.grid
        reach = np.abs(targets - env.positions).max(axis=1) <= cfg.d_max + cfg.delta
        if not reach.any():
            return targets
        offs = np.array([(ox, oy) for oy in REFINE_OFFSETS for ox in REFINE_OFFSETS]) * cfg.delta
        lo, hi = env.grid.subregions[:, [0, 2]], env.grid.subregions[:, [1, 3]]
        flat_gain = gain.ravel()
        out = targets.copy()
        for i in np.flatnonzero(reach):
            pts = np.clip(targets[i] + offs, lo[i], hi[i])
            others = [j for j in range(cfg.N) if j != i]
            taken = np.zeros(gain.size, dtype=bool)
            for fp in footprint_cells(grid.mask, out[others], cfg.delta, cfg.r_c, cfg.backend):
                taken[fp] = True
            fps = footprint_cells(grid.mask, pts, cfg.delta, cfg.r_c, cfg.backend)
            vals = [float(np.where(taken[fp], -self._pen, flat_gain[fp]).sum()) for fp in fps]
            out[i] = pts[int(np.argmax(vals))]
        return out


def _env_config(config: Config | EnvConfig) -> EnvConfig:
    return config.env if hasattr(config, "env") else config


def planner_returns(config: Config | EnvConfig, seed: int, planner: Planner,
                    episodes: int) -> list[float]:
    """Episode returns (unscaled paper reward summed over the T steps) of ``planner`` on ``seed``.

    The scenario is ``env.scenario_seed``, or ``seed`` when that is -1 (as training resolves it);
    the env is seeded once, its first reset with ``seed`` and the later ones continuing its RNG,
    and the planner's ``reset`` runs after every env reset: the episode loop of Phase 1
    (`hbrl.training.explore.explore`) and of the planner-only baseline, so a planner-only run with
    this planner and seed has these returns as its first ``episodes`` episodes.
    """
    from hbrl.envs.env import MultiUAVEnv
    from hbrl.training.explore import planner_policy, run_episode  # Phase 1's loop, above this layer

    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes: must be an integer >= 1, got {episodes!r}")
    env_cfg = _env_config(config)
    if env_cfg.scenario_seed == -1:
        env_cfg = env_cfg.replace(scenario_seed=int(seed))
    env = MultiUAVEnv(env_cfg)
    policy = planner_policy(planner)
    out = []
    for k in range(episodes):
        res = run_episode(env, policy, episode=k + 1, phase="explore",
                          seed=seed if k == 0 else None, on_reset=planner.reset)
        out.append(float(res.metrics["reward"]))
    return out


def reference_rewards(config: Config | EnvConfig, seed: int, episodes: int = 20
                      ) -> dict[str, float]:
    """Mean episode return of the random planner and of the oracle on one seed and scenario.

    Args:
        config: the run's `Config` (its ``env`` section is used) or an `EnvConfig`.
        seed: the run's seed: scenario (unless ``env.scenario_seed`` >= 0) and first env reset.
        episodes: episodes per planner (default 20, the final-reward window of a trained run).

    Returns:
        ``{"random": R_random, "oracle": R_oracle}``: each the mean over ``episodes`` episodes of
        the episode return (the paper's unscaled reward summed over T steps), with the env seeding
        of `planner_returns`; the random planner is `hbrl.planners.RandomPlanner` seeded with
        ``seed`` (as ``hbrl explore --planner random --seed seed``), the oracle `OraclePlanner()`.
        The normalised score of a run's final reward R on this seed is
        ``(R - R_random) / (R_oracle - R_random)``.
    """
    rand = planner_returns(config, seed, RandomPlanner(seed), episodes)
    orac = planner_returns(config, seed, OraclePlanner(), episodes)
    return {"random": float(np.mean(rand)), "oracle": float(np.mean(orac))}
