"""What the policy observes: the paper's state, or the state plus the belief maps (``env.observation``).

Three modes (``EnvConfig.observation``; docs/model.md "Observations"):

* ``"state"`` (default): the paper's ``3N + 4`` vector of eq. (state_space), exactly as before.
* ``"patch"``: the state followed by each agent's ``k x k`` window (``k = env.patch_size``, odd)
  of the three belief channels around the cell that holds the agent, flattened. Width
  ``3N + 4 + 3 N k^2``, order: agent, then channel, then row (y, upwards), then column (x).
* ``"map"``: a ``gymnasium.spaces.Dict`` with ``"maps"``, the three channels over the whole grid,
  channel first ``(3, H, W)`` float32, average-pooled by the smallest integer factor ``f`` that
  gives ``H, W <= 64`` (``H = ceil(Gy / f)``, ``W = ceil(Gx / f)``), and ``"state"``, the vector.

The channels are the quantities the planners decide from, each on a planner's scale:

0. belief mean of the cell density: ``exp(u) / (n_s pi_req)``, the posterior intensity (expected
   requests per step, eq. observation_model) divided by its value at ``rho_bar = 1``, so it
   estimates ``rho_bar`` in [0, 1] (it may exceed 1 where the belief overshoots);
1. posterior variance over its ceiling, ``var / sigma2_max``, in ``[sigma2_min / sigma2_max, 1]``;
2. staleness as PathMI weighs it, ``min(s / s_max, 1)`` (section 5), in [0, 1].

Cells outside the grid or outside G hold the pad value ``0`` in all three channels. No cell of G
can hold it (exp(u) > 0, var >= sigma2_min > 0, staleness >= 1 on G), so 0 marks "no cell here".
A pooled block averages the cells of G it holds; a block without any is padded with 0.

These are floats already on a unit scale, not uint8 images: SB3's ``MultiInputPolicy`` flattens
them into its MLP by default (any map size), and runs its ``NatureCNN`` on ``"maps"`` with
``normalize_images=False``, which needs ``H, W >= 36`` (the paper grid's 100 x 100 pools to
50 x 50; the small preset's 20 x 20 is too small for it). ``train.map_extractor`` chooses
(`hbrl.training.policies.map_extractor`): the CNN where it fits, by default.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from hbrl.model.belief import U_BOUND
from hbrl.model.grid import CNN_MIN, MAP_MAX, pool_factor, pooled_shape

if TYPE_CHECKING:
    from hbrl.config import EnvConfig
    from hbrl.envs.env import MultiUAVEnv

__all__ = ["CNN_MIN", "MAP_MAX", "MODES", "PAD", "ObservationBuilder", "belief_channels", "flat_width",
           "flatten_observation", "map_shape", "pool_factor", "unflatten_observations"]

MODES = ("state", "patch", "map")
#: Value of the cells outside the grid or outside G, in every channel.
PAD = 0.0
N_CHANNELS = 3


def belief_channels(env: MultiUAVEnv) -> NDArray[np.float64]:
    """The three belief channels ``(3, Gy, Gx)`` float64 (mean, variance, staleness on the scales
    of the module docstring), `PAD` outside G."""
    cfg, mask, b = env.cfg, env.grid.mask, env.belief
    out = np.full((N_CHANNELS, *mask.shape), PAD)
    out[0][mask] = np.exp(b.u[mask]) / (cfg.n_s * cfg.pi_req)
    out[1][mask] = b.var[mask] / cfg.sigma2_max
    out[2][mask] = np.minimum(b.staleness[mask] / cfg.staleness_max, 1.0)
    return out


def _channel_high(cfg: EnvConfig) -> NDArray[np.float64]:
    """Upper bounds of the three channels (the mean is bounded by ``exp(U_BOUND)``)."""
    return np.array([math.exp(U_BOUND) / (cfg.n_s * cfg.pi_req), 1.0, 1.0])


def map_shape(cfg: EnvConfig) -> tuple[int, int, int]:
    """Shape ``(3, H, W)`` of the pooled ``"map"`` channels."""
    return (N_CHANNELS, *pooled_shape(cfg.Gy, cfg.Gx))


def flat_width(cfg: EnvConfig) -> int:
    """Width of one observation as the warm-start buffer stores it: ``3N + 4`` (``"state"``),
    ``3N + 4 + 3 N k^2`` (``"patch"``), or ``3 H W + 3N + 4`` (``"map"``, flattened as
    `flatten_observation` does: the maps in C order, then the state)."""
    if cfg.observation == "patch":
        return cfg.obs_dim + N_CHANNELS * cfg.N * cfg.patch_size ** 2
    if cfg.observation == "map":
        return math.prod(map_shape(cfg)) + cfg.obs_dim
    return cfg.obs_dim


def flatten_observation(obs: Any) -> NDArray[np.float32]:
    """One observation as a flat float32 vector (a ``"map"`` Dict becomes maps then state, as
    ``gymnasium.spaces.flatten`` orders its sorted keys); flat observations pass unchanged."""
    if isinstance(obs, dict):
        return np.concatenate([np.ravel(obs["maps"]), np.ravel(obs["state"])]).astype(np.float32)
    return np.asarray(obs, dtype=np.float32)


def unflatten_observations(cfg: EnvConfig, flat: NDArray[np.float32]) -> Any:
    """Rows of `flatten_observation` ``(M, flat_width)`` back to the mode's batch: for ``"map"``
    a dict ``{"maps": (M, 3, H, W), "state": (M, 3N + 4)}``, otherwise ``flat`` itself."""
    flat = np.asarray(flat, dtype=np.float32)
    if flat.ndim != 2 or flat.shape[1] != flat_width(cfg):
        raise ValueError(f"observations: expected shape (M, {flat_width(cfg)}) for "
                         f"env.observation = {cfg.observation!r}, got {flat.shape}")
    if cfg.observation != "map":
        return flat
    shape = map_shape(cfg)
    n = math.prod(shape)
    return {"maps": flat[:, :n].reshape(-1, *shape), "state": flat[:, n:]}


class ObservationBuilder:
    """Builds the observation of one env in the configured mode from the state vector.

    Args:
        cfg: the env config (``observation``, ``patch_size``, grid and fleet size).
        state_space: the ``Box`` of the ``3N + 4`` state vector.
    """

    def __init__(self, cfg: EnvConfig, state_space: spaces.Box) -> None:
        if cfg.observation not in MODES:
            raise ValueError(f"env.observation: must be one of {', '.join(map(repr, MODES))}, "
                             f"got {cfg.observation!r}")
        self.mode = cfg.observation
        self.cfg = cfg
        self.state_space = state_space
        self.k = cfg.patch_size
        self.f = pool_factor(cfg.Gy, cfg.Gx)
        self.map_shape = map_shape(cfg)
        self.space = self._space()

    def _space(self) -> spaces.Space[Any]:
        high = _channel_high(self.cfg).astype(np.float32)
        if self.mode == "state":
            return self.state_space
        if self.mode == "patch":
            per_agent = np.repeat(high, self.k * self.k)
            low = np.concatenate([self.state_space.low, np.zeros(per_agent.size * self.cfg.N)])
            hi = np.concatenate([self.state_space.high, np.tile(per_agent, self.cfg.N)])
            return spaces.Box(low.astype(np.float32), hi.astype(np.float32), dtype=np.float32)
        maps_high = np.broadcast_to(high[:, None, None], self.map_shape).astype(np.float32)
        maps = spaces.Box(np.zeros(self.map_shape, np.float32), maps_high, dtype=np.float32)
        return spaces.Dict({"maps": maps, "state": self.state_space})

    def __call__(self, env: MultiUAVEnv, state: NDArray[np.float32]) -> Any:
        """The observation for ``env`` given its state vector ``(3N + 4,)`` float32."""
        if self.mode == "state":
            return state
        channels = belief_channels(env)
        if self.mode == "patch":
            return np.concatenate([state, self.patches(env, channels).ravel()])
        return {"maps": self.pooled(env, channels), "state": state}

    def agent_cells(self, env: MultiUAVEnv) -> NDArray[np.int64]:
        """The cell ``(iy, ix)`` holding each agent, ``(N, 2)`` (positions on the far edge of the
        area belong to the last row or column)."""
        d = self.cfg.delta
        ix = np.clip(np.floor(env.positions[:, 0] / d).astype(np.int64), 0, env.grid.gx - 1)
        iy = np.clip(np.floor(env.positions[:, 1] / d).astype(np.int64), 0, env.grid.gy - 1)
        return np.stack([iy, ix], axis=1)

    def patches(self, env: MultiUAVEnv, channels: NDArray[np.float64]) -> NDArray[np.float32]:
        """Each agent's ``k x k`` window of ``channels``, ``(N, 3, k, k)`` float32, centred on the
        agent's cell, `PAD` beyond the grid."""
        h = self.k // 2
        padded = np.pad(channels, ((0, 0), (h, h), (h, h)), constant_values=PAD)
        cells = self.agent_cells(env)
        out = np.empty((len(cells), N_CHANNELS, self.k, self.k), np.float32)
        for i, (iy, ix) in enumerate(cells):  # padded index iy + h is the centre
            out[i] = padded[:, iy:iy + self.k, ix:ix + self.k]
        return out

    def pooled(self, env: MultiUAVEnv, channels: NDArray[np.float64]) -> NDArray[np.float32]:
        """``channels`` average-pooled over the cells of G by the factor ``f``, ``(3, H, W)``."""
        if self.f == 1:
            return channels.astype(np.float32)
        f, (_, H, W) = self.f, self.map_shape
        gy, gx = env.grid.shape
        mask = np.zeros((H * f, W * f))
        mask[:gy, :gx] = env.grid.mask
        vals = np.zeros((N_CHANNELS, H * f, W * f))
        vals[:, :gy, :gx] = channels
        count = mask.reshape(H, f, W, f).sum(axis=(1, 3))
        total = (vals * mask).reshape(N_CHANNELS, H, f, W, f).sum(axis=(2, 4))
        out = np.where(count > 0, total / np.maximum(count, 1.0), PAD)
        return out.astype(np.float32)
