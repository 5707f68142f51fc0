"""The environment as a PettingZoo ``ParallelEnv``: one agent per UAV, per-agent rewards.

``parallel_env(config=None, **overrides)`` wraps one `MultiUAVEnv` and is driven by it: the same
config and seed give the same episode (positions, counts, belief, joint reward) as
``gymnasium.make("hbrl/MultiUAV-v0", config=cfg)`` with the joint action ``[a_0, a_1, ...]``.
Needs the optional extra ``hbrl[marl]`` (PettingZoo >= 1.24).

Agents ``uav_0 ... uav_{N-1}``; each acts with a 2-vector in ``[-1, 1]^2`` (eq. action_mapping).

**Observations** are ego-centric versions of the env's observation (``env.observation``), so that
one shared policy serves every agent: the state vector of eq. (state_space) reordered with the
agent's own entries first and the others in cyclic order ``i+1, ..., N-1, 0, ..., i-1``, i.e.
own position (2), the others' positions (2(N-1)), ``phi`` (3), own coverage progress (1), the
others' (N-1), ``t / T`` (1). With ``"patch"`` the agent's own ``3 k^2`` belief window follows;
with ``"map"`` it is a Dict of the shared ``"maps"`` and the ego-centric ``"state"``.
`state()` is the global ``3N + 4`` state, the same for all agents, for centralised critics.

**Rewards** split the paper's reward ``r = w1 N_req + w2 R_explore - w3 (P_overlap + d_travel)``
(eqs. reward to overlap_penalty) over its sums over cells and agents:
``r_i = w1 s_i + w2 e_i - w3 (o_i + d_i)`` where, for the cells c of agent i's footprint and
``m_c`` the number of agents covering c,

* ``s_i = sum_c y_c / m_c`` (service: a cell's requests shared equally by the agents over it),
* ``e_i = sum_c (var~_c - var+_c) / m_c`` (exploration: its variance reduction, likewise),
* ``o_i = sum_{c: m_c >= 2} P_c / m_c`` (each doubly covered cell's penalty of
  ``env.overlap_penalty`` shared by the agents that cause it),
* ``d_i = delta_t ||p_i(t) - p_i(t-1)||`` (the agent's own travel).

So ``sum_i r_i`` is the joint reward (to rounding) and each term sums to its ``info`` value.
Each agent's ``info`` holds its own ``service, explore, overlap, travel`` and the joint ``info``
of the env under ``"joint"``. All agents terminate together at ``t = T - 1``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from hbrl.config import EnvConfig
from hbrl.envs.env import MultiUAVEnv

try:
    from pettingzoo import ParallelEnv
    from pettingzoo.utils import parallel_to_aec
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    raise ImportError("hbrl.envs.pettingzoo needs PettingZoo: pip install 'hbrl[marl]'") from exc

__all__ = ["MultiUAVParallelEnv", "agent_names", "env", "parallel_env"]


def agent_names(n: int) -> list[str]:
    """``["uav_0", ..., "uav_{n-1}"]``."""
    return [f"uav_{i}" for i in range(n)]


def ego_order(n: int, i: int) -> NDArray[np.int64]:
    """Indices of the ``3N + 4`` state reordered for agent ``i`` (see the module docstring)."""
    cyc = [(i + j) % n for j in range(n)]
    pos = [2 * a + d for a in cyc for d in (0, 1)]
    phi = [2 * n, 2 * n + 1, 2 * n + 2]
    cov = [2 * n + 3 + a for a in cyc]
    return np.array(pos + phi + cov + [3 * n + 3], dtype=np.int64)


class MultiUAVParallelEnv(ParallelEnv):
    """N UAVs as PettingZoo agents over one `MultiUAVEnv` (see the module docstring).

    Args:
        config: the env config (`EnvConfig`; default the paper's Table).
        render_mode: ``None``, ``"rgb_array"`` or ``"human"`` (as `MultiUAVEnv`).
    """

    metadata = {"name": "hbrl_multiuav_v0", "render_modes": ["rgb_array", "human"],  # noqa: RUF012
                "render_fps": 8, "is_parallelizable": True}

    def __init__(self, config: EnvConfig | None = None, render_mode: str | None = None) -> None:
        self.env = MultiUAVEnv(config, render_mode=render_mode)
        self.cfg = self.env.cfg
        self.render_mode = render_mode
        n = self.cfg.N
        self.possible_agents = agent_names(n)
        self.agents: list[str] = []
        self._order = [ego_order(n, i) for i in range(n)]
        self._S = self.cfg.obs_dim
        self._win = 3 * self.cfg.patch_size ** 2  # one agent's patch width
        self.state_space = self.env.state_space
        ss = self.env.state_space
        ego = spaces.Box(ss.low[self._order[0]], ss.high[self._order[0]], dtype=np.float32)
        self.observation_spaces = {a: self._agent_space(ego) for a in self.possible_agents}
        self.action_spaces = {a: spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
                              for a in self.possible_agents}

    def _agent_space(self, ego: spaces.Box) -> spaces.Space[Any]:
        full = self.env.observation_space
        if self.cfg.observation == "state":
            return ego
        if self.cfg.observation == "patch":
            S, w = self._S, self._win
            low = np.concatenate([ego.low, full.low[S:S + w]])  # type: ignore[attr-defined]  # the space is the Box of the flat observation modes
            high = np.concatenate([ego.high, full.high[S:S + w]])  # type: ignore[attr-defined]  # the space is the Box of the flat observation modes
            return spaces.Box(low, high, dtype=np.float32)
        return spaces.Dict({"maps": full["maps"], "state": ego})  # type: ignore[index]  # the space is the Dict of the map mode

    def observation_space(self, agent: str) -> spaces.Space[Any]:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space[Any]:
        return self.action_spaces[agent]

    def _split(self, obs: Any) -> dict[str, Any]:
        mode, S, w = self.cfg.observation, self._S, self._win
        state = obs["state"] if mode == "map" else obs[:S]
        out: dict[str, Any] = {}
        for i, a in enumerate(self.possible_agents):
            ego = state[self._order[i]]
            if mode == "state":
                out[a] = ego
            elif mode == "patch":
                out[a] = np.concatenate([ego, obs[S + i * w:S + (i + 1) * w]])
            else:
                out[a] = {"maps": obs["maps"], "state": ego}
        return out

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
        """Reset the episode (``options`` as `MultiUAVEnv.reset`); all agents are live."""
        obs, info = self.env.reset(seed=seed, options=options)
        self.agents = list(self.possible_agents)
        return self._split(obs), {a: dict(info) for a in self.agents}

    def step(self, actions: dict[str, Any]) -> tuple[dict[str, Any], dict[str, float],
                                                     dict[str, bool], dict[str, bool],
                                                     dict[str, dict[str, Any]]]:
        """One env step with the joint action of all live agents (a missing agent: ``(0, 0)``,
        hover); returns per-agent observations, split rewards, flags and infos."""
        if not self.agents:
            raise RuntimeError("step() called on a finished episode: call reset() first")
        joint = np.zeros((self.cfg.N, 2), np.float32)
        for i, a in enumerate(self.possible_agents):
            if a in actions and actions[a] is not None:
                act = np.asarray(actions[a], dtype=np.float32)
                if act.size != 2:
                    raise ValueError(f"actions[{a!r}]: expected 2 values (x, y), got shape {act.shape}")
                joint[i] = act.reshape(2)
        unknown = sorted(set(actions) - set(self.possible_agents))
        if unknown:
            raise ValueError(f"actions: unknown agents {unknown} (agents: {self.possible_agents})")
        obs, _, terminated, truncated, info = self.env.step(joint.ravel())
        terms = self.env.agent_reward_terms()
        c = self.cfg
        r = c.w1 * terms["service"] + c.w2 * terms["explore"] - c.w3 * (terms["overlap"]
                                                                         + terms["travel"])
        agents = self.agents
        rewards = {a: float(r[i]) for i, a in enumerate(agents)}
        infos = {a: {**{k: float(v[i]) for k, v in terms.items()}, "joint": info}
                 for i, a in enumerate(agents)}
        out = self._split(obs)
        terminations = dict.fromkeys(agents, bool(terminated))
        truncations = dict.fromkeys(agents, bool(truncated))
        if terminated or truncated:
            self.agents = []
        return out, rewards, terminations, truncations, infos

    def state(self) -> NDArray[np.float32]:
        """The global state ``(3N + 4,)`` float32 of eq. (state_space)."""
        return self.env.state()

    def render(self) -> NDArray[np.uint8] | None:
        return self.env.render()

    def close(self) -> None:
        self.env.close()


def _resolve(config: EnvConfig | str | None, overrides: dict[str, Any]) -> EnvConfig:
    if config is None:
        return EnvConfig.preset("paper", **overrides)
    if isinstance(config, str):
        return EnvConfig.preset(config, **overrides)
    if not isinstance(config, EnvConfig):
        raise TypeError(f"config: expected an EnvConfig or a preset name, got {type(config).__name__}")
    return config.replace(**overrides) if overrides else config


def parallel_env(config: EnvConfig | str | None = None, *, render_mode: str | None = None,
                 **overrides: Any) -> MultiUAVParallelEnv:
    """A PettingZoo ``ParallelEnv`` of the system model.

    Args:
        config: an `EnvConfig`, a preset name (``"paper"``, ``"small"``) or ``None`` (paper).
        render_mode: ``None``, ``"rgb_array"`` or ``"human"``.
        **overrides: `EnvConfig` fields replacing the config's (``N=3``, ``observation="patch"``).
    """
    return MultiUAVParallelEnv(_resolve(config, overrides), render_mode=render_mode)


def env(config: EnvConfig | str | None = None, *, render_mode: str | None = None,
        **overrides: Any) -> Any:
    """The same environment under PettingZoo's AEC API (``parallel_to_aec``)."""
    return parallel_to_aec(parallel_env(config, render_mode=render_mode, **overrides))
