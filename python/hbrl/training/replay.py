"""Phase 2's replay buffers: channel 2 (replay seeding), experience loss and the demo buffer.

* `ThinnedReplayBuffer` is SB3's `ReplayBuffer` with Bernoulli thinning of SAC's own transitions
  (``p_loss``, the paper's "Robustness to Experience Loss") and `seed_demonstrations` (eq.
  buffer_seeding: D_SAC <- D_LGCP, FIFO beyond ``buffer_size``). `ThinnedDictReplayBuffer` is the
  same for a Dict observation space (SB3's `DictReplayBuffer`).
* ``hbrl_plus`` adds RLPD-style replay (Ball et al., ICML 2023): the demonstrations live in a
  `DemoStore` of their own, never evicted, and each minibatch draws ``demo_ratio`` of its samples
  from it and the rest from SAC's own ring (`mixed sample`). Demonstrations are never thinned.
* With the planner in the loop (``planner_in_loop = "q_select"``) every transition also keeps the
  planner's proposal at the next state (``next_planner_actions``) for the bootstrap target, and
  with Q-filtered behaviour cloning its proposal at the state itself (``planner_actions``); a
  minibatch then is a `PlannerReplaySamples`, SB3's samples with those columns.

Every sample index comes from NumPy's global generator, as in SB3, so a checkpoint that saves that
generator resumes the same minibatches. Checkpoints hold plain arrays (`to_arrays`), never pickles.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch as th
from numpy.typing import NDArray
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, ReplayBufferSamples

from hbrl.storage.buffer import WarmStartBuffer

__all__ = [
    "DemoStore", "PlannerReplaySamples", "ThinnedDictReplayBuffer", "ThinnedReplayBuffer",
    "demo_share", "next_planner_actions", "replay_buffer_class", "seed_replay_buffer",
]

Obs = NDArray[Any] | dict[str, NDArray[Any]]  #: (M, ...) rows, or a dict of them (Dict spaces)


def _rows(obs: Obs, idx: NDArray[Any]) -> Obs:
    return {k: v[idx] for k, v in obs.items()} if isinstance(obs, dict) else obs[idx]


class PlannerReplaySamples(NamedTuple):
    """SB3's replay samples (`ReplayBufferSamples` or its Dict twin) with the planner's columns:
    its proposal at each next state (IBRL's bootstrap) and at each state (Q-filtered BC); None
    where the run keeps none."""

    observations: Any
    actions: th.Tensor
    next_observations: Any
    dones: th.Tensor
    rewards: th.Tensor
    discounts: th.Tensor | None = None
    next_planner_actions: th.Tensor | None = None
    planner_actions: th.Tensor | None = None


def demo_share(batch_size: int, ratio: float) -> int:
    """Demonstrations in a minibatch of ``batch_size`` at ``ratio`` (rounded half up)."""
    return min(batch_size, int(np.floor(ratio * batch_size + 0.5)))


def next_planner_actions(actions: NDArray[Any], dones: NDArray[Any]) -> NDArray[np.float32]:
    """For demonstrations a planner produced: its proposal at each next state is its next action
    within the episode (zeros after a terminal step, where the bootstrap is masked). (M, 2N)."""
    out = np.zeros_like(actions, dtype=np.float32)
    out[:-1] = actions[1:]
    out[np.asarray(dones, bool)] = 0.0
    return out


@dataclass
class DemoStore:
    """The demonstrations of ``hbrl_plus``: a buffer of their own, never evicted. Arrays hold M
    rows: observations (or a dict of them), actions (M, 2N), rewards (M,) already scaled as the
    learner's, dones (M,) and optionally the planner's next proposals (M, 2N)."""

    observations: Obs
    actions: NDArray[np.float32]
    rewards: NDArray[np.float32]
    next_observations: Obs
    dones: NDArray[np.float32]
    next_planner_actions: NDArray[np.float32] | None = None
    #: the planner's proposal at each state: a demonstration's own action (Q-filtered BC)
    planner_actions: NDArray[np.float32] | None = None

    def __len__(self) -> int:
        return len(self.rewards)

    def tensors(self, device: Any) -> dict[str, Any]:
        """The arrays as torch tensors (made once; dones and rewards as (M, 1) columns)."""
        cache = self.__dict__.get("_tensors")
        if cache is None:
            def t(a: Any) -> Any:
                if isinstance(a, dict):
                    return {k: th.as_tensor(v, device=device) for k, v in a.items()}
                return th.as_tensor(a, device=device)

            cache = {"observations": t(self.observations), "actions": t(self.actions),
                     "next_observations": t(self.next_observations),
                     "dones": t(self.dones).reshape(-1, 1),
                     "rewards": t(self.rewards).reshape(-1, 1)}
            for name in ("next_planner_actions", "planner_actions"):
                if getattr(self, name) is not None:
                    cache[name] = t(getattr(self, name))
            self.__dict__["_tensors"] = cache
        return cache

    def to_arrays(self, prefix: str = "demo_") -> dict[str, NDArray[Any]]:
        out: dict[str, NDArray[Any]] = {}
        for name in ("observations", "next_observations"):
            out.update(_flat(f"{prefix}{name}", getattr(self, name)))
        for name in ("actions", "rewards", "dones", "next_planner_actions", "planner_actions"):
            if getattr(self, name) is not None:
                out[f"{prefix}{name}"] = getattr(self, name)
        return out

    @classmethod
    def from_arrays(cls, arrays: dict[str, NDArray[Any]], prefix: str = "demo_") -> DemoStore | None:
        if f"{prefix}actions" not in arrays:
            return None
        return cls(_unflat(f"{prefix}observations", arrays), arrays[f"{prefix}actions"],
                   arrays[f"{prefix}rewards"], _unflat(f"{prefix}next_observations", arrays),
                   arrays[f"{prefix}dones"], arrays.get(f"{prefix}next_planner_actions"),
                   arrays.get(f"{prefix}planner_actions"))


def _flat(name: str, obs: Obs) -> dict[str, NDArray[Any]]:
    if isinstance(obs, dict):
        return {f"{name}.{k}": v for k, v in obs.items()}
    return {name: obs}


def _unflat(name: str, arrays: dict[str, NDArray[Any]]) -> Obs:
    if name in arrays:
        return arrays[name]
    return {k[len(name) + 1:]: v for k, v in arrays.items() if k.startswith(name + ".")}


class _Thinning:
    """Shared behaviour of the two replay buffers (a mixin before SB3's class)."""

    observations: Any
    next_observations: Any
    actions: NDArray[Any]
    rewards: NDArray[Any]
    dones: NDArray[Any]
    timeouts: NDArray[Any]
    buffer_size: int
    pos: int
    full: bool
    device: Any

    def __init__(self, *args: Any, p_loss: float = 0.0, seed: int = 0,
                 planner_actions: bool = False, proposals: bool = False, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.p_loss = float(p_loss)
        self.rng = np.random.default_rng([seed, 0x7415])
        self.offered = 0  #: SAC transitions offered to `add`
        self.kept = 0  #: of those, stored
        self.demonstrations = 0  #: transitions inserted by `seed_demonstrations`
        self.demo: DemoStore | None = None  #: hbrl_plus: the never-evicted demo buffer
        self.demo_ratio = 0.0  #: current share of each minibatch drawn from `demo`
        #: q_select: the planner's proposal at each transition's next state, (buffer_size, 1, 2N)
        self.next_planner_actions = (np.zeros_like(self.actions) if planner_actions else None)
        #: Q-filtered BC: the planner's proposal at each transition's state, (buffer_size, 1, 2N)
        self.planner_actions = (np.zeros_like(self.actions) if proposals else None)

    # -- SAC's own transitions ------------------------------------------------------------------
    def add(self, obs, next_obs, action, reward, done, infos) -> None:
        self.offered += 1
        if self.p_loss > 0.0 and self.rng.random() < self.p_loss:
            return
        self.kept += 1
        if self.next_planner_actions is not None:
            self.next_planner_actions[self.pos, 0] = infos[0].get("planner_action", 0.0)
        if self.planner_actions is not None:
            self.planner_actions[self.pos, 0] = infos[0].get("proposal", 0.0)
        super().add(obs, next_obs, action, reward, done, infos)  # type: ignore[misc]  # SB3's ReplayBuffer.add is untyped

    def seed_demonstrations(self, obs: Obs, actions: NDArray[Any], rewards: NDArray[Any],
                            next_obs: Obs, dones: NDArray[Any],
                            planner_next: NDArray[Any] | None = None) -> None:
        """Insert transitions into the ring as successive `add` calls would (FIFO beyond
        ``buffer_size``), with ``done`` the terminal flag and no time-limit truncation (time is in
        the state)."""
        M, bs = len(rewards), self.buffer_size
        j = np.arange(max(0, M - bs), M)
        idx = (self.pos + j) % bs
        self._put(self.observations, idx, _rows(obs, j))
        self._put(self.next_observations, idx, _rows(next_obs, j))
        self.actions[idx, 0] = actions[j]
        self.rewards[idx, 0] = rewards[j]
        self.dones[idx, 0] = dones[j]
        self.timeouts[idx, 0] = 0.0
        if self.next_planner_actions is not None and planner_next is not None:
            self.next_planner_actions[idx, 0] = planner_next[j]
        if self.planner_actions is not None:  # a demonstration's proposal is its own action
            self.planner_actions[idx, 0] = actions[j]
        self.full = self.full or self.pos + M >= bs
        self.pos = (self.pos + M) % bs
        self.demonstrations += M

    @staticmethod
    def _put(store: Any, idx: NDArray[Any], values: Obs) -> None:
        if isinstance(store, dict):
            for k, v in values.items():  # type: ignore[union-attr]  # the Dict buffer's fields are dicts of arrays
                store[k][idx, 0] = v
        else:
            store[idx, 0] = values

    # -- mixed sampling (RLPD) --------------------------------------------------------------------
    def sample(self, batch_size: int, env: Any = None) -> Any:
        """A minibatch: ``demo_share(batch_size, demo_ratio)`` rows from the demo buffer (all of
        them while SAC's ring is empty), the rest from the ring; SB3's sample when there is no
        demo buffer or the share is zero (then the same random numbers are drawn). With the
        planner's columns kept, a `PlannerReplaySamples`."""
        n_demo = demo_share(batch_size, self.demo_ratio) if self.demo is not None else 0
        if n_demo == 0:
            return super().sample(batch_size, env)  # type: ignore[misc]  # SB3's sample is untyped
        if self.size() == 0:  # type: ignore[attr-defined]  # size() comes from SB3's BaseBuffer through the mixin
            n_demo = batch_size
        parts = [super().sample(batch_size - n_demo, env)] if n_demo < batch_size else []  # type: ignore[misc]  # SB3's sample is untyped
        parts.append(self._demo_samples(n_demo))
        return parts[0] if len(parts) == 1 else _cat(parts[0], parts[1])

    @property
    def _planner_columns(self) -> bool:
        return self.next_planner_actions is not None or self.planner_actions is not None

    def _get_samples(self, batch_inds: NDArray[Any], env: Any = None) -> Any:
        data = super()._get_samples(batch_inds, env)  # type: ignore[misc]  # SB3's _get_samples is untyped
        if not self._planner_columns:
            return data

        def column(store: NDArray[Any] | None) -> th.Tensor | None:
            return None if store is None else th.as_tensor(store[batch_inds, 0], device=self.device)

        return PlannerReplaySamples(data.observations, data.actions, data.next_observations,
                                    data.dones, data.rewards, None,
                                    column(self.next_planner_actions),
                                    column(self.planner_actions))

    def _demo_samples(self, n: int) -> Any:
        d = self.demo
        assert d is not None
        i = th.from_numpy(np.random.randint(0, len(d), size=n))  # noqa: NPY002 - as SB3 samples
        t = d.tensors(self.device)

        def take(a: Any) -> Any:
            return {k: v[i] for k, v in a.items()} if isinstance(a, dict) else a[i]

        fields = (take(t["observations"]), t["actions"][i], take(t["next_observations"]),
                  t["dones"][i], t["rewards"][i])
        if self._planner_columns:
            def column(name: str, wanted: bool) -> th.Tensor | None:
                return t[name][i] if wanted and name in t else None

            return PlannerReplaySamples(
                *fields, None, column("next_planner_actions", self.next_planner_actions is not None),
                column("planner_actions", self.planner_actions is not None))
        cls = DictReplayBufferSamples if isinstance(d.observations, dict) else ReplayBufferSamples
        return cls(*fields)

    # -- checkpoints: plain arrays, never pickled -------------------------------------------------
    ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")

    def to_arrays(self) -> dict[str, NDArray[Any]]:
        out: dict[str, NDArray[Any]] = {}
        for k in self.ARRAYS:
            out.update(_flat(k, getattr(self, k)))
        for name in ("next_planner_actions", "planner_actions"):
            if getattr(self, name) is not None:
                out[name] = getattr(self, name)
        if self.demo is not None:
            out.update(self.demo.to_arrays())
        out["counters"] = np.array([self.pos, int(self.full), self.offered, self.kept,
                                    self.demonstrations], dtype=np.int64)
        return out

    def load_arrays(self, arrays: dict[str, NDArray[Any]], where: str) -> None:
        mine = {}
        for k in self.ARRAYS:
            mine.update(_flat(k, getattr(self, k)))
        for name in ("next_planner_actions", "planner_actions"):
            if getattr(self, name) is not None:
                mine[name] = getattr(self, name)
        for k, dst in mine.items():
            a = arrays.get(k)
            if a is None or a.shape != dst.shape or a.dtype != dst.dtype:
                got = "missing" if a is None else f"shape {a.shape} {a.dtype}"
                raise ValueError(f"{where}: replay array {k} is {got}, expected shape "
                                 f"{dst.shape} {dst.dtype}")
            dst[...] = a
        self.demo = DemoStore.from_arrays(arrays)
        pos, full, self.offered, self.kept, self.demonstrations = map(int, arrays["counters"])
        self.pos, self.full = pos, bool(full)


def _cat(a: Any, b: Any) -> Any:
    """Two minibatches (the ring's, then the demo buffer's) as one, column by column."""
    def c(x: Any, y: Any) -> Any:
        if x is None or y is None:
            return None
        if isinstance(x, dict):
            return {k: th.cat((x[k], y[k])) for k in x}
        return th.cat((x, y))

    return type(a)(*(c(x, y) for x, y in zip(a, b, strict=True)))


class ThinnedReplayBuffer(_Thinning, ReplayBuffer):
    """SB3's replay buffer with p_loss thinning, demonstration seeding and the demo buffer."""


class ThinnedDictReplayBuffer(_Thinning, DictReplayBuffer):
    """The same for a Dict observation space (``env.observation = "map"``)."""


def replay_buffer_class(observation_space: Any) -> type[ReplayBuffer]:
    """`ThinnedDictReplayBuffer` for a Dict observation space, else `ThinnedReplayBuffer`."""
    from gymnasium import spaces

    if isinstance(observation_space, spaces.Dict):
        return ThinnedDictReplayBuffer
    return ThinnedReplayBuffer


def seed_replay_buffer(rb: ThinnedReplayBuffer, buf: WarmStartBuffer, reward_scale: float, *,
                       demo_buffer: bool = False) -> int:
    """Channel 2, eq. (buffer_seeding): D_SAC <- D_LGCP, rewards scaled as the learner's. With
    ``demo_buffer`` (hbrl_plus, RLPD) the demonstrations go into the never-evicted `DemoStore`
    instead of the ring. Returns the number of demonstrations."""
    from hbrl.envs.observation import unflatten_observations

    rewards = (buf.rewards * reward_scale).astype(np.float32)
    dones = buf.dones.astype(np.float32)
    # a buffer stores every observation mode flat; "map" comes back as its Dict batch
    obs = unflatten_observations(buf.config.env, buf.obs)
    next_obs = unflatten_observations(buf.config.env, buf.next_obs)
    planner_next = (next_planner_actions(buf.actions, buf.dones)
                    if rb.next_planner_actions is not None else None)
    if demo_buffer:
        actions = buf.actions.astype(np.float32)
        rb.demo = DemoStore(obs, actions, rewards, next_obs, dones, planner_next,
                            actions if rb.planner_actions is not None else None)
        rb.demonstrations += len(buf)
    else:
        rb.seed_demonstrations(obs, buf.actions, buf.rewards * reward_scale, next_obs, dones,
                               planner_next)
    return len(buf)
