"""The paper's system model as a Gymnasium environment (`MultiUAVEnv`, id ``hbrl/MultiUAV-v0``).

One step (paper Algorithm 1, inner loop; SPEC sections 2 to 4):

1. agents move: ``p_i <- clip(p_i + a_i d_max, A_i)``, eqs. (action_mapping), (position_update)
   with the agent's own subregion A_i;
2. footprints C_i(t) (eq. coverage_footprint) and overlap counts m_c;
3. counts ``y_c ~ Binomial(n_s, pi_req rho_bar(c))`` on the covered cells (eq. observation_model);
4. belief step (`hbrl.model.belief.LGCPBelief`): variance predict, Newton/PCG, variance update;
5. reward ``r = w1 N_req + w2 R_explore - w3 (P_overlap + d_travel)``, eqs. (reward)-(overlap_penalty);
6. hotspots drift (eq. hotspot_drift); state of eq. (state_space).

Observation (float32, ``3N + 4`` values): normalised positions ``2 p / [Lx, Ly] - 1`` (2N), the
belief summary ``phi = [mean exp(u), mean var, mean n]`` over G (3), the coverage progress of each
agent over its own cells G_i (N, eq. coverage_progress) and ``t / T`` (1). Action: ``[-1, 1]^{2N}``.
That is the default ``env.observation = "state"``; ``"patch"`` appends each agent's window of the
belief maps and ``"map"`` gives a Dict of the maps and the state (`hbrl.envs.observation`).
The episode terminates after T steps (``terminated=True`` at ``t = T - 1``; time is in the state).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from hbrl.config import EnvConfig
from hbrl.envs.observation import ObservationBuilder
from hbrl.model.belief import STATE_KEYS, U_BOUND, LGCPBelief
from hbrl.model.demand import Demand, make_demand
from hbrl.model.grid import Grid
from hbrl.reference.env_step import step_python

__all__ = ["INFO_TERMS", "MultiUAVEnv"]

#: Reward terms every step reports in ``info`` (unscaled, as the paper's equations).
INFO_TERMS = ("service", "explore", "overlap", "travel")


class MultiUAVEnv(gym.Env[Any, NDArray[np.float32]]):
    """N agents exploring an unknown, drifting demand field with a shared LGCP belief.

    Args:
        config: the system model (`EnvConfig`); default the paper's Table.
        render_mode: ``None``, ``"rgb_array"`` (`render` returns an ``(H, W, 3)`` uint8 frame) or
            ``"human"`` (a matplotlib window redrawn at every reset and step; `render` returns
            None; under a non-interactive backend such as Agg the figure is drawn, not shown).

    ``reset(seed=..., options={"belief": state})`` starts the episode from a belief state of
    `LGCPBelief.get_state` (the warm start's channel 1): ``u``, ``var`` and the likelihood sums are
    restored, visits and staleness restart (Algorithm 2). Without the option the belief is the prior.
    ``info`` of every step holds ``service, explore, overlap, travel`` (the unscaled reward terms),
    ``n_req``, ``coverage`` (fraction of G seen this episode), ``mean_var`` (mean variance over G),
    ``overlap_cells`` (cells covered by two or more agents, counted in every penalty mode) and, at
    the last step, ``belief_corr`` (Pearson of exp(u) and rho_bar over G).
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 8}  # noqa: RUF012 (gymnasium)

    def __init__(self, config: EnvConfig | None = None, render_mode: str | None = None) -> None:
        super().__init__()
        cfg = config if config is not None else EnvConfig()
        if not isinstance(cfg, EnvConfig):
            raise TypeError(f"config: expected an EnvConfig, got {type(cfg).__name__}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode: expected None, 'rgb_array' or 'human', got {render_mode!r}")
        self.cfg = cfg
        self.render_mode = render_mode
        self.grid = Grid.build(cfg.Lx, cfg.Ly, cfg.delta, cfg.subregion_rects())
        if not self.grid.mask.any():
            raise ValueError("env.subregions: no grid cell centre lies inside any subregion")
        self.belief = LGCPBelief(self.grid.mask, cfg.belief_params())
        N = cfg.N
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2 * N,), dtype=np.float32)
        low = np.concatenate([-np.ones(2 * N), [0.0, 0.0, 0.0], np.zeros(N), [0.0]])
        high = np.concatenate([np.ones(2 * N), [np.exp(U_BOUND), cfg.sigma2_max, cfg.T],
                               np.ones(N), [1.0]])
        #: the paper's 3N+4 state of eq. (state_space), whatever ``cfg.observation`` adds to it
        self.state_space = spaces.Box(low.astype(np.float32), high.astype(np.float32),
                                      dtype=np.float32)
        self._observe = ObservationBuilder(cfg, self.state_space)
        self.observation_space = self._observe.space
        self._ncell = self.grid.gx * self.grid.gy
        self._region_flat = self.grid.region_masks.reshape(N, -1)
        self._region_size = self._region_flat.sum(axis=1).astype(np.float64)
        self._n_active = int(self.grid.mask.sum())
        self._lo = self.grid.subregions[:, [0, 2]]  # (N, 2) xmin, ymin
        self._hi = self.grid.subregions[:, [1, 3]]  # (N, 2) xmax, ymax
        self._scale = np.array([cfg.Lx, cfg.Ly])
        #: the whole step in one core call (backend "rust"); `_python_step` forces the NumPy path
        self._core_step: Any = None
        self._python_step = False
        if cfg.backend == "rust":
            from hbrl import _core

            self._core_step = _core.EnvStep(
                np.ascontiguousarray(self.grid.mask, dtype=bool), cfg.delta,
                np.ascontiguousarray(self._lo, dtype=np.float64),
                np.ascontiguousarray(self._hi, dtype=np.float64),
                np.ascontiguousarray(self._region_flat, dtype=bool),
                cfg.d_max, cfg.r_c, cfg.delta_t, cfg.overlap_penalty)
        self._scenario_seed: int | None = None
        self.demand: Demand | None = None
        if cfg.demand != "gaussian":  # a user's map: static, read (and checked) right away
            self.demand = make_demand(cfg, self.grid, np.random.default_rng(0))
        self.positions = np.zeros((N, 2))
        self.t = 0
        self._fig: Any = None

    # -- episode -----------------------------------------------------------------------------
    def _build_scenario(self, seed: int) -> None:
        self._scenario_seed = seed
        rng = np.random.default_rng([seed, 0x5CE])  # a stream of its own, not the episode's
        self.demand = make_demand(self.cfg, self.grid, rng)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        super().reset(seed=seed)
        cfg = self.cfg
        # a raster or points demand is fixed at construction; Gaussian hotspots are drawn from the
        # scenario seed (the config's, else the reset seed's)
        if cfg.demand == "gaussian" and cfg.scenario_seed >= 0:
            if self._scenario_seed != cfg.scenario_seed:
                self._build_scenario(cfg.scenario_seed)
        elif cfg.demand == "gaussian" and (seed is not None or self.demand is None):
            self._build_scenario(0 if seed is None else int(seed))
        assert self.demand is not None
        rng = self.np_random
        self.demand.reset(rng)
        self.belief.reset()
        options = options or {}
        if options.get("belief") is not None:
            state = dict(options["belief"])
            state = {k: state[k] for k in STATE_KEYS if k in state}
            state["visits"] = np.zeros(self.grid.shape)  # Algorithm 2 restarts n and s
            state["staleness"] = self.grid.mask.astype(np.float64)
            self.belief.set_state(state)
        if cfg.init == "random":
            self.positions = rng.uniform(self._lo, self._hi)
        else:
            self.positions = 0.5 * (self._lo + self._hi)
        self.t = 0
        self._visited = np.zeros((cfg.N, self._ncell), dtype=bool)
        self._visited_count = np.zeros(cfg.N)
        self._seen = np.zeros(self._ncell, dtype=bool)
        self._seen_count = 0
        self._footprints: list[NDArray[np.int64]] = [np.zeros(0, np.int64)] * cfg.N
        obs = self._obs()
        if self.render_mode == "human":
            self._render_human()
        return obs, {"coverage": 0.0}

    def step(
        self, action: NDArray[np.float32]
    ) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        cfg = self.cfg
        a = np.ascontiguousarray(action, dtype=np.float64).reshape(cfg.N, 2)
        if self._core_step is not None and not self._python_step:
            service, explore, overlap, travel, n_multi, phi = self._step_core(a)
        else:
            service, explore, overlap, travel, n_multi = self._step_python(a)
            phi = None
        reward = cfg.w1 * service + cfg.w2 * explore - cfg.w3 * (overlap + travel)  # eq. (reward)
        # 6. eq. (hotspot_drift), then the next state
        assert self.demand is not None
        self.demand.step(self.np_random)
        terminated = self.t >= cfg.T - 1
        self.t += 1
        obs = self._obs(phi)
        info = {
            "service": service, "explore": explore, "overlap": overlap, "travel": travel,
            "n_req": service, "coverage": self._seen_count / self._n_active,
            "overlap_cells": n_multi,  # cells with m_c >= 2, whatever the penalty mode
            "mean_var": self._phi[1],
        }
        if terminated:  # measured before any auto-reset of a vector env
            info["belief_corr"] = self.belief_correlation()
        if self.render_mode == "human":
            self._render_human()
        return obs, float(reward), bool(terminated), False, info

    def _draw_counts(self, covered: NDArray[np.int64]) -> NDArray[np.int64]:
        """Eq. (observation_model): one binomial count per covered cell (ascending flat indices),
        from the env's generator; ``(len(covered),)`` int64."""
        assert self.demand is not None
        cfg = self.cfg
        return self.np_random.binomial(cfg.n_s, cfg.pi_req * self.demand.rho_bar_at(covered))

    def _step_core(self, a: NDArray[np.float64]) -> tuple[Any, ...]:
        """Steps 1 to 5 and the coverage bookkeeping in one core call (`hbrl._core.EnvStep`):
        the same equations and summation order as `_step_python`, the counts drawn by
        `_draw_counts` between sensing and the belief step. Returns the reward terms, the
        overlap cell count and the belief summary phi."""
        old = np.ascontiguousarray(self.positions, dtype=np.float64)
        pos, fps, covered, fields, terms, n_multi, fresh, fresh_any, phi = self._core_step.step(
            self.belief._impl, old, a, self._visited, self._seen, self._draw_counts)
        self.positions = pos
        self._footprints = fps
        self._last_step = (old, covered, *fields)  # for agent_reward_terms
        self._visited_count += fresh
        self._seen_count += fresh_any
        return (*terms, n_multi, phi)

    def _step_python(self, a: NDArray[np.float64]) -> tuple[float, float, float, float, int]:
        """Steps 1 to 5 and the coverage bookkeeping in NumPy (the reference path; `backend =
        "numpy"`): `hbrl.reference.env_step.step_python`. Returns the reward terms and the
        overlap cell count."""
        return step_python(self, a)

    def _obs(self, phi: tuple[float, float, float] | None = None) -> Any:
        """The observation in the configured mode (`hbrl.envs.observation`), built on `state`."""
        return self._observe(self, self._state(phi))

    def _state(self, phi: tuple[float, float, float] | None = None) -> NDArray[np.float32]:
        """The paper's state, eq. (state_space): ``(3N + 4,)`` float32 (``phi``: the belief
        summary if already computed, else the belief's)."""
        cfg = self.cfg
        pos = 2.0 * self.positions / self._scale - 1.0
        phi = self._phi = self.belief.summary() if phi is None else phi
        cov = self._visited_count / self._region_size if self.t > 0 else np.zeros(cfg.N)
        obs = np.concatenate([pos.ravel(), phi, cov, [self.t / cfg.T]]).astype(np.float32)
        return np.clip(obs, self.state_space.low, self.state_space.high)

    def state(self) -> NDArray[np.float32]:
        """The current state vector ``(3N + 4,)`` float32 (eq. state_space), in every mode."""
        return self._state()

    # -- views for planners, metrics and rendering -------------------------------------------
    @property
    def rho_bar(self) -> NDArray[np.float64]:
        """Ground-truth cell densities ``(Gy, Gx)`` in [0, 1] (not visible to the agents)."""
        assert self.demand is not None, "call reset() first"
        return self.demand.rho_bar

    @property
    def footprints(self) -> list[NDArray[np.int64]]:
        """The agents' footprint cells (flat indices) at the last step."""
        return self._footprints

    def agent_reward_terms(self) -> dict[str, NDArray[np.float64]]:
        """The last step's reward terms split over the agents, each ``(N,)`` float64.

        For agent i's footprint cells c, with ``m_c`` agents covering c: ``service`` =
        ``sum y_c / m_c``, ``explore`` = ``sum (var~_c - var+_c) / m_c``, ``overlap`` = the
        penalty of each cell with ``m_c >= 2`` (``env.overlap_penalty``) divided by ``m_c``,
        ``travel`` = ``delta_t`` times the agent's own distance. Each term sums over the agents
        to the step's ``info`` value (to rounding). All zeros before the first step.
        """
        cfg, N = self.cfg, self.cfg.N
        out = {k: np.zeros(N) for k in INFO_TERMS}
        if self.t == 0 or not hasattr(self, "_last_step"):
            return out
        old, covered, y, vp, vq, m = self._last_step  # each field at the covered cells
        if cfg.overlap_penalty == "variance":  # eq. (overlap_penalty), per cell
            pen = np.where(m >= 2, 1.0 - vp / cfg.sigma2_max, 0.0)
        elif cfg.overlap_penalty == "fixed":
            pen = (m >= 2).astype(np.float64)
        else:
            pen = np.zeros(m.size)
        for i, fp in enumerate(self._footprints):
            j = np.searchsorted(covered, fp)  # fp is a subset of the (ascending) covered cells
            share = 1.0 / m[j]
            out["service"][i] = float((y[j] * share).sum())
            out["explore"][i] = float(((vp[j] - vq[j]) * share).sum())
            out["overlap"][i] = float((pen[j] * share).sum())
        out["travel"] = cfg.delta_t * np.linalg.norm(self.positions - old, axis=1)
        return out

    def belief_correlation(self) -> float:
        """Pearson correlation of exp(u) and rho_bar over G (SPEC 7 ``belief_corr``)."""
        mask = self.grid.mask
        lam = np.exp(self.belief.u[mask])
        rho = self.rho_bar[mask]
        if lam.std() == 0 or rho.std() == 0:
            return 0.0
        return float(np.corrcoef(lam, rho)[0, 1])

    def render(self) -> NDArray[np.uint8] | None:
        """The current frame (``"rgb_array"``), or None (``"human"`` redraws its window)."""
        if self.render_mode == "rgb_array":
            from hbrl.envs.render import render_frame

            return render_frame(self)
        if self.render_mode == "human":
            self._render_human()
        return None

    def _render_human(self) -> None:
        """Draw the state into the env's matplotlib window (opened on first use)."""
        import matplotlib.pyplot as plt

        from hbrl.envs.render import draw_state

        if self._fig is None or not plt.fignum_exists(self._fig.number):
            self._fig, self._axes = plt.subplots(1, 3, figsize=(10.5, 3.6))
            self._shown = False
        draw_state(self._axes, self)
        self._fig.suptitle(f"t = {self.t} / {self.cfg.T}", fontsize=9)
        canvas = self._fig.canvas
        if type(canvas).required_interactive_framework is None:  # Agg, pdf ...: nothing to show
            canvas.draw()
            return
        if not self._shown:
            plt.show(block=False)
            self._shown = True
        canvas.draw_idle()
        canvas.start_event_loop(1.0 / self.metadata["render_fps"])

    def close(self) -> None:
        if self._fig is not None:
            import matplotlib.pyplot as plt

            plt.close(self._fig)
        self._fig = None
