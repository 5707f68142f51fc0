"""How Phase 2 uses the demonstrations beyond replay seeding: behaviour cloning, the SAC policy's
critics, the entropy coefficient and the planner in the loop (methods ``bc`` and ``hbrl_plus``).

* `bc_pretrain`: negative log-likelihood of the demonstrations' actions under SAC's
  squashed-Gaussian actor (the ``bc`` baseline; for ``hbrl_plus`` when ``train.bc_pretrain``).
* `policy_spec`: SB3's ``"MlpPolicy"`` for a Box observation, ``"MultiInputPolicy"`` for a Dict
  one; with ``train.critic_layer_norm`` critics whose hidden layers are Linear -> LayerNorm ->
  ReLU (RLPD, Ball et al. 2023), ``train.n_critics`` of them (SB3's ``n_critics``).
* `ent_coef`: ``train.ent_coef_init`` in SB3's form (``"auto"``, ``"auto_<init>"`` or a fixed
  value).
* The planner in the loop: `q_select` (IBRL, Hu et al. 2023: the actor's and the planner's
  proposals, the one with the larger min-over-critics Q is executed) and `ibrl_train` (SAC's update
  with the IBRL bootstrap); the roll-in horizon `roll_in_steps` (Jump-Start RL, Uchendu et al.
  2023) and the demo-ratio schedule `demo_ratio_at`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.common.torch_layers import CombinedExtractor, create_mlp
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.sac.policies import SACPolicy

from hbrl.buffer import WarmStartBuffer
from hbrl.config import Config, TrainConfig
from hbrl.methods import method_default
from hbrl.observation import CNN_MIN

__all__ = [
    "BC_CLIP", "LayerNormCritic", "LayerNormMultiInputPolicy", "LayerNormSACPolicy", "actor_nll",
    "bc_pretrain", "demo_ratio_at", "ent_coef", "ibrl_train", "map_extractor", "policy_class",
    "policy_spec", "q_select", "roll_in_steps",
]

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
    from hbrl.observation import unflatten_observations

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


# -- the SAC policy: LayerNorm critics, n critics, Dict observations ------------------------------

class LayerNormCritic(ContinuousCritic):
    """SB3's `ContinuousCritic` with LayerNorm after every hidden Linear layer (RLPD)."""

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Box,
                 net_arch: list[int], features_extractor: Any, features_dim: int,
                 activation_fn: type[th.nn.Module] = th.nn.ReLU, normalize_images: bool = True,
                 n_critics: int = 2, share_features_extractor: bool = True) -> None:
        super().__init__(observation_space, action_space, net_arch, features_extractor,
                         features_dim, activation_fn, normalize_images, 0,
                         share_features_extractor)
        self.n_critics = n_critics
        action_dim = int(np.prod(action_space.shape))
        for idx in range(n_critics):
            q_net = th.nn.Sequential(*create_mlp(features_dim + action_dim, 1, net_arch,
                                                 activation_fn,
                                                 post_linear_modules=[th.nn.LayerNorm]))
            self.add_module(f"qf{idx}", q_net)
            self.q_networks.append(q_net)


class LayerNormSACPolicy(SACPolicy):
    """SB3's SAC policy with `LayerNormCritic` critics."""

    def make_critic(self, features_extractor: Any = None) -> ContinuousCritic:
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return LayerNormCritic(**critic_kwargs).to(self.device)


class LayerNormMultiInputPolicy(LayerNormSACPolicy):
    """The same for Dict observations (SB3's ``MultiInputPolicy`` features extractor)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("features_extractor_class", CombinedExtractor)
        super().__init__(*args, **kwargs)


def policy_spec(train: TrainConfig, observation_space: spaces.Space) -> tuple[Any, dict[str, Any]]:
    """``(policy, policy_kwargs)`` for SB3's SAC: ``"MlpPolicy"`` (Box: "state", "patch") or
    ``"MultiInputPolicy"`` (Dict: "map"), net_arch ``train.hidden``; the LayerNorm classes with
    ``train.critic_layer_norm``; ``n_critics`` only when it differs from SB3's 2."""
    is_dict = isinstance(observation_space, spaces.Dict)
    kwargs: dict[str, Any] = {"net_arch": list(train.hidden)}
    if is_dict and map_extractor(train, observation_space) == "cnn":
        kwargs["normalize_images"] = False  # float channels on a unit scale: SB3 runs NatureCNN
    n_critics = int(method_default(train.method, "train.n_critics", train.n_critics))
    if n_critics != 2:
        kwargs["n_critics"] = n_critics
    if method_default(train.method, "train.critic_layer_norm", train.critic_layer_norm):
        return (LayerNormMultiInputPolicy if is_dict else LayerNormSACPolicy), kwargs
    return ("MultiInputPolicy" if is_dict else "MlpPolicy"), kwargs


def map_extractor(train: TrainConfig, observation_space: spaces.Space) -> str:
    """``"cnn"`` or ``"flatten"``: how the policy reads the ``"maps"`` of a Dict observation,
    ``train.map_extractor`` with ``"auto"`` resolved by the maps' size (`hbrl.observation.CNN_MIN`).

    With ``"cnn"`` one NatureCNN per network (actor, critic, target) feeds all ``n_critics`` Q heads;
    ``"flatten"`` gives each Q head a first layer as wide as the map (3 H W inputs)."""
    if train.map_extractor != "auto":
        return train.map_extractor
    maps = observation_space["maps"] if isinstance(observation_space, spaces.Dict) else None
    fits = maps is not None and maps.shape is not None and min(maps.shape[1:]) >= CNN_MIN
    return "cnn" if fits else "flatten"


def policy_class(policy: Any) -> type[SACPolicy]:
    """The class behind a `policy_spec` name."""
    return SAC.policy_aliases[policy] if isinstance(policy, str) else policy  # type: ignore[return-value]  # SB3 types policy_aliases values as BasePolicy classes


def ent_coef(train: TrainConfig) -> str | float:
    """SB3's ``ent_coef`` from ``train.ent_coef_init``: ``"auto"`` (learned, initial 1.0),
    ``"auto_<init>"`` (learned from ``init``) or a fixed number."""
    value = train.ent_coef_init
    return value if value.startswith("auto") else float(value)


# -- schedules ------------------------------------------------------------------------------------

def demo_ratio_at(train: TrainConfig, episodes_done: int) -> float:
    """RLPD's share of demonstrations per minibatch after ``episodes_done`` SAC episodes:
    ``demo_ratio``, decaying linearly to 0 over ``demo_decay_episodes`` (0: constant)."""
    if train.demo_decay_episodes == 0:
        return train.demo_ratio
    return train.demo_ratio * max(0.0, 1.0 - episodes_done / train.demo_decay_episodes)


def roll_in_steps(train: TrainConfig, episodes_done: int) -> int:
    """Jump-Start RL's horizon h: the planner flies the first h steps of an episode, h =
    ``roll_in_steps`` shrinking linearly to 0 over ``roll_in_decay_episodes`` (0: constant)."""
    if train.roll_in_decay_episodes == 0:
        return train.roll_in_steps
    frac = max(0.0, 1.0 - episodes_done / train.roll_in_decay_episodes)
    return round(train.roll_in_steps * frac)


# -- IBRL: the planner's proposal competes with the actor's -------------------------------------

def _min_q(critic: Any, obs: Any, actions: th.Tensor) -> th.Tensor:
    return th.min(th.cat(critic(obs, actions), dim=1), dim=1, keepdim=True)[0]


def q_select(model: SAC, obs: Any, actor_action: np.ndarray, planner_action: np.ndarray
             ) -> tuple[np.ndarray, bool]:
    """IBRL's acting rule: of the actor's and the planner's proposals ((1, 2N) each, in [-1, 1])
    the one with the larger min-over-critics Q(s, a). Returns it and whether it is the planner's."""
    with th.no_grad():
        obs_t, _ = model.policy.obs_to_tensor(obs)
        both = th.as_tensor(np.concatenate([actor_action, planner_action.reshape(1, -1)]),
                            dtype=th.float32)
        rep = {k: v.repeat(2, *([1] * (v.dim() - 1))) for k, v in obs_t.items()} \
            if isinstance(obs_t, dict) else obs_t.repeat(2, 1)
        q = _min_q(model.critic, rep, both)
    if float(q[1]) > float(q[0]):
        return both[1:].numpy(), True
    return actor_action, False


def ibrl_train(model: SAC, gradient_steps: int, batch_size: int) -> None:
    """SB3's SAC update with IBRL's bootstrap: the next action is the actor's sample a' or the
    planner's proposal mu(s') (stored with each transition), whichever has the larger
    min-over-target-critics value; the actor's keeps its entropy term,
    y = r + gamma (1 - d) max(Q'(s', a') - alpha log pi(a'|s'), Q'(s', mu(s')))."""
    model.policy.set_training_mode(True)
    optimizers = [model.actor.optimizer, model.critic.optimizer]
    if model.ent_coef_optimizer is not None:
        optimizers.append(model.ent_coef_optimizer)
    model._update_learning_rate(optimizers)
    rb: Any = model.replay_buffer
    logs: dict[str, list[float]] = {"ent_coef": [], "actor_loss": [], "critic_loss": []}
    for step in range(gradient_steps):
        data = rb.sample(batch_size, env=model._vec_normalize_env)
        planner_next = rb.last_next_planner_actions
        actions_pi, log_prob = model.actor.action_log_prob(data.observations)
        log_prob = log_prob.reshape(-1, 1)
        if model.ent_coef_optimizer is not None:
            assert model.log_ent_coef is not None and isinstance(model.target_entropy, float)
            alpha = th.exp(model.log_ent_coef.detach())
            loss = -(model.log_ent_coef * (log_prob + model.target_entropy).detach()).mean()
            model.ent_coef_optimizer.zero_grad()
            loss.backward()
            model.ent_coef_optimizer.step()
        else:
            alpha = model.ent_coef_tensor
        logs["ent_coef"].append(alpha.item())
        with th.no_grad():
            next_a, next_lp = model.actor.action_log_prob(data.next_observations)
            q_pi = _min_q(model.critic_target, data.next_observations, next_a)
            q_pi = q_pi - alpha * next_lp.reshape(-1, 1)
            q_mu = _min_q(model.critic_target, data.next_observations, planner_next)
            target = data.rewards + (1 - data.dones) * model.gamma * th.maximum(q_pi, q_mu)
        current = model.critic(data.observations, data.actions)
        critic_loss = 0.5 * sum(F.mse_loss(q, target) for q in current)
        model.critic.optimizer.zero_grad()
        critic_loss.backward()  # type: ignore[union-attr]  # the critic loss is a tensor once the batch is non-empty
        model.critic.optimizer.step()
        actor_loss = (alpha * log_prob - _min_q(model.critic, data.observations, actions_pi)).mean()
        model.actor.optimizer.zero_grad()
        actor_loss.backward()
        model.actor.optimizer.step()
        logs["critic_loss"].append(critic_loss.item())  # type: ignore[union-attr]  # the critic loss is a tensor once the batch is non-empty
        logs["actor_loss"].append(actor_loss.item())
        if step % model.target_update_interval == 0:
            polyak_update(model.critic.parameters(), model.critic_target.parameters(), model.tau)
            polyak_update(model.batch_norm_stats, model.batch_norm_stats_target, 1.0)
    model._n_updates += gradient_steps
    model.logger.record("train/n_updates", model._n_updates, exclude="tensorboard")
    for key, values in logs.items():
        model.logger.record(f"train/{key}", float(np.mean(values)))
