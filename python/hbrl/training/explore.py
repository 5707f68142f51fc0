"""Phase 1 (paper Algorithm 1): LGCP-PathMI exploration, writing the warm-start buffer.

`run_episode` is the one rollout loop of hbrl: Phase 1, the pure-LGCP baseline and evaluation all
use it. `explore` runs K_w episodes with a planner (the belief reset to the prior each episode),
collects every transition ``(s, a, r, s', d)`` and keeps the final belief B*.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hbrl.config import Config
from hbrl.envs.env import MultiUAVEnv
from hbrl.envs.observation import flat_width, flatten_observation
from hbrl.planners import Planner, make_planner
from hbrl.resolve import Resolved, resolve
from hbrl.storage.buffer import WarmStartBuffer
from hbrl.training.wrappers import EpisodeStatistics

__all__ = ["EpisodeResult", "ExploreResult", "explore", "run_episode"]

Policy = Callable[[MultiUAVEnv, NDArray[np.float32]], NDArray[np.float32]]


@dataclass
class EpisodeResult:
    """One episode: its metrics row (SPEC 7 columns) and, if recorded, its transitions."""

    metrics: dict[str, Any]
    obs: NDArray[np.float32] | None = None
    actions: NDArray[np.float32] | None = None
    rewards: NDArray[np.float64] | None = None
    next_obs: NDArray[np.float32] | None = None
    dones: NDArray[np.bool_] | None = None
    positions: NDArray[np.float64] | None = None  #: (T+1, N, 2) trajectory, if recorded
    frames: list[NDArray[np.uint8]] = field(default_factory=list)


def run_episode(
    env: MultiUAVEnv,
    policy: Policy,
    *,
    episode: int,
    phase: str,
    seed: int | None = None,
    options: dict[str, Any] | None = None,
    record: bool = False,
    on_reset: Callable[[MultiUAVEnv], None] | None = None,
    on_step: Callable[[float], None] | None = None,
    frame_every: int = 0,
) -> EpisodeResult:
    """Reset ``env`` and run one episode with ``policy(env, obs) -> action``.

    Returns the metrics row of `hbrl.training.wrappers.EpisodeStatistics` (``reward``, the return;
    ``reward_mean``, per step; the summed reward terms; ``mean_var``, the mean over steps of the
    mean variance over G; ``belief_corr`` and ``coverage`` at the episode's end) with ``episode``,
    ``phase`` and ``wall_s``. ``on_step(reward)`` is called after each step.
    """
    t0 = time.perf_counter()
    stats = EpisodeStatistics(env)
    obs, _ = stats.reset(seed=seed, options=options)
    if on_reset is not None:
        on_reset(env)
    T, N = env.cfg.T, env.cfg.N
    width = flat_width(env.cfg)  # a "map" Dict is recorded flat (hbrl.envs.observation)
    n = T if record else 0  # nothing is recorded without ``record``: zero-row arrays
    rec_obs = np.zeros((n, width), np.float32)
    rec_act = np.zeros((n, 2 * N), np.float32)
    rec_rew = np.zeros(n)
    rec_next = np.zeros((n, width), np.float32)
    rec_done = np.zeros(n, bool)
    traj = np.zeros((n + 1 if record else 0, N, 2))
    if record:
        traj[0] = env.positions
    frames: list[NDArray[np.uint8]] = []
    steps = 0
    done = False
    while not done:
        action = np.asarray(policy(env, obs), dtype=np.float32)
        next_obs, reward, terminated, truncated, _info = stats.step(action)
        if on_step is not None:
            on_step(reward)
        if record:
            rec_obs[steps] = flatten_observation(obs)
            rec_act[steps] = np.clip(action, -1.0, 1.0)
            rec_rew[steps] = reward
            rec_next[steps] = flatten_observation(next_obs)
            rec_done[steps] = terminated
            traj[steps + 1] = env.positions
        if frame_every and steps % frame_every == 0:
            frame = env.render()
            if frame is not None:  # "human" mode draws a window and returns nothing
                frames.append(frame)
        steps += 1
        obs = next_obs
        done = terminated or truncated
    assert stats.last is not None  # the episode ended
    metrics = {"episode": episode, "phase": phase, **stats.last,
               "wall_s": time.perf_counter() - t0}
    if not record:
        return EpisodeResult(metrics, frames=frames)
    return EpisodeResult(metrics, rec_obs, rec_act, rec_rew, rec_next, rec_done, traj, frames)


def planner_policy(planner: Planner) -> Policy:
    return lambda env, _obs: planner.act(env)


@dataclass
class ExploreResult:
    """Phase-1 output: the buffer (transitions + B*) and one metrics row per episode."""

    buffer: WarmStartBuffer
    metrics: list[dict[str, Any]]
    steps_per_s: float
    interrupted: bool = False  #: Ctrl-C stopped the run; the buffer holds the finished episodes


@dataclass(frozen=True)
class _Finished:
    """One finished Phase-1 episode, committed to the run in one step (a single list append), so an
    interrupt anywhere leaves the transitions, the metrics and B* holding the same episodes."""

    result: EpisodeResult
    belief: dict[str, NDArray[np.float64]]


def explore(
    config: Config | Resolved,
    episodes: int | None = None,
    *,
    seed: int = 0,
    on_episode: Callable[[dict[str, Any]], None] | None = None,
) -> ExploreResult:
    """Run Phase 1: ``config.explore.K_w`` episodes with its planner (``explore.planner``;
    ``"auto"`` is the method's demonstrator), the env seeded once with ``seed``
    (bit-reproducible). ``episodes`` is accepted for callers of the earlier signature and must
    equal ``config.explore.K_w`` when given (the config is the one route). ``config`` may be
    the `hbrl.resolve.Resolved` record a command resolved where it started.

    Ctrl-C stops after the last finished episode: the result holds those episodes (their
    transitions, metrics rows and final belief) and ``interrupted=True``; with none finished the
    interrupt propagates.
    """
    run = config if isinstance(config, Resolved) else resolve(config)
    config = run.config  # "auto" fields: the method's values (the buffer records them)
    if episodes is not None and episodes != config.explore.K_w:
        raise ValueError(f"explore: episodes={episodes} differs from explore.K_w = "
                         f"{config.explore.K_w}; set explore.K_w in the config")
    K = config.explore.K_w
    env = MultiUAVEnv(config.env)
    plan = make_planner(run.planner, config=config.explore, seed=seed)
    policy = planner_policy(plan)
    done: list[_Finished] = []
    t0 = time.perf_counter()
    interrupted = False
    try:
        for k in range(K):
            res = run_episode(env, policy, episode=k + 1, phase="explore",
                              seed=seed if k == 0 else None, record=True, on_reset=plan.reset)
            done.append(_Finished(res, env.belief.get_state()))  # the one commit point
            if on_episode is not None:
                on_episode(res.metrics)
    except KeyboardInterrupt:
        if not done:
            raise
        interrupted = True  # keep the finished episodes; B* is the last finished one's
    wall = time.perf_counter() - t0
    return ExploreResult(_buffer(config, done), [d.result.metrics for d in done],
                         len(done) * config.env.T / wall if wall > 0 else 0.0, interrupted)


def _buffer(config: Config, done: list[_Finished]) -> WarmStartBuffer:
    """The warm-start buffer of the finished episodes (``explore.K_w`` set to their number)."""
    if len(done) != config.explore.K_w:
        config = config.override({"explore": {"K_w": len(done)}})

    def cat(key: str) -> NDArray[Any]:
        return np.concatenate([getattr(d.result, key) for d in done])

    state = done[-1].belief
    return WarmStartBuffer(
        obs=cat("obs"), actions=cat("actions"), rewards=cat("rewards"), next_obs=cat("next_obs"),
        dones=cat("dones"), belief={k: state[k] for k in ("u", "var", "counts", "exposure")},
        episode_rewards=np.array([d.result.metrics["reward"] for d in done]), config=config,
    )
