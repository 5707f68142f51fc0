"""Train one policy shared by all UAVs on the PettingZoo API (REINFORCE, parameter sharing).

Every agent acts with the same Gaussian policy network on its own ego-centric observation
(`hbrl.envs.pettingzoo`) and learns from its own share of the paper's reward. Seconds on the small
preset::

    python examples/marl_shared_policy.py --episodes 10 --observation patch

Needs ``pip install 'hbrl[marl]'``. This is a minimal example of the API, not a tuned learner.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from torch import nn

from hbrl.envs.pettingzoo import parallel_env


class SharedPolicy(nn.Module):
    """Gaussian policy ``a ~ N(tanh(f(o)), sigma^2)`` with a learned log-std, for every agent."""

    def __init__(self, obs_dim: int, hidden: int = 64) -> None:
        super().__init__()
        self.body = nn.Sequential(nn.Linear(obs_dim, hidden), nn.Tanh(), nn.Linear(hidden, 2))
        self.log_std = nn.Parameter(torch.full((2,), -0.5))

    def dist(self, obs: torch.Tensor) -> torch.distributions.Normal:
        return torch.distributions.Normal(torch.tanh(self.body(obs)), self.log_std.exp())


def discounted(rewards: list[float], gamma: float) -> torch.Tensor:
    out, g = [], 0.0
    for r in reversed(rewards):
        g = r + gamma * g
        out.append(g)
    return torch.tensor(out[::-1], dtype=torch.float32)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--observation", choices=["state", "patch"], default="state")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--reward-scale", type=float, default=0.01)
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    env = parallel_env("small", observation=args.observation)
    agents = env.possible_agents
    obs_dim = env.observation_space(agents[0]).shape[0]
    policy = SharedPolicy(obs_dim)
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    for episode in range(args.episodes):
        obs, _ = env.reset(seed=args.seed + episode)
        logps: dict[str, list[torch.Tensor]] = {a: [] for a in agents}
        rewards: dict[str, list[float]] = {a: [] for a in agents}
        while env.agents:
            batch = torch.as_tensor(np.stack([obs[a] for a in env.agents]))
            d = policy.dist(batch)
            act = d.sample()
            logp = d.log_prob(act).sum(-1)
            actions = {a: act[i].clamp(-1, 1).numpy() for i, a in enumerate(env.agents)}
            live = list(env.agents)
            obs, rew, *_ = env.step(actions)
            for i, a in enumerate(live):
                logps[a].append(logp[i])
                rewards[a].append(rew[a] * args.reward_scale)
        returns = torch.stack([discounted(rewards[a], 0.99) for a in agents])  # (N, T)
        adv = (returns - returns.mean()) / (returns.std() + 1e-8)
        loss = -(torch.stack([torch.stack(logps[a]) for a in agents]) * adv).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        total = sum(sum(r) for r in rewards.values()) / args.reward_scale
        per_agent = ", ".join(f"{a} {sum(rewards[a]) / args.reward_scale:9.1f}" for a in agents)
        print(f"episode {episode + 1:3d}  return {total:10.1f}  ({per_agent})")


if __name__ == "__main__":
    main()
