"""Gymnasium wrappers of `hbrl.envs.env.MultiUAVEnv`, each doing one job, and `TrainEnv`, their stack
as Phase 2's SAC sees it.

* `EpisodeStatistics`: sums the unscaled reward terms of an episode into its metrics row
  (``info["episode_stats"]`` at the last step) and times the env's steps; Phase 1, evaluation
  and Phase 2 share it.
* `ResumableReset`: remembers the env's RNG state before each reset and can make the next reset
  start from a saved one (checkpoints).
* `BeliefTransfer`: channel 1 of the warm start: the FIRST reset starts from the Phase-1 belief
  B*, later ones from the prior (Algorithm 2).
* `PlannerProposals`: the planner in the loop: its proposal for the current state, and for the
  next state in ``info``.
* `RewardScale`: the learner's reward ``reward_scale * r``; ``info["reward_unscaled"]`` keeps r.

Gymnasium wrappers do not forward attributes, so `TrainEnv` names the ones training and its
checkpoints read (``belief``, ``planner``, ``proposal``, ``episodes_done``, ``env_s``,
``rng_before_reset``, ``restore``).
"""

from __future__ import annotations

import math
import time
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from hbrl.envs.env import INFO_TERMS, MultiUAVEnv
from hbrl.training.planner_loop import PlannerInLoop

__all__ = ["BeliefTransfer", "EpisodeStatistics", "PlannerProposals", "ResumableReset",
           "RewardScale", "TrainEnv"]


def _base(env: gym.Env[Any, Any]) -> MultiUAVEnv:
    return env.unwrapped  # type: ignore[return-value]  # every stack here is over a MultiUAVEnv


class EpisodeStatistics(gym.Wrapper):
    """The metrics row of each episode (SPEC section 7 columns but ``episode``, ``phase`` and
    ``wall_s``): ``reward`` (the return), ``reward_mean`` (per step), the summed reward terms
    ``service, explore, overlap, travel``, ``mean_var`` (the mean over steps of the mean variance
    over G), ``belief_corr`` and ``coverage`` at the episode's end. The row is ``info
    ["episode_stats"]`` of the episode's last step and `last`; ``env_s`` sums the seconds spent in
    the wrapped env's ``step``. The sums run in step order, so the row is the same bits in
    Phase 1, evaluation and Phase 2."""

    def __init__(self, env: gym.Env[Any, Any]) -> None:
        super().__init__(env)
        self.env_s = 0.0
        self.last: dict[str, Any] | None = None
        self._clear()

    def _clear(self) -> None:
        self.sums = dict.fromkeys(INFO_TERMS, 0.0)
        self.total, self.var_sum, self.steps = 0.0, 0.0, 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self._clear()
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        t0 = time.perf_counter()
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.env_s += time.perf_counter() - t0
        for k in INFO_TERMS:
            self.sums[k] += info[k]
        self.total += reward
        self.var_sum += info["mean_var"]  # mean var over G after this step
        self.steps += 1
        if terminated or truncated:
            self.last = {
                "reward": self.total, "reward_mean": self.total / self.steps, **self.sums,
                "mean_var": self.var_sum / self.steps,
                "belief_corr": float(info.get("belief_corr", math.nan)),
                "coverage": float(info.get("coverage", 0.0)),
            }
            info["episode_stats"] = self.last
        return obs, reward, terminated, truncated, info


class ResumableReset(gym.Wrapper):
    """Bookkeeping for checkpoints: ``rng_before_reset`` is the env RNG state the last reset
    started from (a checkpoint taken before the next step restores it, so that the resumed run
    makes exactly that reset again); `restore` makes the next reset start from a saved state
    (and ignore its seed)."""

    def __init__(self, env: gym.Env[Any, Any]) -> None:
        super().__init__(env)
        self.rng_before_reset: Any = None  #: a bit generator's state (a dict)
        self._restore_rng: dict[str, Any] | None = None

    def restore(self, rng_state: dict[str, Any]) -> None:
        self._restore_rng = rng_state

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        base = _base(self.env)
        if self._restore_rng is not None:
            if base.demand is None:  # build the (fixed) scenario before the state goes back
                base.reset(seed=0)
            base.np_random.bit_generator.state = self._restore_rng
            self._restore_rng, seed = None, None
        self.rng_before_reset = (gym.utils.seeding.np_random(seed)[0].bit_generator.state
                                 if seed is not None else base.np_random.bit_generator.state)
        return self.env.reset(seed=seed, options=options)


class BeliefTransfer(gym.Wrapper):
    """Channel 1: the FIRST reset passes ``options={"belief": B*}``, later resets none, so every
    later episode starts from the prior B0 (Algorithm 2). ``reset_phis`` records the belief
    summary phi right after each reset (what the episode started from)."""

    def __init__(self, env: gym.Env[Any, Any], belief: dict[str, Any] | None) -> None:
        super().__init__(env)
        self.belief = belief
        self.reset_phis: list[tuple[float, float, float]] = []

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        opts = {"belief": self.belief} if self.belief is not None else None
        self.belief = None  # used once: Algorithm 2 resets to the prior B0 afterwards
        out = self.env.reset(seed=seed, options=opts)
        self.reset_phis.append(_base(self.env).belief.summary())
        return out


class PlannerProposals(gym.Wrapper):
    """The planner in the loop (`hbrl.training.planner_loop.PlannerInLoop`): ``proposal`` is the planner's
    action (2N,) for the current state, at every step (``"q_select"``, and then also
    ``info["planner_action"]``, its proposal at the next state, zeros after a terminal step) or
    for the first h steps of an episode (``"roll_in"``, h = the loop's horizon after the SAC
    episodes done; also every step of a frozen-actor episode); None otherwise. With
    ``info["proposal"]`` the proposal the step was chosen against (Q-filtered BC)."""

    def __init__(self, env: gym.Env[Any, Any], loop: PlannerInLoop) -> None:
        super().__init__(env)
        self.loop = loop
        self.proposal: NDArray[np.float32] | None = None
        self.t, self.h, self.episodes_done = 0, 0, 0

    def _propose(self) -> None:
        loop = self.loop
        wanted = loop.mode == "q_select" or self.t < self.h
        self.proposal = (loop.planner.act(_base(self.env))
                         if wanted and loop.planner is not None else None)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        if self.loop.planner is not None:
            self.t, self.h = 0, self.loop.flies(self.episodes_done)
            self.loop.planner.reset(_base(self.env))
            self._propose()
        return obs, info

    def step(self, action):
        now = self.proposal
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self.loop.planner is not None:
            self.t += 1
            if terminated or truncated:
                self.episodes_done += 1
                self.proposal = None
            else:
                self._propose()
            if self.loop.mode == "q_select":
                info["planner_action"] = (self.proposal if self.proposal is not None
                                          else np.zeros(self.action_space.shape, np.float32))
            if self.loop.store_proposals:
                info["proposal"] = (now if now is not None
                                    else np.zeros(self.action_space.shape, np.float32))
        return obs, reward, terminated, truncated, info


class RewardScale(gym.Wrapper):
    """The reward the learner sees is ``scale * r``; ``info["reward_unscaled"]`` keeps ``r``
    (every reported reward is the paper's unscaled one)."""

    def __init__(self, env: gym.Env[Any, Any], scale: float) -> None:
        super().__init__(env)
        self.scale = float(scale)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["reward_unscaled"] = reward
        return obs, reward * self.scale, terminated, truncated, info


class TrainEnv(gym.Wrapper):
    """`MultiUAVEnv` as Phase 2's SAC sees it: `EpisodeStatistics`, `ResumableReset`,
    `BeliefTransfer` (``belief``: B* for the first reset, or None), `PlannerProposals` (``loop``;
    default: no planner) and `RewardScale` (``reward_scale``), in this order from the env out."""

    def __init__(self, env: MultiUAVEnv, *, belief: dict[str, Any] | None = None,
                 reward_scale: float = 1.0, loop: PlannerInLoop | None = None) -> None:
        self.stats = EpisodeStatistics(env)
        self.resets = ResumableReset(self.stats)
        self.transfer = BeliefTransfer(self.resets, belief)
        self.proposals = PlannerProposals(self.transfer, loop or PlannerInLoop.off())
        super().__init__(RewardScale(self.proposals, reward_scale))

    # -- what training and its checkpoints read ---------------------------------------------------
    @property
    def loop(self) -> PlannerInLoop:
        return self.proposals.loop

    @property
    def planner(self) -> Any:
        return self.proposals.loop.planner

    @property
    def proposal(self) -> NDArray[np.float32] | None:
        return self.proposals.proposal

    @property
    def planner_flies(self) -> bool:
        """The planner flies this step (roll-in, or an episode of the critic-first warm-up)."""
        return self.proposals.proposal is not None and self.proposals.t < self.proposals.h

    @property
    def episodes_done(self) -> int:
        """SAC episodes finished (the planner's schedules count them; resume sets it)."""
        return self.proposals.episodes_done

    @episodes_done.setter
    def episodes_done(self, value: int) -> None:
        self.proposals.episodes_done = value

    @property
    def belief(self) -> dict[str, Any] | None:
        return self.transfer.belief

    @belief.setter
    def belief(self, value: dict[str, Any] | None) -> None:
        self.transfer.belief = value

    @property
    def reset_phis(self) -> list[tuple[float, float, float]]:
        return self.transfer.reset_phis

    @property
    def env_s(self) -> float:
        return self.stats.env_s

    @property
    def rng_before_reset(self) -> Any:
        return self.resets.rng_before_reset

    def restore(self, rng_state: dict[str, Any]) -> None:
        self.resets.restore(rng_state)
