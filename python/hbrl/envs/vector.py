"""A native Gymnasium vector env: E copies of `MultiUAVEnv` stepped in one call.

``gymnasium.make_vec("hbrl/MultiUAV-v0", num_envs=E, vectorization_mode="vector_entry_point",
config=cfg)`` returns `MultiUAVVectorEnv` (the ``"sync"`` and ``"async"`` modes build Gymnasium's
own wrappers around single envs and work too). It behaves like ``SyncVectorEnv``:

* ``reset(seed=s)`` seeds env ``i`` with ``s + i`` (or takes a list of E seeds), ``options`` go to
  every env (``options["reset_mask"]``, a bool ``(E,)`` array, resets only those envs);
* autoreset as declared in ``metadata["autoreset_mode"]``: ``NEXT_STEP`` (default; the step after
  an env terminated resets it, ignores its action and returns reward 0) or ``SAME_STEP`` (it is
  reset in the step that ended it; ``info["final_obs"]`` and ``info["final_info"]`` keep the end);
* infos are Gymnasium's dict of arrays with ``_key`` masks.

So env ``i`` produces the same numbers as a single env reset with the same seed (tested). The E
envs are stepped in a loop, or on ``threads`` worker threads (the Rust belief step releases the
GIL; each env has its own RNG, so the numbers do not depend on the thread count). The core has no
batched belief step today; one would replace the per-env belief step of `_step_all` (a single call
over E beliefs on the crate-local pool), which needs `MultiUAVEnv.step` split into the phases
before and after its belief step.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space, concatenate, create_empty_array
from numpy.typing import NDArray

from hbrl.config import EnvConfig
from hbrl.envs.env import MultiUAVEnv

__all__ = ["MultiUAVVectorEnv"]

Step = tuple[Any, float, bool, bool, dict[str, Any]]


#: Accepted autoreset modes (``"next_step"``, ``"NextStep"`` or the enum member); DISABLED is not.
_AUTORESET: dict[Any, AutoresetMode] = {
    AutoresetMode.NEXT_STEP: AutoresetMode.NEXT_STEP, "nextstep": AutoresetMode.NEXT_STEP,
    AutoresetMode.SAME_STEP: AutoresetMode.SAME_STEP, "samestep": AutoresetMode.SAME_STEP,
}


def _check_count(name: str, value: Any, lowest: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lowest:
        raise ValueError(f"{name}: must be an integer >= {lowest}, got {value!r}")
    return int(value)


class MultiUAVVectorEnv(VectorEnv):
    """E independent `MultiUAVEnv` of one config, batched (see the module docstring).

    Args:
        num_envs: E >= 1.
        config: the env config shared by all copies (default the paper's Table).
        render_mode: ``None`` or ``"rgb_array"`` (`render` returns one frame per env).
        autoreset_mode: ``"next_step"`` (default) or ``"same_step"``.
        threads: worker threads stepping the envs (1: a plain loop in the calling thread).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 8,  # noqa: RUF012 (gymnasium API)
                "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, config: EnvConfig | None = None,
                 render_mode: str | None = None,
                 autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
                 threads: int = 1) -> None:
        self.num_envs = _check_count("num_envs", num_envs, 1)
        threads = _check_count("threads", threads, 1)
        mode = _AUTORESET.get(autoreset_mode if isinstance(autoreset_mode, AutoresetMode)
                              else str(autoreset_mode).lower().replace("_", ""))
        if mode is None:
            raise ValueError(f"autoreset_mode: must be 'next_step' or 'same_step', "
                             f"got {autoreset_mode!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode: expected None or 'rgb_array', got {render_mode!r}")
        self.metadata = {**self.metadata, "autoreset_mode": mode}
        self.autoreset_mode = mode
        self.render_mode = render_mode
        self.envs = [MultiUAVEnv(config, render_mode=render_mode) for _ in range(self.num_envs)]
        self.cfg = self.envs[0].cfg
        self.single_observation_space = self.envs[0].observation_space
        self.single_action_space = self.envs[0].action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._pool = ThreadPoolExecutor(threads) if threads > 1 and self.num_envs > 1 else None
        self._autoreset = np.zeros(self.num_envs, dtype=bool)
        self._obs: list[Any] = [None] * self.num_envs

    # -- helpers ------------------------------------------------------------------------------
    def _map(self, fn: Callable[[int], Any], idx: Sequence[int]) -> list[Any]:
        if self._pool is None:
            return [fn(i) for i in idx]
        return list(self._pool.map(fn, idx))

    def _batch(self, obs: list[Any]) -> Any:
        out = create_empty_array(self.single_observation_space, self.num_envs, fn=np.zeros)
        return concatenate(self.single_observation_space, obs, out)  # type: ignore[arg-type]  # gymnasium's concatenate is typed for Sequence, a list is passed

    def _seeds(self, seed: int | Sequence[int | None] | None) -> list[int | None]:
        if seed is None:
            return [None] * self.num_envs
        if isinstance(seed, (int, np.integer)):
            return [int(seed) + i for i in range(self.num_envs)]
        seeds = list(seed)
        if len(seeds) != self.num_envs:
            raise ValueError(f"seed: a list of seeds needs num_envs = {self.num_envs} entries, "
                             f"got {len(seeds)}")
        return seeds

    # -- the VectorEnv API --------------------------------------------------------------------
    def reset(self, *, seed: int | Sequence[int | None] | None = None,
              options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Reset all envs (or those of ``options["reset_mask"]``); see the module docstring."""
        seeds = self._seeds(seed)
        opts = dict(options or {})
        mask = opts.pop("reset_mask", None)
        if mask is None:
            mask = np.ones(self.num_envs, dtype=bool)
        elif not (isinstance(mask, np.ndarray) and mask.dtype == np.bool_
                  and mask.shape == (self.num_envs,) and mask.any()):
            raise ValueError(f"options['reset_mask']: must be a bool array of shape "
                             f"({self.num_envs},) with at least one True")
        idx = [int(i) for i in np.flatnonzero(mask)]
        done = self._map(lambda i: self.envs[i].reset(seed=seeds[i], options=opts or None), idx)
        infos: dict[str, Any] = {}
        for i, (obs, info) in zip(idx, done, strict=True):
            self._obs[i] = obs
            self._autoreset[i] = False
            infos = self._add_info(infos, info, i)
        if any(o is None for o in self._obs):
            raise ValueError("options['reset_mask']: the first reset must reset every env")
        return self._batch(self._obs), infos

    def _step_one(self, i: int, action: NDArray[np.float32]) -> tuple[Step, dict[str, Any]]:
        env = self.envs[i]
        if self.autoreset_mode == AutoresetMode.NEXT_STEP and self._autoreset[i]:
            obs, info = env.reset()
            return (obs, 0.0, False, False, info), {}
        result = env.step(action)
        if self.autoreset_mode == AutoresetMode.SAME_STEP and (result[2] or result[3]):
            final = {"final_obs": result[0], "final_info": result[4]}
            obs, info = env.reset()
            return (obs, result[1], result[2], result[3], info), final
        return result, {}

    def _step_all(self, actions: NDArray[np.float32]) -> list[tuple[Step, dict[str, Any]]]:
        # a batched core call would step the E beliefs here in one call (see the docstring)
        return self._map(lambda i: self._step_one(i, actions[i]), range(self.num_envs))

    def step(self, actions: Any) -> tuple[Any, NDArray[np.float64], NDArray[np.bool_],
                                          NDArray[np.bool_], dict[str, Any]]:
        """Step every env with its row of ``actions`` ``(E, 2N)``; returns batched observations,
        rewards ``(E,)`` float64, terminations and truncations ``(E,)`` bool, and infos."""
        a = np.asarray(actions, dtype=np.float32)
        if a.shape != self.action_space.shape:
            raise ValueError(f"actions: expected shape {self.action_space.shape}, got {a.shape}")
        results = self._step_all(a)
        rewards = np.zeros(self.num_envs)
        terms = np.zeros(self.num_envs, dtype=bool)
        truncs = np.zeros(self.num_envs, dtype=bool)
        infos: dict[str, Any] = {}
        for i, ((obs, r, term, trunc, info), final) in enumerate(results):
            self._obs[i], rewards[i], terms[i], truncs[i] = obs, r, term, trunc
            if final:
                infos = self._add_info(infos, final, i)
            infos = self._add_info(infos, info, i)
        self._autoreset = terms | truncs
        return self._batch(self._obs), rewards, terms, truncs, infos

    def render(self) -> tuple[Any, ...] | None:
        """One ``rgb_array`` frame per env, or ``None`` without a render mode."""
        if self.render_mode is None:
            return None
        return tuple(env.render() for env in self.envs)

    def get_attr(self, name: str) -> tuple[Any, ...]:
        """The attribute ``name`` of every env."""
        return tuple(getattr(env, name) for env in self.envs)

    def call(self, name: str, *args: Any, **kwargs: Any) -> tuple[Any, ...]:
        """Call the method ``name`` on every env and return the results."""
        return tuple(getattr(env, name)(*args, **kwargs) for env in self.envs)

    def close_extras(self, **kwargs: Any) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
        for env in self.envs:
            env.close()
