"""Schedules of Phase 2, as callables of the SAC episodes (or updates) done, as SB3 keeps its
learning-rate schedules: each is built once from the config and handed to what reads it."""

from __future__ import annotations

from collections.abc import Callable

from hbrl.config import TrainConfig

__all__ = ["Schedule", "actor_lr_schedule", "demo_ratio_schedule", "linear_decay",
           "roll_in_schedule"]

Schedule = Callable[[int], float]


def linear_decay(start: float, over: int) -> Schedule:
    """``start`` falling linearly to 0 over ``over`` steps (constant ``start`` when ``over`` is 0)."""
    if over == 0:
        return lambda _done: start
    return lambda done: start * max(0.0, 1.0 - done / over)


def demo_ratio_schedule(train: TrainConfig) -> Schedule:
    """RLPD's share of demonstrations per minibatch after so many SAC episodes: ``demo_ratio``,
    decaying linearly to 0 over ``demo_decay_episodes`` (0: constant)."""
    return linear_decay(train.demo_ratio, train.demo_decay_episodes)


def roll_in_schedule(train: TrainConfig) -> Callable[[int], int]:
    """Jump-Start RL's horizon h after so many SAC episodes: the planner flies the first h steps
    of an episode, h = ``roll_in_steps`` shrinking linearly to 0 over ``roll_in_decay_episodes``
    (0: constant)."""
    decay = linear_decay(float(train.roll_in_steps), train.roll_in_decay_episodes)
    if train.roll_in_decay_episodes == 0:
        return lambda _done: train.roll_in_steps
    return lambda done: round(decay(done))


def actor_lr_schedule(train: TrainConfig) -> Schedule:
    """The actor's learning-rate factor after so many of its own updates (the critic-first
    warm-up): rising linearly from 0 to 1 over ``actor_warmup_updates`` (0: always 1)."""
    n = train.actor_warmup_updates
    if n == 0:
        return lambda _done: 1.0
    return lambda done: min(1.0, (done + 1) / n)
