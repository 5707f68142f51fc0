"""Behaviour cloning of SAC's actor on the Phase-1 demonstrations: the ``bc`` baseline (the
paper's "Behavior Cloning followed by reinforcement learning") and hbrl_plus's optional
pre-training (``train.bc_pretrain``).

`bc_pretrain` minimises the negative log-likelihood of the demonstrations' actions under SAC's
squashed-Gaussian actor (`actor_nll`); the critics are untouched.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import SAC

from hbrl.config import Config
from hbrl.storage.buffer import WarmStartBuffer

__all__ = ["BC_CLIP", "actor_nll", "bc_pretrain"]

BC_CLIP = 1.0 - 1e-6  #: demonstration actions are clipped inside (-1, 1) for the tanh NLL


# -- behaviour cloning ----------------------------------------------------------------------------

def _obs_tensor(obs: Any) -> Any:
    if isinstance(obs, dict):
        return {k: th.as_tensor(v, dtype=th.float32) for k, v in obs.items()}
    return th.as_tensor(obs, dtype=th.float32)


def _take(obs: Any, idx: th.Tensor) -> Any:
    return {k: v[idx] for k, v in obs.items()} if isinstance(obs, dict) else obs[idx]


def actor_nll(model: SAC, obs: Any, actions: th.Tensor) -> th.Tensor:
    """Mean negative log-likelihood of ``actions`` (B, 2N) under the squashed-Gaussian actor."""
    mean, log_std, _ = model.actor.get_action_dist_params(obs)
    # SAC without gSDE: a squashed diagonal Gaussian (the stub also allows gSDE's signature)
    dist = model.actor.action_dist.proba_distribution(mean, log_std)  # type: ignore[call-arg]  # SB3's distribution signatures differ per subclass; SAC's takes these two
    return -dist.log_prob(actions).mean()


def bc_pretrain(model: SAC, buf: WarmStartBuffer, config: Config, seed: int) -> list[float]:
    """Pre-train the actor on the buffer's state-action pairs by NLL (actions clipped to
    ``±(1 - 1e-6)``), Adam at ``train.bc_learning_rate``, ``train.bc_epochs`` epochs of
    ``train.bc_batch_size``; returns the mean NLL of each epoch. The critics are untouched."""
    from hbrl.envs.observation import unflatten_observations

    t = config.train
    obs = _obs_tensor(unflatten_observations(buf.config.env, buf.obs))  # "map": a Dict batch
    act = th.as_tensor(np.clip(buf.actions, -BC_CLIP, BC_CLIP), dtype=th.float32)
    opt = th.optim.Adam(model.actor.parameters(), lr=t.bc_learning_rate)
    gen = th.Generator().manual_seed(seed)
    model.actor.train()
    history = []
    n = len(act)
    for _ in range(t.bc_epochs):
        perm, total = th.randperm(n, generator=gen), 0.0
        for i in range(0, n, t.bc_batch_size):
            b = perm[i:i + t.bc_batch_size]
            loss = actor_nll(model, _take(obs, b), act[b])
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(b)
        history.append(total / n)
    model.actor.eval()
    return history
