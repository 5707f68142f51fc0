"""The planner in the loop of Phase 2 (``hbrl_plus``), built once per run and handed to the env
wrapper that asks it (`hbrl.training.wrappers.PlannerProposals`) and to the learner that uses its
proposals (`hbrl.training.sac.HbrlSAC`), and the rules that choose between the actor's and the planner's
proposals (IBRL, Hu et al. 2023).

``train.planner_in_loop`` is one of:

* ``"off"``: the actor flies;
* ``"q_select"`` (IBRL): the actor's and the planner's proposals compete at every step, the one
  the critics rate higher (`choose`) is executed, and the critic's target bootstraps from the
  better of the actor's next action and the planner's next proposal;
* ``"roll_in"`` (Jump-Start RL, Uchendu et al. 2023): the planner flies the first h steps of each
  SAC episode, h shrinking over the episodes (`hbrl.training.schedules.roll_in_schedule`).

With ``train.actor_freeze_episodes`` (the critic-first warm-up) the planner flies every step of
the first SAC episodes, whatever the mode.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["PlannerInLoop", "choose"]


@dataclass(frozen=True)
class PlannerInLoop:
    """How the planner takes part in a run's Phase 2."""

    mode: str  #: "off", "q_select" or "roll_in"
    planner: Any = None  #: the `hbrl.planners.Planner` (None: no planner in the loop)
    T: int = 0  #: episode length
    roll_in: Callable[[int], int] | None = None  #: "roll_in": SAC episodes done -> steps h
    freeze_episodes: int = 0  #: SAC episodes flown by the planner while the actor is frozen
    store_proposals: bool = False  #: keep the proposal at each state (Q-filtered BC reads it)

    @classmethod
    def off(cls) -> PlannerInLoop:
        return cls("off")

    @property
    def bootstrap(self) -> bool:
        """The critic's target also bootstraps from the planner's next proposal (IBRL)."""
        return self.mode == "q_select"

    def flies(self, episodes_done: int) -> int:
        """Steps at the start of the next episode that the planner flies."""
        if episodes_done < self.freeze_episodes:
            return self.T
        if self.mode == "roll_in" and self.roll_in is not None:
            return self.roll_in(episodes_done)
        return 0


def choose(q_actor: float, q_planner: float, rule: str, beta: float,
           rng: np.random.Generator | None) -> bool:
    """Whether the planner's proposal is executed, from the two proposals' aggregated values:
    greedy (the planner's only when strictly larger), or with ``rule = "soft"`` and a generator
    sampled with probability ``sigmoid(beta (q_planner - q_actor))`` (IBRL's soft selection, the
    softmax of two values); ``rng`` None means deterministic (evaluation): greedy."""
    if rule == "soft" and rng is not None:
        z = float(np.clip(beta * (q_planner - q_actor), -60.0, 60.0))
        return bool(rng.random() < 1.0 / (1.0 + np.exp(-z)))
    return q_planner > q_actor
