"""SB3 callbacks of Phase 2: per-episode metrics and the divergence watchdog.

`EpisodeMetrics` hands each finished episode's row (summed by `hbrl.training.wrappers.EpisodeStatistics`)
over at a clean episode boundary. It also knows where the run is (episode, step), which the
`Watchdog` reports when a loss, a parameter, an observation, a reward or the belief becomes
non-finite: the run stops with `TrainDiverged` ("diverged at episode k, step t: ...") before any
checkpoint of the broken state is written, so the last good checkpoint is what ``resume`` loads.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from hbrl.errors import TrainDiverged

__all__ = ["EpisodeMetrics", "TrainDiverged", "Watchdog"]


class Watchdog:
    """Checks that training stays finite and says where it broke. ``episode`` is the run's
    episode number (as in the metrics, Phase 1 counted), ``step`` the step within it (1..T; 0
    before the episode's first step, e.g. during offline updates)."""

    def __init__(self, episode: int = 1) -> None:
        self.episode = episode
        self.step = 0

    def fail(self, what: str) -> None:
        raise TrainDiverged(f"diverged at episode {self.episode}, step {self.step}: {what}; the "
                            "last good checkpoint is kept (resume with --resume)")

    def check_losses(self, losses: dict[str, float]) -> None:
        for name, value in losses.items():
            if not math.isfinite(value):
                self.fail(f"{name} is {value}")

    def check_parameters(self, named: Iterable[tuple[str, Iterable[th.Tensor]]]) -> None:
        """One sum per network: a NaN or an infinity anywhere makes it non-finite."""
        with th.no_grad():
            for name, params in named:
                total = sum(float(p.sum()) for p in params)
                if not math.isfinite(total):
                    self.fail(f"a parameter of the {name} is not finite")

    def check_step(self, obs: Any, info: dict[str, Any]) -> None:
        """The env's step: its reward, the belief's mean variance and the observation."""
        if not math.isfinite(info["reward_unscaled"]):
            self.fail(f"the reward is {info['reward_unscaled']}")
        if not math.isfinite(info["mean_var"]):
            self.fail(f"the belief's mean variance is {info['mean_var']}")
        arrays = obs.values() if isinstance(obs, dict) else (obs,)
        if not all(np.isfinite(a).all() for a in arrays):
            self.fail("the observation (belief summary or state) is not finite")


class EpisodeMetrics(BaseCallback):
    """Hands each episode's metrics row (``info["episode_stats"]`` of its last step, from
    `hbrl.training.wrappers.EpisodeStatistics`, the unscaled reward terms summed as Phase 1 sums them) to
    ``on_done`` at the next rollout start (or at training end), that is after SB3 stored its last
    transition and made its last update: a clean episode boundary. Every step is checked by
    ``watchdog``, whose position it keeps up to date."""

    def __init__(self, on_done: Callable[[dict[str, Any]], None], watchdog: Watchdog) -> None:
        super().__init__()
        self.on_done = on_done
        self.watchdog = watchdog
        self.pending: dict[str, Any] | None = None
        self.steps = 0

    def _on_step(self) -> bool:
        info = self.locals["infos"][0]
        self.watchdog.step = self.steps + 1
        self.watchdog.check_step(self.locals["new_obs"], info)
        self.steps += 1
        if self.locals["dones"][0]:
            self.pending = dict(info["episode_stats"])
            self.steps = 0
        return True

    @property
    def at_boundary(self) -> bool:
        return self.steps == 0 and self.pending is None

    def flush(self) -> None:
        if self.pending is not None:
            row, self.pending = self.pending, None
            self.on_done(row)
            self.watchdog.episode += 1
            self.watchdog.step = 0

    def _on_rollout_start(self) -> None:
        self.flush()

    def _on_training_end(self) -> None:
        self.flush()
