"""Evaluation during training: the deterministic policy a user deploys, measured as training goes.

Every ``train.eval_every`` episodes (Phase 1 counted) and at the end of a run, `Evaluator` flies
``train.eval_episodes`` deterministic episodes on **evaluation scenarios**: the run's own map
(its scenario seed's base hotspots) with episode draws (hotspot perturbation and drift, sensing
noise) from streams of their own, `eval_seed` ``(scenario seed, j)``. They are the same for every
method of a seed (common random numbers) and at every evaluation of a run, and they never touch
the training env's, the replay's or torch's random streams, so training's numbers do not change
with evaluation on or off (tested).

What is flown (the ``policy`` column, SPEC section 9):

* ``actor``: the actor's deterministic action ``tanh(mean)``;
* ``actor+planner``: the same action and the planner's proposal, the one the learner's own
  selection rule prefers (`hbrl.training.sac.HbrlSAC.select`) executed: what a run with the planner in
  the loop deploys;
* ``planner``: the planner alone, for planner-only runs and for the Phase-1 episodes of a warm
  start (the planner is what flies then). A planner is a fixed function of the belief, so its
  evaluation is computed once per run and repeated at each point.

Each row also carries diagnostics of the learner on the states it visits: ``entropy`` (SAC's
estimate ``-log pi(a|s)`` of the squashed Gaussian at a sampled action, from a generator of its
own), ``entropy_tanh`` (the part of it that the tanh's Jacobian contributes: very negative when
the actor's mean sits far out on the tanh, where SAC's temperature rises without bound),
``saturation`` (share of deterministic action components beyond 0.99 in magnitude), ``q_mean``
(the critics' value of the executed action, the learner's aggregation, in the learner's reward
scale) against ``mc_mean`` (the discounted return that followed, same scale): their difference
is the critics' bias on the deployed policy's states.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch as th
from numpy.typing import NDArray

from hbrl.config import Config
from hbrl.envs.env import MultiUAVEnv
from hbrl.planners import Planner, make_planner
from hbrl.storage.io import EVAL_COLUMNS, EVAL_POLICIES
from hbrl.training.explore import run_episode

__all__ = ["EVAL_COLUMNS", "EVAL_POLICIES", "EVAL_STREAM", "Evaluator", "eval_points", "eval_seed",
           "final_eval_return"]

#: The stream tag of evaluation episodes (`eval_seed`): distinct from every training stream.
EVAL_STREAM = 0xE7A1
SATURATED, TANH_EPS = 0.99, 1e-6  #: as `hbrl.training.sac`'s diagnostics


def eval_seed(scenario_seed: int, scenario: int) -> int:
    """The reset seed of evaluation episode ``scenario`` on the map of ``scenario_seed``."""
    return int(np.random.SeedSequence([scenario_seed, EVAL_STREAM, scenario]).generate_state(1)[0])


def eval_points(K: int, every: int) -> list[int]:
    """The episodes (Phase 1 counted, 1..K) after which a run evaluates: every ``every``-th and
    the last; none when ``every`` is 0."""
    if every <= 0:
        return []
    return sorted({*range(every, K + 1, every), K})


def final_eval_return(rows: Sequence[dict[str, Any]]) -> float | None:
    """A run's final evaluation return (SPEC section 9): the mean ``reward`` of the rows with
    the largest ``episode``, policy ``actor+planner`` where present, else ``actor``, else
    ``planner``; None without rows."""
    if not rows:
        return None
    last = max(int(r["episode"]) for r in rows)
    at = [r for r in rows if int(r["episode"]) == last]
    for policy in EVAL_POLICIES:
        values = [float(r["reward"]) for r in at if r["policy"] == policy]
        if values:
            return float(np.mean(values))
    return None


Act = Callable[[MultiUAVEnv, Any], NDArray[np.float32]]


class Evaluator:
    """The evaluation episodes of one run (``config`` resolved, its scenario seed set).

    ``planner`` names the planner of the run (the Phase-1 planner, or the one in the loop);
    ``gamma`` and ``reward_scale`` are the learner's, for ``mc_mean``."""

    def __init__(self, config: Config, planner: str | None) -> None:
        self.config = config
        self.env_cfg = config.env
        self.planner_name = planner
        self.episodes = config.train.eval_episodes
        self.gamma = config.train.gamma
        self.reward_scale = config.train.reward_scale
        self._env: MultiUAVEnv | None = None
        self._planner_rows: list[dict[str, Any]] | None = None

    @property
    def env(self) -> MultiUAVEnv:
        if self._env is None:
            self._env = MultiUAVEnv(self.env_cfg)
        return self._env

    def seeds(self) -> list[int]:
        return [eval_seed(self.env_cfg.scenario_seed, j) for j in range(self.episodes)]

    def _planner(self, scenario: int) -> Planner:
        assert self.planner_name is not None
        return make_planner(self.planner_name, config=self.config.explore,
                            seed=eval_seed(self.env_cfg.scenario_seed, scenario))

    # -- the planner alone ----------------------------------------------------------------------
    def planner_rows(self, episode: int) -> list[dict[str, Any]]:
        """The planner's evaluation (computed on first use, then the same rows) at ``episode``."""
        if self._planner_rows is None:
            rows = []
            for j, s in enumerate(self.seeds()):
                plan = self._planner(j)
                rows.append(self._episode(j, s, _planner_act(plan), on_reset=plan.reset))
            self._planner_rows = rows
        return [{**r, "episode": episode, "policy": "planner"} for r in self._planner_rows]

    # -- a learner ------------------------------------------------------------------------------
    def learner_rows(self, model: Any, episode: int, with_planner: bool) -> list[dict[str, Any]]:
        """The actor alone and, with ``with_planner``, the actor with its planner, on every
        evaluation scenario at ``episode``. Critics and actor are put in evaluation mode (no
        dropout) and the training mode is restored after; no random stream of training is
        drawn from."""
        policy = model.policy
        was_training = policy.training
        policy.set_training_mode(False)
        try:
            rows = []
            kinds = ["actor", "actor+planner"] if with_planner and self.planner_name else ["actor"]
            for kind in kinds:
                for j, s in enumerate(self.seeds()):
                    probe = _Probe(model, self.gamma, self.reward_scale, j)
                    plan = self._planner(j) if kind == "actor+planner" else None
                    act = probe.actor_with(plan)
                    row = self._episode(j, s, act, on_reset=plan.reset if plan else None,
                                        probe=probe)
                    rows.append({**row, "episode": episode, "policy": kind})
            return rows
        finally:
            policy.set_training_mode(was_training)

    # -- one episode ----------------------------------------------------------------------------
    def _episode(self, scenario: int, seed: int, act: Act,
                 on_reset: Callable[[MultiUAVEnv], None] | None = None,
                 probe: _Probe | None = None) -> dict[str, Any]:
        res = run_episode(self.env, act, episode=0, phase="eval", seed=seed, on_reset=on_reset,
                          on_step=probe.reward if probe is not None else None)
        row = {k: v for k, v in res.metrics.items() if k not in ("phase", "reward_mean")}
        diagnostics = (probe.summary() if probe is not None else dict.fromkeys(
            ("planner_share", "entropy", "entropy_tanh", "saturation", "q_mean", "mc_mean"),
            math.nan))
        return {**row, "scenario": scenario, **diagnostics}


def _planner_act(plan: Planner) -> Act:
    return lambda env, _obs: plan.act(env)


class _Probe:
    """The deterministic actor of one evaluation episode, and what it measures on the way."""

    def __init__(self, model: Any, gamma: float, reward_scale: float, scenario: int) -> None:
        self.model = model
        self.gamma, self.scale = gamma, reward_scale
        self.gen = th.Generator().manual_seed(int(EVAL_STREAM + scenario))
        self.q: list[float] = []
        self.rewards: list[float] = []
        self.entropy: list[float] = []
        self.entropy_tanh: list[float] = []
        self.saturated: list[float] = []
        self.took_planner: list[bool] = []

    def actor_with(self, planner: Planner | None) -> Act:
        def act(env: MultiUAVEnv, obs: Any) -> NDArray[np.float32]:
            model = self.model
            with th.no_grad():
                obs_t, _ = model.policy.obs_to_tensor(obs)
                mean, log_std, _ = model.actor.get_action_dist_params(obs_t)
                a = th.tanh(mean)
                self._entropy(mean, log_std)
                self.saturated.append(float((a.abs() > SATURATED).float().mean()))
                action = a.numpy().reshape(1, -1)
                if planner is not None:
                    chosen = model.select(obs_t, action, planner.act(env), deterministic=True)
                    action, took = chosen.action, chosen.planner
                    self.took_planner.append(took)
                act_t = th.as_tensor(action, dtype=th.float32)
                self.q.append(float(model.q_value(obs_t, act_t)))
            return np.asarray(action, dtype=np.float32).reshape(-1)

        return act

    def _entropy(self, mean: th.Tensor, log_std: th.Tensor) -> None:
        """SAC's one-sample entropy estimate at this state, from the probe's own generator."""
        std = th.exp(log_std)
        eps = th.randn(mean.shape, generator=self.gen)
        u = mean + std * eps
        gauss = th.distributions.Normal(mean, std).log_prob(u).sum()
        tanh_term = th.log(1.0 - th.tanh(u) ** 2 + TANH_EPS).sum()
        self.entropy.append(float(-(gauss - tanh_term)))
        self.entropy_tanh.append(float(tanh_term))

    def reward(self, r: float) -> None:
        self.rewards.append(float(r) * self.scale)

    def summary(self) -> dict[str, float]:
        returns = np.zeros(len(self.rewards))
        g = 0.0
        for t in range(len(self.rewards) - 1, -1, -1):  # the episode ends in a true termination
            g = self.rewards[t] + self.gamma * g
            returns[t] = g
        share = float(np.mean(self.took_planner)) if self.took_planner else math.nan
        return {"planner_share": share, "entropy": float(np.mean(self.entropy)),
                "entropy_tanh": float(np.mean(self.entropy_tanh)),
                "saturation": float(np.mean(self.saturated)), "q_mean": float(np.mean(self.q)),
                "mc_mean": float(returns.mean())}
